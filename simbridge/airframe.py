"""Airframe and motor model, used by both engines (PyBullet and batched numpy).

Rotor order and geometry follow PX4's quad-X convention (the order of HIL_ACTUATOR_CONTROLS
``controls[0..3]``), positions in body FLU:

====  ===========  ==================  =========
idx   position     (x, y) / (L/√2)     spin
====  ===========  ==================  =========
0     front right  (+1, -1)            CCW
1     rear left    (-1, +1)            CCW
2     front left   (+1, +1)            CW
3     rear right   (-1, -1)            CW
====  ===========  ==================  =========

Motor model: thrust ``T_i = kf · rpm_i²`` along body +z; a CCW rotor's drag torque on the body is
``-km · rpm_i²`` about body z (CW: ``+km · rpm_i²``). Rotor speeds follow commands instantly.

Command maps (documented once, here):

- Policy action ``a ∈ [-1, 1]``: ``rpm = hover_rpm + a · (max_rpm - hover_rpm)``, so ``a = 0`` hovers
  and ``a = 1`` is full speed. With thrust-to-weight 2.25, ``max_rpm = 1.5 · hover_rpm`` and
  ``a = -1`` gives ``0.5 · hover_rpm`` (a quarter of hover thrust).
- Wire command ``u ∈ [0, 1]`` (HIL_ACTUATOR_CONTROLS): ``rpm = u · max_rpm``; ``u = 0`` stops the rotor.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from skydodge.skywire.frames import GRAVITY_M_S2

ROTOR_XY_SIGN = np.array([[1.0, -1.0], [-1.0, 1.0], [1.0, 1.0], [-1.0, -1.0]])
ROTOR_SPIN_SIGN = np.array([-1.0, -1.0, 1.0, 1.0])  # sign of drag torque about body z


class Airframe(BaseModel):
    """Crazyflie 2.x class quadrotor (DESIGN.md)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    mass_kg: float = Field(0.027, gt=0.0)
    arm_m: float = Field(0.0397, gt=0.0)
    kf_n_per_rpm2: float = Field(3.16e-10, gt=0.0)
    km_nm_per_rpm2: float = Field(7.94e-12, gt=0.0)
    thrust_to_weight: float = Field(2.25, gt=1.0)
    ixx_kg_m2: float = Field(1.4e-5, gt=0.0)
    iyy_kg_m2: float = Field(1.4e-5, gt=0.0)
    izz_kg_m2: float = Field(2.17e-5, gt=0.0)
    # Lumped linear drag, world frame: order of the Crazyflie's rotor drag near hover
    # (Förster 2015: ~1e-6 kg/s per rad/s of summed rotor speed, ~6e-3 kg/s at hover).
    drag_kg_s: float = Field(0.006, ge=0.0)
    collision_radius_m: float = Field(0.06, gt=0.0)

    @property
    def weight_n(self) -> float:
        return self.mass_kg * GRAVITY_M_S2

    @property
    def hover_rpm(self) -> float:
        return float(np.sqrt(self.weight_n / (4.0 * self.kf_n_per_rpm2)))

    @property
    def max_rpm(self) -> float:
        return float(np.sqrt(self.thrust_to_weight * self.weight_n / (4.0 * self.kf_n_per_rpm2)))

    @property
    def inertia_diag_kg_m2(self) -> np.ndarray:
        return np.array([self.ixx_kg_m2, self.iyy_kg_m2, self.izz_kg_m2])

    @property
    def rotor_xy_m(self) -> np.ndarray:
        """Rotor positions (4, 2) in body FLU, metres."""
        return ROTOR_XY_SIGN * (self.arm_m / np.sqrt(2.0))

    @property
    def hover_command(self) -> float:
        """Wire command ``u`` that hovers."""
        return self.hover_rpm / self.max_rpm

    def action_to_rpm(self, action: np.ndarray) -> np.ndarray:
        a = np.clip(action, -1.0, 1.0)
        return self.hover_rpm + a * (self.max_rpm - self.hover_rpm)

    def command_to_rpm(self, command: np.ndarray) -> np.ndarray:
        return np.clip(command, 0.0, 1.0) * self.max_rpm

    def action_to_command(self, action: np.ndarray) -> np.ndarray:
        return self.action_to_rpm(action) / self.max_rpm

    def command_to_action(self, command: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`action_to_command` (commands below ``a = -1`` clip to -1)."""
        rpm = self.command_to_rpm(command)
        return np.clip((rpm - self.hover_rpm) / (self.max_rpm - self.hover_rpm), -1.0, 1.0)

    def wrench_body(self, rpm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Total thrust (N, along body +z) and torque (N·m, body FLU) of rotor speeds (..., 4)."""
        rpm2 = np.asarray(rpm, dtype=np.float64) ** 2
        thrust_i = self.kf_n_per_rpm2 * rpm2
        xy = self.rotor_xy_m
        torque = np.stack(
            [thrust_i @ xy[:, 1], -(thrust_i @ xy[:, 0]), self.km_nm_per_rpm2 * (rpm2 @ ROTOR_SPIN_SIGN)],
            axis=-1,
        )
        return thrust_i.sum(axis=-1), torque
