"""Rigid-body physics backends behind one small interface.

Both backends integrate the same forces: rotor thrust along body +z and rotor torques from
:meth:`Airframe.wrench_body`, gravity, and linear drag ``-drag_kg_s · (v − w)`` on the velocity relative to the
air (``w`` the wind, :attr:`Physics.wind`, ``realism.wind``; still air without one), at ``physics_hz``.
:class:`NumpyPhysics` steps ``n`` drones as arrays with semi-implicit Euler (velocities first, then
positions with the new velocities; orientation by the exponential map of the new body rate),
which is also how Bullet integrates, so the two agree to well under a centimetre over a second.
A drawn airframe (:attr:`Physics.frame`, ``realism.airframe``) replaces the nominal mass, inertia and drag
and scales the nominal wrench; without one the nominal airframe flies, as before.

A landed drone (a ground start, :attr:`Physics.landed_z_m` set) is held by the ground: at or below
that height with the rotors' vertical thrust not above its weight it stays put, still, and its
accelerometer reads +1 g up. Both backends apply this one rule (:func:`held_by_ground`), so they
agree exactly until take-off.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from skydodge.simbridge.airframe import Airframe
from skydodge.simbridge.realism import AirframeDraw, Rotors, Wind
from skydodge.skywire.frames import GRAVITY_M_S2, quat_from_rotvec, quat_multiply


def held_by_ground(pos_z_m: np.ndarray, thrust_up_n: np.ndarray, weight_n: float,
                   landed_z_m: float | None) -> np.ndarray:
    """Which drones the ground holds still this physics step: landed (at or below ``landed_z_m``) and
    not lifted (vertical thrust <= weight). All False without a ground start (``landed_z_m`` None)."""
    if landed_z_m is None:
        return np.zeros(np.shape(pos_z_m), dtype=bool)
    return (np.asarray(pos_z_m) <= landed_z_m) & (np.asarray(thrust_up_n) <= weight_n)


class Physics(Protocol):
    """State arrays are world ENU / body FLU, SI units, shapes (n, 3) or (n, 4)."""

    n: int
    landed_z_m: float | None  # ground start: the height at which the drone rests on the ground
    rotors: Rotors | None  # rotor dynamics between command and thrust (None: instant, the ideal world)
    frame: AirframeDraw | None  # the actual airframes, drawn per episode (None: the nominal one)
    wind: Wind | None  # the air's velocity, stepped every physics step (None: still air, the ideal world)
    pos_m: np.ndarray
    quat_xyzw: np.ndarray
    vel_m_s: np.ndarray
    omega_b_rad_s: np.ndarray
    accel_m_s2: np.ndarray  # world-frame acceleration over the last physics step

    def set_state(self, idx: np.ndarray, pos_m: np.ndarray, quat_xyzw: np.ndarray, vel_m_s: np.ndarray,
                  omega_b_rad_s: np.ndarray) -> None: ...

    def step(self, rpm: np.ndarray, substeps: int) -> np.ndarray:
        """Hold ``rpm`` (n, 4) for ``substeps`` physics steps; return positions (n, substeps + 1, 3)."""
        ...


class NumpyPhysics:
    """``n`` independent drones integrated as numpy arrays (the batched training engine)."""

    def __init__(self, airframe: Airframe, n: int, physics_hz: int) -> None:
        self.airframe = airframe
        self.n = n
        self.dt = 1.0 / physics_hz
        self.pos_m = np.zeros((n, 3))
        self.quat_xyzw = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
        self.vel_m_s = np.zeros((n, 3))
        self.omega_b_rad_s = np.zeros((n, 3))
        self.accel_m_s2 = np.zeros((n, 3))
        self._inertia = airframe.inertia_diag_kg_m2
        self._gravity = np.array([0.0, 0.0, -GRAVITY_M_S2])
        self.landed_z_m: float | None = None
        self.rotors: Rotors | None = None
        self.frame: AirframeDraw | None = None
        self.wind: Wind | None = None

    def set_state(self, idx: np.ndarray, pos_m: np.ndarray, quat_xyzw: np.ndarray, vel_m_s: np.ndarray,
                  omega_b_rad_s: np.ndarray) -> None:
        self.pos_m[idx] = pos_m
        self.quat_xyzw[idx] = quat_xyzw
        self.vel_m_s[idx] = vel_m_s
        self.omega_b_rad_s[idx] = omega_b_rad_s
        self.accel_m_s2[idx] = 0.0

    def step(self, rpm: np.ndarray, substeps: int) -> np.ndarray:
        af, dt, fr = self.airframe, self.dt, self.frame
        if fr is None:
            mass, weight, drag = af.mass_kg, af.weight_n, af.drag_kg_s / af.mass_kg
            ix, iy, iz = self._inertia
        else:  # each env's actual airframe
            mass, weight, drag = fr.mass_kg, fr.weight_n, (fr.drag_kg_s / fr.mass_kg)[:, None]
            ix, iy, iz = fr.inertia_kg_m2.T
        thrust_n, torque_b = self._wrench(rpm)
        thrust_acc = thrust_n / mass
        path = np.empty((self.n, substeps + 1, 3))
        path[:, 0] = self.pos_m
        q, v, p = self.quat_xyzw, self.vel_m_s, self.pos_m
        wx, wy, wz = self.omega_b_rad_s.T.copy()
        tx, ty, tz = torque_b.T
        accel = np.empty_like(v)
        rotors, wind = self.rotors, self.wind
        for k in range(substeps):
            if rotors is not None:  # the acting rotor speeds change every physics step
                thrust_n, torque_b = self._wrench(rotors.step(rpm))
                thrust_acc = thrust_n / mass
                tx, ty, tz = torque_b.T
            x, y, z, w = q.T
            # Body z axis in world (third column of R): the thrust direction.
            accel[:, 0] = thrust_acc * 2.0 * (x * z + w * y)
            accel[:, 1] = thrust_acc * 2.0 * (y * z - w * x)
            accel[:, 2] = thrust_acc * (1.0 - 2.0 * (x * x + y * y)) - GRAVITY_M_S2
            if wind is None:
                accel -= drag * v
            else:  # drag on the velocity relative to the air
                accel -= drag * (v - wind.step())
            held = None
            if self.landed_z_m is not None:
                held = held_by_ground(p[:, 2], thrust_n * (1.0 - 2.0 * (x * x + y * y)), weight, self.landed_z_m)
                accel[held] = 0.0
                v = np.where(held[:, None], 0.0, v)
            v = v + accel * dt
            p = p + v * dt
            # Euler's equations with the gyroscopic term, diagonal inertia.
            wx, wy, wz = (wx + dt * (tx - (iz - iy) * wy * wz) / ix,
                          wy + dt * (ty - (ix - iz) * wz * wx) / iy,
                          wz + dt * (tz - (iy - ix) * wx * wy) / iz)
            if held is not None:
                wx, wy, wz = (np.where(held, 0.0, c) for c in (wx, wy, wz))
            q = quat_multiply(q, quat_from_rotvec(np.stack([wx, wy, wz], axis=1) * dt))
            q /= np.sqrt((q * q).sum(axis=1, keepdims=True))
            path[:, k + 1] = p
        self.quat_xyzw, self.vel_m_s, self.pos_m = q, v, p
        self.omega_b_rad_s = np.stack([wx, wy, wz], axis=1)
        self.accel_m_s2 = accel
        return path

    def _wrench(self, rpm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        thrust_n, torque_b = self.airframe.wrench_body(rpm)
        return (thrust_n, torque_b) if self.frame is None else self.frame.scale_wrench(thrust_n, torque_b)
