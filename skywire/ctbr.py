"""What a CTBR action means, written once: the simulator's flight controller and the companion share it.

A CTBR policy's four normalised outputs ``a ∈ [-1, 1]⁴`` are a collective thrust and three body rates:

- collective ``T = clip(T_h + a0 · (1 − T_h), 0, 1)``, a fraction of the full collective thrust, with
  ``T_h`` the thrust that hovers (1 / thrust-to-weight of the nominal airframe): ``a0 = 0`` hovers, as the
  rotor actions' 0 is the hover speed;
- body rates ``ω = a1:4 × max_rate`` (rad/s, the frame the caller's body frame is: FLU in the simulator,
  whose rate loop tracks them; the companion turns them into FRD for ``SET_ATTITUDE_TARGET``), with
  ``max_rate`` the rate loop's ``MC_ACRO_R_MAX``, ``MC_ACRO_P_MAX``, ``MC_ACRO_Y_MAX`` in rad/s.

:class:`skydodge.simbridge.flight_controller.RateController` flies a CTBR action with :func:`ctbr_setpoint`;
the companion in flight-controller mode (:mod:`skydodge.companion.offboard`) sends the same setpoint to the
autopilot. Vectorised over leading dimensions, numpy only.
"""

from __future__ import annotations

import numpy as np


def ctbr_setpoint(action: np.ndarray, hover_thrust: float,
                  max_rate_rad_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A CTBR action (..., 4) -> (collective thrust (...,) in [0, 1], body rates (..., 3) rad/s); the action is
    clipped to [-1, 1] first."""
    a = np.clip(action, -1.0, 1.0)
    return np.clip(hover_thrust + a[..., 0] * (1.0 - hover_thrust), 0.0, 1.0), a[..., 1:4] * max_rate_rad_s


def ctbr_action(thrust: np.ndarray, rates_rad_s: np.ndarray, hover_thrust: float,
                max_rate_rad_s: np.ndarray) -> np.ndarray:
    """The action (..., 4) whose :func:`ctbr_setpoint` is this setpoint (a thrust of 0, clipped there, maps to the
    action that asks exactly 0), clipped to [-1, 1]."""
    t = np.asarray(thrust, dtype=np.float64)
    a0 = (t - hover_thrust) / (1.0 - hover_thrust)
    rates = np.asarray(rates_rad_s, dtype=np.float64) / max_rate_rad_s
    return np.clip(np.concatenate([a0[..., None], rates], axis=-1), -1.0, 1.0)
