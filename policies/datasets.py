"""Datasets rendered in the PyBullet world: detector frames (auto-labelled) and policy unrolls.

Detector frames: RGB camera frames with ground-truth boxes from the sim's geometry, recorded while
flying the teacher and the scripted controller with per-episode action noise and random start
gates, so the views match what a policy will see (approach, passage, turns, near-crashes).

Policy data: per control step of an unroll, the drone state s_t (13), the frozen detector's
embedding of the camera frame (128), and the teacher's labels: z_t (8) and action (4). Raw images
are not in the dataset; with ``store_frames`` each step's camera frame goes, PNG-compressed
(lossless, ≈ 4 kB), into a file beside it (``<name>.frames.npz``, :func:`frames_path`), so that
the data can be re-embedded by another detector (:func:`reembed_policy_data`) without flying it
again. Each dataset records which detector embedded it (``detector``, a fingerprint of its
weights, :func:`skydodge.policies.detector.fingerprint`); training refuses to mix embeddings of two
detectors, and a model keeps the fingerprint of its data. The flyer may be the teacher (round 0)
or a vision policy (DAgger rounds, the teacher still labels every step); with ``beta`` the
teacher's action is executed instead with that probability per step.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from skydodge.policies.detector import Detector, fingerprint
from skydodge.policies.networks import TeacherPolicy
from skydodge.simbridge.camera import CLASS_NAMES
from skydodge.simbridge.config import WorldConfig
from skydodge.simbridge.rewards import RewardConfig
from skydodge.simbridge.scripted import ScriptedController
from skydodge.simbridge.sim import PRIV_SLICE, STATE_SLICE

log = logging.getLogger(__name__)
MAX_OBJECTS = 8


def _bar(total: int, desc: str, progress: bool):  # noqa: ANN202
    if not progress:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="frame", dynamic_ncols=True, unit_scale=True)


def teacher_act(teacher: TeacherPolicy, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Teacher action (clipped) and z for one observation (33,)."""
    with torch.inference_mode():
        s = torch.as_tensor(obs[None, STATE_SLICE])
        z = teacher.mu(torch.as_tensor(obs[None, PRIV_SLICE]))
        a = teacher.head(s, z)
    return np.clip(a.numpy()[0], -1.0, 1.0), z.numpy()[0]


class _BatchedFrames:
    """Frames of the batched renderer (:mod:`skydodge.simbridge.render`): scenes recorded while flying,
    rendered and labelled together when the shard is written.

    With ``realism.camera``, each frame gets what :meth:`~skydodge.simbridge.world.PyBulletWorld.render_frame`
    gives a PyBullet one: the episode's mounting error on the camera's pose (so on the image and the labels
    alike) and its gain, contrast and noise, taken when the scene is recorded (never late or blurred)."""

    def __init__(self, world: WorldConfig) -> None:
        self.world = world
        self.rows: list[tuple] = []

    def record(self, sim) -> None:  # noqa: ANN001 - a PyBulletWorld
        eye, r_wc = sim.bullet.camera_pose(self.world.camera)  # with the episode's mounting error, if any
        cam = self.world.camera
        fx = None if sim.camera_fx is None else sim.camera_fx.later(0, (cam.height_px, cam.width_px, 3))
        self.rows.append((eye, r_wc, sim.gate_centres[0].copy(), sim.gate_yaws[0].copy(),
                          sim.projectile_positions()[0].copy(), sim.proj.active[0].copy(), int(sim.gate_idx[0]),
                          sim.phase, fx))

    def render(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        from skydodge.simbridge.render import Scenes, frame_labels, render_batch, seg_ids

        if not self.rows:
            return []
        cols = list(zip(*self.rows))
        scenes = Scenes(*(np.stack(c) for c in cols[:6]))
        out = render_batch(scenes, self.world)
        gate_ids, ball_ids = seg_ids(scenes.gate_yaws.shape[1], scenes.balls.shape[1])
        frames = []
        for i, (gi, phase, fx) in enumerate(zip(cols[6], cols[7], cols[8])):
            b, c = frame_labels(out.seg[i], gate_ids, gi, phase, scenes.balls[i], scenes.balls_active[i], ball_ids,
                                scenes.eye[i], scenes.r_wc[i], self.world)
            frames.append((out.rgb[i] if fx is None else fx(out.rgb[i]), b, c))
        self.rows = []
        return frames


def collect_detector_frames(world: WorldConfig, teacher: TeacherPolicy, n_frames: int, out_dir: str | Path,
                            seed: int = 0, every: int = 2, shard_size: int = 2000, fire_prob: float = 0.08,
                            progress: bool = True, renderer: str = "pybullet") -> dict:
    """Render ``n_frames`` labelled frames into ``out_dir/frames_XXXX.npz`` shards.

    ``renderer``: "pybullet" (TinyRenderer, the reference) or "batched" (:mod:`skydodge.simbridge.render`:
    the same flights, the frames rendered a shard at a time; same colours, segmentation and labels)."""
    from skydodge.simbridge.world import PyBulletWorld

    if renderer not in ("pybullet", "batched"):
        raise ValueError(f"renderer must be 'pybullet' or 'batched', got {renderer!r}")

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    w = world.model_copy(update={"projectiles": world.projectiles.model_copy(
        update={"enabled": True, "fire_prob_per_step": fire_prob})})
    sim = PyBulletWorld(w, RewardConfig.for_phase(3))
    scripted = ScriptedController(w.airframe)
    rng = np.random.default_rng(seed)
    images, boxes, classes = [], [], []
    shard, count, counts = 0, 0, np.zeros(len(CLASS_NAMES), np.int64)
    bar = _bar(n_frames, "frames", progress)

    batched = _BatchedFrames(w) if renderer == "batched" else None

    def add(rgb: np.ndarray, f_boxes: np.ndarray, f_classes: np.ndarray) -> None:
        m = min(len(f_classes), MAX_OBJECTS)
        bx = np.zeros((MAX_OBJECTS, 4), np.float32)
        cl = np.full(MAX_OBJECTS, -1, np.int8)
        bx[:m], cl[:m] = f_boxes[:m], f_classes[:m]
        images.append(rgb)
        boxes.append(bx)
        classes.append(cl)
        counts[:] += np.bincount(f_classes[:m], minlength=len(CLASS_NAMES))

    def flush() -> None:
        nonlocal shard, images, boxes, classes
        if batched is not None:
            for frame in batched.render():
                add(*frame)
        if images:
            np.savez_compressed(out / f"frames_{shard:04d}.npz", images=np.stack(images), boxes=np.stack(boxes),
                                classes=np.stack(classes))
            shard += 1
            images, boxes, classes = [], [], []

    try:
        while count < n_frames:
            start = int(rng.integers(0, w.course.n_gates)) if rng.random() < 0.4 else 0
            sim.reset(rng, start_gate=np.array([start]))
            use_teacher = rng.random() < 0.8
            # Small rotor noise varies the views; much more tumbles the drone into sky-only frames.
            noise = rng.uniform(0.0, 0.05)
            obs = sim.observe()[0]
            k = 0
            while count < n_frames:
                if k % every == 0:
                    if batched is None:
                        f = sim.render_frame()
                        add(f.rgb, f.boxes, f.classes)
                    else:
                        batched.record(sim)
                    count += 1
                    if bar is not None:
                        bar.update(1)
                    if len(images) + (len(batched.rows) if batched else 0) >= shard_size:
                        flush()
                a = teacher_act(teacher, obs)[0] if use_teacher else scripted(obs[None])[0]
                a = np.clip(a + rng.normal(0.0, noise, 4), -1.0, 1.0)
                o, _, term, trunc, _ = sim.step(a[None], rng)
                obs = o[0]
                k += 1
                if term[0] or trunc[0]:
                    break
        flush()
    finally:
        sim.close()
        if bar is not None:
            bar.close()
    return {"frames": count, "shards": shard, "objects": dict(zip(CLASS_NAMES, counts.tolist()))}


def frames_path(data_path: str | Path) -> Path:
    """Where a policy dataset's camera frames live: ``x.npz`` -> ``x.frames.npz``."""
    p = Path(data_path)
    return p.with_name(f"{p.stem}.frames.npz")


def write_frames(path: str | Path, pngs: list[bytes]) -> None:
    """PNG-encoded frames as one byte buffer (``png``) and the start of each (``offset``, one more
    than frames: frame i is ``png[offset[i]:offset[i + 1]]``); no pickled objects."""
    offset = np.zeros(len(pngs) + 1, np.int64)
    offset[1:] = np.cumsum([len(b) for b in pngs])
    np.savez(path, png=np.frombuffer(b"".join(pngs), np.uint8), offset=offset)


def read_frames(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(png buffer, offsets) of a frames file (:func:`write_frames`)."""
    with np.load(path) as f:
        return f["png"], f["offset"]


def concat_frames(paths: list[Path], out: str | Path) -> None:
    """One frames file holding ``paths``' frames in that order."""
    parts = [read_frames(p) for p in paths]
    starts = np.cumsum([0] + [len(b) for b, _ in parts[:-1]])
    offset = np.concatenate([[0]] + [o[1:] + s for (_, o), s in zip(parts, starts)]).astype(np.int64)
    np.savez(out, png=np.concatenate([b for b, _ in parts]), offset=offset)


def decode_frame(png: np.ndarray, offset: np.ndarray, i: int) -> np.ndarray:
    """Frame ``i`` as (H, W, 3) uint8 RGB."""
    import cv2

    bgr = cv2.imdecode(png[offset[i]:offset[i + 1]], cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"frame {i} does not decode")
    return bgr[:, :, ::-1]


def encode_frame_png(rgb: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def reembed_policy_data(data_path: str | Path, detector: Detector, out_path: str | Path, batch: int = 256,
                        progress: bool = True) -> dict:
    """A policy dataset with each step's embedding recomputed by ``detector`` from its stored frame.

    Everything else (states, labels, episodes) is copied; the frames file is copied beside the output
    too, so the result can be re-embedded again. Needs the dataset's frames (``store_frames``).
    """
    src = frames_path(data_path)
    if not src.is_file():
        raise FileNotFoundError(f"{data_path} has no stored frames ({src.name}); collect it with store_frames")
    with np.load(data_path) as f:
        data = {k: f[k] for k in f.files}
    png, offset = read_frames(src)
    n = len(data["embedding"])
    if len(offset) != n + 1:
        raise ValueError(f"{src.name} holds {len(offset) - 1} frames for {n} steps")
    emb = np.empty_like(data["embedding"])
    bar = _bar(n, "re-embed", progress)
    with torch.inference_mode():
        for s in range(0, n, batch):
            rgb = np.stack([decode_frame(png, offset, i) for i in range(s, min(n, s + batch))])
            img = torch.from_numpy(rgb).permute(0, 3, 1, 2).float().div_(255.0)
            emb[s:s + len(rgb)] = detector(img)[1].numpy()
            if bar is not None:
                bar.update(len(rgb))
    if bar is not None:
        bar.close()
    data["embedding"] = emb
    data["detector"] = np.array(fingerprint(detector))
    np.savez_compressed(out_path, **data)
    dst = frames_path(out_path)
    if dst.resolve() != src.resolve():
        import shutil

        shutil.copyfile(src, dst)
    return {"steps": n, "frames": str(dst)}


def embed_frame(detector: Detector, rgb: np.ndarray) -> np.ndarray:
    with torch.inference_mode():
        img = torch.from_numpy(rgb).permute(2, 0, 1)[None].float().div_(255.0)
        return detector(img)[1].numpy()[0]


def collect_policy_data(world: WorldConfig, teacher: TeacherPolicy, detector: Detector, n_steps: int,
                        out_path: str | Path, seed: int = 0, projectiles_prob: float = 0.5,
                        flyer: Callable[[np.ndarray, np.ndarray, bool], np.ndarray] | None = None,
                        beta: float = 0.0, progress: bool = True, store_frames: bool = False) -> dict:
    """Unroll in the PyBullet world with the camera; write one ``.npz`` with per-step records.

    ``flyer(state, embedding, episode_start) -> action`` flies instead of the teacher when given
    (DAgger); every step is still labelled with the teacher's z and action. ``store_frames``: also
    write each step's camera frame (:func:`frames_path`).
    """
    from skydodge.simbridge.world import PyBulletWorld

    sims = {p: PyBulletWorld(world.with_projectiles(p), RewardConfig.for_phase(3 if p else 2)) for p in (False, True)}
    rng = np.random.default_rng(seed)
    rec: dict[str, list] = {k: [] for k in ("state", "embedding", "z", "action", "episode", "step", "privileged")}
    pngs: list[bytes] = []
    ep, count = 0, 0
    stats = {"episodes": 0, "gates": [], "projectiles": 0}
    bar = _bar(n_steps, "steps", progress)
    try:
        while count < n_steps:
            sim = sims[bool(rng.random() < projectiles_prob)]
            sim.reset(rng)
            obs = sim.observe()[0]
            k = 0
            while count < n_steps:
                rgb = sim.render_frame().rgb
                emb = embed_frame(detector, rgb)
                if store_frames:
                    pngs.append(encode_frame_png(rgb))
                a_t, z_t = teacher_act(teacher, obs)
                rec["state"].append(obs[STATE_SLICE])
                rec["privileged"].append(obs[PRIV_SLICE])
                rec["embedding"].append(emb)
                rec["z"].append(z_t)
                rec["action"].append(a_t)
                rec["episode"].append(ep)
                rec["step"].append(k)
                a = a_t
                if flyer is not None and rng.random() >= beta:
                    a = np.clip(flyer(obs[STATE_SLICE], emb, k == 0), -1.0, 1.0)
                o, _, term, trunc, _ = sim.step(a[None], rng)
                obs = o[0]
                k += 1
                count += 1
                if bar is not None:
                    bar.update(1)
                if term[0] or trunc[0]:
                    break
            stats["episodes"] += 1
            stats["gates"].append(int(sim.gates_passed[0]))
            stats["projectiles"] += int(sim.fired_total[0])
            ep += 1
    finally:
        for s in sims.values():
            s.close()
        if bar is not None:
            bar.close()
    arrays = {k: np.asarray(v, dtype=np.int32 if k in ("episode", "step") else np.float32) for k, v in rec.items()}
    arrays["detector"] = np.array(fingerprint(detector))  # which detector embedded the frames
    np.savez_compressed(out_path, **arrays)
    if store_frames:
        write_frames(frames_path(out_path), pngs)
    return {"steps": count, "episodes": stats["episodes"], "gates_mean": float(np.mean(stats["gates"])),
            "projectiles": stats["projectiles"]}
