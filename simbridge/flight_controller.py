"""A flight controller's inner loop: collective thrust + body rates (CTBR) in, rotor speeds out.

What a companion flying PX4's offboard mode or ArduPilot's GUIDED mode commands (``SET_ATTITUDE_TARGET``
with body rates and thrust); the autopilot closes the rate loop and mixes. Both engines run this at
the physics rate (every physics step), so the policy's CTBR action at 24 Hz is tracked at 240 Hz.

**Rate control** has the structure of PX4's ``mc_rate_control`` (``RateControl::update``), per axis:
``torque = K·(P·e + ∫ − D·ω̇) + FF·ω_sp`` with ``e = ω_sp − ω`` in rad/s and ``torque`` normalised to
[−1, 1]; the integral grows by ``K·I·f(e)·e·dt`` with PX4's factor ``f(e) = max(0, 1 − (e / 400°/s)²)``,
is clamped to ``±INT_LIM``, and does not grow while the mixer saturates that axis in the error's
direction. ``ω̇`` is the measured rate's derivative (on the measurement, not the error, as PX4 does).
Parameter names are PX4's; the defaults are PX4's P, I, INT_LIM and FF, with D lowered (PX4's 0.003
needs its filtered 1 kHz loop; at 240 Hz on this airframe it oscillates: docs/world.md).

**Mixing** (quad-X, PX4's rotor order) in thrust space: the normalised collective ``T ∈ [0, 1]`` is
``T · 4 · F_max`` and a normalised torque of 1 is what two rotors at full thrust against two at zero
give (roll, pitch) or the same spin direction pair (yaw). Saturation as PX4's sequential
desaturation: roll and pitch first (shift the collective to fit them; if they cannot fit, scale them
down), then yaw scaled down to what the remaining room allows. Per-rotor thrust → rotor speed
``ω_i = √(F_i / kf)``.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from skydodge.simbridge.airframe import ROTOR_SPIN_SIGN, Airframe
from skydodge.skywire.ctbr import ctbr_setpoint
from skydodge.skywire.frames import GRAVITY_M_S2

I_FACTOR_RATE = math.radians(400.0)  # PX4: the I gain fades out with rate errors towards 400 °/s


class RateControlConfig(BaseModel):
    """PX4's ``MC_*RATE_*`` parameters (normalised torque per rad/s) and ``MC_ACRO_*_MAX`` (deg/s)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    MC_ROLLRATE_P: float = Field(0.15, ge=0.0, le=1.0)
    MC_ROLLRATE_I: float = Field(0.2, ge=0.0, le=5.0)
    MC_ROLLRATE_D: float = Field(0.0005, ge=0.0, le=0.01)
    MC_ROLLRATE_FF: float = Field(0.0, ge=0.0, le=1.0)
    MC_ROLLRATE_K: float = Field(1.0, gt=0.0, le=5.0)
    MC_RR_INT_LIM: float = Field(0.3, ge=0.0, le=1.0)
    MC_PITCHRATE_P: float = Field(0.15, ge=0.0, le=1.0)
    MC_PITCHRATE_I: float = Field(0.2, ge=0.0, le=5.0)
    MC_PITCHRATE_D: float = Field(0.0005, ge=0.0, le=0.01)
    MC_PITCHRATE_FF: float = Field(0.0, ge=0.0, le=1.0)
    MC_PITCHRATE_K: float = Field(1.0, gt=0.0, le=5.0)
    MC_PR_INT_LIM: float = Field(0.3, ge=0.0, le=1.0)
    MC_YAWRATE_P: float = Field(0.2, ge=0.0, le=1.0)
    MC_YAWRATE_I: float = Field(0.1, ge=0.0, le=5.0)
    MC_YAWRATE_D: float = Field(0.0, ge=0.0, le=0.01)
    MC_YAWRATE_FF: float = Field(0.0, ge=0.0, le=1.0)
    MC_YAWRATE_K: float = Field(1.0, gt=0.0, le=5.0)
    MC_YR_INT_LIM: float = Field(0.3, ge=0.0, le=1.0)
    MC_ACRO_R_MAX: float = Field(720.0, gt=0.0, le=1800.0, description="body rate of a full roll action, deg/s")
    MC_ACRO_P_MAX: float = Field(720.0, gt=0.0, le=1800.0)
    MC_ACRO_Y_MAX: float = Field(540.0, gt=0.0, le=1800.0)

    def gains(self) -> dict[str, np.ndarray]:
        """K-scaled P, I, D and FF (3,), integrator limits (3,), max rates (3,) rad/s: roll, pitch, yaw."""
        axes = (("ROLLRATE", "RR"), ("PITCHRATE", "PR"), ("YAWRATE", "YR"))
        k = np.array([getattr(self, f"MC_{a}_K") for a, _ in axes])
        out = {t: k * np.array([getattr(self, f"MC_{a}_{t.upper()}") for a, _ in axes]) for t in ("p", "i", "d")}
        out["ff"] = np.array([getattr(self, f"MC_{a}_FF") for a, _ in axes])
        out["int_lim"] = np.array([getattr(self, f"MC_{s}_INT_LIM") for _, s in axes])
        out["max_rate"] = np.radians([self.MC_ACRO_R_MAX, self.MC_ACRO_P_MAX, self.MC_ACRO_Y_MAX])
        return out


class Mixer:
    """Quad-X allocation with PX4-like desaturation; all arrays (n, …)."""

    def __init__(self, airframe: Airframe) -> None:
        self.airframe = airframe
        xy = airframe.rotor_xy_m
        c = airframe.km_nm_per_rpm2 / airframe.kf_n_per_rpm2
        # [thrust, τx, τy, τz] = A @ per-rotor thrust (the wrench of Airframe.wrench_body, linear in F = kf ω²).
        self.a = np.stack([np.ones(4), xy[:, 1], -xy[:, 0], c * np.asarray(ROTOR_SPIN_SIGN, dtype=np.float64)])
        self.a_inv = np.linalg.inv(self.a)
        self.f_max_n = airframe.kf_n_per_rpm2 * airframe.max_rpm ** 2
        f = self.f_max_n
        self.torque_max = np.array([2.0 * f * np.abs(xy[:, 1]).max(), 2.0 * f * np.abs(xy[:, 0]).max(), 2.0 * f * c])

    def mix(self, thrust_n: np.ndarray, torque_n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised collective (n,) in [0, 1] and torques (n, 3) in [-1, 1] → rotor speeds (n, 4) rpm and the
        axes whose torque was cut (n, 3) bool (for the integrators' anti-windup)."""
        f_max = self.f_max_n
        t = np.clip(thrust_n, 0.0, 1.0) * 4.0 * f_max
        tq = np.clip(torque_n, -1.0, 1.0) * self.torque_max
        zeros = np.zeros_like(t)
        rp = np.stack([zeros, tq[:, 0], tq[:, 1], zeros], axis=1) @ self.a_inv.T  # (n, 4), sums to 0
        yaw = np.stack([zeros, zeros, zeros, tq[:, 2]], axis=1) @ self.a_inv.T
        base = (t / 4.0)[:, None]
        # Roll and pitch first: scale them to fit the range at all, then shift the collective to fit them.
        spread = rp.max(axis=1) - rp.min(axis=1)
        rp_scale = np.where(spread > f_max, f_max / np.maximum(spread, 1e-12), 1.0)
        rp = rp * rp_scale[:, None]
        shift_up = np.maximum(0.0, -(base + rp).min(axis=1))
        shift_down = np.maximum(0.0, (base + rp).max(axis=1) - f_max)
        f = base + rp + (shift_up - shift_down)[:, None]
        # Then yaw, scaled to what room is left on every rotor.
        room = np.where(yaw > 0, (f_max - f) / np.maximum(yaw, 1e-15), np.where(yaw < 0, f / np.maximum(-yaw, 1e-15),
                                                                                 np.inf))
        yaw_scale = np.clip(room.min(axis=1), 0.0, 1.0)
        f = np.clip(f + yaw * yaw_scale[:, None], 0.0, f_max)
        cut = np.stack([rp_scale < 1.0, rp_scale < 1.0, yaw_scale < 1.0], axis=1)
        return np.sqrt(f / self.airframe.kf_n_per_rpm2), cut


class RateController:
    """``n`` rate loops plus the mixer, stepped once per physics step."""

    def __init__(self, cfg: RateControlConfig, airframe: Airframe, n: int, physics_hz: int) -> None:
        self.cfg = cfg
        self.g = cfg.gains()
        self.mixer = Mixer(airframe)
        self.n = n
        self.dt = 1.0 / physics_hz
        self.integral = np.zeros((n, 3))
        self.prev_rate = np.zeros((n, 3))
        self.cut = np.zeros((n, 3), dtype=bool)

    def reset(self, idx: np.ndarray, rate_b_rad_s: np.ndarray | None = None) -> None:
        self.integral[idx] = 0.0
        self.prev_rate[idx] = 0.0 if rate_b_rad_s is None else rate_b_rad_s
        self.cut[idx] = False

    @property
    def hover_thrust_n(self) -> float:
        """The normalised collective that holds the (nominal) airframe's weight: m·g / (4·F_max) = 1 / (T/W)."""
        return self.mixer.airframe.mass_kg * GRAVITY_M_S2 / (4.0 * self.mixer.f_max_n)

    def action_to_setpoint(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A CTBR action (n, 4) in [-1, 1]: collective ``T_h + a0 (1 − T_h)`` clipped to [0, 1] (a0 = 0 hovers,
        as the rotor actions' 0 is the hover speed), rates FLU ``a1:4 × MC_ACRO_*_MAX``: :func:`ctbr_setpoint`,
        the mapping the companion flies a flight controller with too."""
        return ctbr_setpoint(action, self.hover_thrust_n, self.g["max_rate"])

    def step(self, thrust_n: np.ndarray, rate_sp: np.ndarray, rate: np.ndarray) -> np.ndarray:
        """One physics step: setpoints (n,), (n, 3) rad/s FLU and the measured rate (n, 3) → rotor speeds (n, 4)."""
        g, dt = self.g, self.dt
        err = rate_sp - rate
        accel = (rate - self.prev_rate) / dt
        self.prev_rate = rate.copy()
        torque = g["p"] * err + self.integral - g["d"] * accel + g["ff"] * rate_sp
        rpm, cut = self.mixer.mix(thrust_n, torque)
        # The integral, as PX4's updateIntegral: not while the axis saturates in the error's direction.
        pushing = cut & (np.sign(err) == np.sign(torque))
        i_factor = np.maximum(0.0, 1.0 - (err / I_FACTOR_RATE) ** 2)
        grown = self.integral + i_factor * g["i"] * err * dt
        self.integral = np.where(pushing, self.integral, np.clip(grown, -g["int_lim"], g["int_lim"]))
        self.cut = cut
        return rpm
