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

Its own failure (an estimate older than ``estimate_timeout_s``, a policy output that is not finite, no
camera frame for ``camera_timeout_s``, a link gone silent, an exception, or the ``fail_after_s`` drill)
stops the stream at once and nothing more is sent: the autopilot's offboard-loss failsafe
(``COM_OF_LOSS_T``, ``COM_OBL_RC_ACT``) takes over.

The policies:

- ``hover`` is scripted: take off to ``height_m`` above where Offboard started, hold that point and
  heading (position -> velocity -> acceleration -> thrust vector -> attitude -> body rates; the
  airframe's ``hover_thrust`` as feed-forward), at ``ctrl_hz``.
- a CTBR vision policy (``ddmp``, ``student-tcn``, ``student-transformer`` from ``zoo``, on ``runtime``:
  the normal companion's runtimes, :mod:`skydodge.companion.runtime`) flies from the camera and the
  estimate. Step 4 is then: **take off** with the scripted hover to ``handover_height_m`` above the pad,
  the height the policies were trained to start at (the simulator's air start, ``course.start_height_m``
  = 1.0 m for the body centre, which rests ``airframe.collision_radius_m`` = 0.06 m above the ground:
  0.94 m), until it is there within ``handover_tolerance_m`` and slower than ``handover_speed_m_s`` for
  ``handover_settle_s``; then **hand over**: the policy's history starts fresh and it flies ``seconds``,
  one tick every ``1 / policy_hz`` s of wall time (the world's ``ctrl_hz``, 24 Hz). Each tick builds the
  13-d state from the estimate messages only (:func:`skydodge.companion.state.policy_state`: NED velocity
  and FRD rates of LOCAL_POSITION_NED and ATTITUDE_QUATERNION, its NED<-FRD quaternion, the action sent
  last), takes the camera's latest frame, runs the policy and sends its action as the simulator's
  flight controller reads a CTBR action (:func:`skydodge.skywire.ctbr.ctbr_setpoint`: collective
  thrust 0..1 around ``hover_thrust``, body rates ``a × rate_max_deg_s``, FLU turned FRD). A policy
  whose files say it commands rotors is refused before anything connects: no flight controller takes
  rotor speeds.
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
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from skydodge.skywire import mavlink as mv
from skydodge.skywire.ctbr import ctbr_setpoint
from skydodge.skywire.frames import GRAVITY_M_S2, flu_to_frd, quat_to_matrix
from skydodge.skywire.models import VISION_POLICIES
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
    policy: str = Field("hover", description="hover: scripted take-off, hold and land; or a CTBR vision policy "
                        f"({', '.join(VISION_POLICIES)}): take off with the hover, then fly it from the camera")
    runtime: Literal["onnx", "onnx-int8", "torch"] = Field("onnx", description="a vision policy's runtime")
    zoo: str | None = Field(None, description="a vision policy's weights folder (default: the shipped zoo)")
    threads: int = Field(1, ge=1, le=64, description="inference threads")
    camera: str | None = Field(None, description="a vision policy's camera: sim:tcp:HOST:PORT (the endpoint's "
                               "stream), an OpenCV device index, a file or a URL")
    height_m: float = Field(1.0, gt=0.0, le=4.0, description="hover: above where Offboard started")
    seconds: float = Field(10.0, gt=0.0, description="fly this long after Offboard and arming (a vision policy: "
                           "after the handover), then land")
    ctrl_hz: float = Field(50.0, ge=2.0, le=500.0, description="setpoint rate of the hover and the take-off (PX4 "
                           "needs >= 2 Hz)")
    policy_hz: float = Field(24.0, ge=2.0, le=500.0, description="a vision policy's tick rate (wall clock): the "
                             "world's ctrl_hz it was trained at")
    handover_height_m: float = Field(0.94, gt=0.0, le=4.0, description="a vision policy takes over this far above "
                                     "the pad: the simulator's air start (course.start_height_m 1.0 m minus the "
                                     "resting height, airframe.collision_radius_m 0.06 m)")
    handover_tolerance_m: float = Field(0.05, gt=0.0, le=1.0, description="take-off: this close to the handover "
                                        "height ...")
    handover_speed_m_s: float = Field(0.2, gt=0.0, le=2.0, description="... and slower than this (the air "
                                      "start's velocity noise) ...")
    handover_settle_s: float = Field(0.25, ge=0.0, le=5.0, description="... for this long, then hand over")
    takeoff_timeout_s: float = Field(15.0, gt=0.0, description="not settled at the handover height this long after "
                                     "Offboard: own failure")
    camera_timeout_s: float = Field(0.5, gt=0.0, description="no new camera frame this long (wall clock) while a "
                                    "vision policy flies or waits to: own failure, stop streaming")
    rate_max_deg_s: tuple[float, float, float] = Field((720.0, 720.0, 540.0), description="body rates of a full "
                                                       "CTBR action, roll, pitch, yaw: the rate loop's "
                                                       "MC_ACRO_R/P/Y_MAX the policy was trained with")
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

    @field_validator("policy")
    @classmethod
    def _policy(cls, v: str) -> str:
        if v == "teacher":
            raise ValueError("the teacher reads the simulator's privileged vector (gate and projectile poses), "
                             f"which an autopilot does not send: fly a vision policy ({', '.join(VISION_POLICIES)}) "
                             "or hover")
        if v != "hover" and v not in VISION_POLICIES:
            raise ValueError(f"policy must be hover or one of {VISION_POLICIES}, got {v!r}")
        return v

    @field_validator("rate_max_deg_s")
    @classmethod
    def _rates(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(0.0 < r <= 1800.0 for r in v):
            raise ValueError(f"each rate must be in (0, 1800] deg/s, got {v}")
        return v

    @model_validator(mode="after")
    def _camera(self) -> OffboardConfig:
        if self.policy != "hover" and not self.camera:
            raise ValueError(f"policy {self.policy} flies on the camera: set camera (sim:tcp:HOST:PORT, ...)")
        return self


@dataclass
class Estimate:
    """The autopilot's estimate, in its frames: NED position/velocity, attitude NED<-FRD (w, x, y, z)."""

    pos_ned_m: np.ndarray | None = None
    vel_ned_m_s: np.ndarray | None = None
    q_ned_frd_wxyz: np.ndarray | None = None
    rates_frd_rad_s: np.ndarray | None = None
    pos_wall_s: float = -math.inf
    att_wall_s: float = -math.inf
    time_boot_ms: int | None = None  # the autopilot's clock of the newest ATTITUDE_QUATERNION

    def age_s(self, now: float) -> float:
        return now - min(self.pos_wall_s, self.att_wall_s)


class HoverPolicy:
    """Scripted CTBR: hold ``target`` (NED, m) and ``yaw`` (rad) from the autopilot's estimate."""

    def __init__(self, cfg: OffboardConfig) -> None:
        self.cfg = cfg
        self.target_ned_m = np.zeros(3)
        self.yaw_rad = 0.0

    def reset(self, est: Estimate, height_m: float | None = None) -> None:
        """Take off from where the vehicle is: the target is ``height_m`` (default: the config's) above it, the
        heading kept."""
        up = self.cfg.height_m if height_m is None else height_m
        self.target_ned_m = est.pos_ned_m + np.array([0.0, 0.0, -up])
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


def ctbr_wire_setpoint(action: np.ndarray, hover_thrust: float,
                       rate_max_rad_s: np.ndarray) -> tuple[float, np.ndarray]:
    """A CTBR action (4,) as SET_ATTITUDE_TARGET carries it: (collective thrust 0..1, body rates FRD rad/s).

    The simulator's mapping (:func:`skydodge.skywire.ctbr.ctbr_setpoint`, FLU rates), turned FRD. The message
    carries float32: a rate that float32 would round past its limit (a full action, 720 deg/s) is rounded
    towards zero instead, so the autopilot does not reject it as past ``MC_ACRO_*_MAX``."""
    thrust, rates_flu = ctbr_setpoint(np.asarray(action, dtype=np.float64), hover_thrust, rate_max_rad_s)
    r32 = flu_to_frd(rates_flu).astype(np.float32)
    over = np.abs(r32.astype(np.float64)) > rate_max_rad_s
    r32[over] = np.nextafter(r32[over], np.float32(0.0))
    return float(thrust), r32.astype(np.float64)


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
    # a vision policy's flight (empty for hover)
    policy: str = "hover"
    action: str | None = None  # what the policy's files say it commands (ctbr)
    takeoff_s: float | None = None  # Offboard to the handover
    handover: dict[str, Any] = field(default_factory=dict)  # height, speed, time_boot_ms at the handover
    policy_ticks: int = 0
    policy_s: float = 0.0  # wall time of the policy's flight
    policy_hz: float | None = None  # ticks per second of it
    policy_time_boot_ms: list[int] = field(default_factory=list)  # autopilot clock at its first and last tick
    tick_ms: dict[str, float | int] = field(default_factory=dict)  # state + policy + setpoint, per tick
    thrust_range: list[float] = field(default_factory=list)  # of the setpoints the policy sent
    max_abs_rate_frd_rad_s: list[float] = field(default_factory=list)
    nonfinite_setpoints: int = 0
    camera_frames: int = 0
    frames_reused: int = 0  # ticks whose newest frame was the previous tick's


class OffboardCompanion:
    """The loop. ``run()`` connects, flies the sequence and returns the exit code; ``stats`` says what happened."""

    def __init__(self, cfg: OffboardConfig, policy: Any | None = None) -> None:
        self.cfg = cfg
        self.hover = HoverPolicy(cfg)
        self.policy = self.hover  # the scripted hover, or (vision) the runtime loaded by open_policy()
        self.vision = policy  # a runtime given by the caller (tests), else loaded in run()
        self.camera = None
        self.est = Estimate()
        self.stats = OffboardStats(policy=cfg.policy)
        self.prev_action = np.zeros(4)
        self.rate_max_rad_s = np.radians(np.asarray(cfg.rate_max_deg_s, dtype=np.float64))
        self._frame_wall_s = -math.inf
        self._frames_seen = 0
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
        self._poll_camera()

    def _poll_camera(self) -> None:
        """Take in the camera stream's frames whenever the link is drained: a stream left unread fills the socket
        and stalls its sender (the endpoint renders and sends in its real-time loop)."""
        if self.camera is None or not hasattr(self.camera, "recent"):  # only the sim stream pushes frames
            return
        self.camera.poll()
        if self.camera.frames != self._frames_seen:
            self._frames_seen, self._frame_wall_s = self.camera.frames, time.monotonic()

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
            self.est.time_boot_ms = m.time_boot_ms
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
    def _ticks(self, seconds: float, period: float | None = None):  # noqa: ANN202 - a generator of tick times
        """Wall-clock ticks every ``period`` s (default: ``ctrl_hz``'s) for ``seconds`` (inf: until the caller
        stops), link drained each tick."""
        period = 1.0 / self.cfg.ctrl_hz if period is None else period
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

    def _drill(self, now: float, t_fly: float) -> None:
        if self.cfg.fail_after_s is not None and now - t_fly >= self.cfg.fail_after_s:
            raise OwnFailure(f"drill: failing {self.cfg.fail_after_s:g} s into the flight (fail_after_s)")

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

    def open_policy(self) -> None:
        """A vision policy: load it (before connecting, as the normal companion does), refuse it unless its files
        say it commands CTBR, and open the camera. Raises what went wrong."""
        from skydodge.companion.runtime import check_action, make_policy

        c = self.cfg
        if self.vision is None:
            self.vision = make_policy(c.policy, c.runtime, Path(c.zoo) if c.zoo else None, c.threads)
        check_action(self.vision, "ctbr", "the flight controller (SET_ATTITUDE_TARGET: collective thrust + body "
                     "rates)", "a rotor policy cannot fly a flight controller, which takes no rotor speeds: "
                     "train a CTBR policy (policies/zoo/ctbr/, docs/flight-controller.md) or fly this one on "
                     "the simulator protocol (skydodge fly)")
        self.stats.action = "ctbr"  # what its files say (check_action refused anything else)
        from skydodge.companion.camera import open_camera

        self.camera = open_camera(c.camera, c.connect_timeout_s)

    def run(self) -> int:
        c = self.cfg
        if c.policy != "hover":
            try:
                self.open_policy()
            except Exception as exc:  # a missing or corrupt model, a rotor policy, no camera stream
                self.stats.exit_reason = f"setup failed: {exc}"
                self._close_camera()
                return EXIT_SETUP
        try:
            self.conn = mv.mavlink_connection(c.connect, source_system=c.system_id, source_component=c.component_id)
        except (OSError, ValueError) as exc:
            self.stats.exit_reason = f"setup failed: {exc}"
            self._close_camera()
            return EXIT_SETUP
        try:
            return self._fly()
        finally:
            self.conn.close()
            self._close_camera()

    def _close_camera(self) -> None:
        if self.camera is not None:
            self.stats.camera_frames = self.camera.frames
            self.camera.close()
            self.camera = None

    # --- a vision policy ------------------------------------------------------------------------------------
    def _frame(self, now: float) -> Any:
        """The camera's newest frame (taking in what has arrived); own failure when none came for too long."""
        cam = self.camera
        self._poll_camera()
        if not hasattr(cam, "recent"):  # an OpenCV source: read the next frame
            cam.frame_for(int(now * 1e6), 0.0, 0)
            if cam.frames != self._frames_seen:
                self._frames_seen, self._frame_wall_s = cam.frames, now
        if cam.latest is None or now - self._frame_wall_s > self.cfg.camera_timeout_s:
            raise OwnFailure(f"no camera frame for {self.cfg.camera_timeout_s:g} s ({cam.frames} so far)")
        return cam.latest

    def _takeoff(self, t_fly: float) -> None:
        """The scripted hover up to the handover height; returns once settled there."""
        c, st = self.cfg, self.stats
        st.phase = "takeoff"
        self.hover.reset(self.est, c.handover_height_m)
        start_z = float(self.est.pos_ned_m[2])
        settled = None
        for now in self._ticks(math.inf):
            self._fresh_estimate(now)
            self._drill(now, t_fly)
            self._frame(now)  # frames must flow before the policy needs them
            thrust, rates = self.hover.act(self.est)
            self._setpoint(thrust, rates)
            h = start_z - float(self.est.pos_ned_m[2])
            st.max_height_m = max(st.max_height_m, h)
            speed = float(np.linalg.norm(self.est.vel_ned_m_s))
            if abs(h - c.handover_height_m) <= c.handover_tolerance_m and speed <= c.handover_speed_m_s:
                settled = now if settled is None else settled
                if now - settled >= c.handover_settle_s:
                    st.takeoff_s = round(now - t_fly, 3)
                    st.handover = {"height_m": round(h, 4), "speed_m_s": round(speed, 4),
                                   "time_boot_ms": self.est.time_boot_ms}
                    return
            else:
                settled = None
            if now - t_fly > c.takeoff_timeout_s:
                raise OwnFailure(f"take-off: not settled {c.handover_height_m:g} m up within {c.takeoff_timeout_s:g} s "
                                 f"(at {h:.2f} m, {speed:.2f} m/s)")

    def _fly_policy(self, t_fly: float) -> None:
        """The vision policy for ``seconds`` from the handover, one tick per ``1 / policy_hz`` s."""
        from skydodge.companion.state import policy_state
        from skydodge.companion.telemetry import TickTimer

        c, st, pol, est = self.cfg, self.stats, self.vision, self.est
        st.phase = "policy"
        pol.reset()
        self.prev_action = np.zeros(4)
        timer = TickTimer()
        t_lo, t_hi, r_max = math.inf, -math.inf, np.zeros(3)
        last_frame = None
        start_z = float(self.hover.target_ned_m[2]) + c.handover_height_m  # the pad, NED z
        t_pol = None
        try:
            for now in self._ticks(c.seconds, 1.0 / c.policy_hz):
                t0 = time.perf_counter()
                self._fresh_estimate(now)
                self._drill(now, t_fly)
                frame = self._frame(now)
                st.frames_reused += frame is last_frame
                last_frame = frame
                state = policy_state(est.vel_ned_m_s, est.rates_frd_rad_s, est.q_ned_frd_wxyz, self.prev_action)
                action = np.asarray(pol.act(state, None, frame), dtype=np.float64).reshape(-1)
                if action.shape != (4,) or not np.all(np.isfinite(action)):
                    st.nonfinite_setpoints += 1
                    raise OwnFailure(f"policy output not finite or not 4 values: {action.tolist()}")
                a = np.clip(action, -1.0, 1.0)
                thrust, rates = ctbr_wire_setpoint(a, c.hover_thrust, self.rate_max_rad_s)
                self._setpoint(thrust, rates)
                self.prev_action = a
                timer.add(time.perf_counter() - t0)
                if t_pol is None:
                    t_pol = now
                    st.policy_time_boot_ms = [est.time_boot_ms, est.time_boot_ms]
                st.policy_ticks += 1
                st.policy_time_boot_ms[1] = est.time_boot_ms
                st.policy_s = round(now - t_pol, 3)
                st.flight_s = now - t_fly
                t_lo, t_hi, r_max = min(t_lo, thrust), max(t_hi, thrust), np.maximum(r_max, np.abs(rates))
                st.max_height_m = max(st.max_height_m, start_z - float(est.pos_ned_m[2]))
        finally:
            st.tick_ms = timer.summary_ms()
            if st.policy_ticks:
                st.thrust_range = [round(t_lo, 5), round(t_hi, 5)]
                st.max_abs_rate_frd_rad_s = [round(float(r), 5) for r in r_max]
                st.policy_hz = round((st.policy_ticks - 1) / st.policy_s, 3) if st.policy_s > 0 else None

    def _fly(self) -> int:
        c, st = self.cfg, self.stats
        deadline = time.monotonic() + c.connect_timeout_s
        while self.last_heartbeat_s == -math.inf:  # 1. the autopilot
            if time.monotonic() > deadline:
                st.exit_reason = f"no autopilot heartbeat on {c.connect} within {c.connect_timeout_s:g} s"
                return EXIT_LINK_LOST
            m = self.conn.recv_match(blocking=True, timeout=0.05)  # the first one teaches udpin the peer's address
            if m is not None:
                self._handle(m)
            self._poll_camera()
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
            t_fly = time.monotonic()
            if c.policy != "hover":  # 4. take off with the hover, hand over to the vision policy
                self._takeoff(t_fly)
                self._fly_policy(t_fly)
                return self._land()
            st.phase = "fly"  # 4. the policy
            self.policy.reset(self.est)
            for now in self._ticks(c.seconds):
                self._fresh_estimate(now)
                self._drill(now, t_fly)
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
        if self.cfg.policy != "hover":
            return
        last = [h for t, h in self._heights if t >= self.stats.flight_s - 1.0]
        if last and self.stats.flight_s >= 2.0:
            err = np.asarray(last) - self.cfg.height_m
            self.stats.hover_height_error_m = {"mean": round(float(err.mean()), 4),
                                               "max_abs": round(float(np.abs(err).max()), 4)}


class RefusedError(RuntimeError):
    """The autopilot refused (or never answered) a command the sequence needs."""


def run_offboard(cfg: OffboardConfig, policy: Any | None = None) -> tuple[int, dict[str, Any]]:
    """Fly ``cfg``'s sequence; returns (exit code, statistics) and writes them to ``stats_json`` when set.
    ``policy``: a loaded vision runtime to fly instead of loading ``cfg.policy`` (tests)."""
    comp = OffboardCompanion(cfg, policy)
    code = comp.run()
    stats = asdict(comp.stats) | {"exit_code": code, "fc": "px4", "connect": cfg.connect}
    if cfg.stats_json:
        Path(cfg.stats_json).write_text(json.dumps(stats, indent=1))
    return code, stats

