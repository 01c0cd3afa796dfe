"""The bridge and the companion as two OS processes over TCP: flights, garbage, lost companions, signing."""

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from skydodge.simbridge.bridge import step_of_time_usec, time_usec_of_step
from skydodge.simbridge.config import WorldConfig

from tests.conftest import TEST_SIGNING_KEY

pytestmark = pytest.mark.multiprocess

CLI = [sys.executable, "-m", "skydodge.tools.cli"]


def off_the_sample_clock(t_usec: int) -> int:
    """A client's own clock reading, moved 1 us off when it lands on a sample's time by chance (sample times
    are rounded to the microsecond, so odd and even ones occur): the bridge checks any time that is a sample's."""
    hz = WorldConfig().physics_hz
    return t_usec + 1 if time_usec_of_step(step_of_time_usec(t_usec, hz), hz) == t_usec else t_usec


def start_sitl(tmp: Path, *args: str) -> tuple[subprocess.Popen, dict]:
    ready = tmp / "ready.json"
    ready.unlink(missing_ok=True)
    proc = subprocess.Popen(CLI + ["sitl", "--port", "0", "--camera-port", "0", "--ready-file", str(ready),
                                   "--results-json", str(tmp / "bridge.json"), *args],
                            stdout=open(tmp / "sitl.log", "wb"), stderr=subprocess.STDOUT, start_new_session=True)
    t0 = time.monotonic()
    while not ready.is_file():
        assert proc.poll() is None, (tmp / "sitl.log").read_text()
        assert time.monotonic() - t0 < 60
        time.sleep(0.05)
    return proc, json.loads(ready.read_text())


def start_companion(tmp: Path, port: int, zoo: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen(CLI + ["companion", "--connect", f"tcp:127.0.0.1:{port}", "--zoo", str(zoo),
                                   "--stats-json", str(tmp / "companion.json"), *args],
                            stdout=open(tmp / "companion.log", "wb"), stderr=subprocess.STDOUT,
                            start_new_session=True)


def stop(*procs):
    for p in procs:
        if p is not None and p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(5)


@pytest.mark.parametrize("spin_s", [0.0, 0.001], ids=["blocking", "polling"])
def test_fly_over_tcp_matches_in_process_eval(teacher_zoo, spin_s):
    from skydodge.companion.runtime import make_policy
    from skydodge.policies.evaluate import EvalConfig, evaluate
    from skydodge.simbridge.config import WorldConfig
    from skydodge.tools.sitl import fly

    cfg = EvalConfig(layouts=2, seconds=2.0, seed_base=3)
    wire = fly("teacher", "onnx", cfg, zoo=teacher_zoo, spin_s=spin_s)
    local = evaluate(make_policy("teacher", "onnx", teacher_zoo), WorldConfig(), cfg)
    for k in ("episodes", "gates_passed_mean", "crash_causes", "projectiles_encountered_mean",
              "gate_in_view_fraction"):  # the bridge counts control steps and the gate's view as eval does
        assert wire[k] == local[k], k
    assert 0.0 < wire["gate_in_view_fraction"] <= 1.0
    assert [r["seed"] for r in wire["per_layout"]] == [3, 4]
    br, comp = wire["wire"]["bridge"], wire["wire"]["companion"]
    assert br["steps"] == comp["samples"] and br["ticks"] == comp["ticks"] > 0
    assert br["stale_commands"] == br["parser"]["garbage_bytes"] == 0
    assert comp["failsafe"]["entries"] == 0 and comp["exit_reason"] == "run end"
    assert comp["events"]["episode_end"] == wire["episodes"]
    assert br["spin_s"] == spin_s


def test_other_rates_and_airframe_travel_to_the_companion(teacher_zoo):
    """ctrl_hz reaches the companion in SKYDODGE_EPISODE, thrust-to-weight through fly(): still the same episodes."""
    from skydodge.companion.runtime import make_policy
    from skydodge.policies.evaluate import EvalConfig, evaluate
    from skydodge.simbridge.config import WorldConfig
    from skydodge.skywire.config import load_config
    from skydodge.tools.sitl import fly

    overrides = ("ctrl_hz=48", "airframe.thrust_to_weight=2.5")
    cfg = EvalConfig(layouts=1, seconds=1.5, seed_base=1)
    wire = fly("teacher", "onnx", cfg, zoo=teacher_zoo, overrides=overrides)
    local = evaluate(make_policy("teacher", "onnx", teacher_zoo), load_config(WorldConfig, None, overrides), cfg)
    for k in ("episodes", "gates_passed_mean", "crash_causes", "projectiles_encountered_mean"):
        assert wire[k] == local[k], k
    assert wire["wire"]["bridge"]["ticks"] * 5 == wire["wire"]["bridge"]["steps"]


class FaultProxy(threading.Thread):
    """TCP proxy between bridge and companion that injects one kind of fault into both directions
    (seeded, so a mode's outcome repeats): ``garbage`` bytes every few chunks, ``chunks`` of one byte,
    ``delay`` (1-3 ms jitter per chunk), ``drop`` (a chunk now and then lost), ``duplicate`` (a chunk
    now and then sent twice), ``close`` (both links closed after some chunks)."""

    GARBAGE = b"\x00\x13garbage\xfd\x05\x00\x00zz\xfe\x01junk"

    def __init__(self, target_port: int, mode: str = "garbage", every: int = 40) -> None:
        super().__init__(daemon=True)
        self.srv = socket.create_server(("127.0.0.1", 0))
        self.port = self.srv.getsockname()[1]
        self.target_port, self.mode, self.every = target_port, mode, every
        self.injected = 0
        self._lock = threading.Lock()

    def run(self) -> None:
        client, _ = self.srv.accept()
        upstream = socket.create_connection(("127.0.0.1", self.target_port))
        for s in (client, upstream):
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        threading.Thread(target=self.pump, args=(upstream, client, 1), daemon=True).start()
        self.pump(client, upstream, 2)

    def pump(self, src: socket.socket, dst: socket.socket, seed: int) -> None:
        import random

        rng, n = random.Random(seed), 0
        try:
            while data := src.recv(65536):
                n += 1
                due = n % self.every == 0
                if self.mode == "garbage" and due:
                    dst.sendall(self.GARBAGE)
                elif self.mode == "chunks":
                    for k in range(len(data)):
                        dst.sendall(data[k:k + 1])
                    continue
                elif self.mode == "delay":
                    time.sleep(rng.uniform(0.001, 0.003))
                elif self.mode == "drop" and due and rng.random() < 0.5:
                    with self._lock:
                        self.injected += 1
                    continue
                elif self.mode == "duplicate" and due:
                    dst.sendall(data)
                elif self.mode == "close" and n > 100:
                    break
                if due:
                    with self._lock:
                        self.injected += 1
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass


def _through_proxy(tmp_path, teacher_zoo, mode, seconds="2"):
    sitl, info = start_sitl(tmp_path, "--layouts", "1", "--seconds", seconds, "--companion-timeout", "5")
    proxy = FaultProxy(info["port"], mode)
    proxy.start()
    comp = start_companion(tmp_path, proxy.port, teacher_zoo)
    try:
        code = sitl.wait(90)
        comp_code = comp.wait(20)
    finally:
        stop(sitl, comp)
    res = json.loads((tmp_path / "bridge.json").read_text())
    stats = json.loads((tmp_path / "companion.json").read_text())
    return proxy, code, comp_code, res, stats


def test_garbage_is_skipped_and_counted_and_the_flight_goes_on(tmp_path, teacher_zoo):
    proxy, code, _, res, stats = _through_proxy(tmp_path, teacher_zoo, "garbage")
    assert code == 0, (tmp_path / "sitl.log").read_text()
    assert proxy.injected > 2
    assert res["error"] is None and sum(e["duration_s"] for e in res["episodes"]) >= 2.0
    p = res["stats"]["parser"]
    assert p["garbage_bytes"] + p["crc_errors"] + p["unknown_ids"] > 0  # bridge side: our parser
    assert stats["framing"]["garbage_bytes"] > 0  # companion side: framing, then pymavlink decode
    assert stats["exit_reason"] == "run end"


@pytest.mark.parametrize("mode", ["chunks", "delay", "drop", "duplicate", "close"])
def test_faults_on_the_wire_end_as_they_should(tmp_path, teacher_zoo, mode):
    """What each fault does to a flight: it goes on (counted where it shows) or, closed, ends with exit 3."""
    proxy, code, comp_code, res, stats = _through_proxy(tmp_path, teacher_zoo, mode, seconds="1")
    st = res["stats"]
    if mode == "close":
        assert code == 3 and ("closed the link" in res["error"] or "link broken" in res["error"])
        assert comp_code == 3 and stats["exit_reason"] != "run end"
        return
    assert code == 0 and res["error"] is None, (tmp_path / "sitl.log").read_text()
    assert stats["exit_reason"] == "run end" and sum(e["duration_s"] for e in res["episodes"]) >= 1.0
    if mode in ("chunks", "delay"):  # bytes as they came, only later or in pieces: nothing lost, nothing counted
        assert st["resent_samples"] == st["stale_commands"] == 0
        assert st["parser"]["garbage_bytes"] == st["parser"]["crc_errors"] == 0
    elif mode == "drop":  # a lost chunk costs its frames: the unanswered sample is sent again
        assert proxy.injected > 0 and st["resent_samples"] > 0
    elif mode == "duplicate":  # the same frames twice: answered once, the second answer stale
        assert proxy.injected > 0 and stats["repeated_samples"] + st["stale_commands"] > 0


@pytest.mark.parametrize("how", ["kill", "stop"])
def test_a_lost_companion_is_reported_within_the_timeout(tmp_path, teacher_zoo, how):
    timeout = 1.0
    sitl, info = start_sitl(tmp_path, "--layouts", "1", "--seconds", "600", "--companion-timeout", str(timeout))
    comp = start_companion(tmp_path, info["port"], teacher_zoo, "--tlog", str(tmp_path / "c.tlog"))
    try:
        t0 = time.monotonic()
        while not (tmp_path / "c.tlog").is_file() or (tmp_path / "c.tlog").stat().st_size < 20_000:
            assert time.monotonic() - t0 < 30 and comp.poll() is None, (tmp_path / "companion.log").read_text()
            time.sleep(0.05)
        os.killpg(comp.pid, signal.SIGKILL if how == "kill" else signal.SIGSTOP)
        t_lost = time.monotonic()
        code = sitl.wait(timeout + 10)
        elapsed = time.monotonic() - t_lost
    finally:
        if comp.poll() is None:
            os.killpg(comp.pid, signal.SIGCONT)
        stop(sitl, comp)
    assert code == 3
    assert elapsed < timeout + 1.5
    res = json.loads((tmp_path / "bridge.json").read_text())
    if how == "kill":  # the kernel closes its socket: EOF or reset, reported at once
        assert "closed the link" in res["error"] or "link broken" in res["error"]
    else:  # alive but silent: the timeout
        assert "no HIL_ACTUATOR_CONTROLS" in res["error"]


def test_disarmed_commands_keep_the_rotors_off(tmp_path):
    """A companion that answers every sample disarmed (at full command): the drone falls, IMU reads ~0."""
    from skydodge.simbridge.bridge import BridgeConfig, SitlBridge
    from skydodge.simbridge.config import WorldConfig
    from skydodge.skywire import mavlink as mv

    cfg = BridgeConfig(port=0, layouts=1, seconds=0.1, projectiles=False, companion_timeout_s=5.0, linger_s=0.2)
    bridge = SitlBridge(WorldConfig(start_pos_noise_m=0.0, start_att_noise_deg=0.0, start_vel_noise_m_s=0.0), cfg)
    bridge.open()
    runner = threading.Thread(target=lambda: setattr(bridge, "code", bridge.run()), daemon=True)
    runner.start()
    conn = mv.mavlink_connection(f"tcp:127.0.0.1:{bridge.port}", source_system=1, source_component=191)
    enc = mv.Encoder(1, 191)
    act = enc.packer("HIL_ACTUATOR_CONTROLS")
    acc_z, alts = [], []
    try:
        while runner.is_alive():
            m = conn.recv_match(blocking=True, timeout=0.5)
            if m is None:
                continue
            if m.get_type() == "HIL_SENSOR":
                acc_z.append(m.zacc)
                alts.append(m.pressure_alt)
                conn.write(act(m.time_usec, [1.0] * 4, 0, 1))  # mode 0: disarmed
    finally:
        runner.join(10)
        conn.close()
        res = bridge.result()
        bridge.close()
    st = res["stats"]
    assert bridge.code == 0
    assert st["disarmed_steps"] == st["steps"] > 50
    (ep,) = res["episodes"]
    assert ep["crash_cause"] == "ground"
    assert alts[0] - alts[-1] > 0.8  # fell about a metre
    # Free fall: the accelerometer reads ~0 but for the linear drag, drag/m * v (up to ~1 m/s^2 here).
    drag_per_kg = WorldConfig().airframe.drag_kg_s / WorldConfig().airframe.mass_kg
    v_down = 9.81 * np.arange(len(acc_z)) / 240.0
    np.testing.assert_allclose(acc_z[2:-3], -drag_per_kg * v_down[1:-4], rtol=0.1, atol=0.02)


def test_signed_link(tmp_path, teacher_zoo):
    from skydodge.policies.evaluate import EvalConfig
    from skydodge.tools.sitl import fly

    res = fly("teacher", "onnx", EvalConfig(layouts=1, seconds=1.0), zoo=teacher_zoo, signing_key=TEST_SIGNING_KEY)
    br, comp = res["wire"]["bridge"], res["wire"]["companion"]
    assert br["parser"]["frames"] > 0 and br["parser"]["unsigned_rejected"] == 0
    assert comp["signing"]["good"] > 0 and comp["signing"]["rejected"] == 0


@pytest.mark.parametrize("side", ["bridge", "companion"])
def test_signing_rejects_unsigned_peers(tmp_path, teacher_zoo, side):
    key = ["--signing-key", TEST_SIGNING_KEY]
    sitl, info = start_sitl(tmp_path, "--layouts", "1", "--seconds", "5", "--companion-timeout", "1",
                            *(key if side == "bridge" else []))
    comp = start_companion(tmp_path, info["port"], teacher_zoo, *(key if side == "companion" else []),
                           "--set", "link_timeout_s=2")
    try:
        code = sitl.wait(30)
        comp.wait(30)
    finally:
        stop(sitl, comp)
    assert code == 3
    res = json.loads((tmp_path / "bridge.json").read_text())
    if side == "bridge":
        assert res["stats"]["parser"]["unsigned_rejected"] > 0 and res["stats"]["commands"] == 0
        assert "signature mismatch" in res["error"]
    else:
        stats = json.loads((tmp_path / "companion.json").read_text())
        assert stats["signing"]["unsigned_rejected"] > 0 and stats["samples"] == 0
        assert "signature mismatch" in stats["exit_reason"]


def test_camera_stream_and_recording(tmp_path, teacher_zoo):
    import cv2
    from skydodge.policies.evaluate import EvalConfig
    from skydodge.tools.sitl import fly

    video = tmp_path / "out.mp4"
    res = fly("teacher", "onnx", EvalConfig(layouts=1, seconds=0.5), zoo=teacher_zoo, camera=True, record=str(video))
    br, comp = res["wire"]["bridge"], res["wire"]["companion"]
    assert br["camera_frames"] == br["ticks"] == comp["camera_frames"] > 0
    cap = cv2.VideoCapture(str(video))
    ok, img = cap.read()
    assert ok and img.shape[0] == 240 and img.shape[1] == 160 * 2 + 320
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == br["ticks"]
    fourcc = int(cap.get(cv2.CAP_PROP_FOURCC))
    assert fourcc.to_bytes(4, "little").decode().lower() in ("avc1", "h264")  # what browsers play


def test_tlog_replays_through_the_same_decode_path(tmp_path, teacher_zoo):
    from skydodge.companion.app import replay
    from skydodge.companion.config import CompanionConfig
    from skydodge.companion.runtime import make_policy
    from skydodge.policies.evaluate import EvalConfig
    from skydodge.tools.sitl import fly

    tlog = tmp_path / "run.tlog"
    res = fly("teacher", "onnx", EvalConfig(layouts=1, seconds=1.0), zoo=teacher_zoo, tlog=str(tlog))
    comp = res["wire"]["companion"]
    rep = replay(tlog, CompanionConfig(), make_policy("teacher", "onnx", teacher_zoo))
    assert rep["ticks"] == comp["ticks"] and rep["samples"] == comp["samples"]
    assert rep["compared_commands"] == comp["samples"] and rep["max_abs_command_diff"] == 0.0
    plain = replay(tlog)
    assert plain["ticks"] == comp["ticks"] and plain["episodes"] == comp["episodes"]
    # pymavlink's own tools read the log (standard messages with its default dialect).
    out = subprocess.run([sys.executable, "-m", "pymavlink.tools.mavlogdump", "--types", "HIL_SENSOR", str(tlog)],
                         capture_output=True, text=True, env=dict(os.environ, MAVLINK20="1"), timeout=60)
    assert out.returncode == 0 and out.stdout.count("HIL_SENSOR") == comp["samples"]


def test_onnx_companion_imports_no_torch_or_simbridge(teacher_zoo):
    code = ("import sys; from skydodge.companion.app import Companion; "
            "from skydodge.companion.config import CompanionConfig; "
            "from skydodge.companion.runtime import make_policy; import numpy as np; "
            f"p = make_policy('teacher', 'onnx', __import__('pathlib').Path({str(teacher_zoo)!r})); "
            "p.act(np.zeros(13, np.float32), np.zeros(20, np.float32), None); Companion(CompanionConfig(), policy=p); "
            "bad = [m for m in ('torch', 'skydodge.simbridge', 'pybullet', 'skydodge.policies') if m in sys.modules]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_int8_ddmp_runs_on_onnxruntime_alone():
    from skydodge.companion.runtime import default_zoo

    if not (default_zoo() / "ddm.int8.onnx").is_file():
        pytest.skip("no shipped int8 DDM")
    code = ("import sys; import numpy as np; from skydodge.companion.runtime import make_policy; "
            "p = make_policy('ddmp', 'onnx-int8'); "
            "a = p.act(np.zeros(13, np.float32), None, np.zeros((120, 160, 3), np.uint8)); "
            "assert a.shape == (4,) and np.all(np.abs(a) <= 1.0); "
            "bad = [m for m in ('torch', 'skydodge.simbridge', 'pybullet', 'skydodge.policies', 'onnx') "
            "if m in sys.modules]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_realtime_mode_paces_to_the_wall_clock(tmp_path, teacher_zoo):
    sitl, info = start_sitl(tmp_path, "--layouts", "1", "--seconds", "1", "--realtime")
    comp = start_companion(tmp_path, info["port"], teacher_zoo, "--set", "lockstep=false")
    try:
        assert sitl.wait(30) == 0, (tmp_path / "sitl.log").read_text()
        comp.wait(10)
    finally:
        stop(sitl, comp)
    st = json.loads((tmp_path / "bridge.json").read_text())["stats"]
    assert 0.7 < st["realtime_factor"] <= 1.05
    assert st["commands"] > 0.8 * st["steps"] and st["not_lockstep_commands"] == 0


def test_a_px4_style_client_with_its_own_clock_flies_lockstep(tmp_path, monkeypatch):
    """Written from PX4's SimulatorMavlink behaviour, with plain pymavlink (common dialect, none of ours):
    it answers every HIL_SENSOR once, stamped with its own clock, and never echoes the sample's time."""
    from pymavlink import mavutil

    sitl, info = start_sitl(tmp_path, "--seed", "4", "--seconds", "0.5", "--no-projectiles")
    try:
        monkeypatch.setenv("MAVLINK20", "1")
        link = mavutil.mavlink_connection(f"tcp:127.0.0.1:{info['port']}", source_system=1, source_component=191,
                                          dialect="common")
        boot = time.monotonic()
        samples, gps = 0, []
        while samples < 10_000:
            m = link.recv_match(type=["HIL_SENSOR", "HIL_GPS"], blocking=True, timeout=5)
            if m is None:
                break
            if m.get_type() == "HIL_GPS":  # what PX4's EKF2 takes its position from
                gps.append(m)
                continue
            samples += 1
            own_clock_us = int((time.monotonic() - boot) * 1e6) + 7  # PX4's hrt time since its boot
            own_clock_us = off_the_sample_clock(own_clock_us)
            link.mav.hil_actuator_controls_send(own_clock_us, [0.6] * 4 + [0.0] * 12,
                                                mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 1)
        assert sitl.wait(30) == 0, (tmp_path / "sitl.log").read_text()
    finally:
        stop(sitl)
    res = json.loads((tmp_path / "bridge.json").read_text())
    st = res["stats"]
    assert st["steps"] >= 120 and st["own_clock_commands"] == st["commands"] >= st["steps"]
    assert st["future_commands"] == st["stale_commands"] == 0 and len(res["episodes"]) >= 1
    assert samples >= st["steps"]
    assert len(gps) >= st["steps"] // 24 and all(g.fix_type == 3 and g.satellites_visible > 0 for g in gps)
    assert abs(gps[0].lat * 1e-7 - 47.397742) < 1e-3 and gps[0].alt > 480_000  # near the home point, in mm


def test_a_px4_style_client_takes_off_from_a_landed_start(tmp_path, monkeypatch):
    """PX4 boots landed and needs samples before its first output: the bridge freewheels (samples paced to
    the wall clock, rotors off) until the first HIL_ACTUATOR_CONTROLS, then lockstep. The client, plain
    pymavlink with its own clock, stays silent for 24 samples, disarmed for 0.5 s, then climbs open-loop;
    it reads the height from HIL_GPS."""
    from pymavlink import mavutil

    sitl, info = start_sitl(tmp_path, "--seed", "4", "--seconds", "1", "--no-projectiles", "--start", "ground")
    try:
        monkeypatch.setenv("MAVLINK20", "1")
        link = mavutil.mavlink_connection(f"tcp:127.0.0.1:{info['port']}", source_system=1, source_component=191,
                                          dialect="common")
        boot = time.monotonic()
        samples, landed_zacc, gps = 0, [], []  # gps: (samples so far, alt mm)
        while True:
            m = link.recv_match(type=["HIL_SENSOR", "HIL_GPS"], blocking=True, timeout=5)
            if m is None:
                break
            if m.get_type() == "HIL_GPS":
                gps.append((samples, m.alt))
                continue
            samples += 1
            if samples <= 24:  # booting: no output yet
                continue
            armed = samples > 24 + 120
            if not armed:
                landed_zacc.append(m.zacc)
            own_clock_us = int((time.monotonic() - boot) * 1e6) * 2 + 1
            own_clock_us = off_the_sample_clock(own_clock_us)
            link.mav.hil_actuator_controls_send(own_clock_us, [0.75 if armed else 0.0] * 4 + [0.0] * 12,
                                                mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0, 1)
        assert sitl.wait(30) == 0, (tmp_path / "sitl.log").read_text()
    finally:
        stop(sitl)
    res = json.loads((tmp_path / "bridge.json").read_text())
    st = res["stats"]
    assert st["freewheel_steps"] >= 24 and st["own_clock_commands"] == st["commands"] > 0
    np.testing.assert_allclose(landed_zacc, -9.81, atol=0.02)  # at rest on the ground: -1 g in FRD
    landed_mm = [alt for n, alt in gps if n <= 24 + 120]
    assert len(landed_mm) >= 5 and set(landed_mm) == {488_000 + 60}  # home altitude + the landed height, in mm
    assert max(alt for _, alt in gps) > landed_mm[0] + 1000  # climbed more than a metre
    assert res["episodes"][0]["crash_cause"] != "ground"


def test_reconnect_ends_the_episode_as_link_lost_and_flies_on(tmp_path, teacher_zoo):
    sitl, info = start_sitl(tmp_path, "--layouts", "1", "--seconds", "20", "--reconnect", "--connect-timeout", "30")
    comp = start_companion(tmp_path, info["port"], teacher_zoo, "--tlog", str(tmp_path / "c.tlog"))
    comp2 = None
    try:
        t0 = time.monotonic()
        while not (tmp_path / "c.tlog").is_file() or (tmp_path / "c.tlog").stat().st_size < 20_000:
            assert time.monotonic() - t0 < 30 and comp.poll() is None, (tmp_path / "companion.log").read_text()
            time.sleep(0.05)
        os.killpg(comp.pid, signal.SIGKILL)
        time.sleep(0.5)
        assert sitl.poll() is None, (tmp_path / "sitl.log").read_text()  # still there, listening again
        comp2 = start_companion(tmp_path, info["port"], teacher_zoo)
        assert sitl.wait(60) == 0, (tmp_path / "sitl.log").read_text()
    finally:
        stop(sitl, comp, comp2)
    res = json.loads((tmp_path / "bridge.json").read_text())
    causes = [e["crash_cause"] for e in res["episodes"]]
    assert causes.count("link_lost") == 1 and res["stats"]["reconnects"] == 1 and res["error"] is None
    assert causes.index("link_lost") < len(causes) - 1  # the run went on after it
    assert sum(e["duration_s"] for e in res["episodes"]) >= 20.0


@pytest.mark.parametrize("camera", [True, False], ids=["camera", "no-camera"])
def test_port_probes_are_not_taken_for_the_companion_and_a_second_client_is_refused(tmp_path, teacher_zoo, camera):
    # Without the camera the slow probe is flown (sample 0 sent) before it hangs up: the run starts afresh.
    sitl, info = start_sitl(tmp_path, "--seed", "3", "--seconds", "1", "--camera" if camera else "--no-camera",
                            "--connect-timeout", "30")
    comp = None
    try:
        slow = socket.create_connection(("127.0.0.1", info["port"]), timeout=2)  # taken for the companion ...
        time.sleep(0.5)
        slow.close()  # ... until it hangs up without a frame: the bridge takes it back and listens again
        for port in (info["port"], info["camera_port"] if camera else info["port"], info["port"]):  # health checks
            socket.create_connection(("127.0.0.1", port), timeout=2).close()
            time.sleep(0.3)
        cam = ["--camera", f"sim:tcp:127.0.0.1:{info['camera_port']}"] if camera else []
        comp = start_companion(tmp_path, info["port"], teacher_zoo, *cam, "-v")
        t0 = time.monotonic()
        while "episode: layout" not in (tmp_path / "companion.log").read_text():  # it flies
            assert comp.poll() is None and time.monotonic() - t0 < 60, (tmp_path / "companion.log").read_text()
            time.sleep(0.05)
        refused = False
        while sitl.poll() is None and not refused:
            try:  # once the companion flies, nobody else gets in (not even into the backlog)
                socket.create_connection(("127.0.0.1", info["port"]), timeout=1).close()
            except ConnectionRefusedError:
                refused = True
            except TimeoutError:  # the backlog was full before the companion's first frame: try again
                pass
        assert sitl.wait(60) == 0, (tmp_path / "sitl.log").read_text()
        assert comp.wait(30) == 0, (tmp_path / "companion.log").read_text()
    finally:
        stop(sitl, comp)
    res = json.loads((tmp_path / "bridge.json").read_text())
    assert refused and res["error"] is None and res["stats"]["probes"] >= 3 and len(res["episodes"]) >= 1
