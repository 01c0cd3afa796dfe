"""Policy runtimes: the shipped networks behind one small interface, on torch or onnxruntime.

Every runtime implements the rollout interface the evaluator and the companion loop both use:
``privileged`` / ``needs_camera`` flags, ``reset()`` at an episode start, and
``act(state, privileged, frame) -> action`` once per control tick. Runtimes keep their own history.

Backends: ``"onnx"`` imports only onnxruntime (no torch, no policies package) and is what a drone
runs; ``"onnx-int8"`` is the same with the int8-weight graphs of :data:`skywire.models.INT8_ARTIFACTS`
(the DDM: a shorter tick); ``"torch"`` loads the ``.pt`` state dicts into :mod:`policies.networks` modules.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from skywire.models import IO_NAMES, RUNTIMES, checkpoint_of, onnx_file

log = logging.getLogger(__name__)


def default_zoo() -> Path:
    """The shipped weights folder, found beside this package (no import of ``policies``)."""
    return Path(__file__).resolve().parent.parent / "policies" / "zoo"


class Model(Protocol):
    def __call__(self, **inputs: np.ndarray) -> dict[str, np.ndarray]: ...


class OnnxModel:
    """An onnxruntime session with named float32 inputs/outputs, single-threaded by default.

    ``batch`` fixes the graphs' dynamic batch axis (onboard, one sample per tick: 1), so that
    onnxruntime folds the shape arithmetic away at load time; ``None`` keeps it dynamic.
    """

    def __init__(self, path: Path, threads: int = 1, batch: int | None = 1) -> None:
        import onnxruntime as ort

        if not path.is_file():
            raise FileNotFoundError(f"model not found: {path} (run `skydodge export` first?)")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if batch is not None:
            opts.add_free_dimension_override_by_name("batch", batch)
        self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        self.outputs = [o.name for o in self.session.get_outputs()]
        # The detector whose embedding this graph makes or reads, from the float graph's export card.
        card = path.with_name(path.name.split(".")[0] + ".card.json")
        self.detector_fingerprint = json.loads(card.read_text()).get("detector_fingerprint") if card.is_file() else None
        shape = self.session.get_inputs()[0].shape
        self.history_len = shape[1] if len(shape) == 3 and isinstance(shape[1], int) else None

    def __call__(self, **inputs: np.ndarray) -> dict[str, np.ndarray]:
        feed = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in inputs.items()}
        return dict(zip(self.outputs, self.session.run(None, feed)))


class TorchModel:
    """A :mod:`policies.networks` module behind the same named-array interface as :class:`OnnxModel`."""

    def __init__(self, path: Path, name: str, threads: int = 1) -> None:
        import torch

        from policies.networks import build_exportable

        if not path.is_file():
            raise FileNotFoundError(f"model not found: {path}")
        torch.set_num_threads(threads)
        self._torch = torch
        blob = torch.load(path, map_location="cpu", weights_only=True)
        self.module = build_exportable(name, blob)
        self.module.eval()
        self.inputs, self.outputs = IO_NAMES[name]
        self.history_len = getattr(self.module, "history", None)
        if name == "detector":
            from policies.detector import fingerprint

            self.detector_fingerprint = fingerprint(self.module)
        else:
            self.detector_fingerprint = blob.get("detector")

    def __call__(self, **inputs: np.ndarray) -> dict[str, np.ndarray]:
        torch = self._torch
        with torch.inference_mode():
            args = [torch.as_tensor(np.asarray(inputs[k], dtype=np.float32)) for k in self.inputs]
            out = self.module(*args)
        out = out if isinstance(out, tuple) else (out,)
        return {k: v.numpy() for k, v in zip(self.outputs, out)}


def load_model(name: str, runtime: str = "onnx", zoo: Path | None = None, threads: int = 1) -> Model:
    if runtime not in RUNTIMES:
        raise ValueError(f"runtime must be one of {RUNTIMES}, got {runtime!r}")
    zoo = zoo or default_zoo()
    if runtime != "torch":
        return OnnxModel(zoo / onnx_file(name, runtime), threads)
    return TorchModel(zoo / f"{checkpoint_of(name)}.pt", name, threads)


class TeacherRuntime:
    """The privileged teacher: reads the SITL-only privileged vector. Not for a real drone."""

    privileged = True
    needs_camera = False

    def __init__(self, runtime: str = "onnx", zoo: Path | None = None, threads: int = 1) -> None:
        self.model = load_model("teacher", runtime, zoo, threads)

    def reset(self) -> None:
        pass

    def act(self, state: np.ndarray, privileged: np.ndarray | None, frame: Any | None) -> np.ndarray:
        if privileged is None:
            raise ValueError("the teacher needs the privileged vector (SITL ground truth)")
        out = self.model(state=state[None], privileged=privileged[None])
        return np.clip(out["action"][0], -1.0, 1.0)


DETECTOR_HW = (120, 160)
FEATURE_DIM = 13 + 128


def image_tensor(frame: Any) -> np.ndarray:
    """Camera frame (``.rgb`` or an array, H x W x 3 uint8) -> (1, 3, 120, 160) float32 in [0, 1]."""
    rgb = np.asarray(getattr(frame, "rgb", frame))
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an H x W x 3 RGB frame, got shape {rgb.shape}")
    if rgb.shape[:2] != DETECTOR_HW:
        import cv2

        rgb = cv2.resize(rgb, (DETECTOR_HW[1], DETECTOR_HW[0]), interpolation=cv2.INTER_AREA)
    return (rgb.transpose(2, 0, 1)[None].astype(np.float32)) * (1.0 / 255.0)


class VisionRuntime:
    """Camera + IMU only: detector embedding -> k-step history -> student (action) or DDMP (z -> head)."""

    privileged = False
    needs_camera = True

    def __init__(self, kind: str, runtime: str = "onnx", zoo: Path | None = None, threads: int = 1) -> None:
        if kind not in ("student-tcn", "student-transformer", "ddmp"):
            raise ValueError(f"unknown vision policy {kind!r}")
        self.kind = kind
        self.detector = load_model("detector", runtime, zoo, threads)
        self.model = load_model("ddm" if kind == "ddmp" else kind, runtime, zoo, threads)
        # The DDMP flies the head its DDM was trained through (shipped with the DDM), so a retrained
        # teacher does not silently change it.
        self.head = load_model("ddm-head", runtime, zoo, threads) if kind == "ddmp" else None
        made, read = self.detector.detector_fingerprint, self.model.detector_fingerprint
        if made is not None and read is not None and made != read:
            # A vision policy flies only the embedding it was trained on: another detector's is noise to it.
            raise ValueError(f"{kind} was trained on the embedding of detector {read}, but this zoo's detector "
                             f"is {made}: ship the detector it was trained with")
        from companion.telemetry import TickTimer
        from skywire.history import HistoryBuffer

        self.history = HistoryBuffer(self.model.history_len or 12, FEATURE_DIM)
        # Per-stage compute of each act() (s): where a control tick's time goes.
        self.stages = {"image": TickTimer(), "detector": TickTimer(), "model": TickTimer()}
        if self.head is not None:
            self.stages["head"] = TickTimer()

    def reset(self) -> None:
        self.history.reset()

    def embed(self, frame: Any) -> np.ndarray:
        return self.detector(image=image_tensor(frame))["embedding"][0]

    def stage_ms(self) -> dict[str, dict[str, float | int]]:
        """p50/p99/max ms of each stage of act(): frame to tensor, detector, history model, head."""
        return {k: t.summary_ms() for k, t in self.stages.items()}

    def act(self, state: np.ndarray, privileged: np.ndarray | None, frame: Any | None) -> np.ndarray:
        if frame is None:
            raise ValueError(f"{self.kind} needs a camera frame every tick")
        st, clock = self.stages, time.perf_counter
        t0 = clock()
        image = image_tensor(frame)
        t1 = clock()
        emb = self.detector(image=image)["embedding"][0]
        t2 = clock()
        state32 = np.asarray(state, np.float32)
        hist = self.history.push(np.concatenate([state32, emb]))[None]
        out = self.model(history=hist)
        t3 = clock()
        st["image"].add(t1 - t0)
        st["detector"].add(t2 - t1)
        st["model"].add(t3 - t2)
        if self.head is None:
            return np.clip(out["action"][0], -1.0, 1.0)
        action = self.head(state=state32[None], z=out["z"])["action"][0]
        st["head"].add(clock() - t3)
        return np.clip(action, -1.0, 1.0)


VISION_POLICIES = ("student-tcn", "student-transformer", "ddmp")  # camera + IMU only
POLICIES = ("teacher",) + VISION_POLICIES


def make_policy(name: str, runtime: str = "onnx", zoo: Path | None = None, threads: int = 1):  # noqa: ANN201
    """A runtime for a shipped policy by name."""
    if name == "teacher":
        return TeacherRuntime(runtime, zoo, threads)
    if name in VISION_POLICIES:
        return VisionRuntime(name, runtime, zoo, threads)
    raise ValueError(f"unknown policy {name!r}; choose from {POLICIES}")
