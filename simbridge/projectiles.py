"""Projectiles: launch with the ballistic intercept velocity, flight, hits and misses (batched).

Each environment has ``max_airborne`` slots. A projectile launched at ``p0`` at time ``t0`` flies
``p(t) = p0 + v0·τ + ½·g·τ²`` (τ = t - t0, no drag). To meet the drone's constant-velocity
extrapolation ``p_d + v_d·t`` after a chosen time ``t``, the launch velocity is
``v0 = (p_d - p0)/t + v_d + (0, 0, g·t/2)`` — DESIGN.md's formula; the paper's ``½·g·t²`` z-term is
dimensionally wrong, ``g·t/2`` is what cancels gravity's drop ``½·g·t²`` over the flight time.

The launch point is ``launch_distance`` ahead of the camera along a direction inside the central
``fov_fraction`` of its field of view, raised to ``min_launch_height_m`` if it would be lower.
A projectile is *avoided* when it lands or when ``pass_margin_s`` has gone by after its intercept
time without a hit; a *hit* is the drone's and the projectile's spheres overlapping.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from skydodge.simbridge.camera import camera_pose_world
from skydodge.simbridge.config import CameraConfig, ProjectileConfig
from skydodge.skywire.frames import GRAVITY_M_S2

G_VEC = np.array([0.0, 0.0, -GRAVITY_M_S2])


def intercept_velocity(launch_m: np.ndarray, drone_pos_m: np.ndarray, drone_vel_m_s: np.ndarray,
                       t_s: np.ndarray) -> np.ndarray:
    """Launch velocity that meets a constant-velocity drone after ``t_s`` seconds (broadcasts)."""
    t = np.asarray(t_s)[..., None]
    return (drone_pos_m - launch_m) / t + drone_vel_m_s + np.array([0.0, 0.0, 1.0]) * (GRAVITY_M_S2 * t / 2)


def ballistic_position(p0: np.ndarray, v0: np.ndarray, tau_s: np.ndarray) -> np.ndarray:
    tau = np.asarray(tau_s)[..., None]
    return p0 + v0 * tau + 0.5 * G_VEC * tau**2


@dataclass
class ProjectileState:
    """Slots (n, k) of airborne projectiles; inactive slots hold stale values."""

    active: np.ndarray  # (n, k) bool
    p0: np.ndarray  # (n, k, 3) launch position, world ENU
    v0: np.ndarray  # (n, k, 3) launch velocity
    t0: np.ndarray  # (n, k) launch time, s
    t_hit: np.ndarray  # (n, k) planned intercept delay, s

    @classmethod
    def empty(cls, n: int, k: int) -> ProjectileState:
        return cls(np.zeros((n, k), bool), np.zeros((n, k, 3)), np.zeros((n, k, 3)), np.zeros((n, k)),
                   np.ones((n, k)))

    def clear(self, idx: np.ndarray) -> None:
        self.active[idx] = False

    def position(self, t_s: np.ndarray) -> np.ndarray:
        """Positions (n, k, 3) at env times ``t_s`` (n,)."""
        return ballistic_position(self.p0, self.v0, t_s[:, None] - self.t0)

    def velocity(self, t_s: np.ndarray) -> np.ndarray:
        return self.v0 + G_VEC * (t_s[:, None] - self.t0)[..., None]


def launch(state: ProjectileState, cfg: ProjectileConfig, cam: CameraConfig, rng: np.random.Generator,
           t_s: np.ndarray, pos_m: np.ndarray, quat_xyzw: np.ndarray, vel_m_s: np.ndarray) -> np.ndarray:
    """Fire with probability ``fire_prob_per_step`` where a slot is free; returns (n,) fired mask."""
    n, k = state.active.shape
    u = rng.random(n)  # always drawn, so the stream does not depend on the slot occupancy
    free = ~state.active
    can = free.any(axis=1)
    fire = can & (u < cfg.fire_prob_per_step) if cfg.enabled else np.zeros(n, bool)
    idx = np.flatnonzero(fire)
    if idx.size == 0:
        return fire
    slot = np.argmax(free[idx], axis=1)
    half_h = np.radians(cam.hfov_deg) / 2 * cfg.fov_fraction
    half_v = np.radians(cam.vfov_deg) / 2 * cfg.fov_fraction
    az = rng.uniform(-half_h, half_h, idx.size)
    el = rng.uniform(-half_v, half_v, idx.size)
    dist = rng.uniform(cfg.launch_distance_min_m, cfg.launch_distance_max_m, idx.size)
    t_hit = rng.uniform(cfg.intercept_time_min_s, cfg.intercept_time_max_s, idx.size)
    eye, r_wc = camera_pose_world(pos_m[idx], quat_xyzw[idx], cam)
    d_cam = np.stack([np.tan(az), -np.tan(el), np.ones_like(az)], axis=1)
    d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
    p0 = eye + np.einsum("nij,nj->ni", r_wc, d_cam) * dist[:, None]
    p0[:, 2] = np.maximum(p0[:, 2], cfg.min_launch_height_m)
    state.active[idx, slot] = True
    state.p0[idx, slot] = p0
    state.v0[idx, slot] = intercept_velocity(p0, pos_m[idx], vel_m_s[idx], t_hit)
    state.t0[idx, slot] = t_s[idx]
    state.t_hit[idx, slot] = t_hit
    return fire


def closest_approach(drone_path: np.ndarray, proj_path: np.ndarray) -> np.ndarray:
    """Minimum distance over piecewise-linear paths sampled at the same times.

    ``drone_path`` (n, s, 3) and ``proj_path`` (n, k, s, 3) -> (n, k). Each sub-interval is treated
    as linear relative motion, so fast crossings between samples are not missed.
    """
    rel = proj_path - drone_path[:, None]
    r0, r1 = rel[..., :-1, :], rel[..., 1:, :]
    dr = r1 - r0
    denom = np.einsum("...i,...i->...", dr, dr)
    s = np.clip(-np.einsum("...i,...i->...", r0, dr) / np.maximum(denom, 1e-12), 0.0, 1.0)
    closest = r0 + s[..., None] * dr
    return np.sqrt(np.einsum("...i,...i->...", closest, closest)).min(axis=-1)
