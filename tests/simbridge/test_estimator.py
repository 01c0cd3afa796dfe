"""The state estimate (issue 32): its noise statistics, its delay exact in physics steps in both engines, the
bridge's ATTITUDE_QUATERNION / LOCAL_POSITION_NED as PX4 sends them, and the companion reading them (not the
truth) over the wire."""

import numpy as np
import pytest
from skydodge.companion.app import Companion
from skydodge.companion.config import CompanionConfig
from skydodge.companion.state import StateDecoder
from skydodge.simbridge import bridge as br
from skydodge.simbridge.config import WorldConfig
from skydodge.simbridge.realism import PROFILES, Estimator, EstimatorConfig
from skydodge.simbridge.rewards import RewardConfig
from skydodge.simbridge.sim import GateDodgeSim
from skydodge.skywire import mavlink as mv
from skydodge.skywire.frames import matrix_to_rpy, quat_multiply, quat_to_matrix

HZ = 240


def _rotvec_between(q_true, q_est):
    """Small rotation (m, 3) that takes q_true to q_est in the body frame: q_est = q_true ⊗ exp(δ)."""
    inv = q_true * np.array([-1.0, -1.0, -1.0, 1.0])
    d = quat_multiply(inv, q_est)
    d *= np.sign(d[:, 3:4])
    return 2.0 * d[:, :3]  # small angles: the vector part is half the rotation vector


def test_estimate_noise_and_bias_have_their_statistics():
    cfg = EstimatorConfig(vel_noise_m_s=0.05, vel_bias_sigma_m_s=0.1, att_noise_rad=0.01, att_bias_sigma_rad=0.02)
    n, rng = 20_000, np.random.default_rng(5)
    est = Estimator(cfg, n, HZ)
    est.reset(np.arange(n), rng)
    assert est.vel_bias.std() == pytest.approx(0.1, rel=0.03) and est.att_bias.std() == pytest.approx(0.02, rel=0.03)
    q = np.tile([0.1, -0.2, 0.3, 0.9], (n, 1))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    v = np.tile([1.0, -2.0, 0.5], (n, 1))
    v1, q1 = est.corrupt(v, q, rng)
    v2, q2 = est.corrupt(v, q, rng)
    white = v1 - v - est.vel_bias
    assert white.std() == pytest.approx(0.05, rel=0.03) and np.abs(white.mean(axis=0)).max() < 2e-3
    assert (v1 - v).std() == pytest.approx(np.hypot(0.05, 0.1), rel=0.03)
    # two samples: the same bias, independent noise (their difference has σ·√2, no bias)
    assert (v2 - v1).std() == pytest.approx(0.05 * np.sqrt(2), rel=0.03)
    turn = _rotvec_between(q, q1)
    assert np.abs(np.linalg.norm(q1, axis=1) - 1.0).max() < 1e-12
    assert (turn - est.att_bias).std() == pytest.approx(0.01, rel=0.04)
    assert np.abs((turn - est.att_bias).mean(axis=0)).max() < 5e-4
    assert (_rotvec_between(q, q2) - turn).std() == pytest.approx(0.01 * np.sqrt(2), rel=0.04)


def _world(**est):
    return WorldConfig(realism={"estimator": est}).with_projectiles(False)


def _fly(world, seed=3, ticks=12, one_step=False):
    """Control steps of a random flight; per tick the observation, and per physics step the true velocity and
    attitude (roll/pitch/yaw), starting with the start state."""
    sim, rng, act_rng = GateDodgeSim(world, 1), np.random.default_rng(seed), np.random.default_rng(seed + 1)
    sim.reset(rng)
    ph = sim.physics
    obs, truth = [sim.observe()[0]], [np.r_[ph.vel_m_s[0], matrix_to_rpy(quat_to_matrix(ph.quat_xyzw))[0]]]
    for _ in range(ticks):
        a = act_rng.uniform(-0.4, 0.4, (1, 4))
        rpm = world.airframe.action_to_rpm(a)
        if one_step:  # the physics a step at a time, recording each step's truth
            for _ in range(world.substeps):
                sim.step_physics(rpm, 1)
                ph = sim.physics
                truth.append(np.r_[ph.vel_m_s[0], matrix_to_rpy(quat_to_matrix(ph.quat_xyzw))[0]])
            o = sim.update_task(a, rng)[0]
        else:
            o = sim.step(a, rng)[0]
        obs.append(o[0])
    return np.array(obs), np.array(truth)


@pytest.mark.parametrize("delay_steps", [1, 3, 10, 13, 25])
def test_estimate_delay_is_exact_in_physics_steps(delay_steps):
    """With noise off the observation's velocity and attitude at tick k are the truth of step k·10 − d, bit for
    bit (float32), and the truth's physics is not touched by the estimate (the split steps are the same steps)."""
    _, truth = _fly(WorldConfig().with_projectiles(False), one_step=True)
    obs, _ = _fly(_world(delay_s=delay_steps / HZ))
    for k in range(len(obs)):
        j = max(0, 10 * k - delay_steps)
        np.testing.assert_array_equal(obs[k, 0:3], truth[j, 0:3].astype(np.float32), err_msg=f"tick {k}")
        np.testing.assert_array_equal(obs[k, 6:9], truth[j, 3:6].astype(np.float32), err_msg=f"tick {k}")


def test_estimate_leaves_the_physics_and_the_rest_of_the_observation_alone():
    ideal_obs, _ = _fly(WorldConfig().with_projectiles(False))
    real_obs, _ = _fly(_world(vel_noise_m_s=0.1, att_bias_sigma_rad=0.02, delay_s=0.02))
    np.testing.assert_array_equal(real_obs[:, 9:], ideal_obs[:, 9:])  # actions, gate, projectiles: the truth
    np.testing.assert_array_equal(real_obs[:, 3:6], ideal_obs[:, 3:6])  # the rate is the gyro's, not the estimate's
    assert np.abs(real_obs[:, 0:3] - ideal_obs[:, 0:3]).max() > 0.05


def test_real_profile_has_an_estimate_and_ideal_none():
    assert PROFILES["real"].estimator.active and not PROFILES["ideal"].estimator.active
    assert GateDodgeSim(WorldConfig(), 2).estimator is None
    sim = GateDodgeSim(WorldConfig(profile="real"), 4000)
    rng = np.random.default_rng(0)
    sim.reset(rng, noise=False)
    err = sim.observe()[:, 0:3] - sim.physics.vel_m_s  # at the start: the start state with bias and one noise draw
    e = PROFILES["real"].estimator
    assert err.std() == pytest.approx(np.hypot(e.vel_noise_m_s, e.vel_bias_sigma_m_s), rel=0.05)


def _bridge(world):
    from skydodge.simbridge.world import PyBulletWorld

    b = br.SitlBridge(world, br.BridgeConfig(gps_hz=0))
    b._enc = mv.Encoder(1, 1)
    b._build_packers()
    b._sim = PyBulletWorld(b.world, RewardConfig.for_phase(2))
    b._sim.reset(np.random.default_rng(1))
    b._reset_sensors(1, 0)
    return b


def _wire(b, steps, rpm):
    """pymavlink messages of each physics step's sample, and the true (position, velocity, quaternion) of each."""
    mav = mv.dialect().MAVLink(None, 2, 2)
    out, truth = [], []
    for step in range(steps):
        ph = b._sim.physics
        truth.append(np.r_[ph.pos_m[0], ph.vel_m_s[0], ph.quat_xyzw[0]])
        out.append(mav.parse_buffer(b._sample_bytes(br.time_usec_of_step(step, HZ))))
        b._sim.step_physics(rpm, 1)
    return out, np.array(truth)


def test_bridge_sends_the_delayed_estimate_as_px4_does_and_not_the_truth():
    d = 5
    b = _bridge(_world(delay_s=d / HZ))
    try:
        rpm = b.world.airframe.action_to_rpm(np.array([[0.3, 0.1, 0.2, 0.3]]))
        msgs, truth = _wire(b, 40, rpm)
    finally:
        b._sim.close()
    for step, ms in enumerate(msgs):
        types = [m.get_type() for m in ms]
        assert types == ["ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "HIL_SENSOR"]  # no HIL_STATE_QUATERNION
        att, lpos, imu = ms
        assert att.time_boot_ms == lpos.time_boot_ms == br.time_usec_of_step(step, HZ) // 1000
        x, y, z = truth[max(0, step - d), 0:3]
        ve, vn, vu = truth[max(0, step - d), 3:6]
        np.testing.assert_allclose([lpos.x, lpos.y, lpos.z, lpos.vx, lpos.vy, lpos.vz], [y, x, -z, vn, ve, -vu],
                                   atol=1e-6, rtol=1e-6)
        qx, qy, qz, qw = truth[max(0, step - d), 6:10]
        s = np.sqrt(0.5)
        np.testing.assert_allclose([att.q1, att.q2, att.q3, att.q4],
                                   [s * (qw + qz), s * (qx + qy), s * (qx - qy), s * (qw - qz)], atol=1e-6)
        assert (att.rollspeed, att.pitchspeed, att.yawspeed) == (imu.xgyro, imu.ygyro, imu.zgyro)
    assert np.abs(truth[:, 3:6]).max() > 0.05  # it did move: the delay shows


def test_companion_reads_the_estimate_over_the_wire_in_the_real_profile():
    """Bridge (real) -> pymavlink -> companion: the state is the estimate's (delayed, noisy), not the truth."""
    world = WorldConfig(profile="real").with_projectiles(False)
    b = _bridge(world)
    try:
        rpm = b.world.airframe.action_to_rpm(np.array([[0.3, 0.1, 0.2, 0.3]]))
        msgs, truth = _wire(b, 30, rpm)
    finally:
        b._sim.close()
    dec = StateDecoder(source="auto")
    for ms in msgs:
        sample = [r for m in ms if (r := dec.on_message(m)) is not None][-1]
    state, why = dec.state(sample, np.zeros(4), 50_000)
    assert why == "" and dec.reading == "estimate" and "HIL_STATE_QUATERNION" not in dec.counts
    lpos = [m for m in msgs[-1] if m.get_type() == "LOCAL_POSITION_NED"][0]
    np.testing.assert_allclose(state[0:3], [lpos.vy, lpos.vx, -lpos.vz], atol=1e-6)  # ENU of the estimate
    true_v = truth[-1, 3:6]
    assert 1e-3 < np.abs(state[0:3] - true_v).max() < 0.5  # the estimate's errors, not the truth
    cfg = CompanionConfig(state_source="estimate")
    assert Companion(cfg).decoder.reading == "estimate"


def _pack(enc, t_usec, truth_v_cm_s=(100, -200, 0), est_v=(0.5, 0.25, -0.125), est=True, truth=True):
    data = b""
    if truth:
        data += enc.packer("HIL_STATE_QUATERNION")(t_usec, [1, 0, 0, 0], 0, 0, 0, 0, 0, 1000, *truth_v_cm_s,
                                                   0, 0, 0, 0, 0)
    if est:
        q = np.array([np.cos(0.25), np.sin(0.25), 0, 0])  # roll 0.5 rad about north
        data += (enc.packer("ATTITUDE_QUATERNION")(t_usec // 1000, *q, 0, 0, 0, [0] * 4)
                 + enc.packer("LOCAL_POSITION_NED")(t_usec // 1000, 0, 0, 0, *est_v))
    if truth:  # the truth again after the estimate: order does not matter
        data += enc.packer("HIL_STATE_QUATERNION")(t_usec, [1, 0, 0, 0], 0, 0, 0, 0, 0, 1000, *truth_v_cm_s,
                                                   0, 0, 0, 0, 0)
    data += enc.packer("HIL_SENSOR")(t_usec, 0, 0, -9.81, 0, 0, 0, 0.2, 0, 0.4, 1000, 0, 10, 15, 0x1BFF, 0)
    return mv.dialect().MAVLink(None, 9, 9).parse_buffer(data)


@pytest.mark.parametrize("source", ["auto", "estimate", "truth"])
def test_state_source_decides_which_messages_the_state_comes_from(source):
    dec, enc = StateDecoder(source=source), mv.Encoder(1, 1)
    sample = [r for m in _pack(enc, 41_667) if (r := dec.on_message(m)) is not None][-1]
    state, why = dec.state(sample, np.zeros(4), 50_000)
    assert why == ""
    if source == "truth":
        np.testing.assert_allclose(state[0:3], [-2.0, 1.0, 0.0], atol=1e-6)
        assert dec.ignored == {"ATTITUDE_QUATERNION": 1, "LOCAL_POSITION_NED": 1}
    else:  # NED (0.5, 0.25, -0.125) -> ENU (0.25, 0.5, 0.125); roll about north = pitch about ENU's y (FLU)
        np.testing.assert_allclose(state[0:3], [0.25, 0.5, 0.125], atol=1e-6)
        assert dec.ignored["HIL_STATE_QUATERNION"] == (2 if source == "estimate" else 1)
        assert dec.reading == "estimate"


def test_estimate_only_refuses_the_truth_and_the_stale_rule_holds():
    """state_source=estimate never flies on HIL_STATE_QUATERNION; estimate messages that stop trip the failsafe
    once older than state_max_age_s (the delay is in the values: PX4 stamps the sample it publishes with)."""
    enc = mv.Encoder(1, 1)
    dec = StateDecoder(source="estimate")
    sample = [r for m in _pack(enc, 41_667, est=False) if (r := dec.on_message(m)) is not None][-1]
    assert dec.state(sample, np.zeros(4), 50_000) == (None, "no attitude/velocity estimate yet")
    dec = StateDecoder(source="auto")
    for m in _pack(enc, 41_667, truth=False):
        dec.on_message(m)
    later = [r for m in _pack(enc, 41_667 + 62_500, est=False) if (r := dec.on_message(m)) is not None][-1]
    state, why = dec.state(later, np.zeros(4), 50_000)
    assert state is None and why == "attitude estimate is 63.2 ms old"  # the truth that came after: not taken
    with pytest.raises(ValueError, match="state source"):
        StateDecoder(source="ekf")
