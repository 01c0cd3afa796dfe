"""Policy runtimes: the shipped networks behind one small interface, on torch or onnxruntime.

Every runtime implements the rollout interface the evaluator and the companion loop both use:
``privileged`` / ``needs_camera`` flags, ``reset()`` at an episode start, and
``act(state, privileged, frame) -> action`` once per control tick. Runtimes keep their own history.

Backends: ``"onnx"`` imports only onnxruntime (no torch, no policies package) and is what a drone
runs; ``"torch"`` loads the ``.pt`` state dicts into :mod:`policies.networks` modules.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from skywire.models import IO_NAMES

log = logging.getLogger(__name__)

RUNTIMES = ("torch", "onnx")


def default_zoo() -> Path:
    """The shipped weights folder, found beside this package (no import of ``policies``)."""
    return Path(__file__).resolve().parent.parent / "policies" / "zoo"


class Model(Protocol):
    def __call__(self, **inputs: np.ndarray) -> dict[str, np.ndarray]: ...


class OnnxModel:
    """An onnxruntime session with named float32 inputs/outputs, single-threaded by default."""

    def __init__(self, path: Path, threads: int = 1) -> None:
        import onnxruntime as ort

        if not path.is_file():
            raise FileNotFoundError(f"model not found: {path} (run `skydodge export` first?)")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        self.outputs = [o.name for o in self.session.get_outputs()]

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
    if runtime == "onnx":
        return OnnxModel(zoo / f"{name}.onnx", threads)
    pt_name = {"teacher-head": "teacher"}.get(name, name)
    return TorchModel(zoo / f"{pt_name}.pt", name, threads)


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


POLICIES = ("teacher",)


def make_policy(name: str, runtime: str = "onnx", zoo: Path | None = None, threads: int = 1):  # noqa: ANN201
    """A runtime for a shipped policy by name."""
    if name == "teacher":
        return TeacherRuntime(runtime, zoo, threads)
    raise ValueError(f"unknown policy {name!r}; choose from {POLICIES}")
