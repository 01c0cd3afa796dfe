"""Detector evaluation: boxes from the network's cells, NMS and refinement, mAP@0.5 per class, and diagnostics.

:func:`evaluate_map` scores a detector on labelled frames (the held-out split of its training frames,
or another set); the ``found_*`` diagnostics say which gates it finds whatever their name, by size
and whether the frame's edge cuts them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from skydodge.policies.detector import (
    GATE,
    MIN_CONF,
    NET_CLASSES,
    PROJECTILE,
    Detector,
    decode,
)
from skydodge.policies.detector_data import GATE_LABELS, to_tensor
from skydodge.simbridge.camera import CLASS_NAMES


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

    The gate ranking uses the unclipped height, as the graph's geometry does (:func:`skydodge.policies.detector.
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
