"""The whole vision pipeline in one reproducible function (``skydodge train vision``).

1. Detector frames rendered while flying the teacher and the scripted controller (auto-labelled).
2. Detector trained from scratch; mAP@0.5 per class on a held-out split.
3. Policy data round 0: the teacher flies, every step stores [s_t, embedding, z_t, a_t].
4. DDM and both students trained by MSE on all data so far.
5. DAgger rounds: the DDMP (or a student) flies, the teacher labels what it visits; retrain.

:func:`dagger` runs further DAgger rounds from any DDM on top of existing data (``skydodge train
dagger``): how the shipped DDM went on from the pipeline's last round.

Every step writes into ``out_dir`` and is skipped when its output already exists, so an
interrupted run resumes where it stopped.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from skydodge.policies.datasets import collect_detector_frames, collect_policy_data, concat_frames, frames_path
from skydodge.policies.detector_train import V1_DESIGN, DetectorTrainConfig, train_detector
from skydodge.policies.pool import PoolConfig, die_with_parent  # noqa: F401 - die_with_parent: re-exported
from skydodge.policies.students import (
    StudentTrainConfig,
    TorchVisionFlyer,
    check_same_head,
    dataset_detector,
    load_checkpoint,
    load_history_model,
    same_detector,
    train_history_model,
)
from skydodge.policies.teacher import load_teacher, teacher_world
from skydodge.simbridge.config import WorldConfig

log = logging.getLogger(__name__)


class VisionConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    detector_frames: int = Field(16_000, ge=10)
    detector: DetectorTrainConfig = DetectorTrainConfig(epochs=30, **V1_DESIGN)  # v1's embedding
    round0_steps: int = Field(80_000, ge=10)
    dagger_rounds: int = Field(7, ge=0)
    dagger_steps: int = Field(30_000, ge=10)
    dagger_beta: tuple[float, ...] = Field((0.5, 0.25, 0.1, 0.0),
                                           description="teacher-action probability per round (last one repeats)")
    history: int = Field(12, ge=1)
    ddm_epochs: int = Field(10, ge=1)
    ddm_finetune_epochs: int = Field(2, ge=1)
    student_epochs: int = Field(4, ge=1)
    students: tuple[str, ...] = ("student-tcn", "student-transformer")
    workers: int = Field(2, ge=1, le=64, description="processes rendering policy data in parallel")
    store_frames: bool = Field(False, description="keep each policy step's camera frame (PNG, beside the data) "
                                                  "so another detector can re-embed it: skydodge dataset reembed")
    seed: int = 0
    world: WorldConfig = WorldConfig()


def _collect_worker(world_json: dict, teacher_path: str, detector_path: str, ddm_path: str | None,
                    n_steps: int, out_path: str, seed: int, beta: float, progress: bool,
                    store_frames: bool = False) -> dict:
    """One process's share of a policy dataset (module level so it pickles for spawn)."""
    import torch
    from skydodge.policies.networks import build_exportable, load_detector

    torch.set_num_threads(1)
    teacher, _ = load_teacher(teacher_path)
    detector = load_detector(detector_path)
    flyer = None
    if ddm_path is not None:  # a DDM (its DDMP flies) or a student
        model, blob = load_history_model(ddm_path)
        head = None
        if blob["kind"] == "ddm":
            head = build_exportable("ddm-head", blob).eval() if "head_state_dict" in blob else teacher.head
        flyer = TorchVisionFlyer(model, blob["kind"], head)
    return collect_policy_data(WorldConfig.model_validate(world_json), teacher, detector, n_steps, out_path,
                               seed=seed, flyer=flyer, beta=beta, progress=progress, store_frames=store_frames)


def _collect_share(task: tuple, shared: dict | None = None) -> tuple[dict, bytes, bytes | None]:
    """One share of a policy dataset, in a pool's worker: its info and the bytes of its part files (so the
    share may be rendered on another machine; ``shared``: the checkpoints shipped to it, by file name)."""
    import tempfile

    world_json, teacher_path, detector_path, ddm_path, n_steps, seed, beta, progress, store_frames = task
    if shared is not None:  # on Ray: the checkpoints came through the object store, written out once here
        from skydodge.policies.pool import unpacked_folder

        folder = Path(unpacked_folder(shared))
        teacher_path, detector_path = str(folder / "teacher.pt"), str(folder / "detector.pt")
        ddm_path = None if ddm_path is None else str(folder / "flyer.pt")
    with tempfile.TemporaryDirectory(prefix="skydodge-share-") as tmp:
        part = Path(tmp) / "part.npz"
        info = _collect_worker(world_json, teacher_path, detector_path, ddm_path, n_steps, str(part), seed, beta,
                               progress, store_frames)
        return info, part.read_bytes(), frames_path(part).read_bytes() if store_frames else None


def share_plan(total: int, shares: int, seed: int, plain_single: bool = False) -> list[tuple[int, int]]:
    """(count, seed) of each share of a dataset of ``total`` items in ``shares`` shares (at most ``total``):
    near-equal counts, the first ones one more; share i seeded ``seed * 1000 + i``. With ``plain_single`` a
    dataset of one share is seeded ``seed`` itself: the one random stream of ``skydodge dataset policy`` and
    ``dataset detector`` without ``--shares`` (``train vision`` / ``train dagger`` seed even one share
    ``seed * 1000``)."""
    n = min(shares, total)
    if plain_single and n == 1:
        return [(total, seed)]
    return [(total // n + (i < total % n), seed * 1000 + i) for i in range(n)]


def collect_parallel(world: WorldConfig, workers: int, teacher_path: str | Path, detector_path: Path, n_steps: int,
                     out_path: Path, seed: int, ddm_path: Path | None = None, beta: float = 0.0,
                     progress: bool = True, store_frames: bool = False, pool: PoolConfig | None = None,
                     plain_single: bool = False) -> dict:
    """Render a policy dataset in ``workers`` shares (:func:`share_plan`: share i seeded ``seed * 1000 + i``); merge
    into ``out_path`` (and, with ``store_frames``, the camera frames into
    :func:`skydodge.policies.datasets.frames_path`).

    The shares run on ``pool`` (:mod:`skydodge.policies.pool`; default: ``workers`` local processes), so the
    data depends on ``workers`` only, not on where the shares ran (local processes or Ray: the same arrays).
    On Ray the checkpoints go through the object store and each share's data comes back as bytes.
    Rendering is single-threaded in PyBullet, so N processes give close to N× on N cores.
    """
    from skydodge.policies.pool import pack_files, run_tasks
    from skydodge.policies.students import load_policy_data

    plan = share_plan(n_steps, workers, seed, plain_single)
    n = len(plan)
    parts = [out_path.with_name(f"{out_path.stem}.part{i}.npz") for i in range(n)]
    tasks = [(world.model_dump(mode="json"), str(teacher_path), str(detector_path),
              None if ddm_path is None else str(ddm_path), steps, share_seed, beta,
              progress and i == 0 and not (pool and pool.ray), store_frames)
             for i, (steps, share_seed) in enumerate(plan)]
    pool = pool or PoolConfig(workers=n)
    shared = None
    if pool.ray:
        named = {"teacher.pt": teacher_path, "detector.pt": detector_path}
        shared = pack_files(named | ({"flyer.pt": ddm_path} if ddm_path is not None else {}))
    results = run_tasks(_collect_share, tasks, pool, shared=shared, desc="shares", progress=progress and bool(pool.ray))
    infos = []
    for part, (info, data, frames) in zip(parts, results):
        part.write_bytes(data)
        if frames is not None:
            frames_path(part).write_bytes(frames)
        infos.append(info)
    np.savez_compressed(out_path, **load_policy_data(parts))
    if store_frames:  # in the order load_policy_data concatenates the parts
        concat_frames([frames_path(p) for p in parts], frames_path(out_path))
        for p in parts:
            frames_path(p).unlink()
    for p in parts:
        p.unlink()
    gates = [i["gates_mean"] * i["episodes"] for i in infos]
    info = {"steps": sum(i["steps"] for i in infos), "episodes": sum(i["episodes"] for i in infos),
            "projectiles": sum(i["projectiles"] for i in infos), "workers": n}
    info["gates_mean"] = float(sum(gates) / max(1, info["episodes"]))
    out_path.with_suffix(".json").write_text(json.dumps(info, indent=2))
    log.info("%s: %s", out_path.name, info)
    return info


def _detector_share(task: tuple, shared: dict | None = None) -> tuple[dict, list[bytes]]:
    """One share of a detector dataset, in a pool's worker: its info and the bytes of its shards, in order
    (``shared``: the teacher checkpoint shipped to it, on Ray)."""
    import tempfile

    import torch

    world_json, teacher_path, n_frames, seed, options = task
    if shared is not None:
        from skydodge.policies.pool import unpacked_folder

        teacher_path = str(Path(unpacked_folder(shared)) / "teacher.pt")
    torch.set_num_threads(1)  # as a policy data share: the same teacher arithmetic in every backend
    teacher, _ = load_teacher(teacher_path)
    with tempfile.TemporaryDirectory(prefix="skydodge-share-") as tmp:
        info = collect_detector_frames(WorldConfig.model_validate(world_json), teacher, n_frames, tmp, seed=seed,
                                       **options)
        return info, [p.read_bytes() for p in sorted(Path(tmp).glob("frames_*.npz"))]


def collect_detector_parallel(world: WorldConfig, shares: int, teacher_path: str | Path, n_frames: int,
                              out_dir: str | Path, seed: int = 0, pool: PoolConfig | None = None,
                              progress: bool = True, **options: Any) -> dict:
    """Render a detector dataset (:func:`skydodge.policies.datasets.collect_detector_frames`) in ``shares`` shares
    (:func:`share_plan` with ``plain_single``: share i renders its frames with seed ``seed * 1000 + i``, a single
    share with ``seed``, the plain command's stream) on ``pool`` (default: a local process per share).

    Each share writes its own shards; they are merged in share order into ``out_dir/frames_XXXX.npz``, named
    consecutively (:func:`skydodge.policies.detector_data.load_frames` reads them in that order), and the info's
    counts are summed. The data depends on ``shares`` and ``seed`` only, not on where the shares ran.
    ``options``: the rest of ``collect_detector_frames``' keywords (``every``, ``shard_size``, ``fire_prob``,
    ``renderer``), the same for every share."""
    from skydodge.policies.pool import pack_files, run_tasks
    from skydodge.simbridge.camera import CLASS_NAMES

    plan = share_plan(n_frames, shares, seed, plain_single=True)
    tasks = [(world.model_dump(mode="json"), str(teacher_path), count, share_seed,
              options | {"progress": progress and i == 0 and not (pool and pool.ray)})
             for i, (count, share_seed) in enumerate(plan)]
    pool = pool or PoolConfig(workers=len(plan))
    shared = pack_files({"teacher.pt": teacher_path}) if pool.ray else None
    results = run_tasks(_detector_share, tasks, pool, shared=shared, desc="shares",
                        progress=progress and bool(pool.ray))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    shard = 0
    for _, shards in results:
        for data in shards:
            (out / f"frames_{shard:04d}.npz").write_bytes(data)
            shard += 1
    objects = {name: sum(info["objects"][name] for info, _ in results) for name in CLASS_NAMES}
    info = {"frames": sum(i["frames"] for i, _ in results), "shards": shard, "objects": objects, "shares": len(plan)}
    log.info("%s: %s", out.name, info)
    return info


def _step(path: Path, what: str) -> bool:
    if path.exists():
        log.info("%s: %s exists, skipping", what, path)
        return False
    log.info("%s -> %s", what, path)
    return True


def train_vision(cfg: VisionConfig, teacher_path: str | Path, out_dir: str | Path,
                 progress: bool = True, pool: PoolConfig | None = None) -> dict[str, Any]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    teacher, blob = load_teacher(teacher_path)
    cfg = cfg.model_copy(update={"world": teacher_world(cfg.world, blob, str(teacher_path))})  # its action space
    (out / "vision_config.json").write_text(json.dumps(cfg.model_dump(mode="json"), indent=2))
    report: dict[str, Any] = {"teacher": str(teacher_path), "wall_s": {}}
    t0 = time.time()

    frames_dir = out / "detector_frames"
    if _step(frames_dir / "done.json", "detector frames"):
        t = time.time()
        info = collect_detector_frames(cfg.world, teacher, cfg.detector_frames, frames_dir, seed=cfg.seed,
                                       progress=progress)
        info["wall_s"] = round(time.time() - t, 1)
        (frames_dir / "done.json").write_text(json.dumps(info, indent=2))
    det_path = out / "detector.pt"
    if _step(det_path, "detector"):
        train_detector(frames_dir, det_path, cfg.detector, progress=progress)
    data = [out / "policy_round0.npz"]
    if _step(data[0], "policy data round 0 (teacher flies)"):
        collect_parallel(cfg.world, cfg.workers, teacher_path, det_path, cfg.round0_steps, data[0], seed=cfg.seed + 100,
                         progress=progress, store_frames=cfg.store_frames, pool=pool)

    def fit(kind: str, epochs: int, init: Path | None, path: Path) -> None:
        arch = "tcn" if kind == "student-tcn" else "transformer"
        sc = StudentTrainConfig(kind=kind, arch=arch, history=cfg.history, epochs=epochs, seed=cfg.seed)
        train_history_model(data, path, sc, init=init, progress=progress, teacher=teacher,
                            world=blob.get("world"))  # the teacher's: its action space

    ddm_path = out / "ddm_round0.pt"
    if _step(ddm_path, "DDM round 0"):
        fit("ddm", cfg.ddm_epochs, None, ddm_path)
    for r in range(1, cfg.dagger_rounds + 1):
        d = out / f"policy_round{r}.npz"
        if _step(d, f"DAgger round {r} data (DDMP flies)"):
            beta = cfg.dagger_beta[min(r - 1, len(cfg.dagger_beta) - 1)]
            collect_parallel(cfg.world, cfg.workers, teacher_path, det_path, cfg.dagger_steps, d,
                             seed=cfg.seed + 100 + r, ddm_path=ddm_path, beta=beta, progress=progress,
                             store_frames=cfg.store_frames, pool=pool)
        data.append(d)
        nxt = out / f"ddm_round{r}.pt"
        if _step(nxt, f"DDM round {r}"):
            fit("ddm", cfg.ddm_finetune_epochs, ddm_path, nxt)
        ddm_path = nxt
    shutil.copyfile(ddm_path, out / "ddm.pt")  # the last round is the shipped DDM
    report["ddm"] = str(out / "ddm.pt")
    for kind in cfg.students:
        p = out / f"{kind}.pt"
        if _step(p, kind):
            fit(kind, cfg.student_epochs, None, p)
        report[kind] = str(p)
    report["wall_s"]["total"] = round(time.time() - t0, 1)
    (out / "vision_report.json").write_text(json.dumps(report, indent=2))
    return report


class DaggerConfig(BaseModel):
    """More DAgger rounds from a given DDM or student: it flies (no teacher mixing), the teacher labels, fine-tune."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    rounds: int = Field(4, ge=1)
    steps: int = Field(30_000, ge=10, description="policy steps rendered per round")
    epochs: int = Field(2, ge=0, description="fine-tune epochs per round, on all data so far (lr halves each third); "
                        "0: fly and label only (the rounds' data, no fine-tune)")
    lr: float = Field(6.25e-5, gt=0.0)
    beta: float = Field(0.0, ge=0.0, le=1.0, description="probability that the teacher's action is flown")
    workers: int = Field(2, ge=1, le=64)
    history: int = Field(12, ge=1)
    store_frames: bool = Field(False, description="keep each step's camera frame beside the data (VisionConfig)")
    action_weight: float = Field(1.0, ge=0.0, description="DDM fine-tunes: weight of the action-space loss")
    distill_from: str | None = Field(None, description="fine-tune on this trained model's outputs instead of the "
                                     "teacher's labels: DAgger for a model distilled from it (same kind)")
    seed: int = 200
    world: WorldConfig = WorldConfig()


def dagger(cfg: DaggerConfig, teacher_path: str | Path, detector_path: str | Path, ddm_path: str | Path,
           data: list[str | Path], out_dir: str | Path, progress: bool = True,
           pool: PoolConfig | None = None) -> dict[str, Any]:
    """Rounds ``1..cfg.rounds`` into ``out_dir`` (``policy_r.npz``, ``ddm_r.pt``; resumable); ``ddm.pt`` = the last.

    Each round the current DDMP flies ``cfg.steps`` steps, the teacher labels them, and the DDM is
    fine-tuned from its current weights on ``data`` plus every round so far. ``ddm_path`` may also be
    a student checkpoint: then the student flies and is fine-tuned (the files keep the ``ddm`` names).
    With ``cfg.distill_from`` the fine-tunes learn that model's outputs on all the data instead of the
    teacher's labels (the teacher still labels the rounds' data, which keeps them usable either way).
    With ``cfg.epochs`` = 0 it only flies and labels: the start flies every round, no DDM is written.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    teacher, blob = load_teacher(teacher_path)
    cfg = cfg.model_copy(update={"world": teacher_world(cfg.world, blob, str(teacher_path))})  # its action space
    (out / "dagger_config.json").write_text(json.dumps(cfg.model_dump(mode="json"), indent=2))
    all_data = [Path(d) for d in data]
    current = Path(ddm_path)
    start = load_checkpoint(current)
    kind = start["kind"]  # ddm or a student: what flies is what is fine-tuned
    # Before flying: the model, the data and the detector given must share one embedding.
    from skydodge.policies.detector import fingerprint
    from skydodge.policies.networks import load_detector

    source = {cfg.distill_from: load_checkpoint(cfg.distill_from).get("detector")} if cfg.distill_from else {}
    same_detector({str(detector_path): fingerprint(load_detector(detector_path)), str(current): start.get("detector"),
                   **{str(d): dataset_detector(d) for d in all_data}, **source})
    if kind == "ddm" and not cfg.distill_from and cfg.epochs:  # before flying: fine-tunes use the teacher's head
        check_same_head(start, teacher.head, current)
    rounds = []
    for r in range(1, cfg.rounds + 1):
        d = out / f"policy_{r}.npz"
        if _step(d, f"DAgger round {r} data (DDMP flies)"):
            collect_parallel(cfg.world, cfg.workers, teacher_path, Path(detector_path), cfg.steps, d, seed=cfg.seed + r,
                             ddm_path=current, beta=cfg.beta, progress=progress, store_frames=cfg.store_frames,
                             pool=pool)
        all_data.append(d)
        gates = json.loads(d.with_suffix(".json").read_text())["gates_mean"]
        if not cfg.epochs:
            rounds.append({"round": r, "flown_by": str(current), "gates_mean": gates})
            continue
        nxt = out / f"ddm_{r}.pt"
        if _step(nxt, f"DDM round {r}"):
            sc = StudentTrainConfig(kind=kind, history=cfg.history, epochs=cfg.epochs, lr=cfg.lr, seed=cfg.seed + r,
                                    action_weight=cfg.action_weight)
            # A distilled DDM trains through its source's head, not the teacher's.
            train_history_model(all_data, nxt, sc, init=current, progress=progress,
                                teacher=None if cfg.distill_from else teacher, distill_from=cfg.distill_from)
        rounds.append({"round": r, "flown_by": str(current), "gates_mean": gates,
                       "ddm": str(nxt), "val": json.loads(nxt.with_suffix(".json").read_text())["final"]})
        current = nxt
    if cfg.epochs:
        shutil.copyfile(current, out / "ddm.pt")
        shutil.copyfile(current.with_suffix(".json"), out / "ddm.json")
    report = {"start": str(ddm_path), "kind": kind, "data": [str(d) for d in data], "rounds": rounds,
              "ddm": str(out / "ddm.pt") if cfg.epochs else None}
    (out / "dagger_report.json").write_text(json.dumps(report, indent=2))
    return report
