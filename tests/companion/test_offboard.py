"""The companion in flight-controller mode (companion/offboard.py): its scripted CTBR policy, and the whole
sequence against `skydodge sitl --fc px4`, both as separate OS processes."""

import json
import math
import subprocess
import sys
import time

import numpy as np
import pytest
from click.testing import CliRunner
from skydodge.companion.offboard import EXIT_STOPPED_STREAMING, Estimate, HoverPolicy, OffboardConfig
from skydodge.tools.cli import main

from tests.tools.test_cli_px4 import Gcs, _free_udp_port, _main_mode, _start, _stop

HOVER = 1.0 / 2.25


def _estimate(pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), q=(1.0, 0.0, 0.0, 0.0)) -> Estimate:
    return Estimate(np.array(pos, float), np.array(vel, float), np.array(q, float), np.zeros(3), 0.0, 0.0)


def test_hover_policy_holds_climbs_and_levels():
    p = HoverPolicy(OffboardConfig())
    p.reset(_estimate(pos=(1.0, 2.0, 0.0)))
    assert p.target_ned_m == pytest.approx([1.0, 2.0, -1.0])  # 1 m above where it started (NED: up is -z)
    thrust, rates = p.act(_estimate(pos=(1.0, 2.0, -1.0)))  # at the target, still, level
    assert thrust == pytest.approx(HOVER) and rates == pytest.approx(np.zeros(3), abs=1e-12)
    thrust, _ = p.act(_estimate(pos=(1.0, 2.0, 0.0)))  # below it: climbs
    assert thrust > HOVER
    s = math.sin(math.radians(10) / 2)
    _, rates = p.act(_estimate(pos=(1.0, 2.0, -1.0), q=(math.cos(math.radians(10) / 2), s, 0.0, 0.0)))
    assert rates[0] < 0 and abs(rates[1]) < 1e-9  # rolled right: rolls back left
    _, rates = p.act(_estimate(pos=(1.0, 2.0, -1.0), q=(math.cos(math.radians(10) / 2), 0.0, 0.0, s)))
    assert rates[2] < 0  # yawed right of the held heading: yaws back
    _, rates = p.act(_estimate(pos=(0.0, 2.0, -1.0)))  # 1 m south of the target: pitches nose down (FRD: -y)
    assert rates[1] < 0


def _companion(api_port: int, tmp_path, *sets: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "skydodge.tools.cli", "-v", "companion", "--fc", "px4", "--connect",
           f"udpin:127.0.0.1:{api_port}", "--stats-json", str(tmp_path / "companion.json")]
    for s in sets:
        cmd += ["--set", s]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=90)


@pytest.mark.multiprocess
def test_companion_takes_off_hovers_and_lands_the_px4_endpoint(tmp_path):
    api_port = _free_udp_port()
    proc, _ = _start(tmp_path, api_port, 0)
    try:
        run = _companion(api_port, tmp_path, "seconds=3", "height_m=1.0")
    finally:
        res = _stop(proc, tmp_path)
    stats = json.loads((tmp_path / "companion.json").read_text())
    assert run.returncode == 0, run.stderr[-3000:]
    assert stats["exit_reason"] == "flown, landed and disarmed"
    assert stats["modes_seen"] == ["AUTO.LOITER", "OFFBOARD", "AUTO.LAND"]
    assert abs(stats["hover_height_error_m"]["mean"]) < 0.1 and stats["hover_height_error_m"]["max_abs"] < 0.2
    assert stats["acks"]["400:0"] >= 1 and stats["acks"]["176:0"] >= 1  # armed, Offboard: accepted
    ap = res["autopilot"]
    assert [(c["to"], c["reason"]) for c in ap["mode_changes"]] == [("OFFBOARD", "command"), ("AUTO.LAND", "command")]
    assert ap["took_off"] and not res["armed"] and res["landed"] and not ap["setpoints_rejected"]
    assert ap["setpoints"] >= stats["setpoints_sent"] - 5  # UDP on loopback: (almost) all arrive


@pytest.mark.multiprocess
def test_companion_failure_stops_the_stream_and_the_autopilot_failsafe_takes_over(tmp_path):
    api_port, gcs_port = _free_udp_port(), _free_udp_port()
    gcs = Gcs(gcs_port)
    proc, _ = _start(tmp_path, api_port, gcs_port)
    try:
        t_fail = time.monotonic()
        run = _companion(api_port, tmp_path, "seconds=10", "fail_after_s=1.5")
        assert run.returncode == EXIT_STOPPED_STREAMING, run.stderr[-3000:]
        assert time.monotonic() - t_fail < 30  # it stopped at its failure, not after its 10 s of flight
        gcs.drain()
        hb = gcs.wait("HEARTBEAT", 5.0, lambda m: _main_mode(m) == (4, 3))  # COM_OBL_RC_ACT 0, no RC: Hold
        assert hb.base_mode & 128  # armed, holding in the air
        assert -gcs.wait("LOCAL_POSITION_NED").z > 0.3
    finally:
        gcs.close()
        res = _stop(proc, tmp_path)
    stats = json.loads((tmp_path / "companion.json").read_text())
    assert "drill" in stats["exit_reason"] and "stopped streaming" in stats["exit_reason"]
    assert stats["phase"] == "fly" and 1.0 < stats["flight_s"] < 2.0
    assert [c["to"] for c in res["autopilot"]["mode_changes"]] == ["OFFBOARD", "AUTO.LOITER"]
    assert res["autopilot"]["mode_changes"][-1]["reason"] == "failsafe: offboard lost"


def test_companion_fc_px4_refuses_what_does_not_apply():
    res = CliRunner().invoke(main, ["companion", "--fc", "px4", "--policy", "ddmp"])  # a vision policy, no camera
    assert res.exit_code == 2 and "camera" in res.output
    res = CliRunner().invoke(main, ["companion", "--fc", "px4", "--zoo", "x"])  # the hover has no weights
    assert res.exit_code == 2 and "--zoo" in res.output and "hover" in res.output
    res = CliRunner().invoke(main, ["companion", "--fc", "px4", "--failsafe", "hover"])
    assert res.exit_code == 2 and "--failsafe" in res.output
    res = CliRunner().invoke(main, ["companion", "--fc", "px4", "--set", "ctrl_hz=1"])
    assert res.exit_code == 2 and "ctrl_hz" in res.output
