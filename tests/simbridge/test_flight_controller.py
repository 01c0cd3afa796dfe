"""The CTBR flight controller: the mixer against the wrench, step responses within bounds, both engines alike."""

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from skydodge.simbridge.airframe import Airframe
from skydodge.simbridge.config import WorldConfig
from skydodge.simbridge.dynamics import NumpyPhysics
from skydodge.simbridge.flight_controller import Mixer, RateControlConfig, RateController
from skydodge.simbridge.realism import RotorConfig, Rotors
from skydodge.simbridge.sim import GateDodgeSim
from skydodge.simbridge.world import PyBulletWorld

AF = Airframe()
HOVER_THRUST = 1.0 / AF.thrust_to_weight  # normalised collective that carries the weight


def test_mixer_gives_the_asked_wrench_when_it_fits():
    mixer = Mixer(AF)
    thrust = np.array([HOVER_THRUST, 0.5, 0.6])
    torque = np.array([[0.0, 0.0, 0.0], [0.3, -0.2, 0.1], [-0.1, 0.25, -0.2]])
    rpm, cut = mixer.mix(thrust, torque)
    t_n, tq = AF.wrench_body(rpm)
    np.testing.assert_allclose(t_n, thrust * 4 * mixer.f_max_n, rtol=1e-12)
    np.testing.assert_allclose(tq, torque * mixer.torque_max, rtol=1e-9, atol=1e-15)
    assert not cut.any()


def test_mixer_keeps_roll_and_pitch_and_cuts_yaw_when_saturated():
    mixer = Mixer(AF)
    rpm, cut = mixer.mix(np.array([0.9, 0.5]), np.array([[0.3, 0.0, 1.0], [1.0, 1.0, 0.0]]))
    assert (rpm >= 0).all() and (rpm <= AF.max_rpm * (1 + 1e-12)).all()
    _, tq = AF.wrench_body(rpm)
    assert tq[0, 0] == pytest.approx(0.3 * mixer.torque_max[0], rel=1e-9)  # roll kept (collective shifted)
    assert abs(tq[0, 2]) < mixer.torque_max[2] and cut[0].tolist() == [False, False, True]
    assert cut[1, 0] and cut[1, 1]  # both at full does not fit: scaled together, flagged for anti-windup


def _step_response(axis: int, amp_rad_s: float, rotors: RotorConfig | None = None) -> np.ndarray:
    fc = RateController(RateControlConfig(), AF, 1, 240)
    ph = NumpyPhysics(AF, 1, 240)
    ph.set_state(np.arange(1), np.array([[0.0, 0.0, 1.0]]), np.array([[0.0, 0.0, 0.0, 1.0]]), np.zeros((1, 3)),
                 np.zeros((1, 3)))
    if rotors is not None:
        ph.rotors = Rotors(rotors, 1, 240)
        ph.rotors.reset(np.arange(1), np.random.default_rng(0), AF.hover_rpm)
    sp = np.zeros((1, 3))
    sp[0, axis] = amp_rad_s
    out = []
    for _ in range(72):  # 0.3 s
        ph.step(fc.step(np.array([HOVER_THRUST]), sp, ph.omega_b_rad_s), 1)
        out.append(ph.omega_b_rad_s[0, axis] / amp_rad_s)
    return np.array(out)


def _rise_s(y: np.ndarray) -> float:
    return (np.argmax(y >= 0.9) - np.argmax(y >= 0.1)) / 240


@pytest.mark.parametrize("axis", [0, 1, 2], ids=["roll", "pitch", "yaw"])
@pytest.mark.parametrize("amp", [2.0, -8.0])
def test_rate_step_response_within_the_documented_bounds(axis, amp):
    """docs/world.md: rise (10-90 %) <= 40 ms, overshoot <= 10 %, within 2 % after 0.3 s."""
    y = _step_response(axis, amp)
    assert (y >= 0.9).any() and _rise_s(y) <= 0.040
    assert y.max() <= 1.10 and abs(y[-1] - 1.0) <= 0.02


def test_the_rate_loop_absorbs_a_30_ms_rotor_lag():
    y = _step_response(0, 2.0, RotorConfig(tau_s=0.03))
    assert _rise_s(y) <= 0.060 and y.max() <= 1.35 and abs(y[-1] - 1.0) <= 0.03


def test_pxs_d_gain_oscillates_at_240_hz_which_is_why_the_default_is_lower():
    fc_cfg = RateControlConfig(MC_ROLLRATE_D=0.003)
    fc = RateController(fc_cfg, AF, 1, 240)
    ph = NumpyPhysics(AF, 1, 240)
    ph.set_state(np.arange(1), np.array([[0.0, 0.0, 1.0]]), np.array([[0.0, 0.0, 0.0, 1.0]]), np.zeros((1, 3)),
                 np.zeros((1, 3)))
    y = []
    for _ in range(72):
        ph.step(fc.step(np.array([HOVER_THRUST]), np.array([[2.0, 0.0, 0.0]]), ph.omega_b_rad_s), 1)
        y.append(ph.omega_b_rad_s[0, 0] / 2.0)
    assert abs(y[-1] - 1.0) > 0.1  # no settling


def _fly_ctbr(sim, actions):
    rng = np.random.default_rng(3)
    sim.reset(rng, noise=False)
    path = []
    for a in actions:
        sim.step(a[None], rng)
        path.append(sim.physics.pos_m[0].copy())
    return np.array(path)


def test_ctbr_hovers_and_both_engines_track_it_alike():
    world = WorldConfig(action="ctbr").with_projectiles(False)
    hover = np.zeros(4)  # a0 = 0 is the hover collective, as a rotor action of 0 is the hover speed
    roll = hover + np.array([0.03, 0.02, 0.0, 0.01])
    actions = [hover] * 12 + [roll] * 3 + [hover] * 9  # 1 s: hold, a short rate pulse, hold
    numpy_path = _fly_ctbr(GateDodgeSim(world, 1), actions)
    pyb = PyBulletWorld(world)
    try:
        bullet_path = _fly_ctbr(pyb, actions)
    finally:
        pyb.close()
    np.testing.assert_allclose(numpy_path, bullet_path, atol=2e-3)
    assert abs(numpy_path[11, 2] - numpy_path[0, 2]) < 0.02  # the hover action holds the height
    assert np.abs(numpy_path[-1, :2] - numpy_path[11, :2]).max() > 0.01  # the pulse tilted it and it moved


def test_gymnasium_env_takes_ctbr_actions():
    env = gymnasium.make("skydodge/GateDodge-v0", engine="numpy", action="ctbr")
    assert env.unwrapped.world.action == "ctbr"
    check_env(env.unwrapped, skip_render_check=True)


def test_with_imu_errors_the_flight_controller_reads_the_gyro_and_the_policy_sees_that_sample():
    sim = GateDodgeSim(WorldConfig(action="ctbr", profile="real"), 4)
    rng = np.random.default_rng(5)
    sim.reset(rng)
    hover = np.tile([2 * HOVER_THRUST - 1.0, 0.0, 0.0, 0.0], (4, 1))
    obs, *_ = sim.step(hover, rng)
    np.testing.assert_allclose(obs[:, 3:6], sim._last_gyro, rtol=1e-6)  # float32 in the observation
    err = obs[:, 3:6] - sim.physics.omega_b_rad_s
    assert 0 < np.abs(err).max() < 0.2  # bias (σ 1 °/s) and white noise, not the truth



def test_ctbr_action_zero_is_the_hover_collective():
    world = WorldConfig(action="ctbr")
    fc = RateController(world.rate_control, world.airframe, 3, world.physics_hz)
    thrust, rates = fc.action_to_setpoint(np.array([[0.0, 0.0, 0.0, 0.0], [1.0, 1.0, -1.0, 0.5], [-1.0, 0, 0, 0]]))
    assert HOVER_THRUST == pytest.approx(1.0 / world.airframe.thrust_to_weight)
    np.testing.assert_allclose(thrust, [HOVER_THRUST, 1.0, 0.0])  # -1 asks 2 T_h - 1 < 0: no thrust
    np.testing.assert_allclose(rates[1], np.radians([720.0, -720.0, 270.0]))
    assert fc.hover_thrust_n == pytest.approx(HOVER_THRUST)
