"""A narrower detector distilled to make another one's embedding, so the vision policies trained on
that embedding fly it unchanged.

The student has the source's design (classes, context, top-down path) with fewer channels per conv
block (``widths``); the source's 1x1 prediction convs are copied into it and frozen, so what it
learns is the source's hidden head maps (the 27 channels each scale predicts from, and the stride-16
ones are the embedding's pooled part). Loss per batch, on the source's outputs for the same
(photometrically jittered) frames: the hidden maps' squared error weighted per cell by
``1 + 20 x`` the source's confidence there (cells that make boxes count most) and 4x at stride 16;
the objectness logits' squared error weighted by the source's confidence (clamped at 0.02); the
decoded confidences' squared error (x 50); and the boxes' absolute error weighted by the source's
confidence, decoded (image fractions) and per cell in its own stride's units (x 2; a few pixels off
is a large error for a small box, which image fractions hide). The checkpoint records
``embeds_as``, the source's fingerprint (:func:`skydodge.policies.detector.fingerprint`): the runtimes and
the training tools take it for the source's embedding. How closely it makes it is measured on held-out frames
(:func:`embedding_agreement`) and, what matters, by flying the policies on it (the detector card).

The student may instead be another trained detector with an embedding branch (:func:`branch_student`):
the same loss then trains only the branch, on that detector's frozen feature maps.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, PositiveInt
from skydodge.policies.detector import GEOMETRY_DIM, STRIDES, Detector, decode, fingerprint
from skydodge.policies.detector_data import load_frames, relabel_visible, split_frames, to_tensor
from skydodge.policies.detector_metrics import evaluate_map
from skydodge.policies.detector_train import fit_on_frames

SLOTS = ("gate_current", "gate_next", "projectile_1", "projectile_2")  # the geometry's (conf, cx, cy, w, h) slots


class DetectorDistillConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    widths: tuple[PositiveInt, PositiveInt, PositiveInt, PositiveInt, PositiveInt] = Field(
        (8, 16, 32, 48, 64), description="channels of the student's five conv blocks (the source: 16, 32, 48, 64, 96)")
    epochs: int = Field(24, ge=1)
    batch_size: int = Field(64, ge=1)
    lr: float = Field(3e-3, gt=0.0)
    weight_decay: float = Field(1e-5, ge=0.0)
    val_fraction: float = Field(0.1, gt=0.0, lt=1.0, description="held out; with the source's fraction and "
                                "seed, the same frames as the source held out on the same data")
    seed: int = 0
    torch_threads: int = Field(2, ge=1)
    augment: bool = True
    embed_kernel: Literal[1, 3] = Field(3, description="with --onto: the size of the embedding branch's first "
                                        "conv (policies.detector.Detector)")


def distill_loss(student: Detector, source: Detector, image: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
    """The loss of the module docstring for one batch, and its parts."""
    with torch.no_grad():
        t_raw, t_hid = source.heads(image, all_hidden=True)  # raw predictions, hidden maps per scale
        t_box = decode(t_raw, image.shape[-2:], source.strides)
    s_raw, s_hid = student.embedding_heads(image, all_hidden=True)
    s_box = decode(s_raw, image.shape[-2:], student.embed_strides)
    hidden = torch.zeros(())
    logits = torch.zeros(())
    cells = torch.zeros(())
    for i, (sh, th, sr, tr) in enumerate(zip(s_hid, t_hid, s_raw, t_raw)):
        t_conf = torch.sigmoid(tr[:, :, 0])  # (B, classes, h, w)
        cell_w = 1.0 + 20.0 * t_conf.amax(dim=1, keepdim=True)
        hidden = hidden + (4.0 if i == source.embed_scale else 1.0) * torch.mean(cell_w * (sh - th) ** 2)
        logits = logits + torch.mean(t_conf.clamp(min=0.02) * (sr[:, :, 0] - tr[:, :, 0]) ** 2)
        # Each cell's box in its own stride's units (offsets after the sigmoid, log sizes): a few pixels
        # off is a large error for a small box, which image-fraction errors hide.
        s_cell = torch.cat([torch.sigmoid(sr[:, :, 1:3]), sr[:, :, 3:5]], dim=2)
        t_cell = torch.cat([torch.sigmoid(tr[:, :, 1:3]), tr[:, :, 3:5]], dim=2)
        cells = cells + 2.0 * torch.sum(t_conf.unsqueeze(2) * (s_cell - t_cell).abs()) / t_conf.sum().clamp(min=1e-6)
    conf = 50.0 * torch.mean((s_box[..., 0] - t_box[..., 0]) ** 2)
    w = t_box[..., :1]
    boxes = (w * (s_box[..., 1:] - t_box[..., 1:]).abs()).sum() / w.sum().clamp(min=1e-6)
    total = hidden + logits + conf + boxes + cells
    parts = {"hidden": hidden, "logits": logits, "conf": conf, "boxes": boxes, "cells": cells}
    return total, {k: float(v.detach()) for k, v in parts.items()}


@torch.no_grad()
def embedding_agreement(source: Detector, student: Detector, images: np.ndarray, batch: int = 100) -> dict[str, Any]:
    """How closely ``student`` makes ``source``'s embedding on ``images`` (N, H, W, 3) uint8.

    ``pooled_cosine``: of the 108 pooled head features (mean, min); ``geometry_abs``: mean absolute
    difference of the 20 geometry values; ``slot_agreement``: per geometry slot, the share of frames
    where both say present or both absent (and ``all_slots``: all four agree); ``box_abs``: the mean
    absolute difference of (cx, cy, w, h) where both say present.
    """
    a, b = [], []
    for s in range(0, len(images), batch):
        img = to_tensor(images[s:s + batch])
        a.append(source(img)[1].numpy())
        b.append(student(img)[1].numpy())
    ea, eb = np.concatenate(a), np.concatenate(b)
    pooled = ea.shape[1] - GEOMETRY_DIM
    pa, pb = ea[:, :pooled], eb[:, :pooled]
    cos = (pa * pb).sum(1) / np.maximum(np.linalg.norm(pa, axis=1) * np.linalg.norm(pb, axis=1), 1e-12)
    ga, gb = ea[:, pooled:].reshape(-1, len(SLOTS), 5), eb[:, pooled:].reshape(-1, len(SLOTS), 5)
    present_a, present_b = ga[..., 0] > 0, gb[..., 0] > 0
    agree = present_a == present_b
    both = present_a & present_b
    return {"frames": int(len(images)),
            "pooled_cosine": {"mean": round(float(cos.mean()), 5), "min": round(float(cos.min()), 4)},
            "geometry_abs": round(float(np.abs(ga - gb).mean()), 4),
            "slot_agreement": {name: round(float(agree[:, i].mean()), 4) for i, name in enumerate(SLOTS)}
            | {"all_slots": round(float(agree.all(axis=1).mean()), 4)},
            "box_abs": round(float(np.abs(ga[..., 1:] - gb[..., 1:])[both].mean()), 4) if both.any() else None}


def branch_student(source: Detector, onto_blob: dict, embed_kernel: int = 3) -> tuple[Detector, dict]:
    """``onto_blob``'s detector (a checkpoint) with an embedding branch of ``source``'s classes whose
    prediction convs are ``source``'s: everything but the branch's hidden convs frozen, so its boxes stay
    exactly what they were. Returns it and its design (the checkpoint's ``model``)."""
    from skydodge.policies.networks import build_exportable

    if source.strides != STRIDES:
        raise ValueError(f"--onto: the source's heads must be at strides {STRIDES}, not {source.strides}")
    onto = build_exportable("detector", onto_blob)
    if onto.embed_classes is not None:
        raise ValueError("--onto: that detector has an embedding branch already")
    design = dict(onto_blob.get("model", {})) | {"embed_classes": source.classes, "embed_kernel": embed_kernel}
    student = Detector(**design)
    missing, unexpected = student.load_state_dict(onto.state_dict(), strict=False)
    if unexpected or any(not k.startswith("embed_") for k in missing):
        raise ValueError(f"--onto: weights that do not fit: missing {missing}, unexpected {unexpected}")
    student.embed_pred.load_state_dict(source.pred.state_dict())
    for name, p in student.named_parameters():
        p.requires_grad_(name.startswith("embed_hidden."))
    return student, design


def distill_detector(data_dir: str | Path, source_path: str | Path, out_path: str | Path, cfg: DetectorDistillConfig,
                     progress: bool = True, onto_path: str | Path | None = None) -> dict[str, Any]:
    """Train a ``cfg.widths`` student of the detector at ``source_path`` on the frames of ``data_dir``;
    writes the checkpoint and ``<out>.json`` (the report: agreement and mAP on the held-out frames).

    ``onto_path``: a trained detector instead: it keeps its weights and boxes (frozen) and gains an
    embedding branch (:func:`branch_student`) that learns to make the source's embedding from its
    feature maps (its first conv ``cfg.embed_kernel`` wide); ``cfg.widths`` is unused. Its mAP is
    then scored on its own labels."""
    from skydodge.policies.networks import build_exportable

    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.torch_threads)
    blob = torch.load(source_path, map_location="cpu", weights_only=True)
    source = build_exportable("detector", blob).eval()
    for p in source.parameters():
        p.requires_grad_(False)
    onto_blob = None if onto_path is None else torch.load(onto_path, map_location="cpu", weights_only=True)
    if onto_blob is None:
        student = Detector(source.classes, source.context, source.fpn, widths=cfg.widths, p2=source.p2)
        student.pred.load_state_dict(source.pred.state_dict())  # the same box read-out of the same hidden maps
        for p in student.pred.parameters():
            p.requires_grad_(False)
        design = {"classes": source.classes, "context": source.context, "fpn": source.fpn,
                  "widths": list(cfg.widths)} | ({"p2": True} if source.p2 else {})
    else:
        student, design = branch_student(source, onto_blob, cfg.embed_kernel)
    data = load_frames(data_dir)
    rng = np.random.default_rng(cfg.seed)
    val, tr = split_frames(len(data["images"]), cfg.val_fraction, rng)
    t0 = time.time()
    history, _ = fit_on_frames(student, data["images"], tr, lambda img, _: distill_loss(student, source, img), cfg,
                               rng, "detector distillation", progress)
    student.eval()
    # Labels as each detector was trained, this split: `skydodge bench detector` scores it on frames it
    # never trained on.
    source_cfg = dict(blob.get("train_config", {}))
    train_cfg = dict((onto_blob or blob).get("train_config", {})) | {"val_fraction": cfg.val_fraction,
                                                                      "seed": cfg.seed}

    def labels(c: dict) -> np.ndarray:
        return relabel_visible(data["classes"][val]) if c.get("labels") == "visible" else data["classes"][val]

    result = {"source": {"file": str(source_path), "fingerprint": fingerprint(source)}}
    result |= {"onto": str(onto_path)} if onto_path else {"widths": list(cfg.widths)}
    result |= {"frames": int(len(data["images"])), "train_frames": int(len(tr)), "val_frames": int(len(val)),
               "epochs": cfg.epochs, "wall_s": round(time.time() - t0, 1),
               "agreement": embedding_agreement(source, student, data["images"][val]),
               "map50": evaluate_map(student, data["images"][val], data["boxes"][val], labels(train_cfg)),
               "map50_source": evaluate_map(source, data["images"][val], data["boxes"][val], labels(source_cfg)),
               "history": history}
    torch.save({"kind": "detector", "state_dict": student.state_dict(), "model": design,
                "embeds_as": fingerprint(source), "train_config": train_cfg,
                "distill_config": cfg.model_dump(mode="json"),
                "meta": {k: v for k, v in result.items() if k != "history"}}, out_path)
    Path(out_path).with_suffix(".json").write_text(json.dumps(result, indent=2))
    return result
