"""Gate courses: generation and the geometry of passing through or hitting a gate.

A gate is a square frame standing upright: centre ``c`` (world ENU), yaw ``psi`` (its normal
``n = (cos psi, sin psi, 0)`` points in the direction of travel). In gate coordinates a point is
``(along, lateral, up)``: the distance along the normal and the in-plane offsets. The opening is
``|lateral|, |up| < opening/2``; the frame occupies ``opening/2 <= max(|lateral|, |up|) <= opening/2 + width``
within ``|along| <= depth/2``.

Generation: gate 0 at ``first_gate`` metres ahead of the start (origin, ``start_height``), each next
gate ``spacing`` metres further along the mean heading of the two gates, heights uniform, and every
yaw within ``max_yaw_change`` of the previous one (so the next gate stays in view) and within
``max_abs_yaw`` of +x. All functions are batched over a leading environment axis.
"""

from __future__ import annotations

import numpy as np
from skydodge.simbridge.config import CourseConfig


def generate_courses(cfg: CourseConfig, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Return gate centres (n, G, 3) and yaws (n, G) for ``n`` random courses."""
    g = cfg.n_gates
    max_step = np.radians(cfg.max_yaw_change_deg)
    max_abs = np.radians(cfg.max_abs_yaw_deg)
    yaws = np.empty((n, g))
    yaws[:, 0] = rng.uniform(-min(max_step, max_abs), min(max_step, max_abs), n)
    for i in range(1, g):
        lo = np.maximum(yaws[:, i - 1] - max_step, -max_abs)
        hi = np.minimum(yaws[:, i - 1] + max_step, max_abs)
        yaws[:, i] = rng.uniform(lo, hi)
    centres = np.empty((n, g, 3))
    d0 = rng.uniform(cfg.first_gate_min_m, cfg.first_gate_max_m, n)
    centres[:, 0, 0] = d0 * np.cos(0.5 * yaws[:, 0])
    centres[:, 0, 1] = d0 * np.sin(0.5 * yaws[:, 0])
    for i in range(1, g):
        d = rng.uniform(cfg.spacing_min_m, cfg.spacing_max_m, n)
        heading = 0.5 * (yaws[:, i - 1] + yaws[:, i])
        centres[:, i, 0] = centres[:, i - 1, 0] + d * np.cos(heading)
        centres[:, i, 1] = centres[:, i - 1, 1] + d * np.sin(heading)
    centres[:, :, 2] = rng.uniform(cfg.height_min_m, cfg.height_max_m, (n, g))
    return centres, yaws


def to_gate_frame(points: np.ndarray, centre: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """World points (n, ..., 3) into gate coordinates (along, lateral, up) of gates (n, 3), (n,)."""
    extra = points.ndim - 2
    shape = yaw.shape + (1,) * extra
    c, s = np.cos(yaw).reshape(shape), np.sin(yaw).reshape(shape)
    d = points - centre.reshape(centre.shape[:1] + (1,) * extra + (3,))
    out = np.empty_like(d)
    out[..., 0] = c * d[..., 0] + s * d[..., 1]
    out[..., 1] = c * d[..., 1] - s * d[..., 0]
    out[..., 2] = d[..., 2]
    return out


def frame_distance(local: np.ndarray, cfg: CourseConfig) -> np.ndarray:
    """Distance (m) from points in gate coordinates (..., 3) to the gate's frame (0 inside it)."""
    h_in = cfg.gate_opening_m / 2
    h_out = h_in + cfg.gate_frame_width_m
    d_along = np.maximum(np.abs(local[..., 0]) - cfg.gate_depth_m / 2, 0.0)
    au, aw = np.abs(local[..., 1]), np.abs(local[..., 2])
    m = np.maximum(au, aw)
    inside_hole = m < h_in
    outside = m > h_out
    lat_hole = h_in - m
    lat_out = np.hypot(np.maximum(au - h_out, 0.0), np.maximum(aw - h_out, 0.0))
    d_lat = np.where(inside_hole, lat_hole, np.where(outside, lat_out, 0.0))
    return np.hypot(d_along, d_lat)


def crossing(prev_local: np.ndarray, cur_local: np.ndarray, cfg: CourseConfig) -> tuple[np.ndarray, np.ndarray]:
    """Plane crossings (negative to non-negative ``along``) of segments, in gate coordinates.

    Returns ``(crossed, inside)``: the segment crosses the gate plane forwards, and it does so
    inside the opening (the crossing point's ``|lateral|, |up| < opening/2``).
    """
    a0, a1 = prev_local[..., 0], cur_local[..., 0]
    crossed = (a0 < 0.0) & (a1 >= 0.0)
    t = np.where(crossed, -a0 / np.where(crossed, a1 - a0, 1.0), 0.0)
    hit = prev_local + t[..., None] * (cur_local - prev_local)
    h_in = cfg.gate_opening_m / 2
    inside = crossed & (np.abs(hit[..., 1]) < h_in) & (np.abs(hit[..., 2]) < h_in)
    return crossed, inside


def frame_edge_points(centre: np.ndarray, yaw: float, cfg: CourseConfig, per_edge: int = 9) -> np.ndarray:
    """Points (k, 3) on the outer edges of one gate's frame, front and back faces (for labels)."""
    h = cfg.gate_opening_m / 2 + cfg.gate_frame_width_m
    s = np.linspace(-h, h, per_edge)
    lat = np.concatenate([s, s, np.full(per_edge, -h), np.full(per_edge, h)])
    up = np.concatenate([np.full(per_edge, -h), np.full(per_edge, h), s, s])
    pts = []
    for along in (-cfg.gate_depth_m / 2, cfg.gate_depth_m / 2):
        pts.append(np.stack([np.full_like(lat, along), lat, up], axis=-1))
    local = np.concatenate(pts)
    c, sn = np.cos(yaw), np.sin(yaw)
    world = np.empty_like(local)
    world[:, 0] = centre[0] + c * local[:, 0] - sn * local[:, 1]
    world[:, 1] = centre[1] + sn * local[:, 0] + c * local[:, 1]
    world[:, 2] = centre[2] + local[:, 2]
    return world


def course_bounds(centres: np.ndarray, margin_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal bounds (n, 2) low and high around the start (origin) and all gates."""
    xy = np.concatenate([np.zeros(centres.shape[:1] + (1, 2)), centres[..., :2]], axis=1)
    return xy.min(axis=1) - margin_m, xy.max(axis=1) + margin_m
