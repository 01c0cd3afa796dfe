"""Vision policies by imitation: students (history -> action) and the DDM (history -> teacher's z).

Both are :class:`~skydodge.policies.networks.HistoryModel` on k steps of ``[s_t ⊕ embedding]``, trained by
MSE on datasets from :mod:`skydodge.policies.datasets` (precomputed detector embeddings, teacher labels),
with AdamW and a step learning-rate schedule (the paper's recipe: lr 1e-4, ×0.5 every third of
the epochs). DAgger rounds let the vision policy fly and the teacher label what it visits.
DDMP = the DDM's ẑ fed to the teacher's frozen head: ``a = head(s_t, DDM(history))``.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field
from skydodge.policies.networks import HistoryModel, TeacherPolicy, build_exportable, history_spec
from skydodge.skywire.contract import FEATURE_DIM
from skydodge.skywire.history import HistoryBuffer, history_indices

log = logging.getLogger(__name__)

KINDS = ("student-tcn", "student-transformer", "ddm")


class StudentTrainConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: str = Field("ddm", pattern="^(student-tcn|student-transformer|ddm)$")
    arch: str | None = Field(None, pattern="^(tcn|transformer)$", description="default: from kind (ddm: transformer)")
    history: int = Field(12, ge=1, le=256)
    readout: str = Field("mean", pattern="^(mean|last\\+mean)$", description="mean (paper) or newest step ⊕ mean")
    layers: int = Field(6, ge=1, le=12, description="Transformer encoder layers (the paper's 6); not for the TCN")
    init_history: str = Field("keep", pattern="^(keep|extend)$", description="fine-tunes of a Transformer: keep "
                              "the start's history length, or extend it to `history` (older steps start at its "
                              "oldest learned position)")
    distill_init: str = Field("fresh", pattern="^(fresh|blocks)$", description="distillation only: start fresh, or "
                              "from the source's weights with evenly spaced blocks of its encoder (first, last kept)")
    epochs: int = Field(12, ge=1)
    batch_size: int = Field(512, ge=1)
    lr: float = Field(1e-4, gt=0.0)
    weight_decay: float = Field(1e-2, ge=0.0)
    lr_step_fraction: float = Field(1 / 3, gt=0.0, le=1.0, description="lr halves every this part of the epochs")
    val_fraction: float = Field(0.05, ge=0.0, lt=1.0)
    action_weight: float = Field(1.0, ge=0.0, description="DDM only: weight of the action-space loss through "
                                 "the frozen teacher head, |clip(head(s, ẑ)) - clip(head(s, z))|²")
    seed: int = 0
    torch_threads: int = Field(2, ge=1)

    @property
    def model_arch(self) -> str:
        return self.arch or ("tcn" if self.kind == "student-tcn" else "transformer")

    @property
    def target(self) -> str:
        return "z" if self.kind == "ddm" else "action"

    @property
    def out_dim(self) -> int:
        return 8 if self.kind == "ddm" else 4


def dataset_detector(path: str | Path) -> str | None:
    """The fingerprint of the detector that embedded a policy dataset (None: recorded before that was kept)."""
    with np.load(path) as f:
        return str(f["detector"]) if "detector" in f.files else None


def same_detector(named: dict[str, str | None]) -> str | None:
    """The one detector fingerprint of ``{what: fingerprint}`` (unknown ones skipped), or a ValueError
    naming who used which: embeddings of two detectors do not mix."""
    known = {k: v for k, v in named.items() if v is not None}
    if len(set(known.values())) > 1:
        raise ValueError("embeddings of different detectors: " + ", ".join(f"{k}: {v}" for k, v in known.items()))
    return next(iter(known.values()), None)


def load_policy_data(paths: list[str | Path]) -> dict[str, np.ndarray]:
    """Concatenate policy datasets, renumbering episodes so they stay distinct. They must come from one
    detector; its fingerprint is ``detector`` in the result when the datasets record it."""
    parts, offset, detectors = [], 0, {}
    for p in paths:
        d = dict(np.load(p))
        detectors[str(p)] = str(d.pop("detector")) if "detector" in d else None
        d["episode"] = d["episode"] + offset
        offset = int(d["episode"].max()) + 1
        parts.append(d)
    if not parts:
        raise FileNotFoundError("no policy datasets given")
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    det = same_detector(detectors)
    if det is not None:
        out["detector"] = np.array(det)
    return out


def features(data: dict[str, np.ndarray]) -> np.ndarray:
    return np.concatenate([data["state"], data["embedding"]], axis=1).astype(np.float32)


def _config_of_init(cfg: StudentTrainConfig, init: str | Path, blob: dict[str, Any]) -> StudentTrainConfig:
    """A fine-tune keeps the architecture of the model it starts from (arch, history, readout, layers); with
    ``init_history=extend`` a Transformer may read a longer history (:func:`extend_positions`)."""
    m = history_spec(blob["model"])
    keep = {"arch": m["arch"], "history": m["history"], "readout": m["readout"], "layers": m["layers"]}
    if cfg.init_history == "extend":
        if m["arch"] != "transformer" or cfg.history < m["history"]:
            raise ValueError(f"init_history=extend lengthens a Transformer's history: {init} is a {m['arch']} "
                             f"on {m['history']} steps, the config asks for {cfg.history}")
        del keep["history"]
    changed = {k: (getattr(cfg, k), v) for k, v in keep.items() if getattr(cfg, k) not in (None, v)}
    if changed:
        log.info("fine-tuning %s: architecture from the checkpoint, not the config: %s", init, changed)
    return cfg.model_copy(update=keep)


def same_weights(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    """Two state dicts hold the same tensors under the same names (e.g. the policy head a DDM flies)."""
    return a.keys() == b.keys() and all(torch.equal(v, b[k]) for k, v in a.items())


def check_same_head(blob: dict[str, Any], head: torch.nn.Module, path: str | Path) -> None:
    """Refuse to fine-tune a DDM on a teacher's labels through another head than the one it flies: the
    result would fly that teacher's head on a ẑ learned for its own (a DDMP that crashes)."""
    own = blob.get("head_state_dict")
    if own is not None and not same_weights(head.state_dict(), own):
        raise ValueError(f"{path} flies another policy head than this teacher's: fine-tune it with the teacher it "
                         "was trained through (--teacher), or distil it (--distill-from; DAgger: --set distill_from=…)")


def extend_positions(state_dict: dict[str, torch.Tensor], history: int) -> dict[str, torch.Tensor]:
    """A Transformer history model's weights for a ``history`` at least as long as theirs: the newest
    steps keep their learned positions, each older step starts at the oldest one (``init_history=extend``)."""
    pos = state_dict.get("encoder.pos")
    if pos is None or pos.shape[1] == history:
        return state_dict
    pad = pos[:, :1].expand(-1, history - pos.shape[1], -1)
    return {**state_dict, "encoder.pos": torch.cat([pad, pos], dim=1)}


def train_history_model(data_paths: list[str | Path], out_path: str | Path, cfg: StudentTrainConfig,
                        init: str | Path | None = None, progress: bool = True,
                        teacher: TeacherPolicy | None = None,
                        init_encoder: str | Path | None = None,
                        distill_from: str | Path | None = None,
                        source_data: list[str | Path] | None = None,
                        world: dict[str, Any] | None = None) -> dict[str, Any]:
    """Train (or fine-tune from ``init``) a student or DDM; writes ``out_path`` (.pt) and a .json report.

    ``world``: the training world of the teacher whose labels (and head) it learns, saved with it so that its
    actions are flown in that teacher's action space (a CTBR teacher's student commands CTBR); by default
    ``init``'s, else ``distill_from``'s (a file without one: rotors).

    ``init_encoder`` starts the input scaling and the TCN/Transformer encoder from another history
    model of the same architecture (e.g. a student from the DDM, whose encoder already reads the
    embedding history); the readout head starts fresh. ``init`` and ``init_encoder`` exclude each other.

    A DDM's loss is the paper's MSE to z plus, with ``cfg.action_weight`` > 0, the same error seen
    through the teacher's frozen head (what the DDMP flies): the head is steep in some directions of
    z, and an error there costs far more than the plain z-MSE says. That needs ``teacher``.

    ``distill_from`` (knowledge distillation): the targets are that trained model's outputs on the
    same histories instead of the teacher's labels, so that a smaller model (``cfg.layers``) learns to
    fly as a proven one does. It must be of the same kind and read the same detector's embedding; a
    DDM is distilled through the head its source flies (a ``teacher`` given too must have that head).
    ``source_data``: distillation across detectors. The same steps as ``data_paths``, in the same order,
    embedded by the source's detector (``skydodge dataset reembed`` of one set of stored frames): the
    source reads these and the new model learns its outputs from the embedding of ``data_paths``.
    """
    if init is not None and init_encoder is not None:
        raise ValueError("give init (a whole model) or init_encoder (its encoder only), not both")
    if source_data and distill_from is None:
        raise ValueError("source data are what a distillation's source reads: give distill_from too")
    init_blob = load_checkpoint(init) if init is not None else None
    if init_blob is not None:
        cfg = _config_of_init(cfg, init, init_blob)
    source = load_checkpoint(distill_from) if distill_from is not None else None
    head_net = _head_to_train_through(cfg, teacher, source, distill_from)
    if init_blob is not None and source is None and head_net is not None:
        check_same_head(init_blob, head_net, init)
    use_head = cfg.kind == "ddm" and cfg.action_weight > 0
    if use_head and head_net is None:
        raise ValueError("a DDM with action_weight > 0 needs the teacher (its head scores ẑ in action space)")
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.torch_threads)
    data = load_policy_data(data_paths)
    # A fine-tune reads the embedding its start was trained on: data and model must share the detector
    # (and so must a distillation's source, unless it reads its own embedding of the steps, source_data).
    # Across detectors, the start may also be the source itself, learning the data's embedding from there.
    across = source is not None and bool(source_data)
    init_reads_source = across and init_blob is not None and init_blob.get("detector") == source.get("detector")
    detector = same_detector({"the data": str(data["detector"]) if "detector" in data else None,
                              **({str(init): init_blob.get("detector")}
                                 if init_blob is not None and not init_reads_source else {}),
                              **({str(distill_from): source.get("detector")} if source is not None and not across
                                 else {})})
    feats = torch.from_numpy(features(data))
    target = _targets(cfg, data, feats, source, source_data)
    hist_idx = torch.from_numpy(history_indices(data["episode"], cfg.history))
    rng = np.random.default_rng(cfg.seed)
    tr, va = _split_by_episode(data["episode"], cfg.val_fraction, rng)
    model = HistoryModel(cfg.model_arch, cfg.out_dim, cfg.history, feats.shape[1] - 13, cfg.readout, cfg.layers)
    init_blocks = _start_model(model, cfg, init_blob, init_encoder, source)
    head = _frozen(head_net) if use_head else None
    losses_of = _loss_fn(model, feats, hist_idx, target, head)
    history, wall_s = _fit(model, losses_of, tr, va, cfg, rng, progress, with_action=head is not None)
    result = {"kind": cfg.kind, "samples": len(tr), "val_samples": len(va), "epochs": cfg.epochs,
              "wall_s": wall_s, "final": history[-1], "history": history,
              "data": [str(p) for p in data_paths]}
    if init_encoder is not None:
        result["init_encoder"] = str(init_encoder)
    if distill_from is not None:
        result["distilled_from"] = str(distill_from)
        if source_data:
            result["source_data"] = [str(p) for p in source_data]
        if init_blocks is not None:
            result["init_blocks"] = init_blocks
    if world is None:
        world = next((b["world"] for b in (init_blob, source) if b is not None and "world" in b), None)
    _save_history_model(out_path, model, cfg, result, detector, head_net, world)
    return result


def _head_to_train_through(cfg: StudentTrainConfig, teacher: TeacherPolicy | None, source: dict[str, Any] | None,
                           distill_from: str | Path | None) -> torch.nn.Module | None:
    """The policy head a DDM learns through: the teacher's, or a distillation source's own (which must agree)."""
    head_net = teacher.head if teacher is not None else None
    if source is None:
        return head_net
    if source["kind"] != cfg.kind:
        raise ValueError(f"cannot distil a {cfg.kind} from {distill_from}, a {source['kind']}")
    if cfg.kind != "ddm":
        return head_net
    src_head = build_exportable("ddm-head", source)
    if head_net is not None and not same_weights(head_net.state_dict(), src_head.state_dict()):
        raise ValueError(f"the teacher's head is not the one {distill_from} flies: distil through its own "
                         "(leave the teacher out)")
    return src_head


def _targets(cfg: StudentTrainConfig, data: dict[str, np.ndarray], feats: torch.Tensor,
             source: dict[str, Any] | None, source_data: list[str | Path] | None) -> torch.Tensor:
    """What the model learns per step: the teacher's label, or a distillation source's output."""
    if source is None:
        return torch.from_numpy(data[cfg.target].astype(np.float32))
    source_feats = torch.from_numpy(features(aligned_source_data(data, source_data, source))) \
        if source_data else feats
    return distilled_targets(source, source_feats, data["episode"])


def _split_by_episode(episode: np.ndarray, val_fraction: float,
                      rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Training and validation step indices; whole episodes are held out."""
    episodes = np.unique(episode)
    val_eps = rng.choice(episodes, int(len(episodes) * val_fraction), replace=False) if val_fraction else []
    is_val = np.isin(episode, val_eps)
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


def _start_model(model: HistoryModel, cfg: StudentTrainConfig, init_blob: dict[str, Any] | None,
                 init_encoder: str | Path | None, source: dict[str, Any] | None) -> list[int] | None:
    """Load the starting weights (a whole model, an encoder, or a source's blocks); returns the blocks copied."""
    if init_blob is not None:
        model.load_state_dict(extend_positions(init_blob["state_dict"], cfg.history))
    if init_encoder is not None:
        load_encoder(model, init_encoder)
    if source is None or cfg.distill_init != "blocks":
        return None
    if init_blob is not None or init_encoder is not None:
        raise ValueError("distill_init=blocks starts from the source: give no init or init_encoder")
    return start_from_blocks(model, source)


def _frozen(head: torch.nn.Module) -> torch.nn.Module:
    head = head.eval()
    for p in head.parameters():
        p.requires_grad_(False)
    return head


LossFn = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor | None]]


def _loss_fn(model: HistoryModel, feats: torch.Tensor, hist_idx: torch.Tensor, target: torch.Tensor,
             head: torch.nn.Module | None) -> LossFn:
    """Per-sample target MSE and (a DDM through its head) action-space MSE of some rows."""
    states = feats[:, :13]

    def losses_of(rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        pred = model(feats[hist_idx[rows]])
        lt = ((pred - target[rows]) ** 2).mean(dim=1)
        if head is None:
            return lt, None
        s_t = states[rows]
        a_hat = head(s_t, pred).clamp(-1.0, 1.0)
        with torch.no_grad():
            a_ref = head(s_t, target[rows]).clamp(-1.0, 1.0)
        return lt, ((a_hat - a_ref) ** 2).mean(dim=1)

    return losses_of


def _validation(model: HistoryModel, losses_of: LossFn, rows: np.ndarray, with_action: bool) -> dict[str, float]:
    model.eval()
    with torch.inference_mode():
        parts = [losses_of(torch.from_numpy(rows[s:s + 4096])) for s in range(0, len(rows), 4096)]
    out = {"val_mse": float(torch.cat([t for t, _ in parts]).mean())}
    if with_action:
        out["val_action_mse"] = float(torch.cat([a for _, a in parts]).mean())
    return out


def _fit(model: HistoryModel, losses_of: LossFn, tr: np.ndarray, va: np.ndarray, cfg: StudentTrainConfig,
         rng: np.random.Generator, progress: bool, with_action: bool) -> tuple[list[dict[str, Any]], float]:
    """AdamW with the learning rate halved every ``lr_step_fraction`` of the epochs; returns (history, wall s)."""
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    step = max(1, round(cfg.epochs * cfg.lr_step_fraction))
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=step, gamma=0.5)
    n_batches = -(-len(tr) // cfg.batch_size)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.epochs * n_batches, desc=cfg.kind, unit="batch", dynamic_ncols=True)
    t0, history = time.time(), []
    for epoch in range(cfg.epochs):
        model.train()
        order = torch.from_numpy(rng.permutation(tr))
        losses = []
        for b in range(n_batches):
            rows = order[b * cfg.batch_size:(b + 1) * cfg.batch_size]
            lt, la = losses_of(rows)
            loss = lt.mean() if la is None else lt.mean() + cfg.action_weight * la.mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
            if bar is not None:
                bar.update(1)
                bar.set_postfix(epoch=epoch + 1, mse=f"{np.mean(losses[-50:]):.4f}")
        sched.step()
        val = _validation(model, losses_of, va, with_action) if len(va) else {"val_mse": None}
        history.append({"epoch": epoch + 1, "train_loss": float(np.mean(losses)), **val,
                        "lr": opt.param_groups[0]["lr"]})
        log.info("%s epoch %d: %s", cfg.kind, epoch + 1, history[-1])
    if bar is not None:
        bar.close()
    return history, round(time.time() - t0, 1)


def _save_history_model(out_path: str | Path, model: HistoryModel, cfg: StudentTrainConfig, result: dict[str, Any],
                        detector: str | None, head_net: torch.nn.Module | None,
                        world: dict[str, Any] | None = None) -> None:
    """Write the checkpoint (.pt) and its report (.json beside it)."""
    meta = {k: v for k, v in result.items() if k != "history"}
    blob = {"kind": cfg.kind, "state_dict": model.state_dict(),
            "model": model.spec(),
            "train_config": cfg.model_dump(mode="json"), "meta": meta}
    if world is not None:
        blob["world"] = world  # the labels' teacher's: what its actions command
    if detector is not None:
        blob["detector"] = result["detector"] = detector  # the embedding it was trained on
    if cfg.kind == "ddm" and head_net is not None:
        # The DDMP flies this head; it ships with the DDM so that a retrained teacher cannot change it.
        blob["head_state_dict"] = head_net.state_dict()
    torch.save(blob, out_path)
    Path(out_path).with_suffix(".json").write_text(json.dumps(result, indent=2))


def start_from_blocks(model: HistoryModel, source: dict[str, Any]) -> list[int]:
    """Copy a deeper Transformer history model's weights into ``model``: everything outside the encoder's
    blocks as it is, and of its blocks an evenly spaced subset, the first and the last always among them
    (DistilBERT's way to start a shallower student). Returns the source blocks taken."""
    spec, want = history_spec(source["model"]), model.spec()
    if model.arch != "transformer" or any(spec[k] != want[k] for k in want if k != "layers") or \
            spec["layers"] < model.layers:
        raise ValueError(f"cannot start a {want} from the blocks of a {spec}")
    n_src, n = spec["layers"], model.layers
    taken = [round(i * (n_src - 1) / (n - 1)) for i in range(n)] if n > 1 else [n_src - 1]
    state = {}
    for k, v in source["state_dict"].items():
        if k.startswith("encoder.blocks."):
            i, rest = k[len("encoder.blocks."):].split(".", 1)
            if int(i) in taken:
                state[f"encoder.blocks.{taken.index(int(i))}.{rest}"] = v
        else:
            state[k] = v
    model.load_state_dict(state)
    return taken


def aligned_source_data(data: dict[str, np.ndarray], source_data: list[str | Path],
                        source: dict[str, Any]) -> dict[str, np.ndarray]:
    """The datasets ``source_data`` (the source's embedding) after checking that they hold the steps of
    ``data`` in its order (same states and episodes) and that the source model reads their embedding."""
    other = load_policy_data(source_data)
    if not (np.array_equal(other["episode"], data["episode"]) and np.array_equal(other["state"], data["state"])):
        raise ValueError(f"the source data are not the data's steps ({len(other['state'])} steps against "
                         f"{len(data['state'])}, or their states or episodes differ): give the same datasets "
                         "in the same order, re-embedded")
    same_detector({"the source data": str(other["detector"]) if "detector" in other else None,
                   "the distillation's source": source.get("detector")})
    return other


def distilled_targets(source: dict[str, Any], feats: torch.Tensor, episode: np.ndarray) -> torch.Tensor:
    """A trained history model's outputs (``source``: its checkpoint blob) on every step's history."""
    net = history_model_of(source)
    idx = torch.from_numpy(history_indices(episode, net.history))
    with torch.inference_mode():
        return torch.cat([net(feats[idx[s:s + 4096]]) for s in range(0, len(idx), 4096)])


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """A student/DDM checkpoint's blob (``kind``, ``model``, ``state_dict``, …); refuses other files."""
    blob = torch.load(path, map_location="cpu", weights_only=True)
    if blob.get("kind") not in KINDS:
        raise ValueError(f"{path} is not a student/DDM checkpoint (kind={blob.get('kind')!r})")
    return blob


def load_encoder(model: HistoryModel, path: str | Path) -> None:
    """Copy the input scaling and encoder weights of the history model at ``path`` into ``model``.

    The source may be of another kind (a DDM into a student) but must share the encoder's
    architecture, history length and embedding size (then its encoder has the same tensors).
    """
    m = history_spec((blob := load_checkpoint(path))["model"])
    want = {"arch": model.arch, "history": model.history, "embed_dim": model.embed_dim, "layers": model.layers}
    have = {k: m[k] for k in want}
    if have != want:
        raise ValueError(f"{path}: encoder {have} does not fit this model's {want}")
    model.load_state_dict({k: v for k, v in blob["state_dict"].items() if k.startswith(("encoder.", "scale."))},
                          strict=False)


def average_checkpoints(paths: list[str | Path], out_path: str | Path) -> dict[str, Any]:
    """A uniform "model soup": the element-wise mean of the weights of fine-tunes of one model.

    The checkpoints must share kind, architecture and (for DDMs) the head they were trained through;
    the soup keeps that head and the first checkpoint's configuration. Averaging only makes sense for
    fine-tunes from a common ancestor (one loss basin); the caller has to score the result.
    """
    if len(paths) < 2:
        raise ValueError(f"a soup needs at least two checkpoints, got {len(paths)}")
    blobs = [load_checkpoint(p) for p in paths]
    first = blobs[0]
    for p, b in zip(paths, blobs):
        if b["kind"] != first["kind"] or history_spec(b["model"]) != history_spec(first["model"]):
            raise ValueError(f"{p} ({b['kind']}, {b['model']}) does not match {paths[0]} "
                             f"({first['kind']}, {first['model']})")
        if b["state_dict"].keys() != first["state_dict"].keys() or any(
                b["state_dict"][k].shape != v.shape for k, v in first["state_dict"].items()):
            raise ValueError(f"{p}: weights differ in names or shapes from {paths[0]}")
        heads = ("head_state_dict" in b, "head_state_dict" in first)
        if heads[0] != heads[1] or heads[0] and not same_weights(b["head_state_dict"], first["head_state_dict"]):
            raise ValueError(f"{p} was trained through another policy head than {paths[0]}")
    detector = same_detector({str(p): b.get("detector") for p, b in zip(paths, blobs)})
    state = {k: (sum(b["state_dict"][k].double() for b in blobs) / len(blobs)).to(v.dtype)
             for k, v in first["state_dict"].items()}
    meta = {"soup_of": [str(p) for p in paths], "ingredients": [b.get("meta", {}) for b in blobs]}
    blob = dict(first, state_dict=state, meta=meta)
    if detector is not None:
        blob["detector"] = detector
    Path(out_path).parent.mkdir(parents=True, exist_ok=True)
    torch.save(blob, out_path)
    result = {"kind": first["kind"], "soup_of": meta["soup_of"]}
    Path(out_path).with_suffix(".json").write_text(json.dumps(result | {"ingredients": meta["ingredients"]},
                                                              indent=2))
    return result


def rehead_ddm(ddm_path: str | Path, teacher_path: str | Path, out_path: str | Path) -> dict[str, Any]:
    """A DDM whose DDMP flies another teacher's head: that of a teacher trained on the DDM's z.

    ``teacher_path`` must have been trained with ``extrinsics_from`` (PPOConfig) naming the teacher whose
    head the DDM was trained through, and kept that teacher's z encoder: both are checked against the
    files, so the DDM's ẑ means to the new head what z meant in its training. The result is the DDM with
    the new head and the new teacher's world (its action space), e.g. a CTBR DDMP from a rotor one.
    """
    blob = load_checkpoint(ddm_path)
    if blob["kind"] != "ddm" or "head_state_dict" not in blob:
        raise ValueError(f"{ddm_path} is not a DDM with its policy head (kind={blob['kind']!r})")
    from skydodge.policies.teacher import load_teacher  # SB3 comes with it: only here

    new_net, new = load_teacher(teacher_path)
    source_path = new.get("train_config", {}).get("extrinsics_from")
    if source_path is None:
        raise ValueError(f"{teacher_path} is not a teacher trained on another teacher's z (no extrinsics_from)")
    if not Path(source_path).is_file():
        raise ValueError(f"{teacher_path} was trained on the z encoder of {source_path}, which is not there")
    source, _ = load_teacher(source_path)
    if not same_weights(source.head.state_dict(), blob["head_state_dict"]):
        raise ValueError(f"{ddm_path} was not trained through the head of {source_path}, whose z "
                         f"{teacher_path} reads")
    if not same_weights(new_net.mu.state_dict(), source.mu.state_dict()):
        raise ValueError(f"{teacher_path}'s z encoder is not {source_path}'s")
    head = new_net.head.state_dict()
    meta = dict(blob.get("meta", {}), head_from=str(teacher_path), head_was=str(source_path))
    out = dict(blob, head_state_dict=head, world=new["world"], meta=meta)
    Path(out_path).parent.mkdir(parents=True, exist_ok=True)
    torch.save(out, out_path)
    return {"kind": "ddm", "head_from": str(teacher_path), "head_was": str(source_path),
            "action": new["world"].get("action", "rotors")}


def history_model_of(blob: dict[str, Any]) -> HistoryModel:
    """A student/DDM checkpoint's blob as an eval-mode model (the export path's builder, one for both)."""
    return build_exportable(blob["kind"], blob).eval()


def load_history_model(path: str | Path) -> tuple[HistoryModel, dict[str, Any]]:
    blob = load_checkpoint(path)
    return history_model_of(blob), blob


class TorchVisionFlyer:
    """A student or DDMP as a DAgger flyer: (state, embedding, episode_start) -> action, in torch."""

    def __init__(self, model: HistoryModel, kind: str, head: torch.nn.Module | None = None) -> None:
        if kind == "ddm" and head is None:
            raise ValueError("a DDMP flyer needs a policy head (the one its DDM was trained through)")
        self.model, self.kind, self.head = model, kind, head
        self.buf = HistoryBuffer(model.history, FEATURE_DIM)

    def __call__(self, state: np.ndarray, embedding: np.ndarray, episode_start: bool) -> np.ndarray:
        if episode_start:
            self.buf.reset()
        h = torch.from_numpy(self.buf.push(np.concatenate([state, embedding]))[None])
        with torch.inference_mode():
            out = self.model(h)
            if self.kind == "ddm":
                out = self.head(torch.from_numpy(state[None].astype(np.float32)), out)
        return out.numpy()[0]
