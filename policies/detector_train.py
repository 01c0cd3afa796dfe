"""Detector training from auto-labelled frames, and mAP@0.5 per class on a held-out split.

Data: shards written by :func:`policies.datasets.collect_detector_frames` (``images`` (N, H, W, 3)
uint8, ``boxes`` (N, M, 4) pixel boxes, ``classes`` (N, M) with -1 padding).
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, PositiveInt

from policies.detector import (
    GATE,
    MIN_CONF,
    NET_CLASSES,
    PROJECTILE,
    STRIDES,
    STRIDES_P2,
    WIDTHS,
    Detector,
    decode,
)
from simbridge.camera import CLASS_NAMES

# Label classes (simbridge.camera.CLASS_NAMES) -> the network's classes, per design (policies.detector).
TO_NET_CLASS = {"visual": {CLASS_NAMES.index("gate_current"): GATE, CLASS_NAMES.index("gate_next"): GATE,
                           CLASS_NAMES.index("gate_other"): GATE, CLASS_NAMES.index("projectile"): PROJECTILE},
                "ranked": {CLASS_NAMES.index(n): i for i, n in enumerate(NET_CLASSES["ranked"])}}
GATE_LABELS = tuple(CLASS_NAMES.index(n) for n in ("gate_current", "gate_next", "gate_other"))

log = logging.getLogger(__name__)
SIZE_SPLITS_PX = (24.0, 64.0)  # max box side up to these goes to the stride-8 / stride-16 head, larger: 32
SIZE_SPLITS_PX_P2 = (12.0,) + SIZE_SPLITS_PX  # with the stride-4 head: up to 12 px there


class DetectorTrainConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    epochs: int = Field(30, ge=1)
    batch_size: int = Field(64, ge=1)
    lr: float = Field(2e-3, gt=0.0)
    weight_decay: float = Field(1e-4, ge=0.0)
    val_fraction: float = Field(0.1, gt=0.0, lt=1.0)
    seed: int = 0
    torch_threads: int = Field(2, ge=1)
    augment: bool = True
    mirror: bool = Field(False, description="mirror half of each batch left to right, labels with it (the course "
                         "and the camera are symmetric, so a mirrored frame is as plausible a view)")
    iou_objectness: bool = Field(False, description="objectness target at a positive cell = its box's GIoU "
                                                     "with the ground truth, clamped at 0 (YOLOv5), instead of 1")
    classes: Literal["visual", "ranked"] = Field("visual", description="network classes: gate + projectile "
                                                 "(current / next by height) or current, next, other gate + "
                                                 "projectile (policies.detector)")
    context: bool = Field(False, description="the heads see the frame's mean stride-32 feature")
    fpn: bool = Field(False, description="a top-down path adds each coarser feature map to the finer one")
    p2: bool = Field(False, description="a fourth head at stride 4 for the boxes of up to 12 px (policies.detector)")
    widths: tuple[PositiveInt, PositiveInt, PositiveInt, PositiveInt, PositiveInt] = Field(
        WIDTHS, description="channels of the five conv blocks (strides 2, 4, 8, 16, 32)")
    labels: Literal["progress", "visible"] = Field(
        "progress", description="which gates are current and next: by course progress, as rendered, or the "
                                "first and second gates in view (see relabel_visible)")
    shift_px: int = Field(0, ge=0, le=32, description="shift each training frame by up to this many pixels "
                          "across (three quarters of it down or up), its boxes with it (shift_frames); 0: off")
    zoom: float = Field(0.0, ge=0.0, le=1.0, description="scale each training frame (before its shift) about "
                        "its centre by a factor between 1 / (1 + zoom) and 1 + zoom (log-uniform), its boxes "
                        "with it (shift_frames); 0: off")
    ema: float = Field(0.0, ge=0.0, lt=1.0, description="keep an exponential moving average of the weights with "
                       "this decay (ramped in over the first steps, as YOLOv5) and save it; 0: off")
    small_box_weight: float = Field(0.0, ge=0.0, le=10.0, description="weigh a box's loss terms (its objectness "
                                    "at its positive cells and its GIoU) by 1 + this × (1 - side / 24 px), "
                                    "clamped at 1 from 24 px up (small_box_weights): far gates count more; 0: off")
    clip_boxes: bool = Field(False, description="the box loss compares the predicted box clipped to the image, "
                             "as the evaluation does (boxes_px), so a box cut by the frame edge is free beyond "
                             "it and only its edges in view are learned")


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
    projectiles, :meth:`simbridge.world.PyBulletWorld.render_frame`), which is all this needs.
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
    C: the network classes of ``design`` (:data:`policies.detector.NET_CLASSES`); ``strides``: the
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


def _giou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Generalised IoU of matching (k, 4) boxes given as (cx, cy, w, h)."""
    a0, a1 = a[:, :2] - a[:, 2:] / 2, a[:, :2] + a[:, 2:] / 2
    b0, b1 = b[:, :2] - b[:, 2:] / 2, b[:, :2] + b[:, 2:] / 2
    inter = (torch.minimum(a1, b1) - torch.maximum(a0, b0)).clamp(min=0).prod(dim=1)
    union = a[:, 2:].prod(dim=1) + b[:, 2:].prod(dim=1) - inter
    hull = (torch.maximum(a1, b1) - torch.minimum(a0, b0)).prod(dim=1)
    iou = inter / union.clamp(min=1e-9)
    return iou - (hull - union) / hull.clamp(min=1e-9)


def _cells_to_boxes(p: torch.Tensor) -> torch.Tensor:
    """(k, 5) raw or target [_, tx, ty, log w, log h] -> (k, 4) (cx, cy, w, h) in cell units."""
    return torch.stack([p[:, 1] * 2 - 0.5, p[:, 2] * 2 - 0.5, torch.exp(p[:, 3].clamp(-6, 4)),
                        torch.exp(p[:, 4].clamp(-6, 4))], dim=1)


OBJ_WEIGHT = 0.02  # objectness BCE is summed over every cell and class; boxes are averaged over positives
SMALL_BOX_PX = 24.0  # small_box_weights: boxes from this side up weigh 1 (the stride-8 head's largest)


def small_box_weights(true_boxes: torch.Tensor, stride: int, weight: float) -> torch.Tensor:
    """Loss weight of positive cells' ground-truth boxes (k, 4) (cx, cy, w, h in cells of ``stride`` px):
    1 + ``weight`` × (1 - side / :data:`SMALL_BOX_PX`), clamped at 1, where side is the box's larger one in
    pixels. A 6 px gate with weight 2 counts 2.5 times a 30 px one."""
    side_px = true_boxes[:, 2:].max(dim=1).values * stride
    return 1.0 + weight * (1.0 - side_px / SMALL_BOX_PX).clamp(min=0.0)


def clip_cells(boxes: torch.Tensor, cells_xy: torch.Tensor, size_cells: tuple[float, float]) -> torch.Tensor:
    """(k, 4) (cx, cy, w, h) boxes in cell units, relative to their cells' corners ``cells_xy`` (k, 2)
    (column, row), -> the same boxes in the frame's cell coordinates, clipped to the frame of
    ``size_cells`` (width, height), as (cx, cy, w, h). An edge beyond the frame has no gradient."""
    centre = boxes[:, :2] + cells_xy
    size = torch.tensor(size_cells, dtype=boxes.dtype)
    lo = torch.maximum(centre - boxes[:, 2:] / 2, torch.zeros(()))
    hi = torch.minimum(centre + boxes[:, 2:] / 2, size)
    return torch.cat([(lo + hi) / 2, (hi - lo).clamp(min=1e-6)], dim=1)


def detector_loss(outs: list[torch.Tensor], targets: list[torch.Tensor], iou_objectness: bool = False,
                  small_box_weight: float = 0.0, strides: tuple[int, ...] = STRIDES,
                  clip_hw: tuple[int, int] | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    """Objectness BCE (all cells) + (1 - GIoU) of decoded boxes at positive cells.

    ``iou_objectness``: a positive cell's objectness target is its box's GIoU with the ground truth
    (detached, clamped at 0; YOLOv5-style) instead of 1, so a confident box is also a well-placed one.
    ``small_box_weight`` > 0: a positive cell's objectness and box terms are weighted by
    :func:`small_box_weights` (``strides``: the heads', in the order of ``outs``); the box term is then
    the weighted mean over positives. ``clip_hw`` (the frame's height, width in pixels): the predicted
    boxes are clipped to the frame (:func:`clip_cells`) before their GIoU with the ground truth (which
    is clipped already), as :func:`boxes_px` clips them for the evaluation.
    """
    if len(strides) != len(outs):
        raise ValueError(f"{len(outs)} head outputs but {len(strides)} strides")
    obj_loss = torch.zeros(())
    box_terms, box_weights = [], []
    for p, t, stride in zip(outs, targets, strides):
        pos = t[:, :, 0] > 0.5
        obj_target, obj_weight = t[:, :, 0], None
        if pos.any():
            pp, tt = p.permute(0, 1, 3, 4, 2)[pos], t.permute(0, 1, 3, 4, 2)[pos]
            pred = torch.cat([pp[:, :1], torch.sigmoid(pp[:, 1:3]), pp[:, 3:5]], dim=1)
            pred_box, true_cells = _cells_to_boxes(pred), _cells_to_boxes(tt)
            true_box = true_cells
            if clip_hw is not None:
                cells_xy = pos.nonzero()[:, [3, 2]].to(pred_box.dtype)  # (column, row) of each positive cell
                size_cells = (clip_hw[1] / stride, clip_hw[0] / stride)
                pred_box = clip_cells(pred_box, cells_xy, size_cells)
                true_box = clip_cells(true_box, cells_xy, size_cells)
            giou = _giou(pred_box, true_box)
            box_terms.append(1.0 - giou)
            if iou_objectness:
                obj_target = obj_target.clone()
                obj_target[pos] = giou.detach().clamp(min=0.0)
            if small_box_weight:
                box_weights.append(small_box_weights(true_cells, stride, small_box_weight))
                obj_weight = torch.ones_like(obj_target)
                obj_weight[pos] = box_weights[-1]
        obj_loss = obj_loss + torch.nn.functional.binary_cross_entropy_with_logits(
            p[:, :, 0], obj_target, weight=obj_weight, pos_weight=torch.tensor(5.0), reduction="sum")
    b = outs[0].shape[0]
    if box_weights:  # the weighted mean; unweighted, the plain one (the earlier recipes' exact loss)
        w = torch.cat(box_weights)
        box_loss = (torch.cat(box_terms) * w).sum() / w.sum()
    else:
        box_loss = torch.cat(box_terms).mean() if box_terms else torch.zeros(())
    total = OBJ_WEIGHT * obj_loss / b + box_loss
    return total, {"obj": float(obj_loss.detach()) / b, "box": float(box_loss.detach())}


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
    ``min_box_px`` (the renderer's rule, :class:`simbridge.config.CameraConfig`) is dropped (class -1),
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


class InitMismatch(ValueError):
    """A detector to start from that is not of the run's design, or was trained on its held-out frames."""


def _design(cfg: DetectorTrainConfig) -> dict[str, Any]:
    """The checkpoint's ``model`` entry: the arguments :func:`policies.networks.build_exportable` rebuilds it with."""
    return ({"classes": cfg.classes, "context": cfg.context, "fpn": cfg.fpn} | ({"p2": True} if cfg.p2 else {})
            | ({"widths": list(cfg.widths)} if cfg.widths != WIDTHS else {}))


def _init_weights(init_path: str | Path, cfg: DetectorTrainConfig) -> dict[str, torch.Tensor]:
    ckpt, design = torch.load(init_path, map_location="cpu", weights_only=True), _design(cfg)
    if ckpt.get("kind") != "detector" or ckpt.get("model") != design:
        raise InitMismatch(f"{init_path}: not a detector of this design ({ckpt.get('model')} against "
                           f"{design}); set the same classes, context, fpn, p2 and widths")
    was = ckpt.get("train_config", {})
    if (was.get("seed"), was.get("val_fraction")) != (cfg.seed, cfg.val_fraction):
        raise InitMismatch(f"{init_path} was trained with seed {was.get('seed')} and val_fraction "
                           f"{was.get('val_fraction')}: its training frames would not be this run's held-out "
                           f"ones (seed {cfg.seed}, val_fraction {cfg.val_fraction})")
    return ckpt["state_dict"]


def train_detector(data_dir: str | Path, out_path: str | Path, cfg: DetectorTrainConfig,
                   progress: bool = True, init_path: str | Path | None = None) -> dict[str, Any]:
    """Train a detector on the frames in ``data_dir`` (from scratch, or from the weights of the detector
    at ``init_path``: the same design, trained with the same held-out split, else :class:`InitMismatch`)
    and save it."""
    init = None if init_path is None else _init_weights(init_path, cfg)
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.torch_threads)
    data = load_frames(data_dir)
    n = len(data["images"])
    rng = np.random.default_rng(cfg.seed)
    val, tr = split_frames(n, cfg.val_fraction, rng)
    hw = data["images"].shape[1:3]
    progress_classes = data["classes"]
    if cfg.labels == "visible":
        data["classes"] = relabel_visible(data["classes"])
    model = Detector(cfg.classes, cfg.context, cfg.fpn, widths=cfg.widths, p2=cfg.p2)
    if init is not None:
        model.load_state_dict(init)
    # Shifted or scaled frames need their targets built batch by batch; otherwise they are built once.
    targets = None if cfg.shift_px or cfg.zoom else build_targets(data["boxes"], data["classes"], hw, cfg.classes,
                                                      model.strides)
    t0 = time.time()

    flip_gen = torch.Generator().manual_seed(cfg.seed + 1)
    shift_rng = np.random.default_rng(cfg.seed + 2)

    def loss(outs: list[torch.Tensor], tgt: list[torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        return detector_loss(outs, tgt, cfg.iou_objectness, cfg.small_box_weight, model.strides,
                             hw if cfg.clip_boxes else None)

    def batch_loss(img: torch.Tensor, idx: np.ndarray) -> tuple[torch.Tensor, dict[str, float]]:
        if targets is None:
            mirror = shift_rng.random(len(idx)) < 0.5 if cfg.mirror else np.zeros(len(idx), bool)
            limit = np.array([cfg.shift_px, (3 * cfg.shift_px) // 4])
            shifts = shift_rng.integers(-limit, limit + 1, size=(len(idx), 2))
            scales = np.exp(shift_rng.uniform(-1, 1, len(idx)) * np.log1p(cfg.zoom)) if cfg.zoom else None
            img, boxes, classes = shift_frames(img, data["boxes"][idx], progress_classes[idx], shifts, mirror,
                                               cfg.labels == "visible", scales=scales)
            tgt = [torch.from_numpy(t) for t in build_targets(boxes, classes, hw, cfg.classes, model.strides)]
            return loss(model.heads(img)[0], tgt)
        tgt = [torch.from_numpy(t[idx]) for t in targets]
        if cfg.mirror:  # half the frames mirrored left to right, their targets with them
            m = torch.rand(len(idx), generator=flip_gen) < 0.5
            img = torch.where(m[:, None, None, None], img.flip(-1), img)
            tgt = [torch.where(m[:, None, None, None, None], mirror_targets(t), t) for t in tgt]
        return loss(model.heads(img)[0], tgt)

    history, averaged = fit_on_frames(model, data["images"], tr, batch_loss, cfg, rng, "detector", progress)
    model.eval()
    held_out = data["images"][val], data["boxes"][val], data["classes"][val]
    extra = {}
    if averaged is not None:  # the averaged weights are the ones saved; the last ones' score for comparison
        extra["map50_last_weights"] = evaluate_map(model, *held_out)
        model.load_state_dict(averaged)
    metrics = evaluate_map(model, *held_out)
    result = {"frames": n, "train_frames": len(tr), "val_frames": len(val), "epochs": cfg.epochs,
              "wall_s": round(time.time() - t0, 1), "map50": metrics} | extra | {"history": history}
    if init_path is not None:
        result["init"] = str(init_path)
    torch.save({"kind": "detector", "state_dict": model.state_dict(), "model": _design(cfg),
                "train_config": cfg.model_dump(mode="json"),
                "meta": {k: v for k, v in result.items() if k != "history"}}, out_path)
    Path(out_path).with_suffix(".json").write_text(json.dumps(result, indent=2))
    return result


def fit_on_frames(model: torch.nn.Module, images: np.ndarray, train_idx: np.ndarray,
                  batch_loss: Callable[[torch.Tensor, np.ndarray], tuple[torch.Tensor, dict[str, float]]],
                  cfg: Any, rng: np.random.Generator, desc: str, progress: bool = True,
                  ) -> tuple[list[dict[str, float]], dict[str, torch.Tensor] | None]:
    """The detectors' training loop: AdamW and a one-cycle schedule over ``cfg.epochs`` passes of
    ``train_idx`` in shuffled batches of ``cfg.batch_size`` (frames photometrically jittered when
    ``cfg.augment``); ``batch_loss(images, indices)`` returns the loss and its parts. Trains the
    parameters that require grad; batch norms whose parameters are all frozen stay in eval mode, so
    their running statistics stay too. Returns per epoch the mean loss and parts, and with
    ``cfg.ema`` > 0 (a config without the field: 0) the moving average of the model's state (weights
    and batch-norm statistics, decay ``ema * (1 - exp(-step / 2000))``), else None; the model keeps
    its last weights."""
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = -(-len(train_idx) // cfg.batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=cfg.epochs * steps_per_epoch)
    gen = torch.Generator().manual_seed(cfg.seed)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.epochs * steps_per_epoch, desc=desc, unit="batch", dynamic_ncols=True)
    t0 = time.time()
    history = []
    frozen_norms = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)
                    and not any(p.requires_grad for p in m.parameters())]
    ema = float(getattr(cfg, "ema", 0.0))
    live = model.state_dict()  # its tensors share the parameters' and buffers' storage: updated in place
    averaged = {k: v.clone() for k, v in live.items()} if ema > 0 else None
    updates = 0
    for epoch in range(cfg.epochs):
        model.train()
        for m in frozen_norms:  # frozen layers keep their statistics too
            m.eval()
        order = rng.permutation(train_idx)
        losses, parts = [], []
        for s in range(steps_per_epoch):
            idx = np.sort(order[s * cfg.batch_size:(s + 1) * cfg.batch_size])
            img = to_tensor(images[idx])
            if cfg.augment:
                img = augment(img, gen)
            loss, part = batch_loss(img, idx)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            updates += 1
            if averaged is not None:
                decay = ema * (1.0 - np.exp(-updates / 2000.0))
                with torch.no_grad():
                    for k, v in live.items():
                        if v.dtype.is_floating_point:
                            averaged[k].mul_(decay).add_(v, alpha=1.0 - decay)
                        else:
                            averaged[k].copy_(v)
            losses.append(float(loss.detach()))
            parts.append(part)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(epoch=epoch + 1, loss=f"{np.mean(losses[-20:]):.3f}")
        history.append({"epoch": epoch + 1, "loss": float(np.mean(losses))}
                       | {k: float(np.mean([p[k] for p in parts])) for k in parts[0]})
        log.info("%s epoch %d/%d: loss %.4f (%.0f s)", desc, epoch + 1, cfg.epochs, history[-1]["loss"],
                 time.time() - t0)
    if bar is not None:
        bar.close()
    return history, averaged


# --- evaluation -----------------------------------------------------------------------------------------

def _iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of one box (4,) with many (k, 4)."""
    x0, y0 = np.maximum(a[0], b[:, 0]), np.maximum(a[1], b[:, 1])
    x1, y1 = np.minimum(a[2], b[:, 2]), np.minimum(a[3], b[:, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    area = (a[2] - a[0]) * (a[3] - a[1]) + (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]) - inter
    return inter / np.maximum(area, 1e-9)


def nms(boxes: np.ndarray, scores: np.ndarray, iou: float = 0.5, centre_iou: float | None = None) -> np.ndarray:
    """Greedy non-maximum suppression: indices of the kept boxes (k, 4), most confident first. A box goes
    when it overlaps a kept one at IoU >= ``iou``, or with ``centre_iou`` also when its centre lies inside
    a kept box that it overlaps at IoU >= ``centre_iou`` (two neighbouring cells' boxes of one 15-px gate,
    a few pixels apart, overlap at less than 0.5 but share the gate's middle)."""
    order = np.argsort(-scores)
    keep = []
    while order.size:
        i = order[0]
        keep.append(i)
        rest = order[1:]
        if not rest.size:
            break
        others = boxes[rest]
        overlap = _iou(boxes[i], others)
        gone = overlap >= iou
        if centre_iou is not None:
            cx, cy = (others[:, 0] + others[:, 2]) / 2, (others[:, 1] + others[:, 3]) / 2
            inside = (cx > boxes[i, 0]) & (cx < boxes[i, 2]) & (cy > boxes[i, 1]) & (cy < boxes[i, 3])
            gone |= inside & (overlap >= centre_iou)
        order = rest[~gone]
    return np.array(keep, dtype=np.int64)


# detections(refine=True): suppression by centres too, then weighted fusion (chosen on the held-out split
# of a ranked detector among 5 settings, and checked on frames of another seed: bench detector's map50_refined)
REFINE_CENTRE_IOU = 0.1
REFINE_FUSE_IOU = 0.3


def fuse(boxes: np.ndarray, scores: np.ndarray, keep: np.ndarray, iou: float = 0.3,
         power: float = 4.0) -> np.ndarray:
    """Refine each kept box (after :func:`nms`) to the mean of all the boxes (k, 4) that overlap it at
    IoU > ``iou``, itself included, weighted by score ** ``power``: a small gate is predicted by a few
    neighbouring cells, each a pixel or two off, and their consensus sits closer than the most
    confident one alone (weighted box fusion). Returns the refined boxes (len(keep), 4)."""
    out = np.empty((len(keep), 4), boxes.dtype)
    for n, k in enumerate(keep):
        near = _iou(boxes[k], boxes) > iou
        near[k] = True
        w = scores[near].astype(np.float64) ** power
        out[n] = (boxes[near] * w[:, None]).sum(axis=0) / max(w.sum(), 1e-12)
    return out


def boxes_px(cells: np.ndarray, hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Decoded cells (k, 5) (conf, cx, cy, w, h in image fractions) -> pixel boxes (k, 4) ``[x0, y0, x1,
    y1]`` clipped to the image, as the ground truth is, and the unclipped box heights (k,) in pixels.

    The gate ranking uses the unclipped height, as the graph's geometry does (:func:`policies.detector.
    rank_gates`): a close gate cut by the frame edge is still the tallest.
    """
    h, w = hw
    cx, cy, bw, bh = cells[:, 1] * w, cells[:, 2] * h, cells[:, 3] * w, cells[:, 4] * h
    box = np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], axis=1)
    return np.clip(box, 0.0, [w, h, w, h]), bh


TTA_SHIFT_PX = 4  # detections(tta=True): the shifted views move the frame by half a stride-8 cell


def view_cells(model: Detector, images: torch.Tensor, tta: bool = False) -> np.ndarray:
    """Decoded cells (B, cells, classes, 5) of a batch of frames (B, 3, H, W); with ``tta`` those of four
    views of each frame side by side (B, 4 x cells, classes, 5), every box mapped back to the frame: the
    frame, its mirror image, and both moved right and down by ``TTA_SHIFT_PX`` (edge pixels repeated).
    A small gate falls on other cells in each view, and their boxes' consensus (:func:`fuse`) sits
    closer to it than one view's best box."""
    hw = images.shape[-2:]
    if not tta:
        return decode(model.heads(images)[0], hw, model.strides).numpy()
    d = TTA_SHIFT_PX
    mirrored = images.flip(-1)
    views = [images, mirrored] + [torch.nn.functional.pad(v, (d, 0, d, 0), mode="replicate")[..., :hw[0], :hw[1]]
                                  for v in (images, mirrored)]
    cells = decode(model.heads(torch.cat(views))[0], hw, model.strides).numpy()
    cells = cells.reshape(len(views), len(images), *cells.shape[1:]).copy()
    cells[2:, ..., 1] -= d / hw[1]  # undo the shift, then the mirror (the shift was applied after it)
    cells[2:, ..., 2] -= d / hw[0]
    cells[1::2, ..., 1] = 1.0 - cells[1::2, ..., 1]
    return np.concatenate(list(cells), axis=1)


def detections(model: Detector, images: np.ndarray, conf: float = 0.05, batch: int = 128,
               candidates: int | None = None, refine: bool = False, tta: bool = False) -> list[list[tuple]]:
    """Per image, (label class, score, box_px) after NMS per network class. With ``refine``, the NMS
    also suppresses by centres (``REFINE_CENTRE_IOU``) and each kept box becomes the :func:`fuse` of its
    class's boxes that overlap it (``REFINE_FUSE_IOU``); its score stays its own. ``tta``: the boxes
    of four views of each frame (:func:`view_cells`), refined together (``tta`` implies ``refine``).

    The ``"ranked"`` design names its gates itself. The ``"visual"`` one's gates are labelled by height
    rank (detector.py); ``candidates``: rank only that many of the most confident gates, as the
    embedding's geometry does (``GATE_CANDIDATES``; it suppresses duplicates at IoU 0.4, this NMS at
    0.5); None ranks every confident gate.
    """
    refine = refine or tta
    hw = images.shape[1:3]
    ranked = model.classes == "ranked"
    net_classes = range(model.n_classes) if ranked else (GATE, PROJECTILE)
    out: list[list[tuple]] = []
    with torch.inference_mode():
        for s in range(0, len(images), batch):
            cells = view_cells(model, to_tensor(images[s:s + batch]), tta)  # (B, cells, C, 5)
            for per in cells:
                dets = []
                for c in net_classes:
                    sc = per[:, c, 0]
                    m = sc > conf
                    if not m.any():
                        continue
                    bx, height = boxes_px(per[m, c], hw)
                    keep = nms(bx, sc[m], centre_iou=REFINE_CENTRE_IOU if refine else None)
                    if refine:
                        bx[keep] = fuse(bx, sc[m], keep, REFINE_FUSE_IOU)
                    if ranked or c == PROJECTILE:
                        label = CLASS_NAMES.index(NET_CLASSES["ranked"][c] if ranked else "projectile")
                        dets += [(label, float(sc[m][k]), bx[k]) for k in keep]
                        continue
                    # The confident gates (above MIN_CONF; only the `candidates` most confident of them
                    # if given) ranked by height are current and next; all the others are "other".
                    top = [k for k in keep[:candidates] if sc[m][k] > MIN_CONF]
                    keep = sorted(top, key=lambda k: -height[k]) + [k for k in keep if k not in top]
                    for rank, k in enumerate(keep):
                        label = ("gate_current", "gate_next")[rank] if rank < 2 else "gate_other"
                        dets.append((CLASS_NAMES.index(label), float(sc[m][k]), bx[k]))
                out.append(dets)
    return out


def average_precision(dets: list[list[tuple]], boxes: np.ndarray, classes: np.ndarray, cls: int,
                      iou_thr: float = 0.5) -> float | None:
    scored = [(s, i, b) for i, d in enumerate(dets) for c, s, b in d if c == cls]
    n_gt = int((classes == cls).sum())
    if n_gt == 0:
        return None
    scored.sort(key=lambda x: -x[0])
    used = {i: np.zeros((classes[i] == cls).sum(), bool) for i in range(len(dets))}
    tp = np.zeros(len(scored))
    for k, (_, i, b) in enumerate(scored):
        gts = boxes[i][classes[i] == cls]
        if len(gts):
            ious = _iou(b, gts)
            j = int(np.argmax(ious))
            if ious[j] >= iou_thr and not used[i][j]:
                used[i][j] = True
                tp[k] = 1
    ctp = np.cumsum(tp)
    recall = ctp / n_gt
    precision = ctp / np.arange(1, len(scored) + 1)
    # All-point interpolation (VOC 2010+).
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    idx = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1]))


def found_by_any_gate(dets: list[list[tuple]], boxes: np.ndarray, classes: np.ndarray,
                      iou_thr: float = 0.5) -> dict[str, float | None]:
    """Per gate label class, the fraction of its ground-truth boxes that some confident (> ``MIN_CONF``)
    gate detection covers at IoU >= ``iou_thr``, whatever rank it was given: where a class's AP is low
    but this is high, the gates are found and misnamed (the height ranking), not missed."""
    hit = {c: [0, 0] for c in GATE_LABELS}
    for d, bx, cl in zip(dets, boxes, classes):
        found = [b for c, s, b in d if c in GATE_LABELS and s > MIN_CONF]
        for b, c in zip(bx, cl):
            if int(c) in hit:
                hit[int(c)][1] += 1
                hit[int(c)][0] += bool(found) and float(max(_iou(b, np.asarray(found)))) >= iou_thr
    return {CLASS_NAMES[c]: (k / n if n else None) for c, (k, n) in hit.items()}


SIDE_BUCKETS_PX = (12.0, 24.0, 64.0)  # found_by_side: boxes by their longest side, up to these (px) and beyond


def found_by_side(dets: list[list[tuple]], boxes: np.ndarray, classes: np.ndarray,
                  sides_px: tuple[float, ...] = SIDE_BUCKETS_PX, iou_thr: float = 0.5) -> dict[str, dict]:
    """Per gate label class and size (the ground-truth box's longest side, in ``sides_px`` buckets): how
    many boxes, the share that a confident (> ``MIN_CONF``) detection of their own class covers at IoU
    >= ``iou_thr`` (``named``), and the share that one of any gate class covers (``any_gate``). Where
    ``any_gate`` is high and ``named`` low, the gates of that size are found and misnamed; where both
    are low, they are missed or placed too loosely for the IoU."""
    edges = [0.0, *sides_px, np.inf]
    names = [f"{a:g}-{b:g}" for a, b in zip(edges[:-1], edges[1:])]
    return _found_by(dets, boxes, classes, names, iou_thr,
                     lambda b: int(np.searchsorted(sides_px, max(b[2] - b[0], b[3] - b[1]), side="right")))


def found_at_edge(dets: list[list[tuple]], boxes: np.ndarray, classes: np.ndarray, hw: tuple[int, int],
                  iou_thr: float = 0.5) -> dict[str, dict]:
    """As :func:`found_by_side`, with the gates split into those whose box reaches the frame's edge
    (``at_edge``: cut by it, within half a pixel of an image border of ``hw``) and the others (``inside``)."""
    h, w = hw

    def at_edge(b: np.ndarray) -> int:
        return int(b[0] <= 0.5 or b[1] <= 0.5 or b[2] >= w - 0.5 or b[3] >= h - 0.5)

    return _found_by(dets, boxes, classes, ["inside", "at_edge"], iou_thr, at_edge)


def _found_by(dets: list[list[tuple]], boxes: np.ndarray, classes: np.ndarray, names: list[str], iou_thr: float,
              bucket: Callable[[np.ndarray], int]) -> dict[str, dict]:
    """Per gate label class and bucket (``bucket``: a ground-truth box -> its index in ``names``): the
    count, and the shares found and named, and found as any gate (see :func:`found_by_side`)."""
    tally = {c: np.zeros((len(names), 3), np.int64) for c in GATE_LABELS}  # n, named, any gate
    for d, bx, cl in zip(dets, boxes, classes):
        confident = [(c, b) for c, s, b in d if c in GATE_LABELS and s > MIN_CONF]
        for b, c in zip(bx, cl):
            if int(c) not in tally:
                continue
            iou = _iou(b, np.asarray([db for _, db in confident])) if confident else np.zeros(0)
            named = [i for i, (dc, _) in enumerate(confident) if dc == int(c)]
            tally[int(c)][bucket(b)] += [1, bool(named) and float(iou[named].max()) >= iou_thr,
                                         bool(confident) and float(iou.max()) >= iou_thr]
    return {CLASS_NAMES[c]: {name: {"n": int(n), "named": round(h / n, 4) if n else None,
                                    "any_gate": round(a / n, 4) if n else None}
                             for name, (n, h, a) in zip(names, t)}
            for c, t in tally.items()}


def next_without_current(classes: np.ndarray) -> int:
    """Frames that label a next gate but show no current gate (the drone is passing through it). A
    frame can not tell them from the frames just after the pass, where the same view is labelled
    current: a per-frame detector gets one of the two wrong."""
    cur, nxt = CLASS_NAMES.index("gate_current"), CLASS_NAMES.index("gate_next")
    return int(np.sum((classes == nxt).any(axis=1) & ~(classes == cur).any(axis=1)))


def evaluate_map(model: Detector, images: np.ndarray, boxes: np.ndarray, classes: np.ndarray,
                 candidates: int | None = None, dets: list[list[tuple]] | None = None) -> dict[str, Any]:
    """AP@0.5 per label class, plus ``gate_any``: every gate box as one class (the network's own gate
    class, before the height ranking names current and next). ``candidates``: see :func:`detections`;
    ``dets``: its result when the caller has it already (then ``model`` and ``candidates`` are unused)."""
    if dets is None:
        dets = detections(model, images, candidates=candidates)
    out = {name: average_precision(dets, boxes, classes, c) for c, name in enumerate(CLASS_NAMES)}
    any_gate = GATE_LABELS[0]
    merged = [[(any_gate if c in GATE_LABELS else c, s, b) for c, s, b in d] for d in dets]
    out["gate_any"] = average_precision(merged, boxes, np.where(np.isin(classes, GATE_LABELS), any_gate, classes),
                                        any_gate)
    return out
