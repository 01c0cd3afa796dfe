"""A batched numpy renderer of the camera: many frames at once, looking like PyBullet's TinyRenderer.

The world is simple geometry: a textured ground plane, gates (four boxes each), balls, a white
background. :func:`render_batch` rasterizes ``N`` camera views of such scenes at once and returns
RGB, a segmentation mask and (with :func:`frame_labels`) the detector's ground-truth boxes, as
:meth:`skydodge.simbridge.world.PyBulletWorld.render_frame` makes them from TinyRenderer. PyBullet stays
the reference renderer (the companion, ``eval``, the SITL bridge); this one is for data collection.
It draws the ideal camera of the pose it is given: the datasets that use it add ``realism.camera``'s mounting
error to that pose and its photometric effects to the frames (:class:`skydodge.simbridge.realism.CameraEffects`).

What it reproduces of TinyRenderer (Bullet 3.2's ``TinyRenderer.cpp``, ``our_gl.cpp``):

- Sampling: TinyRenderer tests each pixel at integer screen coordinates and flips the image, so
  pixel (row ``r``, column ``c``) sees the camera model's point ``(u, v) = (c, r + 1)``
  (:mod:`skydodge.simbridge.camera`: ``u`` right, ``v`` down, principal point at the image centre).
  Gates thinner than a pixel alias the same way.
- Clipping: a fragment shows when its depth along the optical axis is within ``near_m .. far_m``.
  Faces are not culled, so a box cut by the near plane shows its far side.
- Shading: ``intensity = 0.6 + min(0.35·max(0, n·l) + 0.05·max(r_z, 0)², 0.4)`` with the default
  light ``l = normalize(-50, 30, 100)`` (world), ``r`` the light reflected about ``n``; the colour is
  ``trunc(trunc(255·intensity)·rgba)`` per channel. Gate faces are flat-shaded (the face's normal);
  a ball takes the sphere's normal at the surface point.
- Ground: ``plane100.urdf``, a 200 m square with ``checker_blue.png`` (1 m cells, white and
  light blue), nearest texel, lit from straight above. The background is white.
- Segmentation: PyBullet's body ids in the order :class:`~skydodge.simbridge.world.PyBulletPhysics` makes
  them: -1 background, 0 ground, 1 the drone (never in view: its box lies within the near plane),
  then the gates, then the projectiles.

Balls are true spheres here, not Bullet's 42-vertex hulls (a ball is a few pixels across).

How it is fast (numpy's cost per call dominates at this size, so chunks of many frames, few passes
per pixel):

- Ground: a flat ground is a homography of the image, so one ``cv2.warpPerspective`` per frame
  (nearest texel of a 200×200 texture of the cells, already lit and carrying the ground's id) over
  the rows where ground can show; the near and far planes cut each row at one column (the depth of
  the ground is ``-z / den`` with ``den`` linear along the row), applied only on the rows they cross.
- Gates: one matrix product gives a gate's 32 corners in the camera frame; its bars' faces that face
  the camera (all six, clipped to the near and far planes, for a bar those planes cut) are convex
  polygons, rasterized as runs along their shorter image axis (bars are thin: few runs) with each
  edge bounding the run from one side; flat-shaded, so one packed colour and id a face.
- Balls: per row the columns a ray can hit (a quadratic's roots), then a float32 ray cast and the
  sphere's light per pixel.
- Nearest wins: fragments (pixel, packed R, G, B and id) are written in order and the last one per
  pixel stays; only where shapes overlap (the written id is not the fragment's) are depths computed,
  and the nearer fragments written again. The frame is one uint32 a pixel (R, G, B, id), then one
  conversion to RGB and one strided copy of the ids.
"""

from __future__ import annotations

import functools
import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
from skydodge.simbridge.camera import CLASS_NAMES, sphere_box
from skydodge.simbridge.config import CameraConfig, CourseConfig, WorldConfig

GATE_RGBA = (0.95, 0.35, 0.05, 1.0)  # as simbridge.world (kept in step by tests/simbridge/test_render.py)
PROJECTILE_RGBA = (0.95, 0.9, 0.1, 1.0)

SEG_BACKGROUND, SEG_GROUND, SEG_DRONE, SEG_FIRST_GATE = -1, 0, 1, 2

LIGHT_DIR = np.array([-50.0, 30.0, 100.0]) / np.linalg.norm([-50.0, 30.0, 100.0])
AMBIENT, DIFFUSE, SPECULAR, SHININESS = 0.6, 0.35, 0.05, 2
GROUND_TEXELS = ((255, 255, 255), (173, 199, 239))  # checker_blue.png: even cells (floor x + floor y), odd
GROUND_HALF_M = 100.0  # plane100.obj: the ground ends here
_F32 = np.float32
_LOCAL = threading.local()  # each thread's reused buffers (render_batch renders chunks in threads)


def _intensity(n_world: np.ndarray) -> np.ndarray:
    """TinyRenderer's light intensity (float32) of unit world normals (..., 3)."""
    n_world = n_world.astype(_F32)
    return _light(n_world @ LIGHT_DIR.astype(_F32), n_world[..., 2])


def _light(nl: np.ndarray, nz: np.ndarray) -> np.ndarray:
    """TinyRenderer's light intensity (float32) of unit normals n by n·l and their world z."""
    nl, nz = nl.astype(_F32, copy=False), nz.astype(_F32, copy=False)
    rz = _F32(2.0) * nl * nz - _F32(LIGHT_DIR[2])
    spec = np.maximum(rz, _F32(0.0)) ** SHININESS
    return _F32(AMBIENT) + np.minimum(_F32(DIFFUSE) * np.maximum(nl, _F32(0.0)) + _F32(SPECULAR) * spec,
                                      _F32(1.0 - AMBIENT))


def _lit(base: np.ndarray, intensity: np.ndarray) -> np.ndarray:
    """8-bit colours (..., 3) of 8-bit base colours (3,) under ``intensity`` (...): truncated as in C++."""
    return np.floor(np.asarray(base, _F32) * intensity[..., None].astype(_F32)).astype(np.uint8)


def _base(rgba: tuple[float, ...]) -> np.ndarray:
    """An untextured shape's colour in 8 bits (TinyRenderer's default white texel times its rgba)."""
    return np.floor(_F32(255.0) * np.asarray(rgba[:3], _F32))


GATE_BASE, BALL_BASE = _base(GATE_RGBA), _base(PROJECTILE_RGBA)


def ground_colours() -> np.ndarray:
    """The (2, 3) uint8 colours of the ground's even and odd cells, lit from straight above."""
    up = _intensity(np.array([0.0, 0.0, 1.0]))
    return np.stack([_lit(np.asarray(tex, _F32), up) for tex in GROUND_TEXELS])


@dataclass
class Scenes:
    """``N`` scenes seen by ``N`` cameras (world ENU; camera frame as :mod:`skydodge.simbridge.camera`)."""

    eye: np.ndarray  # (N, 3) camera centres
    r_wc: np.ndarray  # (N, 3, 3) world-from-camera rotations
    gate_centres: np.ndarray  # (N, G, 3)
    gate_yaws: np.ndarray  # (N, G)
    balls: np.ndarray  # (N, K, 3) projectile centres
    balls_active: np.ndarray  # (N, K) bool: inactive balls are not drawn

    def __len__(self) -> int:
        return len(self.eye)

    def subset(self, idx: np.ndarray | slice) -> Scenes:
        return Scenes(self.eye[idx], self.r_wc[idx], self.gate_centres[idx], self.gate_yaws[idx], self.balls[idx],
                      self.balls_active[idx])


@dataclass
class Rendered:
    rgb: np.ndarray  # (N, H, W, 3) uint8
    seg: np.ndarray  # (N, H, W) int16 body ids (SEG_*; gates from SEG_FIRST_GATE, then projectiles)


def seg_ids(n_gates: int, n_balls: int) -> tuple[np.ndarray, np.ndarray]:
    """Segmentation ids of the gates and of the projectiles (PyBullet's body ids)."""
    gates = SEG_FIRST_GATE + np.arange(n_gates)
    return gates, SEG_FIRST_GATE + n_gates + np.arange(n_balls)


def _pixel_rays(cam: CameraConfig, r_wc: np.ndarray) -> np.ndarray:
    """World rays (N, 3, 3): ``A @ (c, r, 1)`` is the direction (camera depth 1) of pixel (r, c)."""
    f = cam.focal_px
    k_inv = np.array([[1 / f, 0.0, -cam.width_px / (2 * f)],
                      [0.0, 1 / f, (1.0 - cam.height_px / 2) / f],
                      [0.0, 0.0, 1.0]])
    return r_wc @ k_inv


# --- ground ---------------------------------------------------------------------------------------------

def _ground_texture() -> np.ndarray:
    """The ground's 1 m cells as an image (200, 200, 4): texel (iy, ix) is the cell [ix - 100, ix - 99) ×
    [iy - 100, iy - 99) m, its lit colour (even cells white, odd light blue: ``(floor x + floor y) & 1``)
    and ``SEG_GROUND``."""
    i = np.arange(int(2 * GROUND_HALF_M))
    odd = (i[:, None] + i[None, :]) & 1
    return np.concatenate([ground_colours()[odd], np.full(odd.shape + (1,), SEG_GROUND, np.uint8)], axis=-1)


_GROUND_TEXTURE = _ground_texture()
_EMPTY = 0xFFFFFFFF  # a pixel of the background: white, segmentation id -1 (as one byte: 255)


def _ground_rows(a: np.ndarray, eye: np.ndarray, cam: CameraConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per frame and row, the columns [lo, hi] (N, H) int16 whose ground point is within ``near_m .. far_m``
    in depth. The depth of the ground along a row is ``-z / den`` with ``den`` (the world z of the pixel's
    ray) linear in the column, so each bound is one division per row (empty rows: lo > hi)."""
    h, w = cam.height_px, cam.width_px
    z = eye[:, 2]
    sgn = np.where(z >= 0, 1.0, -1.0)
    den_c = a[:, 2, :] * sgn[:, None]  # den·sign(z): a ground hit in front needs den·sign(z) < 0
    thr_far = (-np.abs(z) / cam.far_m)[:, None]
    thr_near = (-np.abs(z) / cam.near_m)[:, None]
    alpha = den_c[:, 1, None] * np.arange(h) + den_c[:, 2, None]  # (N, H): den = alpha + beta·c
    beta = den_c[:, 0, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        q_far, q_near = (thr_far - alpha) / beta, (thr_near - alpha) / beta
    pos = beta > 0  # thr_near < den < thr_far: beta > 0: q_near < c < q_far; beta < 0: q_far < c < q_near
    lo = np.floor(np.where(pos, q_near, q_far)) + 1
    hi = np.ceil(np.where(pos, q_far, q_near)) - 1
    flat = np.broadcast_to(beta == 0, lo.shape)
    inside = (alpha > thr_near) & (alpha < thr_far)
    lo = np.where(flat, np.where(inside, 0, w), lo)
    hi = np.where(flat, np.where(inside, w - 1, -1), hi)
    lo = np.clip(np.nan_to_num(lo, nan=w), 0, w).astype(np.int16)
    hi = np.clip(np.nan_to_num(hi, nan=-1), -1, w - 1).astype(np.int16)
    return lo, hi


def _ground(a: np.ndarray, eye: np.ndarray, cam: CameraConfig, image: np.ndarray) -> None:
    """The ground and the background into ``image`` (N, H, W, 4: R, G, B and the segmentation id).

    For a flat ground the map from a pixel to its ground point is a homography: one
    ``cv2.warpPerspective`` per frame (nearest texel of the cell texture, the background outside the
    200 m plane) over the rows where ground can show, then the near and far planes on the rows they cross."""
    n, h, w = image.shape[:3]
    lo, hi = _ground_rows(a, eye, cam)
    has = lo <= hi
    r0, r1 = np.argmax(has, axis=1), h - np.argmax(has[:, ::-1], axis=1)
    r1[~has.any(axis=1)] = 0  # no ground: no rows
    # texel (x, y) = (x, y, 1)·[the pixel's ray] / its z (the ray meets the ground) + an offset: OpenCV's
    # nearest texel rounds, round(x + 99.5) = floor(x) + 100
    off = GROUND_HALF_M - 0.5
    den = a[:, 2, :]
    hom = np.stack([eye[:, 0, None] * den - eye[:, 2, None] * a[:, 0, :] + off * den,
                    eye[:, 1, None] * den - eye[:, 2, None] * a[:, 1, :] + off * den, den], axis=1)
    hom[:, :, 2] += hom[:, :, 1] * r0[:, None]  # the output's row 0 is the image's row r0
    # the rows the near or far plane crosses (frame-major): the background again outside [lo, hi]
    band_rows = np.flatnonzero(has & ((lo > 0) | (hi < w - 1)))
    before, after = _outside(w)
    outside = before[lo.reshape(-1)[band_rows]] | after[hi.reshape(-1)[band_rows]]
    # the background, then the ground over it (rows r0 .. r1 of a frame)
    flat = image.reshape(n * h, w * 4).view("<u4")
    flat[:] = _EMPTY
    flags = cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP
    texture, border = _GROUND_TEXTURE, (255, 255, 255, 255)
    for frame, m, a_row, b_row in zip(image, hom, r0.tolist(), r1.tolist()):
        if a_row < b_row:
            cv2.warpPerspective(texture, m, (w, b_row - a_row), dst=frame[a_row:b_row], flags=flags,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=border)
    if band_rows.size:
        rows = flat[band_rows]
        np.copyto(rows, np.uint32(_EMPTY), where=outside)
        flat[band_rows] = rows


@functools.cache
def _outside(w: int) -> tuple[np.ndarray, np.ndarray]:
    """Row masks (W + 1, W): ``before[lo]`` the columns left of ``lo`` (0 .. W), ``after[hi]`` those right
    of ``hi`` (-1 .. W - 1; ``after[-1]`` is all of them)."""
    c = np.arange(w)
    return c[None, :] < np.arange(w + 1)[:, None], c[None, :] > np.r_[np.arange(w), -1][:, None]


# --- boxes and balls --------------------------------------------------------------------------------------

def _bars(course: CourseConfig) -> tuple[np.ndarray, np.ndarray]:
    """Half extents (4, 3) and centres (4, 3) of a gate's bars in gate coordinates (along, lateral, up),
    as :meth:`skydodge.simbridge.world.PyBulletPhysics._make_gate` builds them: top, bottom, left, right."""
    h_in, wbar, d = course.gate_opening_m / 2, course.gate_frame_width_m, course.gate_depth_m / 2
    half_len = h_in + wbar
    he = np.array([[d, half_len, wbar / 2], [d, half_len, wbar / 2], [d, wbar / 2, h_in], [d, wbar / 2, h_in]])
    ctr = np.array([[0, 0, h_in + wbar / 2], [0, 0, -h_in - wbar / 2], [0, h_in + wbar / 2, 0],
                    [0, -h_in - wbar / 2, 0]])
    return he, ctr


_CORNERS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)


def _face_table() -> np.ndarray:
    """Corner indices (6, 4) of the box faces (axis k, sign s at row 2k + (s > 0)), in cyclic order."""
    faces = []
    for k in range(3):
        a, b = [j for j in range(3) if j != k]
        for sgn in (-1, 1):
            ring = []
            for sa, sb in ((-1, -1), (-1, 1), (1, 1), (1, -1)):
                want = np.zeros(3)
                want[k], want[a], want[b] = sgn, sa, sb
                ring.append(int(np.flatnonzero((_CORNERS == want).all(axis=1))[0]))
            faces.append(ring)
    return np.array(faces)


_FACES = _face_table()


def _arange(n: int, dtype: type = np.int64) -> np.ndarray:
    """0 .. n - 1, a view of this thread's reused ramp of ``dtype``."""
    name = f"ramp_{np.dtype(dtype).name}"
    ramp = getattr(_LOCAL, name, None)
    if ramp is None or ramp.size < n:
        ramp = np.arange(max(n, 1 << 16), dtype=dtype)
        setattr(_LOCAL, name, ramp)
    return ramp[:n]


def _expand(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For runs of ``counts``: the run of each element and its index within the run."""
    run = np.repeat(_arange(len(counts)), counts)
    starts = np.cumsum(counts) - counts
    return run, _arange(run.size) - starts[run]


def _clip(poly: np.ndarray, z0: float, side: float) -> np.ndarray:
    """Convex polygons (F, K, 3) in cyclic order (short ones padded by repeating their last vertex)
    clipped to ``side·(z - z0) >= 0`` (Sutherland-Hodgman): (F, 2K, 3), an empty one all NaN."""
    f, k = poly.shape[:2]
    dist = side * (poly[..., 2] - z0)
    nxt, d_n = np.roll(poly, -1, axis=1), np.roll(dist, -1, axis=1)
    inside = dist >= 0
    cross = inside != (d_n >= 0)
    t = np.where(cross, dist / np.where(cross, dist - d_n, 1.0), 0.0)
    hit = poly + t[..., None] * (nxt - poly)
    hit[..., 2] = np.where(cross, z0, hit[..., 2])
    cand = np.stack([poly, hit], axis=2).reshape(f, 2 * k, 3)  # per edge: its start if inside, the crossing
    ok = np.stack([inside, cross], axis=2).reshape(f, 2 * k)
    order = np.argsort(~ok, axis=1, kind="stable")
    cnt = ok.sum(axis=1)
    slot = np.minimum(np.arange(2 * k), np.maximum(cnt, 1)[:, None] - 1)
    out = np.take_along_axis(cand, np.take_along_axis(order, slot, axis=1)[..., None], axis=1)
    out[cnt == 0] = np.nan
    return out


def _poly_runs(a: np.ndarray, b: np.ndarray, size_a: int, size_b: int) -> tuple[np.ndarray, ...]:
    """The sampled points of convex polygons with vertices (a, b) (K, F) in cyclic order, as runs along
    a: per integer line b (0 .. size_b - 1) the integer a (0 .. size_a - 1) inside all edges. Each edge
    bounds a from one side (below where s·db < 0, above where s·db > 0, s the polygon's orientation;
    a repeated vertex bounds nothing), at a bound linear in b. Returns each run's polygon, line, first a
    and length. (Vertex-major arrays: numpy reduces over a short last axis slowly.)"""
    k = a.shape[0]
    a_n, b_n = np.roll(a, -1, axis=0), np.roll(b, -1, axis=0)
    da, db = a_n - a, b_n - b
    s = np.sign((a * b_n - a_n * b).sum(axis=0))
    b0 = np.clip(np.ceil(b.min(axis=0)), 0, size_b).astype(np.int64)
    b1 = np.clip(np.floor(b.max(axis=0)), -1, size_b - 1).astype(np.int64)
    b1[s == 0] = -1  # no area (seen edge-on): nothing sampled
    with np.errstate(divide="ignore", invalid="ignore"):
        slope = da / db
        icpt = a - b * slope
    s_db = s * db
    low, up = s_db < 0, s_db > 0
    # per polygon the lower bounds' slopes and intercepts, the upper bounds': (4K, F), then per line (4K, E)
    coef = np.concatenate([np.where(low, slope, 0.0), np.where(low, icpt, -np.inf),
                           np.where(up, slope, 0.0), np.where(up, icpt, np.inf)]).astype(_F32)
    lines = np.maximum(b1 - b0 + 1, 0)
    poly, dl = _expand(lines)
    line = b0[poly] + dl
    y = line.astype(_F32)
    c = np.repeat(coef, lines, axis=1)
    lo, hi = c[0] * y + c[k], c[2 * k] * y + c[3 * k]
    for j in range(1, k):
        np.maximum(lo, c[j] * y + c[k + j], out=lo)
        np.minimum(hi, c[2 * k + j] * y + c[3 * k + j], out=hi)
    a0 = np.clip(np.ceil(lo), 0, size_a).astype(np.int64)
    a1 = np.clip(np.floor(hi), -1, size_a - 1).astype(np.int64)
    n = np.maximum(a1 - a0 + 1, 0)
    keep = n > 0
    return poly[keep], line[keep], a0[keep], n[keep]


def _draw_faces(x: np.ndarray, y: np.ndarray, z: np.ndarray, n_c: np.ndarray, dist: np.ndarray, frame: np.ndarray,
                val: np.ndarray, cam: CameraConfig, frags: _Frags) -> None:
    """Flat convex faces (camera-frame vertices x, y, z (K, F) within the near and far planes, on the
    planes ``n_c·X = dist``; values ``val``, :func:`_pack`) as fragments: runs along each face's shorter image
    axis (rows for a wide face, columns for a tall one: a gate's bars are thin), at the face's depth
    (1/depth is linear in the pixel)."""
    f, w, h = cam.focal_px, cam.width_px, cam.height_px
    u = f * x / z + w / 2
    v = f * y / z + h / 2 - 1.0  # in row units: row r samples v = r + 1
    tall = (v.max(axis=0) - v.min(axis=0)) > (u.max(axis=0) - u.min(axis=0))
    # 1/z = A·c + B·r + C at pixel (r, c): its ray z·((c - w/2)/f, (r + 1 - h/2)/f, 1) meets the plane
    coef_a, coef_b = n_c[:, 0] / (f * dist), n_c[:, 1] / (f * dist)
    coef_c = (n_c[:, 2] - n_c[:, 0] * (w / 2) / f + n_c[:, 1] * (1.0 - h / 2) / f) / dist
    for down in (False, True):
        sel = np.flatnonzero(tall == down)
        if sel.size == 0:
            continue
        if down:  # runs down columns
            q, col, row, n = _poly_runs(np.take(v, sel, axis=1), np.take(u, sel, axis=1), h, w)
            stride, step = w, coef_b[sel[q]]
        else:  # runs along rows
            q, row, col, n = _poly_runs(np.take(u, sel, axis=1), np.take(v, sel, axis=1), w, h)
            stride, step = 1, coef_a[sel[q]]
        e = sel[q]
        end = np.cumsum(n)
        start = end - n  # the runs' first fragments
        pix = np.repeat((frame[e] * h + row) * w + col - stride * start, n)
        pix += _arange(pix.size) if stride == 1 else stride * _arange(pix.size)
        near0 = coef_a[e] * col + coef_b[e] * row + coef_c[e] - step * start

        def near(i: np.ndarray, end: np.ndarray = end, near0: np.ndarray = near0, step: np.ndarray = step,
                 ) -> np.ndarray:
            run = np.searchsorted(end, i, side="right")
            return near0[run] + step[run] * i

        frags.add(pix, np.repeat(val[e], n), near)


@functools.cache
def _gate_mesh(course: CourseConfig) -> tuple[np.ndarray, ...]:
    """A gate's 4 bars as 32 corners (32, 3) and 24 faces (gate frame): the faces' corner indices (24, 4)
    in cyclic order, axes k (24,), signs (24,), outward normals (24, 3), plane offsets (n·X = offset) (24,)
    and bars (24,)."""
    he, ctr = _bars(course)
    corners = (ctr[:, None, :] + _CORNERS[None] * he[:, None, :]).reshape(32, 3)
    bar, face = np.divmod(np.arange(24), 6)
    k, sgn = face // 2, np.where(face % 2 == 1, 1.0, -1.0)
    normal = np.zeros((24, 3))
    normal[np.arange(24), k] = sgn
    offset = (normal * ctr[bar]).sum(axis=1) + he[bar, k]
    return corners, bar[:, None] * 8 + _FACES[face], k, sgn, normal, offset, bar


def _gate_boxes(scenes: Scenes, world: WorldConfig, frags: _Frags) -> None:
    """The gates' bars (four boxes a gate) of the gates that can show, as faces: of a box within the near
    and far planes the faces that face the camera, of a box the planes cut all six faces, clipped to
    them (no culling: through the near plane TinyRenderer shows a box's far side)."""
    cam = world.camera
    eye, r_wc = np.asarray(scenes.eye, float), np.asarray(scenes.r_wc, float)
    corners, face_idx, axis, sgn, normal, offset, bar = _gate_mesh(world.course)
    # cull whole gates: a gate's bounding sphere against the frustum (with a pixel's margin)
    centre_c = np.matmul(np.asarray(scenes.gate_centres, float) - eye[:, None, :], r_wc)  # (N, G, 3)
    radius = float(np.sqrt((corners**2).sum(axis=1)).max())
    x, y, z = centre_c[..., 0], centre_c[..., 1], centre_c[..., 2]
    seen = (z + radius >= cam.near_m) & (z - radius <= cam.far_m)
    for half, q in ((cam.width_px / 2 + 1, x), (cam.height_px / 2 + 1, y)):
        th = np.arctan(half / cam.focal_px)
        seen &= (np.abs(q) * np.cos(th) - z * np.sin(th)) <= radius
    fi, gi = np.nonzero(seen)
    if fi.size == 0:
        return
    v = fi.size
    yaw = scenes.gate_yaws[fi, gi]
    cy, sy = np.cos(yaw), np.sin(yaw)
    r_wg = np.zeros((v, 3, 3))
    r_wg[:, 0, 0], r_wg[:, 0, 1], r_wg[:, 1, 0], r_wg[:, 1, 1], r_wg[:, 2, 2] = cy, -sy, sy, cy, 1.0
    r_cg = np.matmul(r_wc[fi].transpose(0, 2, 1), r_wg)  # camera from gate (= from each of its bars)
    g_c = centre_c[fi, gi]
    # the corners in the camera frame, one matrix product: (V, 3 [x, y, z], 32)
    pts = (r_cg.reshape(v * 3, 3) @ corners.T).reshape(v, 3, 32) + g_c[:, :, None]
    zb = pts[:, 2].reshape(v, 4, 8)
    clean = (zb >= cam.near_m).all(axis=2) & (zb <= cam.far_m).all(axis=2)  # (V, 4) per bar
    cut = ~clean & (zb >= cam.near_m).any(axis=2) & (zb <= cam.far_m).any(axis=2)
    # a face faces the camera when the eye is outside its plane (gate frame)
    eye_g = -np.einsum("vji,vj->vi", r_cg, g_c)
    shown = ((eye_g @ normal.T > offset) & clean[:, bar]) | cut[:, bar]  # (V, 24)
    gate, face = np.nonzero(shown)
    if gate.size == 0:
        return
    k, s = axis[face], sgn[face]
    n_c = r_cg[gate, :, k] * s[:, None]  # outward normals, camera frame
    dist = (n_c * g_c[gate]).sum(axis=1) + offset[face]
    val = _pack(_lit(GATE_BASE, _intensity(r_wg[gate, :, k] * s[:, None])), SEG_FIRST_GATE + gi[gate])
    part = cut[gate, bar[face]]
    vert = face_idx[face]  # (F, 4)
    if part.any():  # clipped: a quad cut by two planes has at most six vertices
        sel = np.flatnonzero(part)
        poly = pts.transpose(0, 2, 1)[gate[sel, None], vert[sel]]  # (F, 4, 3)
        poly = _clip(_clip(poly, cam.near_m, 1.0), cam.far_m, -1.0)[:, :6]
        keep = ~np.isnan(poly[:, 0, 0])
        sel = sel[keep]
        _draw_faces(*np.ascontiguousarray(poly[keep].transpose(2, 1, 0)), n_c[sel], dist[sel], fi[gate[sel]],
                    val[sel], cam, frags)
    sel = np.flatnonzero(~part)
    idx = gate[sel] * 96 + vert[sel].T  # (4, F) into pts: gate, then x, y, z (32 each)
    flat = pts.reshape(-1)
    _draw_faces(flat.take(idx), flat.take(idx + 32), flat.take(idx + 64), n_c[sel], dist[sel], fi[gate[sel]],
                val[sel], cam, frags)


def _sphere_bounds(centre_c: np.ndarray, radius: float, cam: CameraConfig) -> tuple[np.ndarray, ...]:
    """Pixel ranges of spheres (P, 3 camera-frame centres): the tangent lines of each image axis."""
    f, w, h = cam.focal_px, cam.width_px, cam.height_px
    x, y, z = centre_c[:, 0], centre_c[:, 1], centre_c[:, 2]
    den = z**2 - radius**2
    front = (z - radius > cam.near_m) & (z - radius < cam.far_m)
    den = np.where(front, den, 1.0)

    def ext(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        root = radius * np.sqrt(np.maximum(q**2 + z**2 - radius**2, 0.0))
        return f * (q * z - root) / den, f * (q * z + root) / den

    u0, u1 = ext(x)
    v0, v1 = ext(y)
    # a ball that reaches the near plane: test the whole image (rare, and cheap for a few balls)
    close = (z - radius <= cam.near_m) & (z + radius > cam.near_m)
    u0, u1 = np.where(close, -w, u0), np.where(close, w, u1)
    v0, v1 = np.where(close, -h, v0), np.where(close, h, v1)
    vis = front | close
    c0 = np.where(vis, np.ceil(u0 + w / 2 - 1e-3), w)
    c1 = np.where(vis, np.floor(u1 + w / 2 + 1e-3), -1)
    r0 = np.where(vis, np.ceil(v0 + h / 2 - 1.0 - 1e-3), h)
    r1 = np.where(vis, np.floor(v1 + h / 2 - 1.0 + 1e-3), -1)
    return (np.clip(c0, 0, w).astype(np.int64), np.clip(c1, -1, w - 1).astype(np.int64),
            np.clip(r0, 0, h).astype(np.int64), np.clip(r1, -1, h - 1).astype(np.int64))


def _buffer(name: str, size: int, dtype: type) -> np.ndarray:
    """A reused buffer (size,) of this thread (its contents are never read before written)."""
    buf = getattr(_LOCAL, name, None)
    if buf is None or buf.size < size:
        buf = np.empty(size, dtype)
        setattr(_LOCAL, name, buf)
    return buf[:size]


def _pack(rgb: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """Fragment values (...,) uint32: the bytes R, G, B and the segmentation id (one byte, -1 as 255)."""
    rgb = rgb.astype(np.uint32)
    return rgb[..., 0] | (rgb[..., 1] << 8) | (rgb[..., 2] << 16) | ((seg.astype(np.uint32) & 0xFF) << 24)


class _Frags:
    """Fragments of the shapes: pixel, packed colour and id (:func:`_pack`) and 1/depth (an array, or a
    function of the fragments' indices, asked only where shapes overlap); the nearest per pixel wins."""

    def __init__(self) -> None:
        self.pix: list[np.ndarray] = []
        self.val: list[np.ndarray] = []
        self.near: list[np.ndarray | Callable[[np.ndarray], np.ndarray]] = []

    def add(self, pix: np.ndarray, val: np.ndarray, near: np.ndarray | Callable[[np.ndarray], np.ndarray]) -> None:
        if pix.size:
            self.pix.append(pix)
            self.val.append(val)
            self.near.append(near)

    def _near(self, idx: np.ndarray) -> np.ndarray:
        """1/depth of the fragments ``idx``."""
        ends = np.cumsum([p.size for p in self.pix])
        src = np.searchsorted(ends, idx, side="right")
        out = np.empty(idx.size)
        for s in range(len(self.pix)):
            sel = src == s
            if not sel.any():
                continue
            local = idx[sel] - (ends[s] - self.pix[s].size)
            near = self.near[s]
            out[sel] = near(local) if callable(near) else near[local]
        return out

    def resolve(self, image: np.ndarray) -> None:
        """Write the nearest fragment of each pixel into ``image`` (N·H·W,) uint32.

        Shapes rarely overlap: all fragments are written in order (the last one per pixel stays), then
        those nearer than the one that stayed are written again, farthest first."""
        if not self.pix:
            return
        owner = _buffer("owner", image.size, np.int32)
        start = 0
        for pix, val in zip(self.pix, self.val):  # fragment i of all: ids start .. start + size
            image[pix] = val
            owner[pix] = _arange(start + pix.size, np.int32)[start:]
            start += pix.size
        lost, start = [], 0
        for pix in self.pix:
            stayed = owner[pix]
            lost.append(np.flatnonzero(stayed != _arange(start + pix.size, np.int32)[start:]) + start)
            start += pix.size
        lost = np.concatenate(lost)
        if lost.size == 0:
            return
        pix, val = np.concatenate(self.pix), np.concatenate(self.val)
        near_lost, near_stayed = self._near(lost), self._near(owner[pix[lost]])
        again = np.flatnonzero(near_lost > near_stayed)
        if again.size:
            again = lost[again[np.argsort(near_lost[again], kind="stable")]]
            image[pix[again]] = val[again]


def _draw_balls(centre_c: np.ndarray, radius: float, r_wc: np.ndarray, eye: np.ndarray,
                bounds: tuple[np.ndarray, ...], frame: np.ndarray, seg_id: np.ndarray, cam: CameraConfig,
                frags: _Frags) -> None:
    """Balls (P camera-frame centres) by rows: per row the columns a ray can hit (a quadratic's roots,
    widened by a pixel), then per pixel the ray-sphere hit (float32), its normal and its light."""
    c0, c1, r0, r1 = bounds
    f, w, h = cam.focal_px, cam.width_px, cam.height_px
    ball, dr = _expand(np.maximum(r1 - r0 + 1, 0) * (c1 >= c0))
    if ball.size == 0:
        return
    row = r0[ball] + dr
    cx, cy, cz = centre_c[ball].T
    # |t·d - C|² = R² with d = (dx, dy, 1): a hit iff (d·C)² - |d|²(|C|² - R²) >= 0, per row quadratic in dx
    k = cx * cx + cy * cy + cz * cz - radius**2
    dy = (row + 1.0 - h / 2) / f
    e = dy * cy + cz
    qa, qb, qc = cx * cx - k, 2.0 * cx * e, e * e - (dy * dy + 1.0) * k
    disc = qb * qb - 4.0 * qa * qc
    bounded = qa < 0  # else (the ball at the near plane) the whole range
    with np.errstate(invalid="ignore", divide="ignore"):
        sq = np.sqrt(np.maximum(disc, 0.0))
        x_a, x_b = (-qb + sq) / (2.0 * qa) * f + w / 2, (-qb - sq) / (2.0 * qa) * f + w / 2
    lo = np.where(bounded, np.ceil(np.minimum(x_a, x_b)) - 1, c0[ball])
    hi = np.where(bounded, np.floor(np.maximum(x_a, x_b)) + 1, c1[ball])
    lo = np.maximum(np.nan_to_num(lo, nan=w), c0[ball]).astype(np.int64)
    hi = np.minimum(np.nan_to_num(hi, nan=-1), c1[ball]).astype(np.int64)
    n = np.where(bounded & (disc < 0), 0, np.maximum(hi - lo + 1, 0))
    run, dc = _expand(n)
    if run.size == 0:
        return
    col = lo[run] + dc
    b = ball[run]
    # the per-pixel test in float32, as a ray cast
    px = ((col - w / 2) / f).astype(_F32)
    py = dy[run].astype(_F32)
    cen = centre_c[b].astype(_F32)
    aa = px * px + py * py + _F32(1.0)
    bb = px * cen[:, 0] + py * cen[:, 1] + cen[:, 2]
    cc = cen[:, 0] * cen[:, 0] + cen[:, 1] * cen[:, 1] + cen[:, 2] * cen[:, 2] - _F32(radius**2)
    dd = bb * bb - aa * cc
    with np.errstate(invalid="ignore"):
        sq = np.sqrt(dd)
        t = (bb - sq) / aa
        t = np.where(t >= cam.near_m, t, (bb + sq) / aa)
        ok = (dd >= 0) & (t >= cam.near_m) & (t <= cam.far_m)
    sel = np.flatnonzero(ok)
    if sel.size == 0:
        return
    t, b, px, py = t[sel], b[sel], px[sel], py[sel]
    # per ball: its centre, the light and the world's up in the camera frame, the eye's height
    up = r_wc[frame, 2, :]
    tab = np.concatenate([centre_c, np.einsum("pji,j->pi", r_wc[frame], LIGHT_DIR), up, eye[frame, 2:3]], axis=1)[b]
    hit = (t * px, t * py, t)  # camera frame
    n = [(hit[j] - tab[:, j]) / radius for j in range(3)]
    norm = np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
    nl = (n[0] * tab[:, 3] + n[1] * tab[:, 4] + n[2] * tab[:, 5]) / norm
    nz = (n[0] * tab[:, 6] + n[1] * tab[:, 7] + n[2] * tab[:, 8]) / norm
    above = np.flatnonzero(tab[:, 9] + tab[:, 6] * hit[0] + tab[:, 7] * hit[1] + tab[:, 8] * hit[2] >= 0.0)
    pix = (frame[b[above]] * h + row[run[sel[above]]]) * w + col[sel[above]]
    frags.add(pix, _pack(_lit(BALL_BASE, _light(nl[above], nz[above])), seg_id[b[above]]), np.reciprocal(t[above]))


def render_batch(scenes: Scenes, world: WorldConfig, chunk: int = 256, threads: int = 1) -> Rendered:
    """RGB (N, H, W, 3) and segmentation (N, H, W) of ``N`` scenes at the camera of ``world``, ``chunk``
    frames at a time (the more frames a chunk, the fewer numpy calls a frame; a chunk's buffers are
    reused), the chunks in ``threads`` threads (numpy and OpenCV release the GIL in their loops: worth it
    on idle cores only). The result does not depend on ``chunk`` or ``threads``."""
    n = len(scenes)
    h, w = world.camera.height_px, world.camera.width_px
    rgb = np.empty((n, h, w, 3), np.uint8)
    seg = np.empty((n, h, w), np.int16)
    threads = max(1, threads)
    chunk = max(1, min(chunk, -(-n // threads)))
    parts = [slice(s, min(s + chunk, n)) for s in range(0, n, chunk)]

    def one(sl: slice) -> None:
        image = _buffer("image", (sl.stop - sl.start) * h * w * 4, np.uint8).reshape(-1, h, w, 4)
        _render_chunk(scenes.subset(sl), world, rgb[sl], seg[sl], image)

    cv_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # OpenCV's own threads cost more than they give on frames this small
    try:
        if threads == 1 or len(parts) == 1:
            for sl in parts:
                one(sl)
        else:
            list(_pool(threads, os.getpid()).map(one, parts))
    finally:
        cv2.setNumThreads(cv_threads)
    return Rendered(rgb=rgb, seg=seg)


@functools.cache
def _pool(threads: int, pid: int) -> ThreadPoolExecutor:
    """A lasting pool of ``threads`` threads (their buffers last with them), one a process (a forked
    child has none of its parent's threads)."""
    return ThreadPoolExecutor(threads, thread_name_prefix="render")


def _render_chunk(scenes: Scenes, world: WorldConfig, rgb_out: np.ndarray, seg: np.ndarray, image: np.ndarray,
                  ) -> None:
    cam = world.camera
    n, g = scenes.gate_yaws.shape
    h, w = cam.height_px, cam.width_px
    eye = np.asarray(scenes.eye, float)
    r_wc = np.asarray(scenes.r_wc, float)
    # image: (N, H, W, 4) R, G, B and the segmentation id (a byte)
    _ground(_pixel_rays(cam, r_wc), eye, cam, image)
    frags = _Frags()
    _gate_boxes(scenes, world, frags)
    on = np.asarray(scenes.balls_active, bool)
    if on.any():
        _, ball_ids = seg_ids(g, scenes.balls.shape[1])
        fi, ki = np.nonzero(on)
        centre_c = np.einsum("pji,pj->pi", r_wc[fi], scenes.balls[fi, ki] - eye[fi])
        radius = world.projectiles.radius_m
        _draw_balls(centre_c, radius, r_wc, eye, _sphere_bounds(centre_c, radius, cam), fi, ball_ids[ki], cam, frags)
    frags.resolve(image.reshape(-1).view("<u4"))
    image = image.reshape(n * h, w, 4)
    cv2.cvtColor(image, cv2.COLOR_RGBA2RGB, dst=rgb_out.reshape(n * h, w, 3))
    seg.reshape(n * h, w)[:] = image[..., 3].view(np.int8)  # the id byte, sign-extended


# --- labels -----------------------------------------------------------------------------------------------

def object_boxes(seg: np.ndarray, gate_ids: np.ndarray, gate_idx: int, phase: int, balls: np.ndarray,
                 balls_active: np.ndarray, ball_ids: np.ndarray, eye: np.ndarray, r_wc: np.ndarray,
                 world: WorldConfig) -> dict[int, tuple[np.ndarray, int]]:
    """The labelled objects of one frame, by segmentation id: (box, class), by the rules of
    :meth:`skydodge.simbridge.world.PyBulletWorld.render_frame`: a gate (from the current one on, phase > 1)
    gets the box of its pixels if at least ``min_box_px`` wide and high; a projectile that shows at all
    gets the box of its projected sphere. In course order, gates before projectiles."""
    cam = world.camera
    out: dict[int, tuple[np.ndarray, int]] = {}
    if phase > 1:
        for g in range(gate_idx, len(gate_ids)):
            ys, xs = np.nonzero(seg == gate_ids[g])
            if xs.size and xs.max() + 1 - xs.min() >= cam.min_box_px and ys.max() + 1 - ys.min() >= cam.min_box_px:
                name = {gate_idx: "gate_current", gate_idx + 1: "gate_next"}.get(g, "gate_other")
                out[int(gate_ids[g])] = (np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], float),
                                         CLASS_NAMES.index(name))
    for body, p, on in zip(ball_ids, balls, balls_active):
        if on and (seg == body).any():
            b = sphere_box(p, world.projectiles.radius_m, eye, r_wc, cam)
            if b is not None:
                out[int(body)] = (b, CLASS_NAMES.index("projectile"))
    return out


def frame_labels(seg: np.ndarray, gate_ids: np.ndarray, gate_idx: int, phase: int, balls: np.ndarray,
                 balls_active: np.ndarray, ball_ids: np.ndarray, eye: np.ndarray, r_wc: np.ndarray,
                 world: WorldConfig) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (k, 4) float32 and classes (k,) int64 of one frame (:func:`object_boxes`), as
    :class:`skydodge.simbridge.world.Frame` holds them."""
    objs = object_boxes(seg, gate_ids, gate_idx, phase, balls, balls_active, ball_ids, eye, r_wc, world)
    return (np.asarray([b for b, _ in objs.values()], np.float32).reshape(-1, 4),
            np.asarray([c for _, c in objs.values()], np.int64))


# --- scenes for benchmarks and tests ----------------------------------------------------------------------

@dataclass
class Poses:
    """Drone poses behind :class:`Scenes` (what a PyBullet world needs to show the same views)."""

    pos_m: np.ndarray  # (N, 3)
    quat_xyzw: np.ndarray  # (N, 4)
    gate_idx: np.ndarray  # (N,) the gate flown to (the current one)


def random_scenes(world: WorldConfig, n: int, seed: int = 0) -> tuple[Scenes, Poses]:
    """``n`` scenes of seeded courses seen from racing poses, with both balls in view.

    Each drone is 0.3-6 m before a random gate of its course (within 0.4 m of its axis), heading at it
    within ±25° with roll and pitch within ±20°; each ball is 1.5-6 m ahead of the camera, inside the
    central 90 % of its view, at least a ball's radius above the ground.
    """
    from skydodge.simbridge.camera import camera_pose_world
    from skydodge.simbridge.course import generate_courses
    from skydodge.skywire.frames import rpy_to_quat

    rng = np.random.default_rng(seed)
    cam = world.camera
    centres, yaws = generate_courses(world.course, rng, n)
    g = rng.integers(0, world.course.n_gates, n)
    c, yaw = centres[np.arange(n), g], yaws[np.arange(n), g]
    back = rng.uniform(0.3, 6.0, n)
    normal = np.stack([np.cos(yaw), np.sin(yaw), np.zeros(n)], axis=1)
    lateral = np.stack([-np.sin(yaw), np.cos(yaw), np.zeros(n)], axis=1)
    pos = c - back[:, None] * normal + rng.uniform(-0.4, 0.4, (n, 1)) * lateral
    pos[:, 2] += rng.uniform(-0.4, 0.4, n)
    to_gate = c - pos
    heading = np.arctan2(to_gate[:, 1], to_gate[:, 0]) + np.radians(rng.uniform(-25, 25, n))
    rpy = np.stack([np.radians(rng.uniform(-20, 20, n)), np.radians(rng.uniform(-20, 20, n)), heading], axis=1)
    quat = rpy_to_quat(rpy)
    eye, r_wc = camera_pose_world(pos, quat, cam)
    k = world.projectiles.max_airborne
    half_h = np.tan(np.radians(cam.hfov_deg) / 2) * 0.9
    half_v = np.tan(np.radians(cam.vfov_deg) / 2) * 0.9
    d_cam = np.stack([rng.uniform(-half_h, half_h, (n, k)), rng.uniform(-half_v, half_v, (n, k)), np.ones((n, k))], -1)
    d_cam /= np.linalg.norm(d_cam, axis=-1, keepdims=True)
    balls = eye[:, None] + np.einsum("nij,nkj->nki", r_wc, d_cam) * rng.uniform(1.5, 6.0, (n, k, 1))
    balls[..., 2] = np.maximum(balls[..., 2], world.projectiles.radius_m)
    scenes = Scenes(eye, r_wc, centres, yaws, balls, np.ones((n, k), bool))
    return scenes, Poses(pos, quat, g)


def render_pybullet(bullet, poses: Poses, scenes: Scenes, world: WorldConfig) -> Rendered:  # noqa: ANN001
    """The same scenes through TinyRenderer, one at a time: ``bullet`` a
    :class:`~skydodge.simbridge.world.PyBulletPhysics` of ``world`` (the reference)."""
    n = len(scenes)
    rgb = np.empty((n, world.camera.height_px, world.camera.width_px, 3), np.uint8)
    seg = np.empty(rgb.shape[:3], np.int16)
    zero = np.zeros(3)
    for i in range(n):
        bullet.place_gates(scenes.gate_centres[i], scenes.gate_yaws[i])
        bullet.place_projectiles(scenes.balls[i], scenes.balls_active[i])
        bullet.set_state(None, poses.pos_m[i], poses.quat_xyzw[i], zero, zero)
        rgb[i], seg[i] = bullet.render(world, segmentation=True)
    return Rendered(rgb, seg)


def _box_iou(a: np.ndarray, b: np.ndarray) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 1.0


def agreement(ref: Rendered, out: Rendered, scenes: Scenes, poses: Poses, world: WorldConfig) -> dict:
    """How two renderings of the same scenes agree: pixels, segmentation and the ground-truth boxes.

    Boxes are those of :func:`frame_labels` (phase 3, each pose's gate the current one), matched by
    object (gate or projectile slot): ``box_iou_min`` and ``box_iou_mean`` over the objects labelled in
    both, ``boxes_unmatched`` the objects labelled in only one (a box at the ``min_box_px`` limit).
    """
    n, g = scenes.gate_yaws.shape
    gate_ids, ball_ids = seg_ids(g, scenes.balls.shape[1])
    ious, unmatched, matched = [], 0, 0
    for i in range(n):
        per = [object_boxes(r.seg[i], gate_ids, int(poses.gate_idx[i]), 3, scenes.balls[i], scenes.balls_active[i],
                            ball_ids, scenes.eye[i], scenes.r_wc[i], world) for r in (ref, out)]
        for key in set(per[0]) | set(per[1]):
            if key in per[0] and key in per[1]:
                ious.append(_box_iou(per[0][key][0], per[1][key][0]))
                matched += 1
            else:
                unmatched += 1
    diff = np.abs(ref.rgb.astype(np.int16) - out.rgb.astype(np.int16))
    ious_a = np.asarray(ious) if ious else np.ones(1)
    return {"pixel_mean_abs_diff": round(float(diff.mean()), 4),
            "pixels_differing": round(float((diff.max(axis=-1) > 0).mean()), 5),
            "seg_agreement": round(float((ref.seg == out.seg).mean()), 5),
            "box_iou_min": round(float(ious_a.min()), 4), "box_iou_mean": round(float(ious_a.mean()), 4),
            "box_iou_p01": round(float(np.quantile(ious_a, 0.01)), 4),
            "boxes_matched": matched, "boxes_unmatched": unmatched}
