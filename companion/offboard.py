"""The companion in flight-controller mode (``skydodge companion --fc px4``): CTBR setpoints to a PX4 in Offboard.

Where :mod:`skydodge.companion.app` answers the simulator's samples with rotor commands, this loop is a
real companion's: the flight controller (PX4, or ``skydodge sitl --fc px4``) runs the rate loop and the
mixer, and the companion sends collective thrust + body rates as ``SET_ATTITUDE_TARGET`` (type mask
0x80: attitude ignored) at ``ctrl_hz`` of its own wall clock. It reads only what an autopilot sends
(``HEARTBEAT``, ``ATTITUDE_QUATERNION``, ``LOCAL_POSITION_NED``, ``COMMAND_ACK``, ``STATUSTEXT``), no
simulator ground truth.

The sequence, as PX4's offboard docs and MAVSDK's offboard plugin have it:

1. wait for the autopilot's HEARTBEAT (``connect_timeout_s``), ask for the estimate streams
   (``MAV_CMD_SET_MESSAGE_INTERVAL``) and wait for a first estimate;
2. stream setpoints (zero thrust, zero rates) for ``prestream_s``: PX4 enters Offboard only while
   setpoints stream;
3. arm (``MAV_CMD_COMPONENT_ARM_DISARM``), then request Offboard (``MAV_CMD_DO_SET_MODE``), each sent
   again every second until its ``COMMAND_ACK`` accepts it (``command_timeout_s``; a refusal is
   reported with the autopilot's ``STATUSTEXT``);
4. fly the policy for ``seconds``, one setpoint per tick;
5. land: ``MAV_CMD_NAV_LAND``, stop streaming, and wait for the autopilot to disarm itself.

Its own failure (an estimate older than ``estimate_timeout_s``, a policy output that is not finite, a
link gone silent, an exception, or the ``fail_after_s`` drill) stops the stream at once and nothing
more is sent: the autopilot's offboard-loss failsafe (``COM_OF_LOSS_T``, ``COM_OBL_RC_ACT``) takes over.

The policy: there is no trained CTBR network yet, so ``hover`` is a scripted one: take off to
``height_m`` above where Offboard started, hold that point and heading (position -> velocity ->
acceleration -> thrust vector -> attitude -> body rates; the airframe's ``hover_thrust`` as feed-forward).
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from skydodge.skywire import mavlink as mv
from skydodge.skywire.frames import GRAVITY_M_S2, quat_to_matrix
from skydodge.skywire.px4 import (
    MAIN_OFFBOARD,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_MODE_FLAG_SAFETY_ARMED,
    RATES_AND_THRUST_MASK,
    decode_custom_mode,
    mode_name,
)

log = logging.getLogger(__name__)

EXIT_OK, EXIT_LINK_LOST, EXIT_SETUP, EXIT_STOPPED_STREAMING, EXIT_REFUSED, EXIT_NOT_LANDED = 0, 3, 4, 5, 6, 7
CMD_NAV_LAND, CMD_DO_SET_MODE, CMD_ARM_DISARM, CMD_SET_MESSAGE_INTERVAL = 21, 176, 400, 511
MSG_ATTITUDE_QUATERNION, MSG_LOCAL_POSITION_NED = 31, 32
MAV_RESULT_ACCEPTED, MAV_RESULT_IN_PROGRESS = 0, 5
MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID = 18, 8


class OffboardConfig(BaseModel):
    """The companion flying a flight controller in Offboard mode."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    connect: str = Field("udpin:0.0.0.0:14540", description="pymavlink connection string: PX4's offboard-API port "
                         "(udpin:), or serial:/dev/ttyAMA0:921600 on a drone")
    policy: Literal["hover"] = Field("hover", description="the CTBR policy; hover: scripted take-off and hold")
    height_m: float = Field(1.0, gt=0.0, le=4.0, description="hover: above where Offboard started")
    seconds: float = Field(10.0, gt=0.0, description="fly this long after Offboard and arming, then land")
    ctrl_hz: float = Field(50.0, ge=2.0, le=500.0, description="setpoint rate (PX4 needs >= 2 Hz)")
    hover_thrust: float = Field(1.0 / 2.25, gt=0.0, lt=1.0, description="collective thrust that hovers (the "
                                "airframe's 1 / thrust-to-weight; on PX4 see MPC_THR_HOVER)")
    climb_m_s: float = Field(0.8, gt=0.0, le=3.0, description="hover: vertical speed limit")
    pos_p: float = Field(1.0, ge=0.0, le=5.0, description="hover: velocity per metre of position error, 1/s")
    vel_p: float = Field(2.5, ge=0.0, le=10.0, description="hover: acceleration per m/s of velocity error, 1/s")
    att_p: float = Field(6.0, ge=0.0, le=20.0, description="hover: roll/pitch rate per rad of attitude error, 1/s")
    yaw_p: float = Field(2.8, ge=0.0, le=10.0)
    max_tilt_deg: float = Field(30.0, gt=0.0, le=80.0)
    max_rate_deg_s: float = Field(200.0, gt=0.0, le=700.0, description="setpoint rate limit per axis")
    estimate_hz: float = Field(50.0, gt=0.0, le=500.0, description="asked of the autopilot for the estimate streams")
    estimate_timeout_s: float = Field(0.3, gt=0.0, description="no attitude or position estimate this long: own "
                                      "failure, stop streaming")
    connect_timeout_s: float = Field(30.0, gt=0.0, description="wait this long for the autopilot's heartbeat")
    link_timeout_s: float = Field(3.0, gt=0.0, description="no heartbeat from the autopilot this long: link lost")
    prestream_s: float = Field(1.0, ge=0.5, le=10.0, description="stream setpoints this long before arming")
    command_timeout_s: float = Field(5.0, gt=0.0, description="wait this long for a command to be accepted")
    land_timeout_s: float = Field(20.0, gt=0.0, description="after the flight: wait this long for the disarm")
    fail_after_s: float | None = Field(None, gt=0.0, description="drill: fail (stop streaming) this long into the "
                                       "flight, to see the autopilot's failsafe take over")
    system_id: int = Field(1, ge=1, le=255, description="the companion's (on a drone: the vehicle's system id)")
    component_id: int = Field(191, ge=1, le=255, description="MAV_COMP_ID_ONBOARD_COMPUTER")
    target_system: int = Field(1, ge=1, le=255)
    target_component: int = Field(1, ge=0, le=255, description="MAV_COMP_ID_AUTOPILOT1")
    stats_json: str | None = Field(None, description="write the flight's statistics here at exit")


@dataclass
class Estimate:
    """The autopilot's estimate, in its frames: NED position/velocity, attitude NED<-FRD (w, x, y, z)."""

    pos_ned_m: np.ndarray | None = None
    vel_ned_m_s: np.ndarray | None = None
    q_ned_frd_wxyz: np.ndarray | None = None
    rates_frd_rad_s: np.ndarray | None = None
    pos_wall_s: float = -math.inf
    att_wall_s: float = -math.inf

    def age_s(self, now: float) -> float:
        return now - min(self.pos_wall_s, self.att_wall_s)


class HoverPolicy:
    """Scripted CTBR: hold ``target`` (NED, m) and ``yaw`` (rad) from the autopilot's estimate."""

    def __init__(self, cfg: OffboardConfig) -> None:
        self.cfg = cfg
        self.target_ned_m = np.zeros(3)
        self.yaw_rad = 0.0

    def reset(self, est: Estimate) -> None:
        """Take off from where the vehicle is: the target is ``height_m`` above it, the heading kept."""
        self.target_ned_m = est.pos_ned_m + np.array([0.0, 0.0, -self.cfg.height_m])
        r = quat_to_matrix(_xyzw(est.q_ned_frd_wxyz))
        self.yaw_rad = math.atan2(r[1, 0], r[0, 0])

    def act(self, est: Estimate) -> tuple[float, np.ndarray]:
        """(collective thrust 0..1, body rates FRD rad/s)."""
        c = self.cfg
        r = quat_to_matrix(_xyzw(est.q_ned_frd_wxyz))  # NED <- FRD
        v_sp = c.pos_p * (self.target_ned_m - est.pos_ned_m)
        n_xy = math.hypot(v_sp[0], v_sp[1])
        if n_xy > 1.0:
            v_sp[:2] /= n_xy
        v_sp[2] = min(max(v_sp[2], -c.climb_m_s), c.climb_m_s)
        f = c.vel_p * (v_sp - est.vel_ned_m_s) - np.array([0.0, 0.0, GRAVITY_M_S2])  # specific thrust, NED
        f[2] = min(f[2], -0.2 * GRAVITY_M_S2)  # always some upward thrust
        h_max = -f[2] * math.tan(math.radians(c.max_tilt_deg))
        h = math.hypot(f[0], f[1])
        if h > h_max:
            f[:2] *= h_max / h
        z_d = -f / np.linalg.norm(f)  # body z (down) opposite the thrust
        thrust = c.hover_thrust * float(f @ -r[:, 2]) / GRAVITY_M_S2
        x_c = np.array([math.cos(self.yaw_rad), math.sin(self.yaw_rad), 0.0])
        y_d = np.cross(z_d, x_c)
        y_d /= np.linalg.norm(y_d)
        r_d = np.stack([np.cross(y_d, z_d), y_d, z_d], axis=1)
        e = r_d.T @ r - r.T @ r_d
        err = 0.5 * np.array([e[2, 1], e[0, 2], e[1, 0]])
        lim = math.radians(c.max_rate_deg_s)
        rates = np.clip(-np.array([c.att_p, c.att_p, c.yaw_p]) * err, -lim, lim)
        return float(np.clip(thrust, 0.0, 1.0)), rates


def _xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    return np.array([q_wxyz[1], q_wxyz[2], q_wxyz[3], q_wxyz[0]])


class OwnFailure(RuntimeError):
    """The companion cannot fly on: it stops streaming and the autopilot's failsafe takes over."""


@dataclass
class OffboardStats:
    exit_reason: str = ""
    phase: str = "connect"
    setpoints_sent: int = 0
    acks: dict[str, int] = field(default_factory=dict)  # "<command>:<result>"
    autopilot_texts: list[str] = field(default_factory=list)
    modes_seen: list[str] = field(default_factory=list)
    flight_s: float = 0.0
    max_height_m: float = 0.0
    hover_height_error_m: dict[str, float] = field(default_factory=dict)  # over the flight's last second
    late_ticks: int = 0


class OffboardCompanion:
    """The loop. ``run()`` connects, flies the sequence and returns the exit code; ``stats`` says what happened."""

    def __init__(self, cfg: OffboardConfig) -> None:
        self.cfg = cfg
        self.policy = HoverPolicy(cfg)
        self.est = Estimate()
        self.stats = OffboardStats()
        self.conn = None
        self.armed = False
        self.mode: tuple[int, int] | None = None
        self.last_heartbeat_s = -math.inf
        self.acks: dict[int, int] = {}
        self._streaming = False
        self._t0 = time.monotonic()
        self._heights: list[tuple[float, float]] = []

    # --- link ------------------------------------------------------------------------------------
    def _drain(self) -> None:
        while (m := self.conn.recv_match(blocking=False)) is not None:
            self._handle(m)

    def _handle(self, m) -> None:  # noqa: ANN001 - a pymavlink message
        now = time.monotonic()
        kind = m.get_type()
        if m.get_srcSystem() != self.cfg.target_system:
            return
        if kind == "HEARTBEAT" and m.get_srcComponent() == self.cfg.target_component:
            if m.autopilot != MAV_AUTOPILOT_INVALID:
                self.last_heartbeat_s = now
                self.armed = bool(m.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
                mode = decode_custom_mode(m.custom_mode)
                if mode != self.mode:
                    self.mode = mode
                    self.stats.modes_seen.append(mode_name(mode))
        elif kind == "ATTITUDE_QUATERNION":
            self.est.q_ned_frd_wxyz = np.array([m.q1, m.q2, m.q3, m.q4])
            self.est.rates_frd_rad_s = np.array([m.rollspeed, m.pitchspeed, m.yawspeed])
            self.est.att_wall_s = now
        elif kind == "LOCAL_POSITION_NED":
            self.est.pos_ned_m = np.array([m.x, m.y, m.z])
            self.est.vel_ned_m_s = np.array([m.vx, m.vy, m.vz])
            self.est.pos_wall_s = now
        elif kind == "COMMAND_ACK":
            self.acks[m.command] = m.result
            key = f"{m.command}:{m.result}"
            self.stats.acks[key] = self.stats.acks.get(key, 0) + 1
        elif kind == "STATUSTEXT":
            self.stats.autopilot_texts.append(m.text)
            log.info("autopilot: %s", m.text)

    def _command(self, cmd: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.acks.pop(cmd, None)
        self.conn.mav.command_long_send(self.cfg.target_system, self.cfg.target_component, cmd, 0, *p)

    def _setpoint(self, thrust: float, rates_frd: np.ndarray) -> None:
        c = self.cfg
        t_ms = int((time.monotonic() - self._t0) * 1000) & 0xFFFFFFFF
        self.conn.mav.set_attitude_target_send(t_ms, c.target_system, c.target_component, RATES_AND_THRUST_MASK,
                                               [1.0, 0.0, 0.0, 0.0], float(rates_frd[0]), float(rates_frd[1]),
                                               float(rates_frd[2]), float(thrust))
        self.stats.setpoints_sent += 1

    def _heartbeat(self) -> None:
        self.conn.mav.heartbeat_send(MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0, 4)  # MAV_STATE_ACTIVE

    # --- the sequence --------------------------------------------------------------------------------
    def _ticks(self, seconds: float):  # noqa: ANN202 - a generator of tick start times
        """Wall-clock ticks at ``ctrl_hz`` for ``seconds`` (inf: until the caller stops), link drained each tick."""
        period = 1.0 / self.cfg.ctrl_hz
        t_start = next_t = time.monotonic()
        next_hb = 0.0
        while time.monotonic() - t_start < seconds:
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -period:
                self.stats.late_ticks += 1
                next_t = time.monotonic()
            next_t += period
            self._drain()
            now = time.monotonic()
            if now >= next_hb:
                self._heartbeat()
                next_hb = now + 1.0
            if now - self.last_heartbeat_s > self.cfg.link_timeout_s:
                raise OwnFailure(f"no heartbeat from the autopilot for {self.cfg.link_timeout_s:g} s")
            yield now

    def _fresh_estimate(self, now: float) -> None:
        if self.est.pos_ned_m is None or self.est.q_ned_frd_wxyz is None:
            raise OwnFailure("no estimate from the autopilot")
        age = self.est.age_s(now)
        if age > self.cfg.estimate_timeout_s:
            raise OwnFailure(f"estimate {age:.2f} s old (> {self.cfg.estimate_timeout_s:g} s)")

    def _until_accepted(self, cmd: int, *params: float, what: str) -> None:
        """Send ``cmd`` (again every second) while streaming idle setpoints, until it is accepted."""
        deadline, resend = time.monotonic() + self.cfg.command_timeout_s, 0.0
        for now in self._ticks(math.inf):
            self._fresh_estimate(now)
            result = self.acks.get(cmd)
            if result == MAV_RESULT_ACCEPTED:
                return
            if result is not None and result != MAV_RESULT_IN_PROGRESS:
                why = self.stats.autopilot_texts[-1] if self.stats.autopilot_texts else "no reason given"
                raise RefusedError(f"{what} refused (MAV_RESULT {result}): {why}")
            if now >= deadline:
                raise RefusedError(f"{what}: no COMMAND_ACK within {self.cfg.command_timeout_s:g} s")
            if now >= resend:
                self._command(cmd, *params)
                resend = now + 1.0
            self._setpoint(0.0, np.zeros(3))

    def run(self) -> int:
        c = self.cfg
        try:
            self.conn = mv.mavlink_connection(c.connect, source_system=c.system_id, source_component=c.component_id)
        except (OSError, ValueError) as exc:
            self.stats.exit_reason = f"setup failed: {exc}"
            return EXIT_SETUP
        try:
            return self._fly()
        finally:
            self.conn.close()

    def _fly(self) -> int:
        c, st = self.cfg, self.stats
        deadline = time.monotonic() + c.connect_timeout_s
        while self.last_heartbeat_s == -math.inf:  # 1. the autopilot
            if time.monotonic() > deadline:
                st.exit_reason = f"no autopilot heartbeat on {c.connect} within {c.connect_timeout_s:g} s"
                return EXIT_LINK_LOST
            m = self.conn.recv_match(blocking=True, timeout=0.2)  # the first one teaches udpin the peer's address
            if m is not None:
                self._handle(m)
        log.info("autopilot found (mode %s); asking for the estimate streams", mode_name(self.mode))
        for msg in (MSG_ATTITUDE_QUATERNION, MSG_LOCAL_POSITION_NED):
            self._command(CMD_SET_MESSAGE_INTERVAL, msg, 1e6 / c.estimate_hz)
        try:
            st.phase = "prestream"  # 2. the setpoint stream before Offboard
            waited = 0.0
            for now in self._ticks(math.inf):
                if self.est.pos_ned_m is not None and self.est.q_ned_frd_wxyz is not None:
                    self._fresh_estimate(now)
                    self._streaming = True
                    self._setpoint(0.0, np.zeros(3))
                    waited += 1.0 / c.ctrl_hz
                    if waited >= c.prestream_s:
                        break
                elif now > deadline:
                    raise OwnFailure("no estimate (ATTITUDE_QUATERNION and LOCAL_POSITION_NED) from the autopilot")
            st.phase = "arm"  # 3. arm, then Offboard
            self._until_accepted(CMD_ARM_DISARM, 1.0, what="arming")
            st.phase = "offboard"
            self._until_accepted(CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MAIN_OFFBOARD, 0,
                                 what="Offboard")
            st.phase = "fly"  # 4. the policy
            self.policy.reset(self.est)
            t_fly = time.monotonic()
            for now in self._ticks(c.seconds):
                self._fresh_estimate(now)
                if c.fail_after_s is not None and now - t_fly >= c.fail_after_s:
                    raise OwnFailure(f"drill: failing {c.fail_after_s:g} s into the flight (fail_after_s)")
                thrust, rates = self.policy.act(self.est)
                if not (math.isfinite(thrust) and np.all(np.isfinite(rates))):
                    raise OwnFailure(f"policy output not finite: {thrust}, {rates.tolist()}")
                self._setpoint(thrust, rates)
                st.flight_s = now - t_fly
                h = float(self.policy.target_ned_m[2] - self.est.pos_ned_m[2]) + c.height_m  # above the start
                st.max_height_m = max(st.max_height_m, h)
                self._heights.append((st.flight_s, h))
        except OwnFailure as exc:
            self._stop_streaming(f"own failure in phase {st.phase}: {exc}")
            return EXIT_STOPPED_STREAMING
        except RefusedError as exc:
            self._stop_streaming(str(exc))
            return EXIT_REFUSED
        finally:
            self._summarise_heights()
        return self._land()

    def _stop_streaming(self, why: str) -> None:
        """Send nothing more: the autopilot sees the stream stop and its failsafe takes over."""
        self.stats.exit_reason = f"{why}; stopped streaming: the autopilot's offboard-loss failsafe takes over"
        log.error("%s", self.stats.exit_reason)

    def _land(self) -> int:
        c, st = self.cfg, self.stats
        st.phase = "land"  # 5. Land, stop streaming, wait for the autopilot to disarm
        self.acks.pop(CMD_NAV_LAND, None)
        self._command(CMD_NAV_LAND)
        deadline = time.monotonic() + c.land_timeout_s
        while time.monotonic() < deadline:
            time.sleep(0.05)
            self._drain()
            if self.acks.get(CMD_NAV_LAND) not in (None, MAV_RESULT_ACCEPTED):
                st.exit_reason = f"Land refused (MAV_RESULT {self.acks[CMD_NAV_LAND]})"
                return EXIT_REFUSED
            if self.acks.get(CMD_NAV_LAND) == MAV_RESULT_ACCEPTED and not self.armed:
                st.exit_reason = "flown, landed and disarmed"
                return EXIT_OK
        st.exit_reason = f"not disarmed within {c.land_timeout_s:g} s of the Land command"
        return EXIT_NOT_LANDED

    def _summarise_heights(self) -> None:
        last = [h for t, h in self._heights if t >= self.stats.flight_s - 1.0]
        if last and self.stats.flight_s >= 2.0:
            err = np.asarray(last) - self.cfg.height_m
            self.stats.hover_height_error_m = {"mean": round(float(err.mean()), 4),
                                               "max_abs": round(float(np.abs(err).max()), 4)}


class RefusedError(RuntimeError):
    """The autopilot refused (or never answered) a command the sequence needs."""


def run_offboard(cfg: OffboardConfig) -> tuple[int, dict[str, Any]]:
    """Fly ``cfg``'s sequence; returns (exit code, statistics) and writes them to ``stats_json`` when set."""
    comp = OffboardCompanion(cfg)
    code = comp.run()
    stats = asdict(comp.stats) | {"exit_code": code, "fc": "px4", "connect": cfg.connect}
    if cfg.stats_json:
        Path(cfg.stats_json).write_text(json.dumps(stats, indent=1))
    return code, stats

