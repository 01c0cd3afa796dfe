"""A PX4-like autopilot model: modes, arming, offboard rules and failsafe, and the controllers behind them.

This is the vehicle side of ``skydodge sitl --fc px4`` (the MAVLink/UDP endpoint around it is
:mod:`skydodge.simbridge.px4_endpoint`). It holds no sockets: MAVLink commands and setpoints come in as
plain values, results and status texts go out as plain values, and :meth:`Px4Model.control` turns the
vehicle's state into the flight controller's setpoint (collective thrust + body rates) once per
physics step. The rate loop and mixer under it are :mod:`skydodge.simbridge.flight_controller`.

What it models, after PX4 (Commander, the failsafe state machine, ``mc_pos_control``/``mc_att_control``):

- **Modes** are PX4's custom modes (:mod:`skydodge.skywire.px4`: main mode in bits 16-23 of
  ``custom_mode``, sub mode in bits 24-31). It boots in Hold (AUTO.LOITER, PX4's
  ``COM_FLTMODE_BOOT`` default). Hold, Land (AUTO.LAND) and Offboard fly; Manual, Altitude, Position,
  Acro and Stabilized need sticks, and this vehicle has no RC or joystick, so switching to them is
  rejected (``MAV_RESULT_TEMPORARILY_REJECTED``, as PX4 rejects a mode that cannot run); Takeoff,
  Mission and Return are not modelled here (``MAV_RESULT_DENIED``).
- **Arming**: accepted in Hold, and in Offboard while setpoints stream; rejected in Land
  (``TEMPORARILY_REJECTED``). Disarming in the air is rejected unless forced (param2 = 21196, PX4's
  magic number). Disarmed, the rotors are stopped. Auto-disarm as PX4: ``COM_DISARM_PRFLT`` s after
  arming without a take-off, ``COM_DISARM_LAND`` s after landing.
- **Offboard**: the only setpoint taken is ``SET_ATTITUDE_TARGET`` with body rates + thrust (type
  mask: attitude ignored, bit 7; rates and thrust used). Switching to Offboard (and arming in it) is
  accepted only while setpoints stream: the newest valid one at most ``min(0.5 s, COM_OF_LOSS_T)``
  old (PX4's docs: a stream of at least 2 Hz). A setpoint with NaN/inf, thrust outside [0, 1] or a
  rate past ``MC_ACRO_*_MAX`` is rejected and counted; the last good one is held. When no valid
  setpoint has come for ``COM_OF_LOSS_T`` s, the offboard-loss failsafe takes the action
  ``COM_OBL_RC_ACT`` names: 0-2 (Position, Altitude, Stabilized) need sticks, so, as PX4's fallback
  chain does without RC, they fly Hold; 3 (Return, not modelled) flies Land; 4 Land; 5 Hold;
  6 Terminate and 7 Disarm stop the rotors. The vehicle stays in that mode until a new mode request.
- **Hold** holds the position and yaw it was entered at (on the ground: rotors at zero thrust);
  **Land** descends at ``MPC_LAND_SPEED`` over the point it was entered at. Both run a position ->
  velocity -> acceleration -> attitude -> body-rate cascade with PX4's gains and names (no velocity
  integrator: the hover thrust is the airframe's, known exactly).

Estimates are the simulator's truth (no estimator model); times are simulation seconds.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from skydodge.simbridge.airframe import Airframe
from skydodge.simbridge.flight_controller import Mixer, RateControlConfig
from skydodge.skywire.frames import GRAVITY_M_S2
from skydodge.skywire.px4 import (
    ARM_FORCE_MAGIC,
    HOLD,
    LAND,
    MAIN_AUTO,
    MAIN_MODES,
    MAIN_OFFBOARD,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_MODE_FLAG_SAFETY_ARMED,
    OFFBOARD,
    RATES_AND_THRUST_MASK,
    SUB_LAND,
    SUB_LOITER,
    USED_MASK_BITS,
    custom_mode,
    mode_name,
)

log = logging.getLogger(__name__)

NEEDS_STICKS = {1, 2, 3, 5, 7}  # manual, altitude, position, acro, stabilized

# MAVLink values used here (common.xml), written out so this module needs no generated dialect.
MAV_RESULT_ACCEPTED, MAV_RESULT_TEMPORARILY_REJECTED, MAV_RESULT_DENIED = 0, 1, 2
MAV_RESULT_UNSUPPORTED, MAV_RESULT_FAILED = 3, 4
MAV_MODE_FLAG_AUTO_GUIDED_STABILIZE = 4 | 8 | 16  # PX4 sets these in Hold, Land and Offboard
MAV_LANDED_STATE_ON_GROUND, MAV_LANDED_STATE_IN_AIR, MAV_LANDED_STATE_LANDING = 1, 2, 4
SEVERITY_CRITICAL, SEVERITY_WARNING, SEVERITY_NOTICE, SEVERITY_INFO = 2, 4, 5, 6

STREAM_RATE_MIN_HZ = 2.0  # PX4: setpoints must stream at 2 Hz or more to enter Offboard
GROUND_SLOP_M = 0.01  # within this of the resting height, and slow, counts as landed
LANDED_SPEED_M_S = 0.25

OBL_ACTIONS = {0: "Position (no RC: Hold)", 1: "Altitude (no RC: Hold)", 2: "Stabilized (no RC: Hold)",
               3: "Return (not modelled: Land)", 4: "Land", 5: "Hold", 6: "Terminate", 7: "Disarm"}


class AutopilotConfig(BaseModel):
    """The autopilot endpoint: its MAVLink links, the world it serves and PX4's parameters it honours.

    Links as PX4 SITL's: the offboard-API instance listens on ``port`` (14580) and sends to
    ``offboard_host:offboard_port`` (14540, where MAVSDK listens with ``udpin://0.0.0.0:14540``); the
    ground-station instance listens on ``gcs_local_port`` (18570) and sends to ``gcs_port`` (14550).
    Upper-case fields are PX4 parameters with PX4's names, units and defaults (exceptions noted); the
    rate loop's are the world's ``rate_control``.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    host: str = Field("127.0.0.1", description="address the links bind to (loopback by default)")
    port: int = Field(14580, ge=0, le=65535, description="offboard-API link: local UDP port; 0 picks a free one")
    offboard_host: str = Field("127.0.0.1", description="where the offboard-API link sends")
    offboard_port: int = Field(14540, ge=1, le=65535)
    gcs_port: int = Field(14550, ge=0, le=65535, description="ground-station link: where it sends; 0: no GCS link")
    gcs_local_port: int = Field(18570, ge=0, le=65535, description="ground-station link: local UDP port; 0: free")
    system_id: int = Field(1, ge=1, le=255)
    component_id: int = Field(1, ge=1, le=255, description="MAV_COMP_ID_AUTOPILOT1")
    seed: int = Field(0, ge=0, description="the course layout the world is built on")
    projectiles: bool = True
    camera: bool = Field(False, description="serve the forward camera on camera_port (TCP, skywire's frame format)")
    camera_port: int = Field(5600, ge=0, le=65535)
    camera_jpeg_quality: int | None = Field(None, ge=1, le=100)
    duration_s: float | None = Field(None, gt=0.0, description="stop after this much simulated time; unset: run "
                                     "until stopped")
    max_lag_s: float = Field(0.1, gt=0.0, description="real-time pacing: behind the wall clock by more than this, "
                             "the simulation drops the lag (counted) instead of racing to catch up")
    offboard_streams_hz: dict[str, float] = Field(default_factory=lambda: {
        "HEARTBEAT": 1.0, "SYS_STATUS": 1.0, "EXTENDED_SYS_STATE": 5.0, "ATTITUDE": 50.0, "ATTITUDE_QUATERNION": 50.0,
        "LOCAL_POSITION_NED": 30.0, "GLOBAL_POSITION_INT": 10.0, "HIGHRES_IMU": 50.0, "ODOMETRY": 30.0},
        description="messages streamed on the offboard-API link and their rates (SET_MESSAGE_INTERVAL changes them)")
    gcs_streams_hz: dict[str, float] = Field(default_factory=lambda: {
        "HEARTBEAT": 1.0, "SYS_STATUS": 1.0, "EXTENDED_SYS_STATE": 1.0, "ATTITUDE": 10.0, "GLOBAL_POSITION_INT": 5.0,
        "LOCAL_POSITION_NED": 5.0})
    home_lat_deg: float = Field(47.397742, ge=-89.0, le=89.0, description="geodetic origin of the ENU world")
    home_lon_deg: float = Field(8.545594, ge=-180.0, le=180.0)
    home_alt_m: float = Field(488.0, ge=-500.0, le=9000.0)

    COM_OF_LOSS_T: float = Field(1.0, ge=0.0, le=60.0, description="offboard loss timeout, s")
    COM_OBL_RC_ACT: int = Field(0, ge=0, le=7, description="offboard loss action: 0 Position, 1 Altitude, 2 "
                                "Stabilized, 3 Return, 4 Land, 5 Hold, 6 Terminate, 7 Disarm (0-2 fly Hold here: "
                                "no RC; 3 flies Land: Return is not modelled)")
    COM_DISARM_LAND: float = Field(2.0, description="auto-disarm this long after landing, s; <= 0: never")
    COM_DISARM_PRFLT: float = Field(10.0, description="auto-disarm this long after arming without take-off, s; "
                                    "<= 0: never")
    MPC_LAND_SPEED: float = Field(0.7, gt=0.0, le=3.0, description="Land mode descent speed, m/s")
    MPC_XY_P: float = Field(0.95, ge=0.0, le=2.0)
    MPC_Z_P: float = Field(1.0, ge=0.0, le=2.0)
    MPC_XY_VEL_P_ACC: float = Field(1.8, ge=0.0, le=10.0)
    MPC_Z_VEL_P_ACC: float = Field(4.0, ge=0.0, le=15.0)
    MPC_XY_VEL_MAX: float = Field(12.0, gt=0.0, le=20.0, description="m/s")
    MPC_Z_VEL_MAX_UP: float = Field(3.0, gt=0.0, le=8.0, description="m/s")
    MPC_Z_VEL_MAX_DN: float = Field(1.5, gt=0.0, le=4.0, description="m/s")
    MPC_TILTMAX_AIR: float = Field(45.0, gt=0.0, le=89.0, description="deg")
    MC_ROLL_P: float = Field(6.5, ge=0.0, le=12.0)
    MC_PITCH_P: float = Field(6.5, ge=0.0, le=12.0)
    MC_YAW_P: float = Field(2.8, ge=0.0, le=5.0)
    MC_ROLLRATE_MAX: float = Field(220.0, gt=0.0, le=1800.0, description="attitude loop's rate limit, deg/s")
    MC_PITCHRATE_MAX: float = Field(220.0, gt=0.0, le=1800.0)
    MC_YAWRATE_MAX: float = Field(200.0, gt=0.0, le=1800.0)

    def params(self) -> dict[str, float | int]:
        """The PX4 parameters (upper-case fields) by name, as the PARAM protocol serves them."""
        return {k: getattr(self, k) for k in type(self).model_fields if k.isupper()}


@dataclass
class VehicleState:
    """What the autopilot reads each physics step: world ENU / body FLU, SI units (the estimate = the truth)."""

    pos_m: np.ndarray
    vel_m_s: np.ndarray
    r_wb: np.ndarray  # rotation ENU <- FLU
    omega_b_rad_s: np.ndarray
    rest_z_m: float  # the height at which the vehicle rests on the ground


@dataclass
class ModelStats:
    setpoints: int = 0
    setpoints_rejected: dict[str, int] = field(default_factory=dict)
    commands: dict[str, int] = field(default_factory=dict)  # "<command id>:<result>" -> count
    mode_changes: list[dict] = field(default_factory=list)
    arms: int = 0
    disarms: int = 0
    failsafes: int = 0
    took_off: bool = False
    max_height_m: float = 0.0


class Px4Model:
    """The autopilot's state machine and controllers for one vehicle (sim time ``t_s`` everywhere)."""

    def __init__(self, cfg: AutopilotConfig, airframe: Airframe, rate_control: RateControlConfig) -> None:
        self.cfg = cfg
        self.airframe = airframe
        self.max_rate_rad_s = rate_control.gains()["max_rate"]  # FLU roll, pitch, yaw: the setpoint limits
        self.f_max_n = Mixer(airframe).f_max_n
        self.mode: tuple[int, int] = HOLD
        self.armed = False
        self.landed = True
        self.failsafe = False
        self.sp_thrust = 0.0
        self.sp_rates_frd = (0.0, 0.0, 0.0)
        self.sp_time_s: float | None = None  # sim time of the newest valid setpoint
        self.texts: list[tuple[int, str]] = []  # STATUSTEXT to send: (severity, text)
        self.stats = ModelStats()
        self._armed_at_s = 0.0
        self._landed_since_s: float | None = 0.0
        self._airborne_since_arming = False
        self._hold_pos: np.ndarray | None = None
        self._hold_yaw = 0.0
        self._unsupported_masks: set[int] = set()

    # --- what the links report --------------------------------------------------------------------------
    @property
    def base_mode(self) -> int:
        return (MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MAV_MODE_FLAG_AUTO_GUIDED_STABILIZE
                | (MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0))

    @property
    def custom_mode(self) -> int:
        return custom_mode(*self.mode)

    @property
    def landed_state(self) -> int:
        if self.landed:
            return MAV_LANDED_STATE_ON_GROUND
        return MAV_LANDED_STATE_LANDING if self.mode == LAND else MAV_LANDED_STATE_IN_AIR

    def _say(self, severity: int, text: str) -> None:
        self.texts.append((severity, text[:50]))
        log.info("autopilot: %s", text)

    def _set_mode(self, mode: tuple[int, int], t_s: float, reason: str) -> None:
        if mode != self.mode:
            self.stats.mode_changes.append({"t_s": round(t_s, 3), "from": mode_name(self.mode), "to": mode_name(mode),
                                            "reason": reason})
            log.info("autopilot: %s -> %s (%s)", mode_name(self.mode), mode_name(mode), reason)
        self.mode = mode
        self._hold_pos = None  # Hold and Land take the position they are entered at

    # --- setpoints ----------------------------------------------------------------------------------------
    def setpoint(self, type_mask: int, rates_frd: tuple[float, float, float], thrust: float, t_s: float) -> str | None:
        """A SET_ATTITUDE_TARGET: taken (None) or the reason it was rejected (counted, the last good one held)."""
        reason = None
        if type_mask & USED_MASK_BITS != RATES_AND_THRUST_MASK:
            reason = f"type_mask {type_mask:#04x}"
            if type_mask not in self._unsupported_masks:
                self._unsupported_masks.add(type_mask)
                self._say(SEVERITY_WARNING, f"SET_ATTITUDE_TARGET mask {type_mask:#04x} unsupported: use 0x80")
        elif not all(math.isfinite(v) for v in (*rates_frd, thrust)):
            reason = "not finite"
        elif not 0.0 <= thrust <= 1.0:
            reason = "thrust outside [0, 1]"
        elif any(abs(r) > m for r, m in zip(rates_frd, self.max_rate_rad_s)):
            reason = "rate past MC_ACRO_*_MAX"
        if reason is not None:
            rej = self.stats.setpoints_rejected
            rej[reason] = rej.get(reason, 0) + 1
            if rej[reason] in (1, 10, 100, 1000):
                log.warning("SET_ATTITUDE_TARGET rejected (%s), %d so far: the last good setpoint is held",
                            reason, rej[reason])
            return reason
        self.stats.setpoints += 1
        self.sp_thrust, self.sp_rates_frd, self.sp_time_s = float(thrust), tuple(map(float, rates_frd)), t_s
        return None

    def streaming(self, t_s: float) -> bool:
        """Setpoints stream: the newest valid one is recent enough to enter (or arm in) Offboard."""
        window = min(1.0 / STREAM_RATE_MIN_HZ, self.cfg.COM_OF_LOSS_T) if self.cfg.COM_OF_LOSS_T > 0 else 0.5
        return self.sp_time_s is not None and t_s - self.sp_time_s <= window

    # --- commands -----------------------------------------------------------------------------------------
    def arm_disarm(self, param1: float, param2: float, t_s: float) -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM as PX4's Commander answers it."""
        action = int(round(param1)) if math.isfinite(param1) else -1
        forced = math.isfinite(param2) and int(round(param2)) == ARM_FORCE_MAGIC
        if action == 1:
            if self.armed:
                return MAV_RESULT_ACCEPTED
            if self.mode == LAND:
                self._say(SEVERITY_CRITICAL, "Arming denied: Land mode")
                return MAV_RESULT_TEMPORARILY_REJECTED
            if self.mode == OFFBOARD and not self.streaming(t_s):
                self._say(SEVERITY_CRITICAL, "Arming denied: no offboard setpoints")
                return MAV_RESULT_TEMPORARILY_REJECTED
            self.armed, self._armed_at_s, self._airborne_since_arming = True, t_s, not self.landed
            self.stats.arms += 1
            self._say(SEVERITY_INFO, "Armed by external command")
            return MAV_RESULT_ACCEPTED
        if action == 0:
            if not self.armed:
                return MAV_RESULT_ACCEPTED
            if not self.landed and not forced:
                self._say(SEVERITY_CRITICAL, "Disarming denied: not landed")
                return MAV_RESULT_TEMPORARILY_REJECTED
            self._disarm(t_s, "Disarmed by external command")
            return MAV_RESULT_ACCEPTED
        return MAV_RESULT_UNSUPPORTED

    def _disarm(self, t_s: float, why: str) -> None:
        self.armed = False
        self.stats.disarms += 1
        self._say(SEVERITY_INFO, why)

    def request_mode(self, base_mode: int, main: int, sub: int, t_s: float) -> int:
        """MAV_CMD_DO_SET_MODE (and SET_MODE): PX4 main/sub mode when ``base_mode`` has CUSTOM_MODE_ENABLED."""
        if not int(base_mode) & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self._say(SEVERITY_WARNING, "Mode change: only PX4 custom modes are taken")
            return MAV_RESULT_DENIED
        if main == MAIN_OFFBOARD:
            if not self.streaming(t_s):
                self._say(SEVERITY_CRITICAL, "Switching to Offboard is currently not available")
                return MAV_RESULT_TEMPORARILY_REJECTED
            self._set_mode(OFFBOARD, t_s, "command")
            self.failsafe = False
            return MAV_RESULT_ACCEPTED
        if main == MAIN_AUTO and sub in (SUB_LOITER, SUB_LAND):
            self._set_mode((MAIN_AUTO, sub), t_s, "command")
            self.failsafe = False
            return MAV_RESULT_ACCEPTED
        if main in NEEDS_STICKS:
            self._say(SEVERITY_CRITICAL, f"Switching to {MAIN_MODES[main]} is currently not available (no RC)")
            return MAV_RESULT_TEMPORARILY_REJECTED
        self._say(SEVERITY_WARNING, f"Mode {mode_name((main, sub))} not modelled by this endpoint")
        return MAV_RESULT_DENIED

    def land(self, t_s: float) -> int:
        """MAV_CMD_NAV_LAND: always accepted (PX4 forces Land)."""
        self._set_mode(LAND, t_s, "command")
        return MAV_RESULT_ACCEPTED

    # --- per physics step ------------------------------------------------------------------------------------
    def control(self, s: VehicleState, t_s: float) -> tuple[float, np.ndarray] | None:
        """The flight controller's setpoint this step: (collective thrust in [0, 1], body rates FLU rad/s), or
        None when the rotors are stopped (disarmed). Runs the failsafe and auto-disarm checks first."""
        z = float(s.pos_m[2])
        self.landed = z <= s.rest_z_m + GROUND_SLOP_M and abs(float(s.vel_m_s[2])) < LANDED_SPEED_M_S
        self.stats.max_height_m = max(self.stats.max_height_m, z - s.rest_z_m)
        if not self.landed:
            self._landed_since_s = None
        elif self._landed_since_s is None:
            self._landed_since_s = t_s
        if self.armed and not self.landed:
            self._airborne_since_arming = True
            self.stats.took_off = True
        self._checks(t_s)
        if not self.armed:
            return None
        if self.mode == OFFBOARD:
            rr, rp, ry = self.sp_rates_frd
            return self.sp_thrust, np.array([rr, -rp, -ry])  # FRD -> FLU
        if self.landed and (self.mode == LAND or self._hold_pos is None):
            self._hold_pos = None
            return 0.0, np.zeros(3)  # on the ground: rotors at zero thrust (idle spin is not modelled)
        if self._hold_pos is None:
            yaw = math.atan2(s.r_wb[1, 0], s.r_wb[0, 0])
            self._hold_pos, self._hold_yaw = s.pos_m.copy(), yaw
        vz_sp = -self.cfg.MPC_LAND_SPEED if self.mode == LAND else None
        return self._position_control(s, self._hold_pos, self._hold_yaw, vz_sp)

    def _checks(self, t_s: float) -> None:
        c = self.cfg
        if self.armed and self.mode == OFFBOARD and (self.sp_time_s is None or t_s - self.sp_time_s > c.COM_OF_LOSS_T):
            self.failsafe = True
            self.stats.failsafes += 1
            act = c.COM_OBL_RC_ACT
            self._say(SEVERITY_CRITICAL, f"Failsafe: no offboard, {OBL_ACTIONS[act]}")
            if act in (6, 7):
                self._set_mode(HOLD, t_s, "failsafe: offboard lost")
                self._disarm(t_s, "Disarmed by failsafe (offboard lost)")
            else:
                self._set_mode(LAND if act in (3, 4) else HOLD, t_s, "failsafe: offboard lost")
        if not self.armed:
            return
        if not self._airborne_since_arming and c.COM_DISARM_PRFLT > 0 and t_s - self._armed_at_s > c.COM_DISARM_PRFLT:
            self._disarm(t_s, "Disarmed: no takeoff (COM_DISARM_PRFLT)")
        elif (self._airborne_since_arming and c.COM_DISARM_LAND > 0 and self._landed_since_s is not None
              and t_s - self._landed_since_s > c.COM_DISARM_LAND):
            self._disarm(t_s, "Disarmed: landed (COM_DISARM_LAND)")

    def _position_control(self, s: VehicleState, pos_sp: np.ndarray, yaw_sp: float,
                          vz_sp: float | None) -> tuple[float, np.ndarray]:
        """PX4's cascade in ENU: position P -> velocity P (to acceleration) -> thrust vector and tilt limit ->
        attitude P (on the rotation error) -> body rates."""
        c = self.cfg
        vel_xy = c.MPC_XY_P * (pos_sp[:2] - s.pos_m[:2])
        n = float(np.hypot(*vel_xy))
        if n > c.MPC_XY_VEL_MAX:
            vel_xy *= c.MPC_XY_VEL_MAX / n
        if vz_sp is None:
            vz_sp = float(np.clip(c.MPC_Z_P * (pos_sp[2] - s.pos_m[2]), -c.MPC_Z_VEL_MAX_DN, c.MPC_Z_VEL_MAX_UP))
        acc = np.array([*(c.MPC_XY_VEL_P_ACC * (vel_xy - s.vel_m_s[:2])), c.MPC_Z_VEL_P_ACC * (vz_sp - s.vel_m_s[2])])
        f = acc + np.array([0.0, 0.0, GRAVITY_M_S2])  # specific thrust wanted, ENU
        f[2] = max(f[2], 0.1 * GRAVITY_M_S2)
        h_max = f[2] * math.tan(math.radians(c.MPC_TILTMAX_AIR))
        h = float(np.hypot(f[0], f[1]))
        if h > h_max:
            f[:2] *= h_max / h
        z_d = f / np.linalg.norm(f)
        thrust = float(np.clip(self.airframe.mass_kg * float(f @ s.r_wb[:, 2]) / (4.0 * self.f_max_n), 0.0, 1.0))
        x_c = np.array([math.cos(yaw_sp), math.sin(yaw_sp), 0.0])
        y_d = np.cross(z_d, x_c)
        y_d /= np.linalg.norm(y_d)
        r_d = np.stack([np.cross(y_d, z_d), y_d, z_d], axis=1)
        e = r_d.T @ s.r_wb - s.r_wb.T @ r_d
        err = 0.5 * np.array([e[2, 1], e[0, 2], e[1, 0]])  # rotation error, body FLU
        gains = np.array([c.MC_ROLL_P, c.MC_PITCH_P, c.MC_YAW_P])
        lim = np.radians([c.MC_ROLLRATE_MAX, c.MC_PITCHRATE_MAX, c.MC_YAWRATE_MAX])
        return thrust, np.clip(-gains * err, -lim, lim)
