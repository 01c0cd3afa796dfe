"""The companion in flight-controller mode flying a CTBR vision policy (issue 33): the state it builds from the
autopilot's estimate messages, the setpoint it sends for an action, the refusal of a rotor policy, and the whole
sequence (take-off, handover, policy ticks, land) as `skydodge fly --fc px4`: endpoint and companion as two
OS processes. The policies are tiny random ones built here (nothing depends on trained weights)."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from skydodge.companion.offboard import EXIT_SETUP, OffboardConfig, ctbr_wire_setpoint, run_offboard
from skydodge.companion.state import policy_state
from skydodge.simbridge.autopilot import AutopilotConfig, Px4Model
from skydodge.simbridge.bridge import sensor_sample
from skydodge.simbridge.config import WorldConfig
from skydodge.simbridge.flight_controller import RateController
from skydodge.simbridge.rewards import RewardConfig
from skydodge.simbridge.sim import GateDodgeSim
from skydodge.skywire.ctbr import ctbr_action, ctbr_setpoint
from skydodge.skywire.frames import rpy_to_quat
from skydodge.tools.cli import main
from skydodge.tools.fly_px4 import layout_episode


def make_ddmp_zoo(zoo: Path, action: str = "ctbr") -> Path:
    """A tiny DDMP whose checkpoint (ddm.pt's training world) says it commands ``action``, exported to its
    pipeline graph. Its head's last layer is zero: it always asks action 0 (CTBR: hover thrust, no rates)."""
    import torch
    from skydodge.policies.detector import Detector, fingerprint
    from skydodge.policies.export import export_pipeline
    from skydodge.policies.networks import Z_DIM, HistoryModel, PolicyHead

    zoo.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    det = Detector(widths=(4, 4, 8, 8, 8)).eval()
    with torch.no_grad():  # an untrained detector sits near 0.5 objectness: make it see nothing (parity)
        for conv in det.pred:
            conv.bias[0::5] = -8.0
    ddm, head = HistoryModel("transformer", Z_DIM, history=4, layers=1).eval(), PolicyHead().eval()
    with torch.no_grad():
        head.out.weight.zero_()
        head.out.bias.zero_()
    torch.save({"state_dict": det.state_dict(), "model": {"widths": det.widths}}, zoo / "detector.pt")
    torch.save({"state_dict": ddm.state_dict(), "model": ddm.spec(), "head_state_dict": head.state_dict(),
                "detector": fingerprint(det), "world": WorldConfig(action=action).model_dump(mode="json")},
               zoo / "ddm.pt")
    export_pipeline("ddmp", zoo, zoo)
    return zoo


@pytest.fixture(scope="module")
def ctbr_ddmp_zoo(tmp_path_factory) -> Path:
    return make_ddmp_zoo(tmp_path_factory.mktemp("ctbr_ddmp"), "ctbr")


def _sim_state(pos, rpy, vel, omega_flu, prev_action):
    """The simulator's 13-d policy state (obs[0:13]) of a vehicle state, and that state's MAVLink messages' values
    as the autopilot endpoint sends them (sensor_sample: NED velocity, FRD rates, NED<-FRD quaternion)."""
    world = WorldConfig(action="ctbr")
    sim = GateDodgeSim(world, 1, RewardConfig.for_phase(2))
    sim.reset(np.random.default_rng(0))
    q = rpy_to_quat(np.asarray(rpy, float))
    sim.physics.set_state(np.arange(1), np.array([pos], float), q[None], np.array([vel], float),
                          np.array([omega_flu], float))
    sim.prev_action[:] = prev_action
    obs = sim.observe()[0, :13]
    s = sensor_sample(list(pos), q.tolist(), list(vel), list(omega_flu), [0.0, 0.0, 0.0], 0.0)
    return obs, s


def test_the_state_from_the_estimate_messages_is_the_simulators():
    prev = np.array([0.3, -0.2, 0.1, -1.0])
    cases = [((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.5, 0.0, 0.0)),
             ((2.0, -1.0, 1.5), (0.2, -0.3, 1.0), (1.5, -0.7, 0.4), (0.4, -1.1, 2.0)),
             ((0.0, 1.0, 2.0), (-0.6, 0.4, -2.8), (-0.3, 2.0, -1.0), (-3.0, 0.2, -0.7))]
    for pos, rpy, vel, omega in cases:
        obs, s = _sim_state(pos, rpy, vel, omega, prev)
        got = policy_state(s["vel_ned"], s["gyro_frd"], s["q_ned_frd_wxyz"], prev)
        np.testing.assert_allclose(got, obs, rtol=0, atol=2e-6)
        assert got.dtype == np.float32
    # Closed form: heading north (NED yaw 0 = ENU yaw +90°), rolled 10° right (FRD), flying north at 2 m/s and
    # climbing at 1 m/s; rates FRD p, q, r = 0.1, 0.2, 0.3.
    roll = math.radians(10.0)
    q_wxyz = (math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0)
    got = policy_state((2.0, 0.0, -1.0), (0.1, 0.2, 0.3), q_wxyz, np.zeros(4))
    np.testing.assert_allclose(got[0:3], [0.0, 2.0, 1.0], atol=1e-6)  # ENU: east 0, north 2, up 1
    np.testing.assert_allclose(got[3:6], [0.1, -0.2, -0.3], atol=1e-6)  # FLU
    np.testing.assert_allclose(got[6:9], [roll, 0.0, math.pi / 2], atol=1e-6)  # ENU<-FLU: roll 10° (FLU), yaw 90°
    assert not got[9:].any()


def test_the_setpoint_of_an_action_is_the_simulators():
    world = WorldConfig(action="ctbr")
    fc = RateController(world.rate_control, world.airframe, 1, world.physics_hz)
    cfg = OffboardConfig()
    assert cfg.hover_thrust == pytest.approx(fc.hover_thrust_n, rel=1e-12)  # the defaults are the world's
    assert np.radians(cfg.rate_max_deg_s) == pytest.approx(fc.g["max_rate"], rel=0)
    autopilot = Px4Model(AutopilotConfig(), world.airframe, world.rate_control)
    rng = np.random.default_rng(1)
    actions = np.concatenate([rng.uniform(-1.2, 1.2, (200, 4)), [[0, 0, 0, 0], [1, 1, 1, 1], [-1, -1, -1, -1],
                                                                 [0.5, 1, -1, 1]]])
    for a in actions:
        want_t, want_r_flu = fc.action_to_setpoint(a[None])
        thrust, rates_frd = ctbr_wire_setpoint(a, fc.hover_thrust_n, fc.g["max_rate"])
        assert thrust == want_t[0]
        # the wire's FRD rates, taken back to FLU as the autopilot does, are the simulator's (to float32)
        np.testing.assert_allclose(rates_frd * [1, -1, -1], want_r_flu[0], rtol=2e-7, atol=0)
        r32 = rates_frd.astype(np.float32)
        assert autopilot.setpoint(0x80, tuple(float(r) for r in r32), float(np.float32(thrust)), 0.0) is None, a
    assert ctbr_wire_setpoint(np.zeros(4), fc.hover_thrust_n, fc.g["max_rate"])[0] == fc.hover_thrust_n
    # the endpoint's task takes a setpoint back to its action with the inverse (where the thrust is not clipped)
    a = rng.uniform(-1.0, 1.0, (100, 4))
    a[:, 0] = rng.uniform(-0.79, 1.0, 100)  # above -T_h / (1 - T_h) = -0.8: a thrust above 0
    t, r = ctbr_setpoint(a, fc.hover_thrust_n, fc.g["max_rate"])
    np.testing.assert_allclose(ctbr_action(t, r, fc.hover_thrust_n, fc.g["max_rate"]), a, rtol=0, atol=1e-12)


def test_a_rotor_policy_cannot_fly_a_flight_controller(tmp_path):
    zoo = make_ddmp_zoo(tmp_path / "rotors", "rotors")
    # refused before the camera or the link is opened: nothing listens on these ports
    code, stats = run_offboard(OffboardConfig(policy="ddmp", zoo=str(zoo), camera="sim:tcp:127.0.0.1:9",
                                              connect="udpin:127.0.0.1:0", connect_timeout_s=0.5))
    assert code == EXIT_SETUP
    why = stats["exit_reason"]
    assert "policy ddmp commands rotors" in why and "ddmp-pipeline.onnx" in why  # the file that says so
    assert "cannot fly a flight controller" in why
    res = CliRunner().invoke(main, ["companion", "--fc", "px4", "--policy", "ddmp", "--zoo", str(zoo), "--camera",
                                    "sim:tcp:127.0.0.1:9", "--set", "connect_timeout_s=0.5"])
    assert res.exit_code == EXIT_SETUP and "commands rotors" in res.output
    res = CliRunner().invoke(main, ["fly", "--fc", "px4", "--policy", "ddmp", "--zoo", str(zoo), "--layouts", "1"])
    assert res.exit_code == 2 and "commands rotors" in res.output
    res = CliRunner().invoke(main, ["companion", "--fc", "px4", "--policy", "teacher"])
    assert res.exit_code == 2 and "privileged" in res.output
    res = CliRunner().invoke(main, ["companion", "--fc", "px4", "--policy", "ddmp"])
    assert res.exit_code == 2 and "camera" in res.output
    res = CliRunner().invoke(main, ["fly", "--fc", "px4", "--layouts", "1"])  # the default teacher: no
    assert res.exit_code == 2 and "--policy" in res.output
    res = CliRunner().invoke(main, ["fly", "--fc", "px4", "--policy", "teacher", "--layouts", "1"])
    assert res.exit_code == 2 and "privileged" in res.output
    res = CliRunner().invoke(main, ["fly", "--fc", "px4", "--policy", "ddmp", "--tlog", "x.tlog"])
    assert res.exit_code == 2 and "--tlog" in res.output


def test_the_companions_tick_needs_onnxruntime_alone(ctbr_ddmp_zoo):
    code = ("import sys; import numpy as np; from skydodge.companion.offboard import ctbr_wire_setpoint; "
            "from skydodge.companion.state import policy_state; "
            "from skydodge.companion.runtime import check_action, make_policy; "
            f"p = make_policy('ddmp', 'onnx', __import__('pathlib').Path({str(ctbr_ddmp_zoo)!r})); "
            "check_action(p, 'ctbr', 'test'); "
            "s = policy_state((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), np.zeros(4)); "
            "a = p.act(s, None, np.zeros((120, 160, 3), np.uint8)); "
            "t, r = ctbr_wire_setpoint(a, 1 / 2.25, np.radians([720.0, 720.0, 540.0])); "
            "assert abs(t - 1 / 2.25) < 1e-6 and not r.any(), (t, r); "
            "bad = [m for m in ('torch', 'skydodge.simbridge', 'pybullet', 'skydodge.policies', 'onnx') "
            "if m in sys.modules]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_a_layout_scores_its_first_episode_from_the_handover():
    def ev(t, kind, **kw):
        return {"t_s": t, "event": kind, **kw}

    events = [ev(3.0, "crash", cause="tilt"), ev(3.5, "projectile_fired"),  # take-off: not the policy's
              ev(5.2, "projectile_fired"), ev(6.0, "gate_passed", gate=0), ev(7.5, "gate_passed", gate=1),
              ev(8.0, "crash", cause="projectile"), ev(9.0, "gate_passed", gate=2)]
    endpoint = {"stats": {"task_events": events}}
    comp = {"policy_time_boot_ms": [5000, 12000]}
    ep, before = layout_episode(endpoint, comp, 0, 5, 24.0)
    assert (ep.gates_passed, ep.gate_times_s, ep.crash_cause, ep.success) == (2, [1.0, 2.5], "projectile", False)
    assert ep.duration_s == 3.0 and ep.projectiles_fired == 1 and before == 1
    ep, _ = layout_episode(endpoint, {"policy_time_boot_ms": [5000, 7000]}, 0, 5, 24.0)  # flown 2 s: no crash
    assert (ep.gates_passed, ep.crash_cause, ep.duration_s) == (1, "none", pytest.approx(2.0 + 1 / 24, abs=1e-3))
    ep, _ = layout_episode(endpoint, {"policy_time_boot_ms": [5000, 7000]}, 5, 5, 24.0)  # then stopped streaming
    assert ep.crash_cause == "stopped_streaming"
    ep, _ = layout_episode(endpoint, comp, 0, 2, 24.0)  # two gates is the whole course: success at the second
    assert ep.success and ep.crash_cause == "none" and ep.duration_s == 2.5


@pytest.mark.multiprocess
def test_fly_fc_px4_takes_off_hands_over_and_flies_the_policy(ctbr_ddmp_zoo, tmp_path):
    res = CliRunner().invoke(main, ["fly", "--fc", "px4", "--policy", "ddmp", "--zoo", str(ctbr_ddmp_zoo),
                                    "--layouts", "1", "--seconds", "3", "--seed-base", "4", "--no-projectiles",
                                    "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output[res.output.index("{"):])
    assert out["fc"] == "px4" and out["action"] == "ctbr" and out["policy"] == "ddmp" and out["runtime"] == "onnx"
    assert out["layouts"] == 1 and out["episodes"] == 1 and out["seed_base"] == 4 and out["seconds_per_layout"] == 3
    for key in ("gates_passed_mean", "success_rate", "time_to_gate_mean_s", "crash_causes", "profile", "per_layout"):
        assert key in out
    lay = out["wire"]["layouts"][0]
    comp = lay["companion"]
    assert lay["companion_exit"] == 0 and comp["exit_reason"] == "flown, landed and disarmed"
    assert lay["endpoint_exit"] == 0  # stopped by SIGTERM after the flight, results written
    assert comp["modes_seen"] == ["AUTO.LOITER", "OFFBOARD", "AUTO.LAND"]
    assert comp["acks"]["400:0"] >= 1 and comp["acks"]["176:0"] >= 1  # armed, Offboard accepted
    assert comp["action"] == "ctbr" and comp["takeoff_s"] > 0
    assert abs(comp["handover"]["height_m"] - 0.94) <= 0.05  # took off to the policies' start height
    assert comp["policy_ticks"] >= 0.8 * 3 * 24 and 20.0 < comp["policy_hz"] < 26.0
    # its action is 0: exactly the hover thrust and no rates, finite and taken by the autopilot
    assert comp["thrust_range"] == [pytest.approx(1 / 2.25, abs=1e-5)] * 2 and comp["max_abs_rate_frd_rad_s"] == [0] * 3
    ep = lay["endpoint"]
    assert ep["took_off"] and not ep["setpoints_rejected"] and not ep["armed"]
    assert ep["camera_frames"] >= comp["policy_ticks"]
