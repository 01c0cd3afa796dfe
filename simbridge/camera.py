"""Forward camera geometry: mount, pinhole projection, and ground-truth boxes from sim geometry.

Camera frame is OpenCV's: x right, y down, z forward (the optical axis). The camera is mounted at
``offset_forward_m`` ahead of the body origin with its axis tilted ``tilt_deg`` up from body +x.
Pixel ``(u, v)`` has ``u`` to the right from the left edge and ``v`` down from the top edge, with the
principal point at the image centre and square pixels of focal length :attr:`CameraConfig.focal_px`.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from skydodge.simbridge.config import CameraConfig, CourseConfig
from skydodge.simbridge.course import frame_edge_points
from skydodge.skywire.frames import quat_to_matrix

# Object classes labelled in camera frames (the detector's classes). Gates beyond the next one are
# labelled too ("gate_other"): they look like the others, and leaving them unlabelled would teach a
# detector to miss small gates.
CLASS_NAMES = ("gate_current", "gate_next", "projectile", "gate_other")


@lru_cache(maxsize=8)
def body_from_camera(cfg: CameraConfig) -> np.ndarray:
    """Rotation (3, 3) whose columns are the camera's x, y, z axes in body FLU."""
    t = np.radians(cfg.tilt_deg)
    z_c = np.array([np.cos(t), 0.0, np.sin(t)])
    x_c = np.array([0.0, -1.0, 0.0])
    y_c = np.cross(z_c, x_c)
    return np.stack([x_c, y_c, z_c], axis=1)


def camera_pose_world(pos_m: np.ndarray, quat_xyzw: np.ndarray, cfg: CameraConfig,
                      r_wb: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre (..., 3) and world-from-camera rotation (..., 3, 3) of drone poses.

    ``r_wb`` may pass the body rotation matrices when the caller has them already.
    """
    if r_wb is None:
        r_wb = quat_to_matrix(quat_xyzw)
    eye = pos_m + r_wb[..., :, 0] * cfg.offset_forward_m
    return eye, r_wb @ body_from_camera(cfg)


def project(points_world: np.ndarray, eye: np.ndarray, r_wc: np.ndarray,
            cfg: CameraConfig) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (k, 2) and depths (k,) of world points (k, 3) for one camera."""
    pc = (points_world - eye) @ r_wc  # rows: camera-frame coordinates
    z = pc[:, 2]
    zs = np.where(z > 1e-6, z, 1e-6)
    f = cfg.focal_px
    uv = np.stack([f * pc[:, 0] / zs + cfg.width_px / 2, f * pc[:, 1] / zs + cfg.height_px / 2], axis=1)
    return uv, z


def _clip_box(uv: np.ndarray, cfg: CameraConfig) -> np.ndarray | None:
    x0, y0 = np.clip(uv.min(axis=0), 0, [cfg.width_px, cfg.height_px])
    x1, y1 = np.clip(uv.max(axis=0), 0, [cfg.width_px, cfg.height_px])
    if x1 - x0 < cfg.min_box_px or y1 - y0 < cfg.min_box_px:
        return None
    return np.array([x0, y0, x1, y1])


def gate_box(centre: np.ndarray, yaw: float, eye: np.ndarray, r_wc: np.ndarray, cam: CameraConfig,
             course: CourseConfig) -> np.ndarray | None:
    """Pixel box ``[x0, y0, x1, y1]`` of a gate's frame, clipped to the image, or None if unseen.

    Points on the frame's outer edges are projected; the part in front of the near plane gives the
    box. A gate partly behind the camera keeps only its visible part.
    """
    pts = frame_edge_points(centre, yaw, course)
    uv, z = project(pts, eye, r_wc, cam)
    front = z > cam.near_m
    if front.sum() < 2:
        return None
    return _clip_box(uv[front], cam)


def sphere_box(centre: np.ndarray, radius_m: float, eye: np.ndarray, r_wc: np.ndarray,
               cam: CameraConfig) -> np.ndarray | None:
    """Pixel box of a sphere (its projected disc), clipped to the image, or None if unseen."""
    uv, z = project(centre[None], eye, r_wc, cam)
    if z[0] <= cam.near_m + radius_m:
        return None
    r_px = cam.focal_px * radius_m / np.sqrt(max(z[0] ** 2 - radius_m**2, 1e-12))
    return _clip_box(np.array([uv[0] - r_px, uv[0] + r_px]), cam)
