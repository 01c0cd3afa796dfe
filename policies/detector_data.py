"""Detector training data: auto-labelled frames, their labels as the network's targets, and augmentations.

Data: shards written by :func:`skydodge.policies.datasets.collect_detector_frames` (``images`` (N, H, W, 3)
uint8, ``boxes`` (N, M, 4) pixel boxes, ``classes`` (N, M) with -1 padding). Label classes are
:data:`skydodge.simbridge.camera.CLASS_NAMES`; the network's classes depend on its design
(:mod:`skydodge.policies.detector`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from skydodge.policies.detector import (
    GATE,
    NET_CLASSES,
    PROJECTILE,
    STRIDES,
    STRIDES_P2,
)
from skydodge.simbridge.camera import CLASS_NAMES

# Label classes (simbridge.camera.CLASS_NAMES) -> the network's classes, per design (policies.detector).
TO_NET_CLASS = {"visual": {CLASS_NAMES.index("gate_current"): GATE, CLASS_NAMES.index("gate_next"): GATE,
                           CLASS_NAMES.index("gate_other"): GATE, CLASS_NAMES.index("projectile"): PROJECTILE},
                "ranked": {CLASS_NAMES.index(n): i for i, n in enumerate(NET_CLASSES["ranked"])}}


GATE_LABELS = tuple(CLASS_NAMES.index(n) for n in ("gate_current", "gate_next", "gate_other"))


SIZE_SPLITS_PX = (24.0, 64.0)  # max box side up to these goes to the stride-8 / stride-16 head, larger: 32


SIZE_SPLITS_PX_P2 = (12.0,) + SIZE_SPLITS_PX  # with the stride-4 head: up to 12 px there


def load_frames(data_dir: str | Path) -> dict[str, np.ndarray]:
    shards = sorted(Path(data_dir).glob("frames_*.npz"))
    if not shards:
        raise FileNotFoundError(f"no frames_*.npz shards in {data_dir} (run `skydodge dataset detector`)")
    parts = [np.load(s) for s in shards]
    return {k: np.concatenate([p[k] for p in parts]) for k in ("images", "boxes", "classes")}


def relabel_visible(classes: np.ndarray) -> np.ndarray:
    """Gate labels by what is in view: the first gate of the course still ahead that shows in the frame
    is the current one, the second the next, the rest other (projectiles keep theirs).

    Rendered frames label by course progress, so while the drone passes through a gate (it is out of
    view) the gate after it is labelled next, and a frame later, once passed, the same view labels it
    current (:func:`next_without_current`). Boxes of a frame are stored in course order (gates before
    projectiles, :meth:`skydodge.simbridge.world.PyBulletWorld.render_frame`), which is all this needs.
    """
    out = classes.copy()
    for row in out:
        for rank, j in enumerate(np.flatnonzero(np.isin(row, GATE_LABELS))):
            row[j] = CLASS_NAMES.index(("gate_current", "gate_next")[rank] if rank < 2 else "gate_other")
    return out


def split_frames(n: int, val_fraction: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Held-out and training frame indices: the first ``val_fraction`` of a random permutation."""
    perm = rng.permutation(n)
    n_val = max(1, int(n * val_fraction))
    return perm[:n_val], perm[n_val:]


def build_targets(boxes: np.ndarray, classes: np.ndarray, hw: tuple[int, int],
                  design: str = "visual", strides: tuple[int, ...] = STRIDES) -> list[np.ndarray]:
    """Per scale (N, C, 5, h, w) targets: [objectness, tx, ty, log w, log h] (tx/ty in sigmoid space);
    C: the network classes of ``design`` (:data:`skydodge.policies.detector.NET_CLASSES`); ``strides``: the
    detector's (with the stride-4 head, :data:`SIZE_SPLITS_PX_P2` assigns the boxes)."""
    if strides not in (STRIDES, STRIDES_P2):
        raise ValueError(f"strides must be {STRIDES} or {STRIDES_P2}, got {strides}")
    splits = SIZE_SPLITS_PX_P2 if strides == STRIDES_P2 else SIZE_SPLITS_PX
    to_net = TO_NET_CLASS[design]
    n = boxes.shape[0]
    out = []
    for stride in strides:
        gh, gw = -(-hw[0] // stride), -(-hw[1] // stride)
        out.append(np.zeros((n, len(NET_CLASSES[design]), 5, gh, gw), np.float32))
    for i in range(n):
        for b, label in zip(boxes[i], classes[i]):
            if label < 0:
                continue
            c = to_net[int(label)]
            x0, y0, x1, y1 = b
            w, h = max(x1 - x0, 1.0), max(y1 - y0, 1.0)
            cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
            s = int(np.searchsorted(splits, max(w, h)))
            stride, t = strides[s], out[s]
            gh, gw = t.shape[3], t.shape[4]
            gx, gy = cx / stride, cy / stride
            j, k = min(int(gx), gw - 1), min(int(gy), gh - 1)
            cells = [(j, k)]
            cells.append((j - 1 if gx - j < 0.5 else j + 1, k))
            cells.append((j, k - 1 if gy - k < 0.5 else k + 1))
            for cj, ck in cells:
                if 0 <= cj < gw and 0 <= ck < gh:
                    tx, ty = gx - cj, gy - ck  # in [-0.5, 1.5]
                    t[i, c, :, ck, cj] = [1.0, (tx + 0.5) / 2, (ty + 0.5) / 2, np.log(w / stride), np.log(h / stride)]
    return out


def augment(img: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Photometric jitter only (geometry must stay: boxes encode where things are)."""
    b = img.shape[0]
    gain = 1.0 + 0.25 * (torch.rand(b, 1, 1, 1, generator=gen) - 0.5)
    bias = 0.1 * (torch.rand(b, 3, 1, 1, generator=gen) - 0.5)
    noise = 0.02 * torch.randn(img.shape, generator=gen)
    return (img * gain + bias + noise).clamp(0.0, 1.0)


def mirror_targets(targets: torch.Tensor) -> torch.Tensor:
    """The targets (N, C, 5, h, w) of :func:`build_targets` for the frames mirrored left to right: the
    cells' columns reversed and, at the positive cells, the x offset mirrored within its cell (its
    sigmoid-space value e -> 1 - e); width and height stay."""
    out = targets.flip(-1).clone()
    pos = out[:, :, 0] > 0
    out[:, :, 1] = torch.where(pos, 1.0 - out[:, :, 1], out[:, :, 1])
    return out


def shift_frames(img: torch.Tensor, boxes: np.ndarray, classes: np.ndarray, shifts_px: np.ndarray,
                 mirror: np.ndarray, visible: bool, min_box_px: float = 2.0, scales: np.ndarray | None = None,
                 ) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
    """Frames (B, 3, H, W) mirrored left to right where ``mirror`` (B,) and moved by ``shifts_px``
    (B, 2) integer (dx, dy) pixels, the uncovered border filled with its edge pixels; their boxes
    (B, M, 4) moved with them and cut at the image border (a box touching the border that the shift
    uncovers reaches it still, over its repeated edge pixels). A box left narrower or shorter than
    ``min_box_px`` (the renderer's rule, :class:`skydodge.simbridge.config.CameraConfig`) is dropped (class -1),
    and with ``visible`` the gates are named again in view order (:func:`relabel_visible`), since a gate
    shifted out of view is no longer the first one in it. ``classes`` are by course progress.

    ``scales`` (B,), if given: each frame is also scaled by its factor about the image centre before
    the shift (a factor above 1 zooms in), resampled bilinearly with the same edge fill; a point at
    ``x`` px goes to ``(x - W/2) · scale + W/2 + dx``. Without it the frames are moved by whole pixels
    only, exactly (no resampling)."""
    h, w = img.shape[-2:]
    pad = int(np.abs(shifts_px).max(initial=0))
    img = torch.where(torch.from_numpy(mirror)[:, None, None, None], img.flip(-1), img)
    s = np.ones(len(img)) if scales is None else np.asarray(scales, np.float64)
    if scales is not None:
        # affine_grid maps each output pixel to the input (coordinates in [-1, 1], pixel centres).
        theta = np.zeros((len(img), 2, 3))
        theta[:, 0, 0] = theta[:, 1, 1] = 1.0 / s
        theta[:, 0, 2] = -2.0 * shifts_px[:, 0] / (w * s)
        theta[:, 1, 2] = -2.0 * shifts_px[:, 1] / (h * s)
        grid = torch.nn.functional.affine_grid(torch.from_numpy(theta).to(img.dtype), list(img.shape),
                                               align_corners=False)
        img = torch.nn.functional.grid_sample(img, grid, mode="bilinear", padding_mode="border",
                                              align_corners=False)
    elif pad:
        padded = torch.nn.functional.pad(img, (pad, pad, pad, pad), mode="replicate")
        img = torch.stack([padded[i, :, pad - dy:pad - dy + h, pad - dx:pad - dx + w]
                           for i, (dx, dy) in enumerate(shifts_px.astype(int))])
    boxes = boxes.copy()
    boxes[mirror] = np.stack([w - boxes[mirror][..., 2], boxes[mirror][..., 1], w - boxes[mirror][..., 0],
                              boxes[mirror][..., 3]], axis=-1)
    # A box at the border the shift uncovers stays at it: the fill repeats its edge pixels there.
    at = [boxes[..., 0] <= 0, boxes[..., 1] <= 0, boxes[..., 2] >= w, boxes[..., 3] >= h]
    centre, offset = np.array([w, h, w, h]) / 2.0, np.concatenate([shifts_px, shifts_px], axis=1)
    boxes = ((boxes - centre) * s[:, None, None] + centre + offset[:, None, :]).astype(boxes.dtype)
    # where the image's own edges land: inside the frame, the border beyond them is edge fill
    edges = (np.array([0.0, 0.0, w, h]) - centre) * s[:, None] + centre + offset
    grow = [edges[:, 0] > 0, edges[:, 1] > 0, edges[:, 2] < w, edges[:, 3] < h]
    for k, (edge, uncovered) in enumerate(zip(at, grow)):
        boxes[..., k] = np.where(edge & uncovered[:, None], (0, 0, w, h)[k], boxes[..., k])
    boxes[..., 0::2] = boxes[..., 0::2].clip(0, w)
    boxes[..., 1::2] = boxes[..., 1::2].clip(0, h)
    gone = (boxes[..., 2] - boxes[..., 0] < min_box_px) | (boxes[..., 3] - boxes[..., 1] < min_box_px)
    classes = np.where(gone, -1, classes)
    return img, boxes, relabel_visible(classes) if visible else classes


def to_tensor(images: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(images).permute(0, 3, 1, 2).float().div_(255.0)
