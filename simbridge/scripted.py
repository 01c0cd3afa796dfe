"""A scripted geometric controller: flies at the current gate from the privileged observation.

It ignores projectiles. Outer loop: a velocity command along the line towards an aim point on the
gate's axis (``lookahead_m`` ahead of the drone's projection on it, at most ``beyond_m`` past the
gate), so the drone converges to the axis and crosses the opening square-on. Inner loop: the
geometric attitude controller of Lee et al. (2010) on SO(3) (desired thrust direction and yaw ->
attitude error -> PD torques), then the exact inverse of the rotor mixer. Gains are sized for the
default 24 Hz control rate (attitude natural frequency ~10 rad/s, well under the Nyquist limit).
Batched over the first axis of the observation.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from skydodge.simbridge.airframe import ROTOR_SPIN_SIGN, Airframe
from skydodge.skywire.frames import GRAVITY_M_S2, quat_to_matrix, rpy_to_quat


class ScriptedGains(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    speed_m_s: float = Field(2.5, gt=0.0)
    lookahead_m: float = Field(1.0, gt=0.0)
    beyond_m: float = Field(0.8, ge=0.0)
    k_vel_1_s: float = Field(3.0, gt=0.0)
    max_tilt_deg: float = Field(30.0, gt=0.0, lt=90.0)
    att_omega_rad_s: float = Field(10.0, gt=0.0)
    att_zeta: float = Field(0.8, gt=0.0)
    yaw_omega_rad_s: float = Field(4.0, gt=0.0)


class ScriptedController:
    """Observation (n, 33) -> action (n, 4), see :mod:`skydodge.simbridge.sim` for the layout."""

    def __init__(self, airframe: Airframe | None = None, gains: ScriptedGains | None = None) -> None:
        self.af = airframe or Airframe()
        self.g = gains or ScriptedGains()
        af = self.af
        xy = af.rotor_xy_m
        mixer = np.stack([np.ones(4), xy[:, 1], -xy[:, 0], ROTOR_SPIN_SIGN * af.km_nm_per_rpm2 / af.kf_n_per_rpm2])
        self._unmix = np.linalg.inv(mixer)
        inertia = af.inertia_diag_kg_m2
        w = np.array([self.g.att_omega_rad_s, self.g.att_omega_rad_s, self.g.yaw_omega_rad_s])
        self._kr = inertia * w**2
        self._kw = inertia * 2.0 * self.g.att_zeta * w

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        obs = np.atleast_2d(np.asarray(obs, dtype=np.float64))
        g, af = self.g, self.af
        vel, omega, rpy = obs[:, 0:3], obs[:, 3:6], obs[:, 6:9]
        r = quat_to_matrix(rpy_to_quat(rpy))
        gate_rel = np.einsum("nij,nj->ni", r, obs[:, 13:16])
        r_gate = r @ quat_to_matrix(rpy_to_quat(obs[:, 16:19]))
        normal = r_gate[:, :, 0]
        along = -np.einsum("ni,ni->n", gate_rel, normal)
        s = np.minimum(along + g.lookahead_m, g.beyond_m)
        aim = gate_rel + normal * s[:, None]
        dist = np.linalg.norm(aim, axis=1, keepdims=True)
        v_des = aim / np.maximum(dist, 1e-6) * g.speed_m_s * np.minimum(1.0, dist / g.lookahead_m)
        a_des = g.k_vel_1_s * (v_des - vel)
        a_max = GRAVITY_M_S2 * np.tan(np.radians(g.max_tilt_deg))
        a_xy = np.linalg.norm(a_des[:, :2], axis=1, keepdims=True)
        a_des[:, :2] *= np.minimum(1.0, a_max / np.maximum(a_xy, 1e-9))
        f = af.mass_kg * (a_des + np.array([0.0, 0.0, GRAVITY_M_S2]))
        z_des = f / np.linalg.norm(f, axis=1, keepdims=True)
        yaw = np.arctan2(normal[:, 1], normal[:, 0])
        x_c = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=1)
        y_des = np.cross(z_des, x_c)
        y_des /= np.linalg.norm(y_des, axis=1, keepdims=True)
        x_des = np.cross(y_des, z_des)
        r_des = np.stack([x_des, y_des, z_des], axis=2)
        e = 0.5 * (np.transpose(r_des, (0, 2, 1)) @ r - np.transpose(r, (0, 2, 1)) @ r_des)
        e_r = np.stack([e[:, 2, 1], e[:, 0, 2], e[:, 1, 0]], axis=1)
        torque = -self._kr * e_r - self._kw * omega
        thrust = np.einsum("ni,ni->n", f, r[:, :, 2])
        t_i = np.einsum("ij,nj->ni", self._unmix, np.concatenate([thrust[:, None], torque], axis=1))
        rpm = np.sqrt(np.clip(t_i, 0.0, None) / af.kf_n_per_rpm2)
        return np.clip((rpm - af.hover_rpm) / (af.max_rpm - af.hover_rpm), -1.0, 1.0)
