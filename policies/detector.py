"""A compact one-stage (YOLO-style, anchor-free) detector and the 128-d embedding the vision policies see.

Torch only (no simbridge import): the companion's torch runtime builds it from its state dict.

Network: 4 stride-2 conv blocks (16, 32, 48, 64 channels) take a 120×160 RGB frame to feature maps
at strides 8 (15×20) and 16 (8×10). Each scale has a head: 1×1 conv to ``HIDDEN`` channels, ReLU,
1×1 conv to 3 classes × (objectness, cx, cy, log w, log h). Targets: each ground-truth box is
assigned to the scale that fits its size and to the cell holding its centre (and the neighbouring
cells its centre is near), YOLOv5-style.

Embedding (128 values, what a student or the DDM sees instead of the privileged vector):

- 108 = the stride-16 head's hidden feature maps average-pooled to a 2×3 grid, L2-normalised
  (the paper's "pooled detection-head feature maps, L2-normalised");
- 20 = decoded geometry, our addition: for the current gate, the next gate, and the two most
  confident projectiles, ``(confidence, cx, cy, w, h)`` of the best cell, in image fractions.
  Pooled features alone blur *where* the gate is, which is what the policy needs most.
"""

from __future__ import annotations

import torch
from torch import nn

N_CLASSES = 4  # gate_current, gate_next, projectile, gate_other (simbridge.camera.CLASS_NAMES)
HIDDEN = 18
STRIDES = (8, 16)
IMAGE_HW = (120, 160)
EMBED_POOL = (2, 3)
GEOMETRY_DIM = 20


def _conv(cin: int, cout: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class Detector(nn.Module):
    """image (B, 3, 120, 160) in [0, 1] -> (predictions per scale, embedding (B, 128))."""

    def __init__(self) -> None:
        super().__init__()
        self.c1 = _conv(3, 16, 2)
        self.c2 = _conv(16, 32, 2)
        self.c3 = _conv(32, 48, 2)  # stride 8
        self.c4 = _conv(48, 64, 2)  # stride 16
        self.hidden = nn.ModuleList([nn.Sequential(nn.Conv2d(c, HIDDEN, 1), nn.ReLU(inplace=True)) for c in (48, 64)])
        self.pred = nn.ModuleList([nn.Conv2d(HIDDEN, N_CLASSES * 5, 1) for _ in STRIDES])
        self.pool = nn.AdaptiveAvgPool2d(EMBED_POOL)

    def heads(self, image: torch.Tensor) -> tuple[list[torch.Tensor], torch.Tensor]:
        """Raw predictions per scale (B, 3, 5, h, w) and the stride-16 hidden maps."""
        f8 = self.c3(self.c2(self.c1(image)))
        f16 = self.c4(f8)
        outs, hid16 = [], None
        for i, f in enumerate((f8, f16)):
            h = self.hidden[i](f)
            p = self.pred[i](h)
            outs.append(p.reshape(p.shape[0], N_CLASSES, 5, p.shape[2], p.shape[3]))
            hid16 = h
        return outs, hid16

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        outs, hid16 = self.heads(image)
        boxes = decode(outs, image.shape[-2:])  # (B, cells, 3, 5): conf, cx, cy, w, h in image fractions
        pooled = torch.flatten(self.pool(hid16), 1)
        pooled = pooled / (pooled.norm(dim=1, keepdim=True) + 1e-6)
        return boxes, torch.cat([pooled, geometry(boxes)], dim=1)


def cell_grid(h: int, w: int, device: torch.device | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    ys = torch.arange(h, device=device, dtype=torch.float32).view(h, 1).expand(h, w)
    xs = torch.arange(w, device=device, dtype=torch.float32).view(1, w).expand(h, w)
    return xs, ys


def decode(outs: list[torch.Tensor], image_hw) -> torch.Tensor:  # noqa: ANN001 - torch.Size or tuple
    """Per-cell boxes of all scales, (B, cells, classes, 5) with (conf, cx, cy, w, h) in image fractions."""
    img_h, img_w = float(image_hw[0]), float(image_hw[1])
    per_scale = []
    for p, stride in zip(outs, STRIDES):
        b, c, _, h, w = p.shape
        xs, ys = cell_grid(h, w, p.device)
        conf = torch.sigmoid(p[:, :, 0])
        cx = (xs + torch.sigmoid(p[:, :, 1]) * 2.0 - 0.5) * stride / img_w
        cy = (ys + torch.sigmoid(p[:, :, 2]) * 2.0 - 0.5) * stride / img_h
        bw = torch.exp(p[:, :, 3].clamp(-6.0, 4.0)) * stride / img_w
        bh = torch.exp(p[:, :, 4].clamp(-6.0, 4.0)) * stride / img_h
        boxes = torch.stack([conf, cx, cy, bw, bh], dim=-1)  # (B, C, h, w, 5)
        per_scale.append(boxes.permute(0, 2, 3, 1, 4).reshape(b, h * w, c, 5))
    return torch.cat(per_scale, dim=1)


def geometry(boxes: torch.Tensor) -> torch.Tensor:
    """(B, 20): best cell of each gate class and the two best projectile detections, (conf, cx, cy, w, h).

    The second projectile is the best cell whose centre lies outside the first one's box, so one
    projectile seen by neighbouring cells is not reported twice.
    """
    b = boxes.shape[0]
    parts = []
    for cls in (0, 1):
        idx = torch.argmax(boxes[:, :, cls, 0], dim=1, keepdim=True)  # (B, 1)
        parts.append(torch.gather(boxes[:, :, cls], 1, idx.unsqueeze(-1).expand(-1, -1, 5)).reshape(b, 5))
    proj = boxes[:, :, 2]  # (B, cells, 5)
    idx = torch.argmax(proj[:, :, 0], dim=1, keepdim=True)
    first = torch.gather(proj, 1, idx.unsqueeze(-1).expand(-1, -1, 5))  # (B, 1, 5)
    inside = ((proj[:, :, 1] - first[:, :, 1]).abs() < first[:, :, 3] / 2) & \
             ((proj[:, :, 2] - first[:, :, 2]).abs() < first[:, :, 4] / 2)
    conf2 = torch.where(inside, torch.zeros_like(proj[:, :, 0]), proj[:, :, 0])
    idx2 = torch.argmax(conf2, dim=1, keepdim=True)
    second = torch.gather(proj, 1, idx2.unsqueeze(-1).expand(-1, -1, 5)) * \
        (1.0 - torch.gather(inside.float(), 1, idx2)).unsqueeze(-1)
    parts += [first.reshape(b, 5), second.reshape(b, 5)]
    return torch.cat(parts, dim=1)
