"""Wind (issue 32): the gusts' Gauss-Markov statistics, the drag of the air's velocity in closed form in both
engines, engine parity in a gusty wind, the draws per episode, ideal untouched, bad values refused."""

import math

import numpy as np
import pytest
from skydodge.simbridge.config import WorldConfig
from skydodge.simbridge.realism import PROFILES, Wind, WindConfig
from skydodge.simbridge.sim import GateDodgeSim
from skydodge.simbridge.world import PyBulletWorld
from skydodge.skywire.config import ConfigError, load_config

from tests.helpers import assert_engines_agree, scripted_path

HZ = 240
STILL = {"start_pos_noise_m": 0.0, "start_att_noise_deg": 0.0, "start_vel_noise_m_s": 0.0}


def _world(**wind):
    return WorldConfig(**STILL, realism={"wind": wind}).with_projectiles(False)


def test_gusts_have_their_stationary_sigma_and_autocorrelation():
    """From the stationary start the gusts keep σ per axis; corr(x(t), x(t + Δt)) = e^(−Δt/τ); the mean is the drawn
    wind, horizontal, its speed within the range and its direction uniform."""
    cfg = WindConfig(speed_min_m_s=1.0, speed_max_m_s=3.0, gust_sigma_m_s=0.5, gust_vertical_sigma_m_s=0.3,
                     gust_tau_s=0.25)
    n = 4000
    wind = Wind(cfg, n, HZ)
    wind.reset(np.arange(n), np.random.default_rng(0))
    speed = np.hypot(*wind.mean_m_s[:, :2].T)
    assert 1.0 <= speed.min() < 1.01 and 2.99 < speed.max() <= 3.0 and not wind.mean_m_s[:, 2].any()
    heading = np.arctan2(wind.mean_m_s[:, 1], wind.mean_m_s[:, 0])
    assert np.abs(np.exp(1j * heading).mean()) < 0.05  # uniform on the circle
    x0 = wind.step() - wind.mean_m_s
    lags = (12, 60, 120)  # 50, 250, 500 ms
    seen = {}
    for k in range(1, max(lags) + 1):
        x = wind.step() - wind.mean_m_s
        if k in lags:
            seen[k] = x
    sigma = np.array([0.5, 0.5, 0.3])
    for k, x in seen.items():
        np.testing.assert_allclose(x.std(axis=0), sigma, rtol=0.04)  # stationary
        corr = (x0 * x).mean(axis=0) / (x0.std(axis=0) * x.std(axis=0))
        np.testing.assert_allclose(corr, math.exp(-k / HZ / 0.25), atol=0.04)
    assert np.abs(np.concatenate(list(seen.values())).mean(axis=0)).max() < 0.02


def test_each_env_has_its_own_gust_stream():
    """Each env's gusts come from its own stream, seeded at its reset: another env's reset does not move them."""
    cfg = WindConfig(gust_sigma_m_s=0.5, gust_tau_s=2.0)
    runs = []
    for reset_other in (False, True):
        wind = Wind(cfg, 3, HZ)
        wind.reset(np.arange(3), np.random.default_rng(1))
        out = []
        for k in range(200):  # past three blocks of draws
            if reset_other and k == 70:
                wind.reset(np.array([2]), np.random.default_rng(9))
            out.append(wind.step().copy())
        runs.append(np.array(out))
    np.testing.assert_array_equal(runs[0][:, :2], runs[1][:, :2])
    assert not np.array_equal(runs[0][70:, 2], runs[1][70:, 2])


@pytest.mark.parametrize("engine", ["numpy", "pybullet"])
def test_a_drone_at_rest_in_the_wind_feels_the_drag_of_the_air_speed(engine):
    """Level at the hover command from rest: the thrust holds the weight, and the drag on the velocity relative to the
    air, −d·(0 − w), is the only force left: a = d·w / m on every axis, |F| = d·|w| for a constant wind."""
    for wind in ({"speed_min_m_s": 2.0, "speed_max_m_s": 2.0},
                 {"speed_min_m_s": 1.0, "speed_max_m_s": 3.0, "gust_sigma_m_s": 0.8, "gust_vertical_sigma_m_s": 0.5,
                  "gust_tau_s": 1.0}):
        world = _world(**wind)
        sim = GateDodgeSim(world, 1) if engine == "numpy" else PyBulletWorld(world)
        try:
            sim.reset(np.random.default_rng(3), noise=False)
            af = world.airframe
            sim.step_physics(np.full((1, 4), af.hover_rpm), 1)
            air = sim.wind.mean_m_s[0] + sim.wind.gust_m_s[0]  # the air's velocity over that step
            a = sim.physics.accel_m_s2[0].copy()
        finally:
            if engine == "pybullet":
                sim.close()
        np.testing.assert_allclose(a, af.drag_kg_s * air / af.mass_kg, rtol=1e-6, atol=1e-9)
        if "gust_sigma_m_s" not in wind:  # a constant wind: exactly its speed's drag, horizontal
            assert np.linalg.norm(a * af.mass_kg) == pytest.approx(af.drag_kg_s * 2.0, rel=1e-6)
            assert abs(a[2]) < 1e-9


def test_engines_agree_in_a_gusty_wind_and_the_wind_moves_the_flight():
    world = WorldConfig(realism={"wind": {"speed_min_m_s": 2.0, "speed_max_m_s": 3.0, "gust_sigma_m_s": 0.8,
                                          "gust_vertical_sigma_m_s": 0.4, "gust_tau_s": 1.0}}).with_projectiles(False)
    numpy_path = assert_engines_agree(world, 5)
    still = scripted_path(GateDodgeSim(WorldConfig().with_projectiles(False), 1), 5)
    assert np.abs(still[:24] - numpy_path[:24]).max() > 0.01


def test_ideal_has_no_wind_real_has_one_and_bad_values_are_refused():
    assert not PROFILES["ideal"].wind.active and PROFILES["real"].wind.active
    assert GateDodgeSim(WorldConfig(), 1).wind is None and GateDodgeSim(WorldConfig(), 1).physics.wind is None
    assert isinstance(GateDodgeSim(WorldConfig(profile="real"), 1).physics.wind, Wind)
    for bad, field in (("realism.wind.gust_sigma_m_s=-1", "realism.wind.gust_sigma_m_s"),
                       ("realism.wind.speed_max_m_s=40", "realism.wind.speed_max_m_s"),
                       ("realism.wind.gust_tau_s=0", "realism.wind"),
                       ("realism.wind.speed_min_m_s=3.5", "realism.wind")):
        with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
            load_config(WorldConfig, None, ["profile=real", bad])
    with pytest.raises(ConfigError, match="gust_tau_s must be > 0"):
        load_config(WorldConfig, None, ["profile=real", "realism.wind.gust_tau_s=0"])
