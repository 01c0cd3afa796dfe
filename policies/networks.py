"""Network definitions, shared by training, evaluation, the companion's torch runtime and ONNX export.

Torch only: this module must not import simbridge or pybullet (the companion imports it on a drone).

Shapes (DESIGN.md):

- μ (extrinsics encoder): privileged vector R^20 → 256 → 128 → z ∈ R^8, GELU.
- policy head: [s_t (13), z (8)] → 128 → 64 → 32 → 16 → 4, GELU.
- student / DDM: a history of k steps of [s_t ⊕ embedding] → TCN (3 dilated conv layers, 128 ch)
  or Transformer encoder (6 layers, width 128) → mean pool → MLP head.

Inputs are in SI units (see ``simbridge.sim``); every network divides them by fixed scales first, so
the same weights work wherever the observation is built (sim, SITL, a real drone).
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
from skydodge.skywire.contract import ACTION_DIM, EMBED_DIM, PRIV_DIM, STATE_DIM, Z_DIM  # noqa: F401
from skydodge.skywire.models import PIPELINE_PARTS, checkpoint_action, pipeline_of
from torch import nn

# Fixed input scales: v (m/s), ω (rad/s), rpy (rad), previous action.
STATE_SCALE = [3.0] * 3 + [5.0] * 3 + [1.0] * 3 + [1.0] * 4
# Gate rel. position (m), rel. rpy (rad); per projectile: rel. position (m), distance (m), rel. velocity (m/s).
PRIV_SCALE = [3.0] * 3 + [1.0] * 3 + ([3.0] * 4 + [5.0] * 3) * 2


def mlp(sizes: list[int], last_act: bool = False) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2 or last_act:
            layers.append(nn.GELU())
    return nn.Sequential(*layers)


class Scale(nn.Module):
    """Divide by fixed per-feature scales (a buffer: saved with the weights, exported to ONNX)."""

    def __init__(self, scale: list[float]) -> None:
        super().__init__()
        self.register_buffer("inv_scale", 1.0 / torch.tensor(scale, dtype=torch.float32))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.inv_scale


class ExtrinsicsEncoder(nn.Module):
    """μ: privileged vector (…, 20) → z (…, 8)."""

    def __init__(self) -> None:
        super().__init__()
        self.scale = Scale(PRIV_SCALE)
        self.net = mlp([PRIV_DIM, 256, 128, Z_DIM])

    def forward(self, priv: torch.Tensor) -> torch.Tensor:
        return self.net(self.scale(priv))


class PolicyHead(nn.Module):
    """[s_t, z] → 16-d latent (``features``) → 4 actions (``out``); split so PPO can own the last layer."""

    def __init__(self) -> None:
        super().__init__()
        self.scale = Scale(STATE_SCALE)
        self.features = mlp([STATE_DIM + Z_DIM, 128, 64, 32, 16], last_act=True)
        self.out = nn.Linear(16, ACTION_DIM)

    def latent(self, state: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.features(torch.cat([self.scale(state), z], dim=-1))

    def forward(self, state: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.out(self.latent(state, z))


class TeacherPolicy(nn.Module):
    """Privileged teacher: (state (…, 13), privileged (…, 20)) → action mean (…, 4), unclipped."""

    def __init__(self) -> None:
        super().__init__()
        self.mu = ExtrinsicsEncoder()
        self.head = PolicyHead()

    def forward(self, state: torch.Tensor, priv: torch.Tensor) -> torch.Tensor:
        return self.head(state, self.mu(priv))

    def extrinsics(self, priv: torch.Tensor) -> torch.Tensor:
        return self.mu(priv)


# --- history models (students and the Drone Dynamics Module) ------------------------------------------

class TCNEncoder(nn.Module):
    """3 dilated causal conv layers (128 ch, kernel 3, dilation 1, 2, 4) over (B, k, d) → (B, k, 128)."""

    def __init__(self, in_dim: int, width: int = 128) -> None:
        super().__init__()
        self.convs = nn.ModuleList()
        self.pads = []
        for i, dil in enumerate((1, 2, 4)):
            self.convs.append(nn.Conv1d(in_dim if i == 0 else width, width, kernel_size=3, dilation=dil))
            self.pads.append(2 * dil)
        self.act = nn.GELU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x.transpose(1, 2)
        for conv, pad in zip(self.convs, self.pads):
            h = self.act(conv(nn.functional.pad(h, (pad, 0))))
        return h.transpose(1, 2)


class TransformerEncoder(nn.Module):
    """Linear embed + learned positions + 6 pre-norm encoder layers (width 128, 4 heads) → (B, k, 128).

    The attention is written out (no ``nn.MultiheadAttention``), so ONNX export never meets the
    fused fast path and the exported graph is the same maths as training.
    """

    def __init__(self, in_dim: int, history: int, width: int = 128, layers: int = 6, heads: int = 4) -> None:
        super().__init__()
        self.embed = nn.Linear(in_dim, width)
        self.pos = nn.Parameter(torch.zeros(1, history, width))
        nn.init.normal_(self.pos, std=0.02)
        self.blocks = nn.ModuleList([_Block(width, heads) for _ in range(layers)])
        self.norm = nn.LayerNorm(width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.embed(x) + self.pos[:, -x.shape[1]:]
        for blk in self.blocks:
            h = blk(h)
        return self.norm(h)


class _Block(nn.Module):
    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.n1 = nn.LayerNorm(width)
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.n2 = nn.LayerNorm(width)
        self.ff = nn.Sequential(nn.Linear(width, 2 * width), nn.GELU(), nn.Linear(2 * width, width))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, k, d = x.shape
        h = self.heads
        q, kk, v = self.qkv(self.n1(x)).reshape(b, k, 3, h, d // h).permute(2, 0, 3, 1, 4)
        att = torch.softmax(q @ kk.transpose(-1, -2) / math.sqrt(d // h), dim=-1)
        y = (att @ v).transpose(1, 2).reshape(b, k, d)
        x = x + self.proj(y)
        return x + self.ff(self.n2(x))


def history_spec(spec: dict) -> dict:
    """A checkpoint's ``model`` entry with the keys added since the first ones at their old defaults."""
    return {"embed_dim": EMBED_DIM, "readout": "mean", "layers": 6} | dict(spec)


class HistoryModel(nn.Module):
    """Student or DDM: history (B, k, 13 + 128) of [s_t ⊕ embedding] -> (B, out_dim).

    The state part is scaled like the teacher's input; the encoder (TCN or Transformer) output is
    mean-pooled over time (the paper's ``readout="mean"``) or, with ``readout="last+mean"``, the
    newest step's encoding is concatenated to the mean (what matters most is now, and a mean over
    0.5 s of a drone turning at several rad/s blurs it); then an MLP head (→ 64 → out, GELU).
    """

    READOUTS = ("mean", "last+mean")

    def __init__(self, arch: str, out_dim: int, history: int = 12, embed_dim: int = EMBED_DIM,
                 readout: str = "mean", layers: int = 6) -> None:
        super().__init__()
        if arch not in ("tcn", "transformer"):
            raise ValueError(f"arch must be 'tcn' or 'transformer', got {arch!r}")
        if readout not in self.READOUTS:
            raise ValueError(f"readout must be one of {self.READOUTS}, got {readout!r}")
        if arch == "tcn" and layers != 6:
            raise ValueError("layers sets the Transformer's depth; the TCN has its three dilated convolutions")
        self.arch, self.history, self.out_dim, self.readout = arch, history, out_dim, readout
        self.embed_dim, self.layers = embed_dim, layers
        in_dim = STATE_DIM + embed_dim
        self.scale = Scale(STATE_SCALE + [1.0] * embed_dim)
        self.encoder = TCNEncoder(in_dim) if arch == "tcn" else TransformerEncoder(in_dim, history, layers=layers)
        self.head = mlp([128 if readout == "mean" else 256, 64, out_dim])

    @classmethod
    def from_spec(cls, spec: dict) -> HistoryModel:
        """The model a checkpoint's ``model`` entry describes."""
        return cls(**history_spec(spec))

    def spec(self) -> dict:
        """What :meth:`from_spec` needs to rebuild this model (a checkpoint's ``model`` entry)."""
        return {"arch": self.arch, "out_dim": self.out_dim, "history": self.history, "embed_dim": self.embed_dim,
                "readout": self.readout, "layers": self.layers}

    def forward(self, history: torch.Tensor) -> torch.Tensor:
        enc = self.encoder(self.scale(history))
        pooled = enc.mean(dim=1)
        if self.readout == "last+mean":
            pooled = torch.cat([enc[:, -1], pooled], dim=1)
        return self.head(pooled)


# --- exportable wrappers: forward(*inputs) -> outputs, in skywire.models.IO_NAMES order --------------

class TeacherExport(nn.Module):
    """(state, privileged) -> (action, z)."""

    def __init__(self, teacher: TeacherPolicy) -> None:
        super().__init__()
        self.teacher = teacher

    def forward(self, state: torch.Tensor, priv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        z = self.teacher.mu(priv)
        return self.teacher.head(state, z), z


def build_exportable(name: str, blob: dict) -> nn.Module:
    """The module for a shipped artifact (its ``.pt`` blob), with the runtime's calling convention."""
    if name in ("teacher", "teacher-head"):
        teacher = TeacherPolicy()
        teacher.load_state_dict(blob["state_dict"])
        return TeacherExport(teacher) if name == "teacher" else teacher.head
    if name == "ddm-head":
        if "head_state_dict" not in blob:
            raise ValueError("this DDM checkpoint carries no teacher head (train it with a teacher: "
                             "`skydodge train ddm --teacher …`)")
        head = PolicyHead()
        head.load_state_dict(blob["head_state_dict"])
        return head
    if name in ("student-tcn", "student-transformer", "ddm"):
        net = HistoryModel.from_spec(blob["model"])
        net.load_state_dict(blob["state_dict"])
        return net
    if name == "detector":
        from skydodge.policies.detector import Detector

        det = Detector(**blob.get("model", {}))  # no "model": the first design (visual classes, no context)
        det.load_state_dict(blob["state_dict"])
        det.embeds_as = blob.get("embeds_as")  # a distilled detector: the embedding it reproduces
        return det
    raise ValueError(f"no exportable network named {name!r}")


class VisionPipeline(nn.Module):
    """A vision policy's whole control tick as one module (one exported graph, one onnxruntime call
    per tick): camera image -> detector embedding -> history of [s_t ⊕ embedding] -> the student's
    action, or the DDM's ẑ -> the teacher head's action.

    ``forward(image, state, past, fresh) -> (action, next_past)`` (:data:`skydodge.skywire.models.PIPELINE_IO`):
    ``past`` is the k - 1 steps before this one; where ``fresh`` is 1 (an episode's first step) the
    history is this step repeated instead, the rule of :class:`skydodge.skywire.history.HistoryBuffer`. The
    caller feeds ``next_past`` back at the next tick, so the history lives in the graph's terms.
    ``commands`` is what its action output commands (the policy checkpoint's, ``source``).
    """

    def __init__(self, detector: nn.Module, model: HistoryModel, head: PolicyHead | None = None,
                 commands: str = "rotors", source: str = "") -> None:
        super().__init__()
        self.detector, self.model, self.head = detector, model, head
        self.history = model.history
        self.commands, self.source = commands, source

    def forward(self, image: torch.Tensor, state: torch.Tensor, past: torch.Tensor,
                fresh: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        _, embedding = self.detector(image)
        step = torch.cat([state, embedding], dim=1)[:, None]  # (B, 1, 13 + 128)
        past = torch.where(fresh[:, :, None] > 0.5, step.expand_as(past), past)
        history = torch.cat([past, step], dim=1)
        out = self.model(history)
        action = out if self.head is None else self.head(state, out)
        return action, history[:, 1:]


def build_pipeline(policy: str, detector_blob: dict, model_blob: dict) -> VisionPipeline:
    """The one-module tick of a vision policy (``student-tcn``, ``student-transformer`` or ``ddmp``)
    from the detector's checkpoint and the policy's (the DDMP's: ``ddm.pt``, which holds its head).

    A vision policy flies only the embedding it was trained on: a detector whose fingerprint is not
    the one the policy's checkpoint records is refused.
    """
    from skydodge.policies.detector import fingerprint

    detector_name, model_name, *head_name = PIPELINE_PARTS[pipeline_of(policy)]  # the DDMP's head: ddm-head
    det = build_exportable(detector_name, detector_blob)
    trained_on, made = model_blob.get("detector"), fingerprint(det)
    if trained_on and trained_on != made:
        raise ValueError(f"{policy} was trained on the embedding of detector {trained_on}, but this zoo's detector "
                         f"is {made}: ship the detector it was trained with")
    model = build_exportable(model_name, model_blob)
    head = build_exportable(head_name[0], model_blob) if head_name else None
    # What its action output commands: the policy checkpoint's (the DDMP's head is the teacher's it was trained on).
    return VisionPipeline(det, model, head, checkpoint_action(model_blob), f"{model_name}.pt").eval()


def load_pipeline(policy: str, zoo: str | Path) -> VisionPipeline:
    """:func:`build_pipeline` from a zoo folder's ``detector.pt`` and the policy's checkpoint."""
    detector_name, model_name = PIPELINE_PARTS[pipeline_of(policy)][:2]  # the DDMP's head lives in ddm.pt
    paths = [Path(zoo) / f"{detector_name}.pt", Path(zoo) / f"{model_name}.pt"]
    for path in paths:
        if not path.is_file():
            raise FileNotFoundError(f"checkpoint not found: {path}")
    det, model = (torch.load(p, map_location="cpu", weights_only=True) for p in paths)
    pipeline = build_pipeline(policy, det, model)
    pipeline.source = str(paths[1])
    return pipeline


def load_detector(path: str | Path) -> nn.Module:
    """A detector checkpoint (``detector.pt``) as an eval-mode module, whichever design it is."""
    return build_exportable("detector", torch.load(path, map_location="cpu", weights_only=True)).eval()
