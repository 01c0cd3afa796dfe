"""A compact one-stage (YOLO-style, anchor-free) detector and the 128-d embedding the vision policies see.

Torch only (no simbridge import): the companion's torch runtime builds it from its state dict.

Network: 5 stride-2 conv blocks (16, 32, 48, 64, 96 channels, ``widths``; the last with a second 3×3 conv)
take a 120×160 RGB frame to feature maps at strides 8 (15×20), 16 (8×10) and 32 (4×5). Each scale
has a head: 1×1 conv to ``HIDDEN`` channels, ReLU, 1×1 conv to 2 (or 4, below) classes ×
(objectness, cx, cy, log w, log h). Targets: each ground-truth box is assigned to the scale that fits its size (up to 24
px: stride 8, up to 64 px: stride 16, larger: stride 32) and to the cell holding its centre (and the
neighbouring cells its centre is near), YOLOv5-style. A gate is hollow: the centre of a close gate's
box is sky or ground, so the coarsest scale needs a receptive field (~150 px) that spans the frame.

Classes, two designs (``Detector(classes=...)``):

- ``"visual"`` (the shipped detector): the network sees two visual classes, *gate* and *projectile*;
  which gate is the current one and which the next is assigned after detection: gates are square
  and upright, their box height shrinks with distance, so the tallest detected gate is the current
  one and the second tallest the next (the others are "other"). Its weak spot (``skydodge bench
  detector``'s diagnostics): partial boxes of the current gate outrank the next gate, which is found
  but misnamed.
- ``"ranked"``: the network names the gates itself, four classes (current, next, other gate,
  projectile). With ``context=True`` every cell's head also sees the frame's mean stride-32 feature
  (a linear map of it added before the hidden ReLU), so a cell can tell whether a bigger gate is
  in view, which a receptive field of a few dozen pixels can not. With ``fpn=True`` the stride-16 and
  stride-8 maps also get the coarser map above them (a 1×1 conv, nearest upsampling, added: a
  feature pyramid's top-down path), so the small, far gates' cells see what surrounds them. With
  ``p2=True`` a fourth head works at stride 4 (30×40 cells, on the second block's map, which the
  top-down path reaches too with ``fpn``) for the boxes of up to 12 px: far gates and projectiles.

Either way the output classes are gate_current, gate_next, projectile, gate_other
(:data:`skydodge.simbridge.camera.CLASS_NAMES`).

An embedding branch (``embed_classes="visual"``): a second set of heads at strides 8, 16 and 32 on the
same feature maps (a 3×3 or 1×1 conv block, ``embed_kernel``, then the usual hidden and prediction
convs, with the classes ``embed_classes`` names), which makes the embedding while the first heads make
the boxes. A detector that names its gates well (``"ranked"``) can so carry another detector's
embedding, which policies were trained on: :mod:`skydodge.policies.detector_distill` trains only the branch to
reproduce it.

Embedding (128 values, what a student or the DDM sees instead of the privileged vector):

- 108 = the stride-16 head's hidden feature maps (27 channels) average-pooled to a 2×2 grid, L2-normalised
  (the paper's "pooled detection-head feature maps, L2-normalised");
- 20 = decoded geometry, our addition: ``(confidence, cx, cy, w, h)`` in image fractions of the
  current gate, the next gate and the two most confident projectiles (distinct detections by IoU
  suppression; zeros when absent). Pooled features alone blur *where* the gate is, which is what
  the policy needs most.
"""

from __future__ import annotations

from typing import Any

import torch
from skydodge.skywire.contract import IMAGE_HW
from torch import nn

GATE, PROJECTILE = 0, 1
# Network classes of each design; the "ranked" one names the gates (label names, simbridge.camera).
NET_CLASSES = {"visual": ("gate", "projectile"),
               "ranked": ("gate_current", "gate_next", "gate_other", "projectile")}
WIDTHS = (16, 32, 48, 64, 96)  # channels of the five conv blocks (the trained detector's, detector-source)
HIDDEN = 27
STRIDES = (8, 16, 32)
STRIDES_P2 = (4,) + STRIDES  # with the stride-4 head (Detector(p2=True))


def feature_hw(stride: int) -> tuple[int, int]:
    """The (h, w) of a head's map at ``stride`` on the 120×160 frame: (30, 40) at 4 ... (4, 5) at 32."""
    return -(-IMAGE_HW[0] // stride), -(-IMAGE_HW[1] // stride)


LOG_SIZE_MAX = 2.5  # box side <= e^2.5 strides: 2.4 frame widths at stride 32; keeps outputs O(1)
TIE_BREAK = 1e-6
EMBED_POOL = (2, 2)  # must divide the stride-16 map (8 x 10) for ONNX export
GEOMETRY_DIM = 20
GATE_CANDIDATES = 3  # distinct gate detections considered for current / next
MIN_CONF = 0.25  # below this a geometry slot reads as absent (zeros)
SUPPRESS_IOU = 0.4
PROJECTILE_SLOTS = 2  # projectiles in the geometry; at most GATE_CANDIDATES (one loop serves both)


def _conv(cin: int, cout: int, stride: int, kernel: int = 3) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, kernel, stride, kernel // 2, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class Detector(nn.Module):
    """image (B, 3, 120, 160) in [0, 1] -> (per-cell boxes (B, cells, classes, 5), embedding (B, 128)).

    ``classes``: ``"visual"`` (gate, projectile; current and next by height) or ``"ranked"`` (the
    network names current, next and other gates); ``context``: the heads see the frame's mean feature;
    ``fpn``: a top-down path brings each coarser map to the finer one below it; ``p2``: a fourth head
    at stride 4 (``strides``: the heads' strides, finest first); ``embed_classes``: the classes of an
    embedding branch (module docstring), None for none (the boxes' heads make the embedding);
    ``embed_kernel``: the size of its first conv (3, or 1 for a per-cell map, a third of the cost).
    """

    def __init__(self, classes: str = "visual", context: bool = False, fpn: bool = False,
                 widths: tuple[int, ...] = WIDTHS, p2: bool = False, embed_classes: str | None = None,
                 embed_kernel: int = 3) -> None:
        super().__init__()
        for name in (classes, embed_classes or classes):
            if name not in NET_CLASSES:
                raise ValueError(f"classes and embed_classes must be one of {tuple(NET_CLASSES)}, got {name!r}")
        if embed_kernel not in (1, 3):
            raise ValueError(f"embed_kernel must be 1 or 3, got {embed_kernel}")
        widths = tuple(int(w) for w in widths)
        if len(widths) != len(WIDTHS) or min(widths) < 1:
            raise ValueError(f"widths: {len(WIDTHS)} positive channel counts, one per conv block, got {widths}")
        self.classes, self.context, self.fpn, self.widths, self.p2 = classes, context, fpn, widths, p2
        self.strides = STRIDES_P2 if p2 else STRIDES
        self.embeds_as: str | None = None  # distilled: the fingerprint of the detector whose embedding it makes
        self.n_classes = len(NET_CLASSES[classes])
        w1, w2, w8, w16, w32 = widths
        self.c1 = _conv(3, w1, 2)
        self.c2 = _conv(w1, w2, 2)
        self.c3 = _conv(w2, w8, 2)  # stride 8
        self.c4 = _conv(w8, w16, 2)  # stride 16
        self.c5 = nn.Sequential(_conv(w16, w32, 2), _conv(w32, w32, 1))  # stride 32
        self.hidden = nn.ModuleList([nn.Sequential(nn.Conv2d(c, HIDDEN, 1), nn.ReLU(inplace=True))
                                     for c in ((w2,) if p2 else ()) + (w8, w16, w32)])
        self.ctx = nn.ModuleList([nn.Linear(w32, HIDDEN) for _ in self.strides]) if context else None
        top_down = [nn.Conv2d(w32, w16, 1), nn.Conv2d(w16, w8, 1)] + ([nn.Conv2d(w8, w2, 1)] if p2 else [])
        self.top_down = nn.ModuleList(top_down) if fpn else None
        self.pred = nn.ModuleList([nn.Conv2d(HIDDEN, self.n_classes * 5, 1) for _ in self.strides])
        self.embed_scale = self.strides.index(16)  # the head whose hidden maps the embedding pools
        self.embed_classes, self.embed_kernel = embed_classes, embed_kernel
        self.embed_strides = STRIDES if embed_classes else self.strides  # those of the embedding's heads
        self.embed_hidden = self.embed_pred = None
        if embed_classes is not None:
            self.embed_hidden = nn.ModuleList([
                nn.Sequential(_conv(c, c, 1, embed_kernel), nn.Conv2d(c, HIDDEN, 1), nn.ReLU(inplace=True))
                for c in (w8, w16, w32)])
            self.embed_pred = nn.ModuleList([nn.Conv2d(HIDDEN, len(NET_CLASSES[embed_classes]) * 5, 1)
                                             for _ in STRIDES])
        # A fixed pooling window (the stride-16 map is 8 x 10): the same sums as an adaptive pool, and
        # its export does not need the map's size (which a top-down path's resize leaves unknown).
        self.pool = nn.AvgPool2d(tuple(n // p for n, p in zip(feature_hw(16), EMBED_POOL)))

    def features(self, image: torch.Tensor) -> tuple[list[torch.Tensor], torch.Tensor | None]:
        """The maps the heads read, finest first (one per stride of ``strides``), and the frame's mean
        stride-32 feature (None without ``context``)."""
        f4 = self.c2(self.c1(image))
        f8 = self.c3(f4)
        f16 = self.c4(f8)
        f32 = self.c5(f16)
        if self.top_down is not None:
            f16 = f16 + nn.functional.interpolate(self.top_down[0](f32), size=feature_hw(16), mode="nearest")
            f8 = f8 + nn.functional.interpolate(self.top_down[1](f16), size=feature_hw(8), mode="nearest")
            if self.p2:
                f4 = f4 + nn.functional.interpolate(self.top_down[2](f8), size=feature_hw(4), mode="nearest")
        frame = f32.mean(dim=(2, 3)) if self.ctx is not None else None
        return ([f4] if self.p2 else []) + [f8, f16, f32], frame

    @staticmethod
    def _predict(preds: nn.ModuleList, hidden: list[torch.Tensor]) -> tuple[list[torch.Tensor], list]:
        """Each scale's raw predictions (B, classes, 5, h, w) from its hidden maps, and the hidden maps."""
        outs = [pred(h) for pred, h in zip(preds, hidden)]
        return [p.reshape(p.shape[0], -1, 5, p.shape[2], p.shape[3]) for p in outs], hidden

    def _heads(self, feats: list[torch.Tensor], frame: torch.Tensor | None) -> tuple[list[torch.Tensor], list]:
        hidden = []
        for i, f in enumerate(feats):
            conv, relu = self.hidden[i]
            pre = conv(f)
            if frame is not None:
                pre = pre + self.ctx[i](frame)[:, :, None, None]
            hidden.append(relu(pre))
        return self._predict(self.pred, hidden)

    def _branch(self, feats: list[torch.Tensor]) -> tuple[list[torch.Tensor], list]:
        """The embedding branch's raw predictions and hidden maps on the stride-8, -16 and -32 maps."""
        return self._predict(self.embed_pred, [hid(f) for f, hid in zip(feats[-len(STRIDES):], self.embed_hidden)])

    def heads(self, image: torch.Tensor, all_hidden: bool = False) -> tuple[list[torch.Tensor], Any]:
        """Raw predictions per scale (B, classes, 5, h, w) and the stride-16 hidden maps, or with
        ``all_hidden`` the list of every scale's. The boxes' heads (for the embedding's:
        :meth:`embedding_heads`)."""
        outs, hidden = self._heads(*self.features(image))
        return outs, hidden if all_hidden else hidden[self.embed_scale]

    def embedding_heads(self, image: torch.Tensor, all_hidden: bool = False) -> tuple[list[torch.Tensor], Any]:
        """As :meth:`heads`, for the heads whose hidden maps and boxes make the embedding: the branch's
        (strides ``STRIDES``, classes ``embed_classes``) if it has one, else the same as :meth:`heads`."""
        if self.embed_hidden is None:
            return self.heads(image, all_hidden)
        outs, hidden = self._branch(self.features(image)[0])
        return outs, hidden if all_hidden else hidden[self.embed_strides.index(16)]

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        feats, frame = self.features(image)
        outs, hidden = self._heads(feats, frame)
        boxes = decode(outs, image.shape[-2:], self.strides)
        if self.embed_hidden is None:
            embed_boxes, hid16, classes = boxes, hidden[self.embed_scale], self.classes
        else:
            e_outs, e_hidden = self._branch(feats)
            embed_boxes = decode(e_outs, image.shape[-2:], self.embed_strides)
            hid16 = e_hidden[self.embed_strides.index(16)]
            classes = self.embed_classes
        pooled = torch.flatten(self.pool(hid16), 1)
        pooled = pooled / (pooled.norm(dim=1, keepdim=True) + 1e-6)
        return boxes, torch.cat([pooled, geometry(embed_boxes, classes)], dim=1)


class EmbeddingHeads(nn.Module):
    """A detector's embedding heads seen as a detector of their own (``classes``, ``n_classes``,
    ``strides`` and ``heads``): what :func:`skydodge.policies.detector_metrics.detections` reads to score the boxes
    the embedding's geometry is made of. The same as the detector itself where it has no branch."""

    def __init__(self, det: Detector) -> None:
        super().__init__()
        self.det = det
        self.classes = det.embed_classes or det.classes
        self.n_classes = len(NET_CLASSES[self.classes])
        self.strides = det.embed_strides

    def heads(self, image: torch.Tensor, all_hidden: bool = False) -> tuple[list[torch.Tensor], Any]:
        return self.det.embedding_heads(image, all_hidden)


def fingerprint(det: nn.Module) -> str:
    """Which embedding a detector makes, as a policy dataset or a model records it (a vision policy
    flies only the embedding it was trained on): a short hash of the detector's weights, or for a
    detector distilled to reproduce another one's embedding (``embeds_as``, set from its checkpoint
    by :func:`skydodge.policies.networks.build_exportable`) that one's."""
    if getattr(det, "embeds_as", None):
        return det.embeds_as
    return weights_hash(det)


def weights_hash(det: nn.Module) -> str:
    """A short hash of a module's weights (its state dict)."""
    import hashlib

    h = hashlib.sha256()
    for k, v in det.state_dict().items():
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def cell_grid(h: int, w: int, device: torch.device | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    ys = torch.arange(h, device=device, dtype=torch.float32).view(h, 1).expand(h, w)
    xs = torch.arange(w, device=device, dtype=torch.float32).view(1, w).expand(h, w)
    return xs, ys


def decode(outs: list[torch.Tensor], image_hw, strides: tuple[int, ...] = STRIDES) -> torch.Tensor:  # noqa: ANN001
    """Per-cell boxes of all scales, (B, cells, classes, 5) with (conf, cx, cy, w, h) in image fractions;
    ``strides``: the scales' (the detector's ``strides``; ``image_hw`` a torch.Size or a tuple).

    Cells run scale by scale (the finest first), row-major within a scale. All scales are decoded in one
    pass over their concatenated cells, so the exported graph holds one set of ops, not one per scale.
    """
    dev = outs[0].device
    grid, stride = [], []
    if len(outs) != len(strides):
        raise ValueError(f"{len(outs)} scales of predictions for {len(strides)} strides {strides}")
    for p, s in zip(outs, strides):
        xs, ys = cell_grid(p.shape[3], p.shape[4], dev)
        grid.append(torch.stack([xs.flatten(), ys.flatten()]))
        stride.append(torch.full((p.shape[3] * p.shape[4],), float(s), device=dev))
    grid_xy, stride_c = torch.cat(grid, dim=1), torch.cat(stride)  # (2, cells), (cells,)
    size_xy = torch.tensor([[float(image_hw[1])], [float(image_hw[0])]], device=dev)  # (2, 1): width, height
    raw = torch.cat([p.flatten(3) for p in outs], dim=3)  # (B, C, 5, cells)
    conf = torch.sigmoid(raw[:, :, 0:1])
    xy = (grid_xy + torch.sigmoid(raw[:, :, 1:3]) * 2.0 - 0.5) * stride_c / size_xy
    wh = torch.exp(raw[:, :, 3:5].clamp(-6.0, LOG_SIZE_MAX)) * stride_c / size_xy
    return torch.cat([conf, xy, wh], dim=2).permute(0, 3, 1, 2)


def distinct(cells: torch.Tensor, k: int) -> torch.Tensor:
    """Per group, the ``k`` most confident distinct boxes (greedy IoU suppression): cells (B, G, N, 5)
    -> (B, G, k, 5), absent ones zeroed. Groups (the classes) are suppressed independently, side by side.
    """
    # A saturated sigmoid gives exact ties (conf == 1.0 in float32), and torch and onnxruntime break
    # argmax ties differently; a tiny per-cell offset makes the first cell win in both.
    key = cells[..., 0] - torch.arange(cells.shape[-2], dtype=cells.dtype, device=cells.device) * TIE_BREAK
    half_w, half_h = cells[..., 3] / 2, cells[..., 4] / 2
    corners = torch.stack([cells[..., 1] - half_w, cells[..., 2] - half_h, cells[..., 1] + half_w,
                           cells[..., 2] + half_h, cells[..., 3] * cells[..., 4]], dim=-1)  # x0 y0 x1 y1 area
    found = []
    for _ in range(k):
        idx = torch.argmax(key, dim=-1, keepdim=True)  # (B, G, 1)
        at = idx.unsqueeze(-1).expand(-1, -1, -1, 5)
        sel_key = torch.gather(key, -1, idx)  # -1 once suppressed
        found.append(torch.gather(cells, -2, at) * (sel_key > MIN_CONF).float().unsqueeze(-1))
        sel = torch.gather(corners, -2, at)  # (B, G, 1, 5)
        lo, hi = torch.maximum(sel[..., :2], corners[..., :2]), torch.minimum(sel[..., 2:4], corners[..., 2:4])
        side = (hi - lo).clamp(min=0)
        inter = side[..., 0] * side[..., 1]
        iou = inter / (sel[..., 4] + corners[..., 4] - inter).clamp(min=1e-9)
        key = torch.where(iou > SUPPRESS_IOU, torch.full_like(key, -1.0), key)
    return torch.cat(found, dim=-2)


def rank_gates(gates: torch.Tensor) -> torch.Tensor:
    """Distinct gate boxes (B, k, 5) ordered tallest first (absent ones last)."""
    height = torch.where(gates[..., 0] > 0, gates[..., 4], -torch.ones_like(gates[..., 4]))
    order = torch.argsort(height, dim=1, descending=True)
    return torch.gather(gates, 1, order.unsqueeze(-1).expand(-1, -1, 5))


def geometry(boxes: torch.Tensor, classes: str = "visual") -> torch.Tensor:
    """(B, 20): current gate, next gate, two projectiles, each (conf, cx, cy, w, h).

    ``"visual"``: the tallest and second tallest of the ``GATE_CANDIDATES`` most confident distinct
    gates. One suppression loop serves both classes (projectiles keep their first two), which halves
    the ops in the exported graph. ``"ranked"``: the most confident box of each gate class.
    """
    b = boxes.shape[0]
    if classes == "ranked":
        both = distinct(boxes.transpose(1, 2), PROJECTILE_SLOTS)  # (B, 4, 2, 5)
        gates = both[:, :2, 0]  # current, next: the first two ranked classes
        proj = both[:, NET_CLASSES["ranked"].index("projectile")]
    else:
        both = distinct(boxes.transpose(1, 2), GATE_CANDIDATES)  # (B, 2, k, 5)
        gates = rank_gates(both[:, GATE])[:, :2]
        proj = both[:, PROJECTILE, :PROJECTILE_SLOTS]
    return torch.cat([gates.reshape(b, 10), proj.reshape(b, 10)], dim=1)
