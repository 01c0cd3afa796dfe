"""Rotor dynamics and IMU errors against their closed forms and statistics; the profiles."""

import math

import numpy as np
import pytest
from skydodge.simbridge.config import WorldConfig
from skydodge.simbridge.realism import PROFILES, Imu, ImuConfig, RotorConfig, Rotors
from skydodge.simbridge.sim import GateDodgeSim
from skydodge.skywire.config import ConfigError, load_config

from tests.helpers import assert_engines_agree, scripted_path

HZ = 240


@pytest.mark.parametrize("tau_s", [0.01, 0.03, 0.1])
def test_rotor_lag_is_the_first_order_step_response(tau_s):
    rotors = Rotors(RotorConfig(tau_s=tau_s), 1, HZ)
    rotors.reset(np.arange(1), np.random.default_rng(0), 0.0)
    cmd = np.full((1, 4), 20_000.0)
    got = np.array([rotors.step(cmd)[0, 0] for _ in range(120)])
    t_s = np.arange(1, 121) / HZ
    np.testing.assert_allclose(got, 20_000.0 * (1.0 - np.exp(-t_s / tau_s)), rtol=1e-9)


def test_rotor_delay_holds_the_command_back_whole_steps():
    rotors = Rotors(RotorConfig(delay_s=0.0125), 1, HZ)  # 3 physics steps at 240 Hz
    rotors.reset(np.arange(1), np.random.default_rng(0), 100.0)
    seen = [rotors.step(np.full((1, 4), 100.0 + k))[0, 0] for k in range(1, 8)]
    assert seen == [100.0, 100.0, 100.0, 101.0, 102.0, 103.0, 104.0]


def test_rotor_spread_scales_thrust_per_rotor_within_its_range():
    rotors = Rotors(RotorConfig(coeff_spread=0.05), 500, HZ)
    rotors.reset(np.arange(500), np.random.default_rng(1), 10_000.0)
    acting = rotors.step(np.full((500, 4), 10_000.0))
    factor = (acting / 10_000.0) ** 2  # what multiplies kf · ω² (and km · ω²)
    assert factor.min() >= 0.95 and factor.max() <= 1.05 and factor.std() > 0.02


def test_imu_white_noise_bias_and_walk_have_their_statistics():
    cfg = ImuConfig(gyro_noise_density=2e-4, gyro_bias_sigma=0.02, accel_noise_density=2e-3, accel_bias_sigma=0.2)
    n, rng = 4000, np.random.default_rng(2)
    imu = Imu(cfg, n, HZ)
    imu.reset(np.arange(n), rng)
    assert imu.gyro_bias.std() == pytest.approx(0.02, rel=0.03)
    assert imu.accel_bias.std() == pytest.approx(0.2, rel=0.03)
    bias = imu.gyro_bias.copy()
    g, a = imu.measure(np.zeros((n, 3)), np.zeros((n, 3)), rng)
    assert (g - bias).std() == pytest.approx(2e-4 * math.sqrt(HZ), rel=0.03)  # density × √rate per sample
    assert np.abs((g - bias).mean()) < 1e-4
    walk = Imu(ImuConfig(gyro_bias_walk=1e-3), n, HZ)
    walk.reset(np.arange(n), rng)
    for _ in range(HZ):  # one second of samples: the bias has walked K √t
        walk.measure(np.zeros((n, 3)), np.zeros((n, 3)), rng)
    assert walk.gyro_bias.std() == pytest.approx(1e-3, rel=0.05)


def test_imu_white_noise_averages_down_as_white_noise_does():
    """Allan-like check: the mean of m samples has σ / √m (no correlation between samples)."""
    imu = Imu(ImuConfig(gyro_noise_density=1e-3), 1, HZ)
    rng = np.random.default_rng(3)
    x = np.array([imu.measure(np.zeros((1, 3)), np.zeros((1, 3)), rng)[0][0] for _ in range(24_000)])
    sigma = 1e-3 * math.sqrt(HZ)
    for m in (1, 24, 240):
        means = x[: len(x) // m * m].reshape(-1, m, 3).mean(axis=1)
        assert means.std() == pytest.approx(sigma / math.sqrt(m), rel=0.12), m


def test_ideal_is_todays_world_and_draws_nothing_extra():
    """Nothing of the realism runs in ideal (the pinned eval, tests/tools/test_same_scores.py, holds it bit for
    bit); real draws its rotor factors and IMU biases from the episode's generator."""
    assert WorldConfig(profile="ideal") == WorldConfig() and not WorldConfig().realism.rotors.active
    states = []
    for profile in ("ideal", "real"):
        sim, rng = GateDodgeSim(WorldConfig(profile=profile), 2), np.random.default_rng(4)
        sim.reset(rng)
        states.append(rng.random())
        assert (sim.physics.rotors is None and sim.imu is None and sim.wind is None) == (profile == "ideal")
    assert states[0] != states[1]


def test_real_profile_values_can_be_overridden_and_bad_ones_are_refused():
    w = load_config(WorldConfig, None, ["profile=real", "realism.rotors.tau_s=0.05"])
    assert w.realism.rotors.tau_s == 0.05 and w.realism.imu == PROFILES["real"].imu
    assert WorldConfig.model_validate(w.model_dump(mode="json")) == w  # a saved config reads back as it was
    for bad, field in (("realism.imu.gyro_noise_density=-1", "realism.imu.gyro_noise_density"),
                       ("realism.rotors.tau_s=2", "realism.rotors.tau_s"), ("profile=wet", "profile")):
        with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
            load_config(WorldConfig, None, ["profile=real", bad])


def test_real_profile_engines_agree_and_each_is_deterministic():
    world = WorldConfig(profile="real").with_projectiles(False)
    numpy_path = assert_engines_agree(world, 7)
    ideal_path = scripted_path(GateDodgeSim(WorldConfig().with_projectiles(False), 1), 7)
    assert np.abs(ideal_path[: len(numpy_path)] - numpy_path[: len(ideal_path)]).max() > 0.01  # it does differ
