"""Decoding the link into the policy's drone state, exactly as the simulator builds it.

The policy state is ``s_t = [v (3), ω (3), roll/pitch/yaw (3), a_{t-1} (4)]`` (``simbridge.sim``
observation ``obs[0:13]``): world ENU velocity m/s, body FLU rate rad/s, ZYX Euler angles of the
ENU<-FLU attitude, and the previous action, clipped to the same bounds, float32.

Where each part comes from:

==========  ==========================================  ==============================================
part        SITL (this bridge)                          a real deployment
==========  ==========================================  ==============================================
velocity    HIL_STATE_QUATERNION vx/vy/vz (ground       the flight controller's EKF: LOCAL_POSITION_NED
            truth, NED, **integer cm/s**: quantised     (float m/s) or ODOMETRY; used here too when a
            to 1 cm/s); with a state estimate (real     link sends them instead
            profile) LOCAL_POSITION_NED
rate        HIL_SENSOR gyro (FRD rad/s)                 HIGHRES_IMU gyro (FRD rad/s; also accepted)
attitude    HIL_STATE_QUATERNION quaternion (NED<-FRD)  ATTITUDE_QUATERNION from the EKF
            or, with a state estimate, ATTITUDE_QUATERNION
previous    what the companion itself last sent         the same
==========  ==========================================  ==============================================

Which source the state takes (``state_source``, :class:`~skydodge.companion.config.CompanionConfig`):
``truth`` reads only HIL_STATE_QUATERNION, ``estimate`` only the flight controller's ATTITUDE_QUATERNION and
LOCAL_POSITION_NED (HIL_STATE_QUATERNION is counted in ``ignored`` and never used), ``auto`` (the default)
HIL_STATE_QUATERNION until a flight controller's estimate arrives and from then on the estimate only, as a
companion on a real flight controller does. The bridge sends the estimate instead of the truth in a world
with a state estimate (the ``real`` profile), so there the companion flies on the estimate either way.

HIL_SENSOR (or HIGHRES_IMU) closes a sample (the bridge sends it last); the sample is a control tick when its
physics-step index, ``round(time_usec · physics_hz / 1e6)`` counted from the episode's first
sample, is a multiple of ``physics_hz / ctrl_hz``. SKYDODGE_* messages are SITL-only ground truth.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from skydodge.skywire.contract import PRIV_DIM, STATE_DIM  # noqa: F401 - the contract's sizes
from skydodge.skywire.frames import frd_to_flu, ned_to_enu, rpy_enu_flu_of_ned_frd

log = logging.getLogger(__name__)

# Clip bounds of the state: the same as simbridge.sim.OBS_HIGH[:13] (a test keeps them equal).
# A received attitude quaternion is used when its squared norm is within this range (float32 on the wire
# is unit to 1e-7; anything far off is not an attitude).
QUAT_NORM2_RANGE = (0.81, 1.21)
# An estimate older than the one held is refused (reordered or replayed), unless it is older by more than
# this: then the sender's clock restarted (a flight controller rebooted) and the new clock is taken.
CLOCK_RESET_US = 1_000_000
STATE_HIGH = np.array([30.0] * 3 + [60.0] * 3 + [np.pi] * 3 + [1.0] * 4, dtype=np.float32)
STATE_LOW = -STATE_HIGH


def policy_state(vel_ned_m_s: Any, rates_frd_rad_s: Any, q_ned_frd_wxyz: tuple[float, float, float, float],
                 prev_action: np.ndarray) -> np.ndarray:
    """The 13-d policy state (float32, clipped as the simulator clips it) from what a flight controller sends:
    NED velocity m/s, FRD body rates rad/s and the NED<-FRD attitude quaternion (w, x, y, z), and the action
    last sent. Every frame change is :mod:`skydodge.skywire.frames`'."""
    s = np.empty(STATE_DIM)
    s[0:3] = ned_to_enu(np.asarray(vel_ned_m_s, dtype=np.float64))
    s[3:6] = frd_to_flu(np.asarray(rates_frd_rad_s, dtype=np.float64))
    s[6:9] = rpy_enu_flu_of_ned_frd(tuple(q_ned_frd_wxyz))  # closed form, straight from the quaternion
    s[9:13] = prev_action
    return np.clip(s, STATE_LOW, STATE_HIGH).astype(np.float32)


@dataclass
class Sample:
    """One IMU sample (a HIL_SENSOR), with whether the policy runs on it."""

    time_usec: int
    step: int  # physics-step index of the run
    tick: bool
    gyro_frd: tuple[float, float, float]
    accel_frd: tuple[float, float, float]
    precedes_tick: bool = False  # the next sample is a tick


@dataclass
class Episode:
    """A SKYDODGE_EPISODE (SITL-only): where ticks are counted from, and the rates to use."""

    time_usec: int
    layout_seed: int
    layout: int
    episode: int
    physics_hz: int
    ctrl_hz: int
    n_gates: int
    projectiles: bool


class StateDecoder:
    """Keeps the latest estimate messages and turns HIL_SENSOR samples into ticks and states."""

    def __init__(self, physics_hz: int = 240, ctrl_hz: int = 24,
                 source: Literal["auto", "truth", "estimate"] = "auto") -> None:
        if source not in ("auto", "truth", "estimate"):
            raise ValueError(f"state source must be auto, truth or estimate, got {source!r}")
        self.physics_hz = physics_hz
        self.ctrl_hz = ctrl_hz
        self.source = source
        # What the state is read from: auto reads the truth until the first estimate message, then the estimate.
        self.reading: Literal["truth", "estimate"] = "estimate" if source == "estimate" else "truth"
        self.ignored: dict[str, int] = {}  # messages of the source not used, by type
        self.episode: Episode | None = None
        self._start_step = 0
        self.attitude: tuple[int, tuple[float, ...]] | None = None  # (time_usec, q NED<-FRD wxyz)
        self.velocity: tuple[int, tuple[float, float, float]] | None = None  # (time_usec, v NED m/s)
        self.privileged: tuple[int, np.ndarray, int] | None = None  # (time_usec, vector, gate index)
        self.last_sample: Sample | None = None
        self.counts: dict[str, int] = {}
        self.bad_data: dict[str, int] = {}  # decoded values refused, by what was wrong: the estimate is held
        self._gyro_ok: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def _bad(self, what: str, detail: str) -> None:
        n = self.bad_data[what] = self.bad_data.get(what, 0) + 1
        if n <= 3 or n % 1000 == 0:
            log.warning("bad data (%s, %d so far): %s; holding the last good value", what, n, detail)

    def _take_attitude(self, t_usec: int, q_wxyz: tuple[float, ...]) -> None:
        """Keep a quaternion only if it is finite and near unit norm (a zero one has no attitude)."""
        n2 = sum(c * c for c in q_wxyz)
        if not all(math.isfinite(c) for c in q_wxyz) or not QUAT_NORM2_RANGE[0] <= n2 <= QUAT_NORM2_RANGE[1]:
            self._bad("attitude", f"quaternion {q_wxyz}")
        elif self._in_order("attitude", self.attitude, t_usec):
            self.attitude = (t_usec, q_wxyz)

    def _take_velocity(self, t_usec: int, v_ned: tuple[float, float, float]) -> None:
        if not all(math.isfinite(c) for c in v_ned):
            self._bad("velocity", f"velocity {v_ned}")
        elif self._in_order("velocity", self.velocity, t_usec):
            self.velocity = (t_usec, v_ned)

    def _in_order(self, what: str, held: tuple | None, t_usec: int) -> bool:
        """Not older than the estimate held (a jump back by more than CLOCK_RESET_US is a restarted clock)."""
        if held is not None and 0 < held[0] - t_usec <= CLOCK_RESET_US:
            self._bad(f"{what}_time", f"{what} at {t_usec} us after one at {held[0]} us")
            return False
        return True

    @property
    def substeps(self) -> int:
        return self.physics_hz // self.ctrl_hz

    def step_of(self, time_usec: int) -> int:
        return (time_usec * self.physics_hz + 500_000) // 1_000_000

    def on_message(self, m: Any) -> Sample | Episode | None:
        """Feed one pymavlink message; returns a :class:`Sample` on HIL_SENSOR, an :class:`Episode` on
        SKYDODGE_EPISODE, else None."""
        t = m.get_type()
        self.counts[t] = self.counts.get(t, 0) + 1
        if t == "HIL_SENSOR" or t == "HIGHRES_IMU":  # SITL / a flight controller's IMU (both FRD, SI)
            step = self.step_of(m.time_usec)
            gyro = (m.xgyro, m.ygyro, m.zgyro)
            if all(math.isfinite(g) for g in gyro):
                self._gyro_ok = gyro
            else:
                self._bad("gyro", f"gyro {gyro}")
                gyro = self._gyro_ok
            s = Sample(m.time_usec, step, (step - self._start_step) % self.substeps == 0,
                       gyro, (m.xacc, m.yacc, m.zacc),
                       (step + 1 - self._start_step) % self.substeps == 0)
            self.last_sample = s
            return s
        if t == "HIL_STATE_QUATERNION":
            if self.reading == "truth":
                self._take_attitude(m.time_usec, tuple(m.attitude_quaternion))
                self._take_velocity(m.time_usec, (m.vx * 0.01, m.vy * 0.01, m.vz * 0.01))
            else:
                self.ignored[t] = self.ignored.get(t, 0) + 1
        elif t == "ATTITUDE_QUATERNION" or t == "LOCAL_POSITION_NED":  # a flight controller's EKF (time_boot_ms)
            if self.source == "truth":
                self.ignored[t] = self.ignored.get(t, 0) + 1
                return None
            if self.reading == "truth":  # auto: the flight controller's estimate from now on, never the truth again
                log.info("state from the flight controller's estimate (%s); HIL_STATE_QUATERNION ignored", t)
                self.reading, self.attitude, self.velocity = "estimate", None, None
            if t == "ATTITUDE_QUATERNION":
                self._take_attitude(m.time_boot_ms * 1000, (m.q1, m.q2, m.q3, m.q4))
            else:  # velocity, float m/s NED
                self._take_velocity(m.time_boot_ms * 1000, (m.vx, m.vy, m.vz))
        elif t == "SKYDODGE_PRIVILEGED":
            self.privileged = (m.time_usec, np.asarray(m.privileged, dtype=np.float32), m.gate_index)
        elif t == "SKYDODGE_EPISODE":
            ep = Episode(m.time_usec, m.layout_seed, m.layout, m.episode, m.physics_hz, m.ctrl_hz, m.n_gates,
                         bool(m.projectiles))
            if (ep.physics_hz, ep.ctrl_hz) != (self.physics_hz, self.ctrl_hz):
                if ep.physics_hz <= 0 or ep.ctrl_hz <= 0 or ep.physics_hz % ep.ctrl_hz:
                    log.error("ignoring bad rates in SKYDODGE_EPISODE: %d / %d Hz", ep.physics_hz, ep.ctrl_hz)
                else:
                    log.warning("bridge runs %d Hz physics / %d Hz control (configured %d / %d): using the bridge's",
                                ep.physics_hz, ep.ctrl_hz, self.physics_hz, self.ctrl_hz)
                    self.physics_hz, self.ctrl_hz = ep.physics_hz, ep.ctrl_hz
            self.episode = ep
            self._start_step = self.step_of(ep.time_usec)
            self.privileged = None
            return ep
        return None

    def state(self, sample: Sample, prev_action: np.ndarray, max_age_usec: int) -> tuple[np.ndarray | None, str]:
        """The 13-d state at ``sample``, or (None, why) when attitude or velocity is missing or stale."""
        if self.attitude is None or self.velocity is None:
            return None, "no attitude/velocity estimate yet"
        for name, (t, _) in (("attitude", self.attitude), ("velocity", self.velocity)):
            if sample.time_usec - t > max_age_usec:
                return None, f"{name} estimate is {(sample.time_usec - t) / 1e3:.1f} ms old"
        return policy_state(self.velocity[1], sample.gyro_frd, self.attitude[1], prev_action), ""

    def privileged_for(self, sample: Sample) -> np.ndarray | None:
        """The SITL-only privileged vector sent for this very sample, or None."""
        if self.privileged is None or self.privileged[0] != sample.time_usec:
            return None
        return self.privileged[1]
