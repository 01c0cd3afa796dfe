"""`skydodge sitl --fc px4` as a separate OS process, against third-party MAVLink clients: MAVSDK (the C++ library's
Python binding, mavsdk >= 4) flies it in offboard mode; pymavlink's mavutil is a ground station and sends bad input.

Every port is a free one, so parallel test workers do not collide.
"""

import asyncio
import json
import math
import signal
import socket
import subprocess
import sys
import time

import pytest
from click.testing import CliRunner
from skydodge.skywire import mavlink as mv
from skydodge.skywire.camera_stream import FrameReader
from skydodge.tools.cli import main

pytestmark = pytest.mark.multiprocess

HOVER = 1.0 / 2.25  # the airframe's hover thrust (thrust-to-weight 2.25)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(tmp_path, offboard_port: int, gcs_port: int, *extra: str) -> tuple[subprocess.Popen, dict]:
    ready = tmp_path / "ready.json"
    cmd = [sys.executable, "-m", "skydodge.tools.cli", "-v", "sitl", "--fc", "px4", "--port", "0",
           "--offboard-port", str(offboard_port), "--gcs-port", str(gcs_port), "--gcs-local-port", "0",
           "--no-projectiles", "--duration", "120", "--ready-file", str(ready),
           "--results-json", str(tmp_path / "results.json"), *extra]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=open(tmp_path / "sitl.log", "wb"),
                            stdin=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while not ready.is_file():
        assert proc.poll() is None, (tmp_path / "sitl.log").read_text()
        assert time.monotonic() < deadline, "the endpoint did not come up"
        time.sleep(0.05)
    return proc, json.loads(ready.read_text())


def _stop(proc: subprocess.Popen, tmp_path) -> dict:
    """SIGTERM ends the endpoint cleanly: exit 0 and its results written."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        assert proc.wait(20) == 0, (tmp_path / "sitl.log").read_text()[-3000:]
    finally:
        if proc.poll() is None:
            proc.kill()
    return json.loads((tmp_path / "results.json").read_text())


class Gcs:
    """pymavlink's mavutil as a ground station on the endpoint's GCS port."""

    def __init__(self, port: int) -> None:
        self.conn = mv.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
        self.mav = self.conn.mav
        self.history: list = []  # every message received

    @property
    def texts(self) -> list[str]:
        return [m.text for m in self.history if m.get_type() == "STATUSTEXT"]

    def _recv(self, **kw):  # noqa: ANN003, ANN202
        m = self.conn.recv_match(**kw)
        if m is not None:
            self.history.append(m)
        return m

    def wait(self, kind: str | list[str], timeout_s: float = 10.0, cond=lambda m: True,  # noqa: ANN001, ANN201
             since: int | None = None):
        """The next message of ``kind`` meeting ``cond`` (with ``since``: also those received from that index on)."""
        kinds = [kind] if isinstance(kind, str) else kind
        for msg in self.history[since:] if since is not None else []:
            if msg.get_type() in kinds and cond(msg):
                return msg
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self._recv(blocking=True, timeout=0.2)
            if msg is not None and msg.get_type() in kinds and cond(msg):
                return msg
        raise AssertionError(f"no {kind} within {timeout_s} s")

    def drain(self) -> set[str]:
        """Drop what has queued up (old messages); return their types."""
        got = set()
        while (m := self._recv(blocking=False)) is not None:
            got.add(m.get_type())
        return got

    def command(self, cmd: int, *params: float, timeout_s: float = 5.0) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.command_long_send(1, 1, cmd, 0, *p)
        return self.wait("COMMAND_ACK", timeout_s, lambda m: m.command == cmd).result

    def close(self) -> None:
        self.conn.close()


def _main_mode(hb) -> tuple[int, int]:  # noqa: ANN001
    return (hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF


def test_mavsdk_flies_offboard_attitude_rates_then_the_failsafe_holds_and_gcs_lands_it(tmp_path):
    """MAVSDK connects, reads telemetry, arms, starts offboard with set_attitude_rate: the body rates from
    telemetry follow a yaw-rate step and it lifts off. When MAVSDK goes away, the offboard-loss failsafe
    (COM_OF_LOSS_T) switches to Hold, which holds the height; the ground station lands it; it disarms itself."""
    mavsdk = pytest.importorskip("mavsdk", minversion="4")
    from mavsdk import Autopilot
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    from mavsdk.plugins.offboard import AttitudeRate
    from mavsdk.plugins.telemetry import FlightMode, LandedState

    api_port, gcs_port = _free_udp_port(), _free_udp_port()
    gcs = Gcs(gcs_port)
    proc, ports = _start(tmp_path, api_port, gcs_port)
    seen: dict = {}

    async def first(gen, cond, timeout_s: float = 10.0):  # noqa: ANN001, ANN202
        async def go():  # noqa: ANN202
            async for v in gen:
                if cond(v):
                    return v
        return await asyncio.wait_for(go(), timeout_s)

    async def fly() -> None:
        async with Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)) as sdk:
            await sdk.add_any_connection(f"udpin://127.0.0.1:{api_port}")
            system = await sdk.first_autopilot(timeout_s=30.0)
            assert system is not None, "MAVSDK found no autopilot"
            seen["autopilot"] = await system.autopilot_type()
            tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
            health = await first(tel.subscribe_health(), lambda h: h.is_armable and h.is_home_position_ok)
            assert health.is_global_position_ok and health.is_gyrometer_calibration_ok
            assert await first(tel.subscribe_landed_state(), lambda s: True) == LandedState.ON_GROUND
            assert await first(tel.subscribe_flight_mode(), lambda m: True) == FlightMode.HOLD
            assert not await tel.armed()
            await action.arm()
            assert await first(tel.subscribe_armed(), bool)
            await offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, 0.0))
            await offboard.start()
            await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, 5.0)
            await offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, 90.0, 0.5))  # yaw-rate step, climb
            t0, samples = time.monotonic(), []
            async for w in tel.subscribe_attitude_angular_velocity_body():
                samples.append((time.monotonic() - t0, math.degrees(w.roll_rad_s), math.degrees(w.yaw_rad_s)))
                if samples[-1][0] > 1.2:
                    break
            seen["rates"] = samples
            assert await first(tel.subscribe_in_air(), bool, 5.0)
            await offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, 90.0, HOVER))
            await asyncio.sleep(0.5)
            seen["height_m"] = -(await tel.position_velocity_ned()).position.down_m
            # The companion dies: no more setpoints.

    try:
        asyncio.run(fly())
        late = [y for t, _, y in seen["rates"] if t > 0.5]
        assert len(late) >= 10 and all(abs(y - 90.0) < 9.0 for y in late), seen["rates"]
        assert all(abs(r) < 5.0 for _, r, _ in seen["rates"])  # no roll from a yaw step
        assert seen["autopilot"] == Autopilot.PX4 and seen["height_m"] > 0.3
        gcs.drain()
        hb = gcs.wait("HEARTBEAT", 10.0, lambda m: _main_mode(m) == (4, 3))  # failsafe: AUTO.LOITER
        assert hb.base_mode & 128 and hb.system_status == mv.dialect().MAV_STATE_CRITICAL  # armed, in failsafe
        assert any("Failsafe: no offboard" in t for t in gcs.texts), gcs.texts
        z0 = gcs.wait("LOCAL_POSITION_NED").z
        time.sleep(1.5)
        lp = gcs.wait("LOCAL_POSITION_NED")
        assert abs(lp.z - z0) < 0.3 and abs(lp.vz) < 0.3 and -lp.z > 0.3  # Hold holds the height
        assert gcs.command(21) == 0  # MAV_CMD_NAV_LAND: accepted
        gcs.wait("EXTENDED_SYS_STATE", 15.0, lambda m: m.landed_state == 1)  # on the ground
        gcs.wait("HEARTBEAT", 6.0, lambda m: not m.base_mode & 128)  # COM_DISARM_LAND: disarmed itself
    finally:
        gcs.close()
        res = _stop(proc, tmp_path)
    ap = res["autopilot"]
    assert [(c["to"], c["reason"]) for c in ap["mode_changes"]] == [
        ("OFFBOARD", "command"), ("AUTO.LOITER", "failsafe: offboard lost"), ("AUTO.LAND", "command")]
    assert ap["setpoints"] > 20 and not ap["setpoints_rejected"] and ap["took_off"]
    assert res["links"]["offboard"]["rx_frames"]["SET_ATTITUDE_TARGET"] == ap["setpoints"]
    assert all(n < 10 for n in res["stats"]["unsupported_commands"].values())  # MAVSDK asks little else
    assert ports["gcs_port"] == gcs_port and mavsdk.__version__


def test_pymavlink_ground_station_and_bad_input(tmp_path):
    """A ground station sees a PX4 quadrotor (heartbeat, attitude); commands get PX4's COMMAND_ACK results;
    bad setpoints are rejected and reported, never flown."""
    api_port, gcs_port = _free_udp_port(), _free_udp_port()
    gcs, api = Gcs(gcs_port), Gcs(api_port)  # api: a client on the offboard-API port, as MAVSDK would be
    proc, ports = _start(tmp_path, api_port, gcs_port, "--camera", "--camera-port", "0")
    d = mv.dialect()
    try:
        hb = gcs.wait("HEARTBEAT")
        assert (hb.autopilot, hb.type) == (d.MAV_AUTOPILOT_PX4, d.MAV_TYPE_QUADROTOR)
        assert hb.base_mode & d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and not hb.base_mode & 128
        assert _main_mode(hb) == (4, 3) and hb.system_status == d.MAV_STATE_STANDBY
        att = gcs.wait("ATTITUDE")
        assert abs(att.roll) < 0.01 and abs(att.pitch) < 0.01  # landed, level
        api.wait("HEARTBEAT")  # learns the endpoint's address
        # Offboard without a setpoint stream: TEMPORARILY_REJECTED, as PX4.
        assert api.command(d.MAV_CMD_DO_SET_MODE, 1, 6, 0) == d.MAV_RESULT_TEMPORARILY_REJECTED
        # An attitude setpoint (type mask 0x07): not taken, reported; still no offboard.
        api.mav.set_attitude_target_send(0, 1, 1, 0x07, [1, 0, 0, 0], 0, 0, 0, 0.5)
        api.wait("STATUSTEXT", 3.0, lambda m: "mask 0x07" in m.text)
        assert api.command(d.MAV_CMD_DO_SET_MODE, 1, 6, 0) == d.MAV_RESULT_TEMPORARILY_REJECTED
        for bad in ((math.nan, 0.0, 0.5), (0.0, 0.0, 1.5), (0.0, 20.0, 0.5)):  # NaN, thrust > 1, 1146 deg/s
            api.mav.set_attitude_target_send(0, 1, 1, 0x80, [1, 0, 0, 0], bad[0], 0, bad[1], bad[2])
        assert api.command(d.MAV_CMD_DO_SET_MODE, 1, 6, 0) == d.MAV_RESULT_TEMPORARILY_REJECTED
        # Modes that need sticks: rejected; Mission (not modelled): denied.
        assert api.command(d.MAV_CMD_DO_SET_MODE, 1, 3, 0) == d.MAV_RESULT_TEMPORARILY_REJECTED
        assert api.command(d.MAV_CMD_DO_SET_MODE, 1, 4, 4) == d.MAV_RESULT_DENIED
        # Arming is acknowledged; a command it does not know is UNSUPPORTED, never silence.
        assert api.command(d.MAV_CMD_COMPONENT_ARM_DISARM, 1) == d.MAV_RESULT_ACCEPTED
        gcs.wait("HEARTBEAT", 3.0, lambda m: m.base_mode & 128 and m.system_status == d.MAV_STATE_ACTIVE)
        assert api.command(d.MAV_CMD_DO_SET_SERVO, 1, 1500) == d.MAV_RESULT_UNSUPPORTED
        assert api.command(d.MAV_CMD_COMPONENT_ARM_DISARM, 0) == d.MAV_RESULT_ACCEPTED
        # Requests: AUTOPILOT_VERSION, a parameter, a message interval.
        mark = len(api.history)
        assert api.command(d.MAV_CMD_REQUEST_MESSAGE, d.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == d.MAV_RESULT_ACCEPTED
        av = api.wait("AUTOPILOT_VERSION", 3.0, since=mark)
        assert av.capabilities & d.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        assert av.capabilities & d.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
        assert api.command(d.MAV_CMD_REQUEST_MESSAGE, d.MAVLINK_MSG_ID_MISSION_CURRENT) == d.MAV_RESULT_DENIED
        api.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
        assert api.wait("PARAM_VALUE", 3.0).param_value == pytest.approx(1.0)
        api.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 99.0, d.MAV_PARAM_TYPE_REAL32)  # past its 60 s maximum
        assert api.wait("PARAM_VALUE", 3.0, lambda m: m.param_id == "COM_OF_LOSS_T").param_value == pytest.approx(1.0)
        assert api.command(d.MAV_CMD_SET_MESSAGE_INTERVAL, d.MAVLINK_MSG_ID_ATTITUDE, -1) == d.MAV_RESULT_ACCEPTED
        time.sleep(0.3)
        api.drain()  # what was already on its way
        time.sleep(0.5)
        got = api.drain()
        assert "ATTITUDE" not in got and "ATTITUDE_QUATERNION" in got  # that stream stopped, on that link only
        assert gcs.wait("ATTITUDE", 2.0)
        with socket.create_connection(("127.0.0.1", ports["camera_port"]), timeout=5.0) as cam:  # the camera
            cam.setblocking(False)
            reader, frames, deadline = FrameReader(cam), [], time.monotonic() + 10.0
            while len(frames) < 3 and time.monotonic() < deadline:
                frames += reader.poll()
                time.sleep(0.02)
        assert len(frames) >= 3 and frames[0][1].shape == (120, 160, 3) and frames[0][1].std() > 0
        assert frames[1][0].time_usec > frames[0][0].time_usec
    finally:
        gcs.close()
        api.close()
        res = _stop(proc, tmp_path)
    ap = res["autopilot"]
    assert ap["setpoints"] == 0 and not ap["took_off"] and res["mode"] == "AUTO.LOITER"
    assert ap["setpoints_rejected"] == {"type_mask 0x07": 1, "not finite": 1, "thrust outside [0, 1]": 1,
                                        "rate past MC_ACRO_*_MAX": 1}
    assert res["stats"]["unsupported_commands"] == {str(mv.dialect().MAV_CMD_DO_SET_SERVO): 1}


def test_sitl_px4_refuses_options_that_do_not_apply():
    res = CliRunner().invoke(main, ["sitl", "--fc", "px4", "--realtime"])
    assert res.exit_code == 2 and "--realtime" in res.output and "--fc px4" in res.output
    res = CliRunner().invoke(main, ["sitl", "--fc", "px4", "--start", "air"])
    assert res.exit_code == 2 and "landed" in res.output
    res = CliRunner().invoke(main, ["sitl", "--fc", "px4", "--set", "action=rotors", "--port", "0"])
    assert res.exit_code == 2 and "action: ctbr" in res.output
