"""Smoke tests (tiny budgets) of the SITL entry points: sitl, companion, fly, replay, export, bench sitl."""

import json
import os
import socket

import pytest
from click.testing import CliRunner
from skydodge.skywire.affinity import sitl_split
from skydodge.tools.cli import main

pytestmark = pytest.mark.multiprocess


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_help_lists_the_sitl_commands():
    res = CliRunner().invoke(main, ["--help"])
    for cmd in ("sitl", "companion", "fly", "replay", "export"):
        assert cmd in res.output
    assert "sitl" in CliRunner().invoke(main, ["bench", "--help"]).output


def test_sitl_without_a_companion_times_out_cleanly(tmp_path):
    res = CliRunner().invoke(main, ["sitl", "--seed", "3", "--port", "0", "--connect-timeout", "0.3", "--json"])
    assert res.exit_code == 4
    data = json.loads(res.output)
    assert "no companion" in data["error"] and data["episodes"] == []


def test_sitl_rejects_a_busy_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        res = CliRunner().invoke(main, ["sitl", "--port", str(s.getsockname()[1]), "--connect-timeout", "0.1"])
    assert res.exit_code == 2 and "--port 0" in res.output


def test_companion_without_a_bridge_fails_cleanly(teacher_zoo):
    res = CliRunner().invoke(main, ["companion", "--connect", f"tcp:127.0.0.1:{_free_port()}", "--zoo",
                                    str(teacher_zoo), "--set", "connect_timeout_s=0.2", "--json"])
    assert res.exit_code == 4
    assert "setup failed" in json.loads(res.output.strip().splitlines()[-1])["exit_reason"]


def test_companion_rejects_bad_config():
    res = CliRunner().invoke(main, ["companion", "--set", "ctrl_hz=7"])
    assert res.exit_code == 2 and "ctrl_hz" in res.output
    res = CliRunner().invoke(main, ["companion", "--cpus", "1-x"])
    assert res.exit_code == 2 and "bad CPU list" in res.output


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="needs sched_setaffinity (Linux)")
def test_companion_refuses_cores_it_may_not_use(teacher_zoo):
    res = CliRunner().invoke(main, ["companion", "--cpus", str(max(os.sched_getaffinity(0)) + 1), "--zoo",
                                    str(teacher_zoo), "--connect", f"tcp:127.0.0.1:{_free_port()}", "--json"])
    assert res.exit_code == 4
    assert "cannot pin" in json.loads(res.output.strip().splitlines()[-1])["exit_reason"]


def test_fly_json_and_table_then_replay(tmp_path, teacher_zoo):
    tlog = tmp_path / "run.tlog"
    res = CliRunner().invoke(main, ["fly", "--zoo", str(teacher_zoo), "--layouts", "1", "--seconds", "0.5",
                                    "--seed-base", "4", "--no-projectiles", "--tlog", str(tlog), "--json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.output)
    for key in ("gates_passed_mean", "time_to_gate_mean_s", "projectiles_encountered_mean", "per_layout", "wire"):
        assert key in data
    assert data["projectiles"] is False and data["per_layout"][0]["seed"] == 4
    assert data["profile"] == "ideal" and data["realism_overrides"] == {}
    assert data["wire"]["bridge"]["cpus"] is None and data["wire"]["companion"]["cpus"] is None  # not pinned
    res = CliRunner().invoke(main, ["fly", "--zoo", str(teacher_zoo), "--layouts", "1", "--seconds", "0.2", "--pin",
                                    "--json"])
    assert res.exit_code == 0, res.output
    split = sitl_split()  # the kernel's own answer, read back in each process
    wire = json.loads(res.output)["wire"]
    assert wire["bridge"]["cpus"] == (list(split[0]) if split else None)
    assert wire["companion"]["cpus"] == (list(split[1]) if split else None)
    res = CliRunner().invoke(main, ["fly", "--zoo", str(teacher_zoo), "--layouts", "1", "--seconds", "0.2",
                                    "--profile", "real", "--set", "realism.rotors.tau_s=0.01"])
    assert res.exit_code == 0 and "gates passed" in res.output and "over MAVLink" in res.output
    assert "world profile     real with realism.rotors.tau_s=0.01" in res.output
    res = CliRunner().invoke(main, ["replay", str(tlog), "--policy", "teacher", "--zoo", str(teacher_zoo), "--json"])
    assert res.exit_code == 0, res.output
    rep = json.loads(res.output)
    assert rep["ticks"] > 0 and rep["max_abs_command_diff"] == 0.0
    res = CliRunner().invoke(main, ["replay", str(tlog)])
    assert res.exit_code == 0 and "ticks" in res.output
    # A log is known by its content, not its name: the same log renamed replays; a PNG or garbage named .tlog
    # is refused in one line; a log whose records hold no MAVLink message ends with a non-zero exit.
    renamed = tmp_path / "run.dat"
    renamed.write_bytes(tlog.read_bytes())
    res = CliRunner().invoke(main, ["replay", str(renamed), "--json"])
    assert res.exit_code == 0 and json.loads(res.output)["ticks"] == rep["ticks"]
    for name, data in (("png.tlog", b"\x89PNG\r\n\x1a\n" + bytes(100)), ("junk.bin", b"junk" * 50), ("e.tlog", b"")):
        (tmp_path / name).write_bytes(data)
        res = CliRunner().invoke(main, ["replay", str(tmp_path / name)])
        assert res.exit_code == 2 and "not a MAVLink telemetry log" in res.output
    import struct

    (tmp_path / "hollow.tlog").write_bytes(struct.pack(">Q", 1_766_000_000 * 10**6) + b"\xfd" + bytes(40))
    res = CliRunner().invoke(main, ["replay", str(tmp_path / "hollow.tlog")])
    assert res.exit_code == 1 and "no MAVLink message decoded" in res.output
    for policy in ("ddmp", "scripted"):  # no camera frames in a log; no such companion policy
        res = CliRunner().invoke(main, ["replay", str(tlog), "--policy", policy])
        assert res.exit_code == 2 and "--policy" in res.output and "Traceback" not in res.output


def test_export_command(tmp_path, teacher_zoo):
    res = CliRunner().invoke(main, ["export", "--policy", "teacher", "--zoo", str(teacher_zoo), "--out",
                                    str(tmp_path), "--json"])
    assert res.exit_code == 0, res.output
    cards = json.loads(res.output)
    assert set(cards) == {"teacher", "teacher-head"}
    assert (tmp_path / "teacher.onnx").is_file() and (tmp_path / "teacher.md").is_file()  # one card for both graphs
    assert set(json.loads((tmp_path / "teacher.json").read_text())["export"]) == {"teacher.onnx", "teacher-head.onnx"}
    res = CliRunner().invoke(main, ["export", "--zoo", str(tmp_path / "empty"), "--out", str(tmp_path / "x")])
    assert res.exit_code != 0 and "not found" in res.output


def test_bench_sitl_json(teacher_zoo):
    res = CliRunner().invoke(main, ["bench", "sitl", "--seconds", "0.5", "--zoo", str(teacher_zoo), "--pin", "--json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.output)
    assert data["realtime_factor"] > 0 and data["realtime_factor_camera"] > 0 and data["realtime_factor_no_spin"] > 0
    assert data["spin_s"] == 0.001
    for rt in ("torch", "onnx"):
        assert data["tick_ms"][rt]["p50"] > 0 and data["tick_ms"][rt]["p99"] >= data["tick_ms"][rt]["p50"]
        assert data["companion_rss_mb"][rt] > 0
        assert data["tick_max_ms"][rt] >= data["tick_ms"][rt]["p99"] and data["warm_ups_late"][rt] >= 0
    assert data["tick_policy"] == "teacher" and 0 < data["graph_ms_onnx"]["teacher"]["p50"] < 100
    split = sitl_split()
    assert data["cpus"] == ({"bridge": list(split[0]), "companion": list(split[1])} if split else
                            {"bridge": None, "companion": None})


def _children(pid):
    """Pids of processes whose parent is ``pid`` (Linux /proc)."""
    from pathlib import Path

    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                if int((p / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(p.name))
            except (OSError, IndexError, ValueError):
                pass
    return out


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_fly_leaves_no_orphans_when_interrupted(teacher_zoo, sig):
    import os
    import signal
    import subprocess
    import sys
    import time

    # SIGINT as a terminal's Ctrl-C finds it: a test run started in the background without job control
    # inherits SIGINT ignored (POSIX shells), and Python keeps it ignored.
    fly = subprocess.Popen([sys.executable, "-m", "skydodge.tools.cli", "fly", "--zoo", str(teacher_zoo),
                            "--layouts", "1", "--seconds", "600"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                           preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        t0 = time.monotonic()
        while len(kids := _children(fly.pid)) < 2:  # sitl and companion both started
            assert fly.poll() is None and time.monotonic() - t0 < 30
            time.sleep(0.1)
        time.sleep(0.5)
        fly.send_signal(getattr(signal, sig))
        fly.wait(20)
    finally:
        if fly.poll() is None:
            fly.kill()
    time.sleep(0.2)
    alive = [k for k in kids if os.path.exists(f"/proc/{k}") and
             open(f"/proc/{k}/stat").read().rsplit(")", 1)[1].split()[0] != "Z"]
    assert alive == []
