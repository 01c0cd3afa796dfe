"""Barometer and magnetometer errors (issue 32): their statistics, HIL_SENSOR (the lockstep bridge) and HIGHRES_IMU
(the PX4-like endpoint) decoded by pymavlink, on a stream of their own, and ideal's exact values."""

import types

import numpy as np
import pytest
from skydodge.simbridge import bridge as br
from skydodge.simbridge.autopilot import AutopilotConfig
from skydodge.simbridge.config import WorldConfig
from skydodge.simbridge.px4_endpoint import Px4Endpoint
from skydodge.simbridge.realism import PROFILES, Baro, BaroConfig, Mag, MagConfig
from skydodge.simbridge.rewards import RewardConfig
from skydodge.simbridge.world import PyBulletWorld
from skydodge.skywire import mavlink as mv
from skydodge.skywire.config import ConfigError, load_config
from skydodge.skywire.frames import altitude_m_from_pressure_hpa

HZ = 240
BARO = {"noise_pa": 5.0, "bias_sigma_pa": 20.0}
MAG = {"noise_gauss": 0.01, "bias_sigma_gauss": 0.05}


def test_baro_and_mag_noise_and_bias_have_their_statistics():
    n, rng = 20_000, np.random.default_rng(4)
    baro, mag = Baro(BaroConfig(**BARO), n), Mag(MagConfig(**MAG), n)
    baro.reset(np.arange(n), rng)
    mag.reset(np.arange(n), rng)
    assert baro.bias_pa.std() == pytest.approx(20.0, rel=0.03) and mag.bias_gauss.std() == pytest.approx(0.05, rel=0.03)
    p = np.full(n, 95_000.0)
    p1, p2 = baro.measure(p, rng), baro.measure(p, rng)
    assert (p1 - p - baro.bias_pa).std() == pytest.approx(5.0, rel=0.03)
    assert (p2 - p1).std() == pytest.approx(5.0 * np.sqrt(2), rel=0.03)  # the same bias, independent noise
    b = np.tile([0.2, -0.1, 0.4], (n, 1))
    white = mag.measure(b, rng) - b - mag.bias_gauss
    np.testing.assert_allclose(white.std(axis=0), 0.01, rtol=0.04)
    assert np.abs(white.mean(axis=0)).max() < 5e-4


def _world(**realism):
    return WorldConfig(realism=realism).with_projectiles(False)


def _bridge(world, episode=0):
    b = br.SitlBridge(world, br.BridgeConfig(gps_hz=0))
    b._enc = mv.Encoder(1, 1)
    b._build_packers()
    b._sim = PyBulletWorld(b.world, RewardConfig.for_phase(2))
    b._sim.reset(np.random.default_rng(1))
    b._reset_sensors(1, episode)
    return b


def _hil_sensors(world, steps=480, episode=0):
    """Each physics step's HIL_SENSOR (pymavlink), the exact sample it came from (hovering), and the bridge's baro
    and magnetometer (None where off)."""
    mav = mv.dialect().MAVLink(None, 2, 2)
    b = _bridge(world, episode)
    out, truth = [], []
    try:
        rpm = np.full((1, 4), b.world.airframe.hover_rpm)
        for step in range(steps):
            ph = b._sim.physics
            truth.append(br.sensor_sample(ph.pos_m[0].tolist(), ph.quat_xyzw[0].tolist(), ph.vel_m_s[0].tolist(),
                                          ph.omega_b_rad_s[0].tolist(), ph.accel_m_s2[0].tolist(),
                                          b.cfg.home_alt_m))
            out.append([m for m in mav.parse_buffer(b._sample_bytes(br.time_usec_of_step(step, HZ)))
                        if m.get_type() == "HIL_SENSOR"][0])
            b._sim.step_physics(rpm, 1)
    finally:
        b._sim.close()
    return out, truth, (b._baro, b._mag)


def test_hil_sensor_carries_the_baro_and_mag_errors_the_config_asks():
    msgs, truth, (baro, mag) = _hil_sensors(_world(baro=BARO, mag=MAG))
    p_err = np.array([(m.abs_pressure - s["abs_pressure_hpa"]) * 100.0 for m, s in zip(msgs, truth)])  # Pa
    assert p_err.std() == pytest.approx(5.0, rel=0.1)  # white noise about the flight's bias
    assert p_err.mean() == pytest.approx(baro.bias_pa[0], abs=4 * 5.0 / np.sqrt(len(msgs)))
    # the pressure altitude is the ISA altitude of the pressure sent (float32 on the wire)
    np.testing.assert_allclose([m.pressure_alt for m in msgs],
                               altitude_m_from_pressure_hpa(np.array([m.abs_pressure for m in msgs])), atol=2e-3)
    m_err = np.array([[m.xmag, m.ymag, m.zmag] for m in msgs]) - np.array([s["mag_frd"] for s in truth])
    np.testing.assert_allclose(m_err.std(axis=0), 0.01, rtol=0.12)
    np.testing.assert_allclose(m_err.mean(axis=0), mag.bias_gauss[0], atol=4 * 0.01 / np.sqrt(len(msgs)))
    again, _, _ = _hil_sensors(_world(baro=BARO, mag=MAG), steps=40)
    assert [m.abs_pressure for m in again] == [m.abs_pressure for m in msgs[:40]]  # a stream per episode: repeatable
    other, _, _ = _hil_sensors(_world(baro=BARO, mag=MAG), steps=40, episode=1)
    assert other[0].abs_pressure != msgs[0].abs_pressure


def test_ideal_sends_the_exact_values_and_the_imus_draws_do_not_move():
    msgs, truth, sensors = _hil_sensors(_world(), steps=24)
    assert sensors == (None, None)
    f32 = np.float32
    for m, s in zip(msgs, truth):
        assert m.abs_pressure == f32(s["abs_pressure_hpa"]) and m.pressure_alt == f32(s["alt_m"])
        assert [m.xmag, m.ymag, m.zmag] == [f32(v) for v in s["mag_frd"]]
    imu = {"gyro_noise_density": 1e-3, "accel_bias_sigma": 0.1}
    alone, _, _ = _hil_sensors(_world(imu=imu), steps=24)
    with_baro, _, _ = _hil_sensors(_world(imu=imu, baro=BARO, mag=MAG), steps=24)
    fields = ("xgyro", "ygyro", "zgyro", "xacc", "yacc", "zacc")
    assert [[getattr(m, k) for k in fields] for m in alone] == [[getattr(m, k) for k in fields] for m in with_baro]


def test_the_px4_endpoints_highres_imu_has_the_same_errors():
    world = WorldConfig(action="ctbr", start="ground", realism={"baro": BARO, "mag": MAG}).with_projectiles(False)
    ep = Px4Endpoint(world, AutopilotConfig())
    ep._sim = PyBulletWorld(ep.world, RewardConfig.for_phase(2))
    link = types.SimpleNamespace(enc=mv.Encoder(1, 1))
    mav = mv.dialect().MAVLink(None, 2, 2)
    try:
        ep._sim.reset(np.random.default_rng(0))  # landed: the truth stays put
        ph = ep._sim.physics
        exact = br.sensor_sample(ph.pos_m[0].tolist(), ph.quat_xyzw[0].tolist(), ph.vel_m_s[0].tolist(),
                                 ph.omega_b_rad_s[0].tolist(), ph.accel_m_s2[0].tolist(), ep.cfg.home_alt_m)
        msgs = []
        for _ in range(480):
            ep._snap = None  # a new step's sample
            msgs += mav.parse_buffer(ep._message("HIGHRES_IMU", link))
    finally:
        ep._sim.close()
    p_err = np.array([m.abs_pressure for m in msgs]) * 100.0 - exact["abs_pressure_hpa"] * 100.0
    assert p_err.std() == pytest.approx(5.0, rel=0.1)
    np.testing.assert_allclose([m.pressure_alt for m in msgs],
                               altitude_m_from_pressure_hpa(np.array([m.abs_pressure for m in msgs])), atol=2e-3)
    m_err = np.array([[m.xmag, m.ymag, m.zmag] for m in msgs]) - np.array(exact["mag_frd"])
    np.testing.assert_allclose(m_err.std(axis=0), 0.01, rtol=0.12)


def test_real_profile_has_baro_and_mag_errors_ideal_none_and_bad_values_are_refused():
    assert PROFILES["real"].baro.active and PROFILES["real"].mag.active
    assert not PROFILES["ideal"].baro.active and not PROFILES["ideal"].mag.active
    assert br.SitlBridge(WorldConfig(profile="real"), br.BridgeConfig())._baro is not None
    for bad in ("realism.baro.noise_pa=-1", "realism.mag.noise_gauss=2", "realism.baro.bias_sigma_pa=1e4"):
        with pytest.raises(ConfigError, match=bad.split("=")[0].replace(".", r"\.")):
            load_config(WorldConfig, None, ["profile=real", bad])
