"""``skydodge sitl --fc px4``: the world and a PX4-like autopilot behind MAVLink 2 over UDP.

Where the lockstep bridge (:mod:`skydodge.simbridge.bridge`) serves rotor commands over PX4's simulator
protocol, this endpoint is the vehicle as a companion computer meets a real PX4: an autopilot
(:class:`~skydodge.simbridge.autopilot.Px4Model`: modes, arming, offboard rules, failsafe, Hold and Land)
over the flight-controller model (:mod:`skydodge.simbridge.flight_controller`: PX4's rate loop and a
quad-X mixer), over the PyBullet world (action ``ctbr``, ground start: it boots landed and disarmed).

Links, as PX4 SITL's two instances (:class:`~skydodge.simbridge.autopilot.AutopilotConfig`):

- offboard API: bound to ``host:port`` (127.0.0.1:14580), sending to ``offboard_host:offboard_port``
  (127.0.0.1:14540; MAVSDK listens there with ``udpin://0.0.0.0:14540``);
- ground station: bound to ``host:gcs_local_port`` (18570), sending to ``gcs_port`` (14550).

A link answers whoever last sent to it (PX4 does the same). Each link streams its own set of
messages at its own rates (``SET_MESSAGE_INTERVAL`` changes them per link): HEARTBEAT (autopilot
PX4, quadrotor, base mode and PX4 custom mode), SYS_STATUS (sensors and pre-arm check healthy),
EXTENDED_SYS_STATE (landed state), ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED (origin: where
it booted), GLOBAL_POSITION_INT, HIGHRES_IMU, ODOMETRY; AUTOPILOT_VERSION and HOME_POSITION on request;
STATUSTEXT for what PX4 would say. Taken in: COMMAND_LONG / COMMAND_INT (arm/disarm, set mode, land,
set message interval, request message, request autopilot capabilities; any other command is answered
``MAV_RESULT_UNSUPPORTED``), SET_MODE, SET_ATTITUDE_TARGET (body rates + thrust), PARAM_REQUEST_LIST /
PARAM_REQUEST_READ / PARAM_SET (the upper-case AutopilotConfig fields; the rate loop's gains read-only),
TIMESYNC.

Timing. MAVSDK and ground stations are real-time clients with their own clocks (setpoints at 20 Hz of
wall time, command timeouts, heartbeat watchdogs), so this endpoint is **not** lockstep: it runs one
physics step every ``1 / physics_hz`` s of wall time, paced to the clock. A step that falls behind by
more than ``max_lag_s`` (a loaded machine) drops the lag instead of racing (counted as ``overruns``),
so simulated time then runs slower than the wall clock, never faster. Message times (``time_boot_ms``,
``time_usec``) are simulation time since boot. The autopilot reads the simulator's state as its
estimate, and the world's gyro (with the IMU's errors, for ``--profile real``) every physics step.

The task's logic runs beside it each control step (gates passed, crashes, projectiles fired: logged and in
the result's ``stats.task_events``, with their simulated time), but nothing ends: the vehicle flies one course
(``seed``) until stopped, so no episode restarts (``skydodge fly --fc px4`` scores a layout's first episode
from these events: :mod:`skydodge.tools.fly_px4`). The camera (``camera``) is
served as the bridge serves it: a TCP stream of skywire frames at the control rate, to one client.
"""

from __future__ import annotations

import json
import logging
import math
import select
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from skydodge.simbridge.autopilot import (
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_UNSUPPORTED,
    AutopilotConfig,
    Px4Model,
    VehicleState,
)
from skydodge.simbridge.bridge import EARTH_RADIUS_M, baro_mag_readings, sensor_sample
from skydodge.simbridge.config import WorldConfig
from skydodge.simbridge.realism import Baro, Mag
from skydodge.simbridge.rewards import RewardConfig
from skydodge.simbridge.sim import CRASH_CAUSES
from skydodge.skywire import mavlink as mv
from skydodge.skywire.camera_stream import encode_frame
from skydodge.skywire.ctbr import ctbr_action
from skydodge.skywire.frames import quat_to_matrix
from skydodge.skywire.px4 import decode_custom_mode, mode_name

log = logging.getLogger(__name__)

CMD_NAV_LAND, CMD_DO_SET_MODE, CMD_ARM_DISARM = 21, 176, 400
CMD_SET_MESSAGE_INTERVAL, CMD_REQUEST_MESSAGE, CMD_REQUEST_AUTOPILOT_CAPABILITIES = 511, 512, 520
HIGHRES_FIELDS_UPDATED = 0x1BFF  # accel, gyro, mag, abs pressure, pressure altitude, temperature
SYS_SENSORS = ("SENSOR_3D_GYRO", "SENSOR_3D_ACCEL", "SENSOR_3D_MAG", "SENSOR_ABSOLUTE_PRESSURE", "SENSOR_GPS",
               "SENSOR_ANGULAR_RATE_CONTROL", "SENSOR_ATTITUDE_STABILIZATION", "SENSOR_YAW_POSITION",
               "SENSOR_Z_ALTITUDE_CONTROL", "SENSOR_XY_POSITION_CONTROL", "SENSOR_MOTOR_OUTPUTS", "AHRS",
               "PREARM_CHECK")
UINT16_UNKNOWN = 65535
MAX_TASK_EVENTS = 2000  # gates, crashes and projectiles fired kept in the results (a 20 s episode has far fewer)


@dataclass
class LinkStats:
    rx_frames: dict[str, int] = field(default_factory=dict)
    tx_frames: int = 0
    send_errors: int = 0
    not_for_us: int = 0
    peer: str | None = None


class _Link:
    """One UDP MAVLink link: its socket, whom it sends to, its streams and their schedule."""

    def __init__(self, name: str, sock: socket.socket, remote: tuple[str, int], streams_hz: dict[str, float],
                 system_id: int, component_id: int) -> None:
        self.name, self.sock, self.remote = name, sock, remote
        self.default_hz = dict(streams_hz)
        self.interval_s: dict[str, float] = {k: 1.0 / v for k, v in streams_hz.items() if v > 0}
        self.due: dict[str, float] = dict.fromkeys(self.interval_s, 0.0)
        self.enc = mv.Encoder(system_id, component_id)
        self.parser = mv.FrameParser()
        self.stats = LinkStats()

    def set_interval(self, name: str, interval_us: float, now_s: float) -> None:
        """SET_MESSAGE_INTERVAL: -1 stops the stream, 0 restores its default, > 0 is the interval in µs."""
        if interval_us < 0 or (interval_us == 0 and not self.default_hz.get(name)):
            self.interval_s.pop(name, None)
            self.due.pop(name, None)
            return
        self.interval_s[name] = 1.0 / self.default_hz[name] if interval_us == 0 else interval_us * 1e-6
        self.due[name] = now_s

    def send(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.remote)
            self.stats.tx_frames += 1
        except OSError as exc:  # nobody listening yet (ICMP refused) or a full buffer: UDP drops it
            self.stats.send_errors += 1
            if self.stats.send_errors in (1, 100, 10_000):
                log.debug("%s link: send to %s:%d failed (%s)", self.name, *self.remote, exc)


@dataclass
class EndpointStats:
    steps: int = 0
    sim_s: float = 0.0
    wall_s: float = 0.0
    overruns: int = 0
    camera_frames: int = 0
    unsupported_commands: dict[str, int] = field(default_factory=dict)
    gates_passed: int = 0
    task_events: list[dict] = field(default_factory=list)

    @property
    def realtime_factor(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else 0.0


class Px4Endpoint:
    """The world behind a PX4-like MAVLink interface. ``open()`` binds and builds, ``run()`` flies, ``close()``."""

    def __init__(self, world: WorldConfig, cfg: AutopilotConfig) -> None:
        if world.action != "ctbr":
            raise ValueError("the autopilot endpoint needs a world with action: ctbr (its flight controller "
                             f"tracks collective thrust + body rates), got action: {world.action}")
        if world.start != "ground":
            raise ValueError(f"the autopilot endpoint boots landed: it needs start: ground, got start: {world.start}")
        self.world = world.with_projectiles(cfg.projectiles)
        self.cfg = cfg
        self.model = Px4Model(cfg, world.airframe, world.rate_control)
        self.stats = EndpointStats()
        self.links: list[_Link] = []
        self.ports: dict[str, Any] = {}
        self._sim = None
        self._cam_listen: socket.socket | None = None
        self._cam: socket.socket | None = None
        self._rng = np.random.default_rng(cfg.seed)
        real = self.world.realism  # HIGHRES_IMU's baro and magnetometer errors, on their own stream (the task's stays)
        self._baro = Baro(real.baro, 1) if real.baro.active else None
        self._mag = Mag(real.mag, 1) if real.mag.active else None
        self._baro_mag_rng = np.random.default_rng([cfg.seed, 2])
        for sensor in (self._baro, self._mag):
            if sensor is not None:
                sensor.reset(np.arange(1), self._baro_mag_rng)
        self._param_names: list[str] = []
        self._read_only: dict[str, float] = {}
        self._boot_wall = time.time()
        self._home_enu = np.zeros(3)
        self._gyro_flu = np.zeros(3)
        self._last_cause = 0
        self._t_s = 0.0
        self._snap: dict[str, Any] | None = None

    # --- set-up ------------------------------------------------------------------------------------------
    @staticmethod
    def _bind_udp(host: str, port: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind((host, port))
        except OSError as exc:
            s.close()
            raise OSError(f"cannot bind UDP {host}:{port} ({exc.strerror}); choose another port (0: a free one)") \
                from None
        s.setblocking(False)
        return s

    def open(self) -> Px4Endpoint:
        from skydodge.simbridge.world import PyBulletWorld

        c = self.cfg
        off = self._bind_udp(c.host, c.port)
        self.links.append(_Link("offboard", off, (c.offboard_host, c.offboard_port), c.offboard_streams_hz,
                                c.system_id, c.component_id))
        self.ports = {"host": c.host, "port": off.getsockname()[1], "offboard_port": c.offboard_port,
                      "gcs_port": c.gcs_port or None, "gcs_local_port": None, "camera_port": None}
        if c.gcs_port:
            gcs = self._bind_udp(c.host, c.gcs_local_port)
            self.links.append(_Link("gcs", gcs, (c.offboard_host, c.gcs_port), c.gcs_streams_hz, c.system_id,
                                    c.component_id))
            self.ports["gcs_local_port"] = gcs.getsockname()[1]
        if c.camera:
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind((c.host, c.camera_port))
            except OSError as exc:
                s.close()
                raise OSError(f"cannot listen on {c.host}:{c.camera_port} ({exc.strerror}); use --camera-port 0") \
                    from None
            s.listen(1)
            s.setblocking(False)
            self._cam_listen = s
            self.ports["camera_port"] = s.getsockname()[1]
        for name, hz in {**c.offboard_streams_hz, **c.gcs_streams_hz}.items():
            if name not in STREAMS:
                raise ValueError(f"cannot stream {name!r}: the endpoint streams {sorted(STREAMS)}")
            if not 0.0 <= hz <= self.world.physics_hz:
                raise ValueError(f"stream rate of {name} must be in [0, {self.world.physics_hz}] Hz, got {hz}")
        self._sim = PyBulletWorld(self.world, RewardConfig.for_phase(3 if c.projectiles else 2))
        self._sim.reset(np.random.default_rng(c.seed))
        self._home_enu = self._sim.physics.pos_m[0].copy()
        self._param_names = list(c.params())
        self._read_only = {k: v for k, v in self.world.rate_control.model_dump().items()}
        log.info("autopilot endpoint: offboard link %s:%d -> %s:%d%s", c.host, self.ports["port"], c.offboard_host,
                 c.offboard_port, f", GCS link {c.host}:{self.ports['gcs_local_port']} -> :{c.gcs_port}"
                 if c.gcs_port else "")
        return self

    def close(self) -> None:
        for s in [lk.sock for lk in self.links] + [self._cam, self._cam_listen]:
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass
        self.links, self._cam, self._cam_listen = [], None, None
        if self._sim is not None:
            self._sim.close()
            self._sim = None

    def __enter__(self) -> Px4Endpoint:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- the loop ------------------------------------------------------------------------------------------
    def run(self, stop: threading.Event | None = None) -> int:
        """Fly until ``stop`` is set or ``duration_s`` of sim time has passed; returns the exit code (0)."""
        if self._sim is None:
            self.open()
        sim, w, st, m = self._sim, self.world, self.stats, self.model
        dt, substeps = w.physics_dt_s, w.substeps
        fc = sim.fc
        rest_z = w.airframe.collision_radius_m
        socks = [lk.sock for lk in self.links]
        t0 = time.perf_counter()
        wall0 = t0
        zero = np.zeros((1, 4))
        while not (stop is not None and stop.is_set()):
            if self.cfg.duration_s is not None and st.sim_s >= self.cfg.duration_s - 1e-9:
                break
            due = t0 + st.steps * dt
            while True:  # wait for the step's time, taking datagrams as they come
                left = due - time.perf_counter()
                self._receive(socks, max(0.0, left))
                if left <= 0:
                    break
            lag = time.perf_counter() - due
            if lag > self.cfg.max_lag_s:
                t0 += lag
                st.overruns += 1
            self._t_s = t_s = st.steps * dt
            ph = sim.physics
            state = VehicleState(ph.pos_m[0], ph.vel_m_s[0], quat_to_matrix(ph.quat_xyzw[0]), ph.omega_b_rad_s[0],
                                 rest_z)
            out = m.control(state, t_s)
            gyro = self._gyro()
            if out is None or m.landed:
                fc.reset(np.arange(1), gyro)  # PX4 resets the rate integrators while landed
            rpm = zero if out is None else fc.step(np.array([out[0]]), out[1][None], gyro)
            sim.step_physics(rpm, 1)
            st.steps += 1
            st.sim_s = st.steps * dt
            self._snap = None
            if st.steps % substeps == 0:
                self._task_step(out)
            self._stream()
        st.wall_s = time.perf_counter() - wall0
        return 0

    def _gyro(self) -> np.ndarray:
        """The body rate the flight controller reads this step (FLU): the gyro's, with its errors when modelled."""
        sim = self._sim
        rate = sim.physics.omega_b_rad_s
        if sim.imu is not None:
            rate = sim.imu.measure(rate, np.zeros((1, 3)), self._rng)[0]
        self._gyro_flu = rate[0]
        return rate

    def _task_step(self, out: tuple[float, np.ndarray] | None) -> None:
        """The task's logic over the last control step (gates, crashes), and the camera frame."""
        sim, st = self._sim, self.stats
        # The task's previous action: the CTBR action that asks this setpoint (the rotors stopped: zero thrust).
        thrust, rates = (0.0, np.zeros(3)) if out is None else out
        action = ctbr_action(thrust, rates, sim.fc.hover_thrust_n, sim.fc.g["max_rate"])
        _, _, _, _, ev = sim.update_task(action[None], self._rng)
        t = round(float(sim.t_s[0]), 3)
        if ev.fired[0]:
            self._event({"t_s": t, "event": "projectile_fired"})
        if ev.gate_passed[0]:
            st.gates_passed += 1
            self._event({"t_s": t, "event": "gate_passed", "gate": int(sim.gate_idx[0]) - 1})
        cause = int(ev.crash_cause[0])
        if cause and cause != self._last_cause:
            self._event({"t_s": t, "event": "crash", "cause": CRASH_CAUSES[cause]})
        self._last_cause = cause
        self._camera()

    def _event(self, ev: dict) -> None:
        log.info("task: %s", ev)
        if len(self.stats.task_events) < MAX_TASK_EVENTS:
            self.stats.task_events.append(ev)

    def _camera(self) -> None:
        if self._cam_listen is not None and self._cam is None:
            try:
                conn, addr = self._cam_listen.accept()
            except (BlockingIOError, OSError):
                conn = None
            if conn is not None:
                conn.settimeout(0.5)
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self._cam = conn
                log.info("camera client connected from %s:%d", *addr)
        if self._cam is None:
            return
        sim = self._sim
        rgb = sim.bullet.render(sim.world)
        try:
            self._cam.sendall(encode_frame(rgb, int(round(self._t_s * 1e6)), self.stats.camera_frames,
                                           self.cfg.camera_jpeg_quality))
            self.stats.camera_frames += 1
        except OSError as exc:
            log.warning("camera client dropped (%s)", exc)
            self._cam.close()
            self._cam = None

    # --- receiving ---------------------------------------------------------------------------------------------
    def _receive(self, socks: list[socket.socket], timeout_s: float) -> None:
        ready = select.select(socks, [], [], timeout_s)[0] if timeout_s > 0 else socks
        for link in self.links:
            if link.sock not in ready:
                continue
            while True:
                try:
                    data, addr = link.sock.recvfrom(65536)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:  # an ICMP error from an earlier send to a port nobody listens on
                    continue
                if addr != link.remote:
                    log.info("%s link: now sending to %s:%d (it sent to us)", link.name, *addr)
                    link.remote = addr
                    link.stats.peer = f"{addr[0]}:{addr[1]}"
                for fr in link.parser.feed(data):
                    rx = link.stats.rx_frames
                    rx[fr.name] = rx.get(fr.name, 0) + 1
                    self._handle(link, fr)

    def _for_us(self, link: _Link, msg: dict[str, Any], component: bool = True) -> bool:
        ok = msg["target_system"] in (0, self.cfg.system_id) and (
            not component or msg["target_component"] in (0, self.cfg.component_id))
        if not ok:
            link.stats.not_for_us += 1
        return ok

    def _handle(self, link: _Link, fr: mv.Frame) -> None:
        name = fr.name
        if name not in HANDLED:
            return
        msg = mv.FrameParser.decode(fr)
        m, t_s = self.model, self._t_s
        if name == "SET_ATTITUDE_TARGET":
            if self._for_us(link, msg):
                m.setpoint(msg["type_mask"], (msg["body_roll_rate"], msg["body_pitch_rate"], msg["body_yaw_rate"]),
                           msg["thrust"], t_s)
        elif name == "COMMAND_LONG":
            if self._for_us(link, msg):
                params = [msg[f"param{i}"] for i in range(1, 8)]
                self._ack(link, fr, msg["command"], self._command(link, msg["command"], params, t_s))
        elif name == "COMMAND_INT":
            if self._for_us(link, msg):
                params = [msg["param1"], msg["param2"], msg["param3"], msg["param4"], msg["x"], msg["y"], msg["z"]]
                self._ack(link, fr, msg["command"], self._command(link, msg["command"], params, t_s))
        elif name == "SET_MODE":
            if self._for_us(link, msg, component=False):
                main, sub = decode_custom_mode(msg["custom_mode"])
                self._ack(link, fr, CMD_DO_SET_MODE, m.request_mode(msg["base_mode"], main, sub, t_s))
        elif name == "PARAM_REQUEST_LIST":
            if self._for_us(link, msg):
                for i in range(len(self._param_names) + len(self._read_only)):
                    self._send_param(link, i)
        elif name == "PARAM_REQUEST_READ":
            if self._for_us(link, msg):
                self._send_param(link, self._param_index(msg["param_id"], msg["param_index"]))
        elif name == "PARAM_SET":
            if self._for_us(link, msg):
                self._set_param(link, msg["param_id"], msg["param_value"], msg["param_type"])
        elif name == "TIMESYNC" and msg["tc1"] == 0:
            link.send(link.enc.pack("TIMESYNC", tc1=int((time.time() - self._boot_wall) * 1e9), ts1=msg["ts1"]))

    def _ack(self, link: _Link, fr: mv.Frame, command: int, result: int) -> None:
        key = f"{command}:{result}"
        cmds = self.model.stats.commands
        cmds[key] = cmds.get(key, 0) + 1
        link.send(link.enc.pack("COMMAND_ACK", command=command, result=result, target_system=fr.system_id,
                                target_component=fr.component_id))
        self._flush_texts()

    def _command(self, link: _Link, command: int, p: list[float], t_s: float) -> int:
        m = self.model
        if command == CMD_ARM_DISARM:
            return m.arm_disarm(p[0], p[1], t_s)
        if command == CMD_DO_SET_MODE:
            if not all(math.isfinite(v) for v in p[:3]):
                return MAV_RESULT_DENIED
            return m.request_mode(int(p[0]), int(p[1]), int(p[2]), t_s)
        if command == CMD_NAV_LAND:
            return m.land(t_s)
        if command == CMD_SET_MESSAGE_INTERVAL:
            name = _message_name(p[0])
            if name not in STREAMS or not math.isfinite(p[1]):
                return MAV_RESULT_DENIED
            link.set_interval(name, p[1], time.perf_counter())
            return MAV_RESULT_ACCEPTED
        if command == CMD_REQUEST_MESSAGE:
            name = _message_name(p[0])
            if name not in STREAMS and name not in ON_REQUEST:
                return MAV_RESULT_DENIED
            link.send(self._message(name, link))
            return MAV_RESULT_ACCEPTED
        if command == CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            link.send(self._message("AUTOPILOT_VERSION", link))
            return MAV_RESULT_ACCEPTED
        un = self.stats.unsupported_commands
        un[str(command)] = un.get(str(command), 0) + 1
        if un[str(command)] == 1:
            log.warning("MAV_CMD %d is not supported by this endpoint: answered MAV_RESULT_UNSUPPORTED", command)
        return MAV_RESULT_UNSUPPORTED

    # --- parameters --------------------------------------------------------------------------------------------
    def _param_index(self, param_id: bytes, index: int) -> int | None:
        names = self._param_names + list(self._read_only)
        if index >= 0:
            return index if index < len(names) else None
        pid = param_id.decode("ascii", errors="replace")
        return names.index(pid) if pid in names else None

    def _param_value(self, name: str) -> tuple[float, int]:
        """Value as sent (ints bytewise, as PX4 encodes them) and MAV_PARAM_TYPE."""
        v = getattr(self.model.cfg, name) if name in self._param_names else self._read_only[name]
        if isinstance(v, bool) or isinstance(v, int):
            return struct.unpack("<f", struct.pack("<i", int(v)))[0], 6  # MAV_PARAM_TYPE_INT32
        return float(v), 9  # MAV_PARAM_TYPE_REAL32

    def _send_param(self, link: _Link, index: int | None) -> None:
        if index is None:
            return  # PX4 stays silent on an unknown parameter; the client times out
        names = self._param_names + list(self._read_only)
        value, typ = self._param_value(names[index])
        link.send(link.enc.pack("PARAM_VALUE", param_id=names[index], param_value=value, param_type=typ,
                                param_count=len(names), param_index=index))

    def _set_param(self, link: _Link, param_id: bytes, value: float, typ: int) -> None:
        """PARAM_SET of an autopilot parameter (validated like the config); answered with PARAM_VALUE, which carries
        the old value when the new one is refused (the parameter protocol's way to say no)."""
        name = param_id.decode("ascii", errors="replace")
        index = self._param_index(param_id, -1)
        if index is None:
            return
        if name in self._param_names:
            v: float = struct.unpack("<i", struct.pack("<f", value))[0] if typ == 6 else value
            try:
                self.model.cfg = AutopilotConfig.model_validate(self.model.cfg.model_dump() | {name: v})
                log.info("parameter %s set to %s", name, v)
            except ValueError as exc:
                log.warning("PARAM_SET %s=%s refused: %s", name, v, str(exc).splitlines()[-1])
        else:
            log.warning("PARAM_SET %s refused: the rate loop's parameters are read-only here (world config)", name)
        self._send_param(link, index)

    # --- sending -----------------------------------------------------------------------------------------------
    def _stream(self) -> None:
        now = time.perf_counter()
        for link in self.links:
            for name, period in link.interval_s.items():
                if now >= link.due[name]:
                    link.due[name] = max(link.due[name] + period, now)
                    link.send(self._message(name, link))
        self._flush_texts()

    def _flush_texts(self) -> None:
        texts, self.model.texts = self.model.texts, []
        for severity, text in texts:
            for link in self.links:
                link.send(link.enc.pack("STATUSTEXT", severity=severity, text=text))

    def _state(self) -> dict[str, Any]:
        """This step's values in MAVLink's frames (computed once per step, on first use)."""
        if self._snap is not None:
            return self._snap
        ph, c = self._sim.physics, self.cfg
        pos, q, vel, w = ph.pos_m[0], ph.quat_xyzw[0], ph.vel_m_s[0], ph.omega_b_rad_s[0]
        s = sensor_sample(pos.tolist(), q.tolist(), vel.tolist(), w.tolist(), ph.accel_m_s2[0].tolist(), c.home_alt_m)
        s["abs_pressure_hpa"], s["pressure_alt_m"], s["mag_frd"] = baro_mag_readings(s, self._baro, self._mag,
                                                                                      self._baro_mag_rng)
        qw, qx, qy, qz = s["q_ned_frd_wxyz"]
        if qw < 0:
            qw, qx, qy, qz = -qw, -qx, -qy, -qz
        s["q_ned_frd_wxyz"] = (qw, qx, qy, qz)
        s["rpy_ned_frd"] = (math.atan2(2 * (qw * qx + qy * qz), 1 - 2 * (qx * qx + qy * qy)),
                            math.asin(max(-1.0, min(1.0, 2 * (qw * qy - qz * qx)))),
                            math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz)))
        d = pos - self._home_enu
        s["local_ned"] = (float(d[1]), float(d[0]), float(-d[2]))
        v_flu = quat_to_matrix(q).T @ vel
        s["vel_frd"] = (float(v_flu[0]), float(-v_flu[1]), float(-v_flu[2]))
        g = self._gyro_flu
        s["gyro_frd_meas"] = (float(g[0]), float(-g[1]), float(-g[2]))
        s["lat_e7"] = int(round((c.home_lat_deg + math.degrees(pos[1] / EARTH_RADIUS_M)) * 1e7))
        s["lon_e7"] = int(round((c.home_lon_deg + math.degrees(
            pos[0] / (EARTH_RADIUS_M * math.cos(math.radians(c.home_lat_deg))))) * 1e7))
        s["time_boot_ms"] = int(self._t_s * 1000.0)
        s["time_usec"] = int(round(self._t_s * 1e6))
        self._snap = s
        return s

    def _message(self, name: str, link: _Link) -> bytes:
        m, c, pk = self.model, self.cfg, link.enc.pack
        if name == "HEARTBEAT":
            d = mv.dialect()
            status = d.MAV_STATE_CRITICAL if m.failsafe and m.armed else (
                d.MAV_STATE_ACTIVE if m.armed else d.MAV_STATE_STANDBY)
            return pk("HEARTBEAT", type=d.MAV_TYPE_QUADROTOR, autopilot=d.MAV_AUTOPILOT_PX4, base_mode=m.base_mode,
                      custom_mode=m.custom_mode, system_status=status, mavlink_version=3)
        if name == "AUTOPILOT_VERSION":
            d = mv.dialect()
            caps = (d.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | d.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                    | d.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE | d.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET)
            return pk("AUTOPILOT_VERSION", capabilities=caps, flight_sw_version=_sw_version(), uid=c.system_id)
        s = self._state()
        if name == "SYS_STATUS":
            d = mv.dialect()
            bits = 0
            for n in SYS_SENSORS:
                bits |= getattr(d, f"MAV_SYS_STATUS_{n}")
            return pk("SYS_STATUS", onboard_control_sensors_present=bits, onboard_control_sensors_enabled=bits,
                      onboard_control_sensors_health=bits, voltage_battery=UINT16_UNKNOWN, current_battery=-1,
                      battery_remaining=-1)
        if name == "EXTENDED_SYS_STATE":
            return pk("EXTENDED_SYS_STATE", vtol_state=0, landed_state=m.landed_state)
        if name == "ATTITUDE":
            (r, p, y), (gx, gy, gz) = s["rpy_ned_frd"], s["gyro_frd"]
            return pk("ATTITUDE", time_boot_ms=s["time_boot_ms"], roll=r, pitch=p, yaw=y, rollspeed=gx,
                      pitchspeed=gy, yawspeed=gz)
        if name == "ATTITUDE_QUATERNION":
            (qw, qx, qy, qz), (gx, gy, gz) = s["q_ned_frd_wxyz"], s["gyro_frd"]
            return pk("ATTITUDE_QUATERNION", time_boot_ms=s["time_boot_ms"], q1=qw, q2=qx, q3=qy, q4=qz,
                      rollspeed=gx, pitchspeed=gy, yawspeed=gz)
        if name == "LOCAL_POSITION_NED":
            (x, y, z), (vx, vy, vz) = s["local_ned"], s["vel_ned"]
            return pk("LOCAL_POSITION_NED", time_boot_ms=s["time_boot_ms"], x=x, y=y, z=z, vx=vx, vy=vy, vz=vz)
        if name == "GLOBAL_POSITION_INT":
            vn, ve, vd = s["vel_ned"]
            hdg = int(round(math.degrees(s["rpy_ned_frd"][2]) * 100)) % 36000
            return pk("GLOBAL_POSITION_INT", time_boot_ms=s["time_boot_ms"], lat=s["lat_e7"], lon=s["lon_e7"],
                      alt=int(round(s["alt_m"] * 1000)), relative_alt=int(round(-s["local_ned"][2] * 1000)),
                      vx=_i16(vn * 100), vy=_i16(ve * 100), vz=_i16(vd * 100), hdg=hdg)
        if name == "HIGHRES_IMU":
            (ax, ay, az), (gx, gy, gz), (mx, my, mz) = s["accel_frd"], s["gyro_frd_meas"], s["mag_frd"]
            return pk("HIGHRES_IMU", time_usec=s["time_usec"], xacc=ax, yacc=ay, zacc=az, xgyro=gx, ygyro=gy,
                      zgyro=gz, xmag=mx, ymag=my, zmag=mz, abs_pressure=s["abs_pressure_hpa"], diff_pressure=0.0,
                      pressure_alt=s["pressure_alt_m"], temperature=s["temperature_c"],
                      fields_updated=HIGHRES_FIELDS_UPDATED)
        if name == "ODOMETRY":
            d = mv.dialect()
            (x, y, z), (vx, vy, vz), (gx, gy, gz) = s["local_ned"], s["vel_frd"], s["gyro_frd"]
            nan21 = [math.nan] + [0.0] * 20  # covariances unknown
            return pk("ODOMETRY", time_usec=s["time_usec"], frame_id=d.MAV_FRAME_LOCAL_NED,
                      child_frame_id=d.MAV_FRAME_BODY_FRD, x=x, y=y, z=z, q=list(s["q_ned_frd_wxyz"]), vx=vx, vy=vy,
                      vz=vz, rollspeed=gx, pitchspeed=gy, yawspeed=gz, pose_covariance=nan21,
                      velocity_covariance=nan21, estimator_type=d.MAV_ESTIMATOR_TYPE_AUTOPILOT, quality=100)
        if name == "HOME_POSITION":
            return pk("HOME_POSITION", latitude=int(round(c.home_lat_deg * 1e7)),
                      longitude=int(round(c.home_lon_deg * 1e7)),
                      altitude=int(round((c.home_alt_m + float(self._home_enu[2])) * 1000)), q=[1.0, 0.0, 0.0, 0.0],
                      time_usec=s["time_usec"])
        raise KeyError(name)

    # --- results -------------------------------------------------------------------------------------------------
    def result(self) -> dict[str, Any]:
        st, m = self.stats, self.model
        return {
            "fc": "px4", "ports": self.ports, "seed": self.cfg.seed, "profile": self.world.profile,
            "mode": mode_name(m.mode), "armed": m.armed, "landed": m.landed,
            "autopilot": asdict(m.stats) | {"params": m.cfg.params()},
            "links": {lk.name: asdict(lk.stats) | {"remote": f"{lk.remote[0]}:{lk.remote[1]}",
                                                   "parser": lk.parser.stats.as_dict()} for lk in self.links},
            "stats": asdict(st) | {"realtime_factor": round(st.realtime_factor, 3)},
        }


STREAMS = frozenset({"HEARTBEAT", "SYS_STATUS", "EXTENDED_SYS_STATE", "ATTITUDE", "ATTITUDE_QUATERNION",
                     "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "HIGHRES_IMU", "ODOMETRY"})
ON_REQUEST = frozenset({"AUTOPILOT_VERSION", "HOME_POSITION"})
HANDLED = frozenset({"SET_ATTITUDE_TARGET", "COMMAND_LONG", "COMMAND_INT", "SET_MODE", "PARAM_REQUEST_LIST",
                     "PARAM_REQUEST_READ", "PARAM_SET", "TIMESYNC"})


def _message_name(msgid: float) -> str | None:
    if not math.isfinite(msgid) or msgid < 0:
        return None
    sp = mv.spec_by_id(int(msgid))
    return sp.name if sp is not None else None


def _i16(v: float) -> int:
    return max(-32768, min(32767, int(round(v))))


def _sw_version() -> int:
    """skydodge's version in PX4's flight_sw_version layout: major, minor, patch, type (0: dev)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        parts = [int(x) for x in version("skydodge").split(".")[:3]]
    except (PackageNotFoundError, ValueError):
        parts = [0, 0, 0]
    major, minor, patch = (parts + [0, 0, 0])[:3]
    return (major & 0xFF) << 24 | (minor & 0xFF) << 16 | (patch & 0xFF) << 8


def serve_autopilot(world: WorldConfig, cfg: AutopilotConfig, results_json: str | Path | None = None,
                    ready_file: str | Path | None = None, on_ready: Callable[[dict[str, Any]], None] | None = None,
                    stop: threading.Event | None = None) -> tuple[int, dict[str, Any]]:
    """Open the endpoint, announce its ports (``ready_file``, ``on_ready``), fly until stopped, write the results."""
    with Px4Endpoint(world, cfg) as ep:
        if ready_file is not None:
            tmp = Path(str(ready_file) + ".tmp")
            tmp.write_text(json.dumps(ep.ports))
            tmp.replace(ready_file)
        if on_ready is not None:
            on_ready(ep.ports)
        code = ep.run(stop)
        res = ep.result()
    if results_json is not None:
        Path(results_json).write_text(json.dumps(res, indent=1))
    return code, res
