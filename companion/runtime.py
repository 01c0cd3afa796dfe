"""Policy runtimes: the shipped networks behind one small interface, on torch or onnxruntime.

Every runtime implements the rollout interface the evaluator and the companion loop both use:
``privileged`` / ``needs_camera`` flags, ``reset()`` at an episode start, and
``act(state, privileged, frame) -> action`` once per control tick. Runtimes keep their own history.
The shipped runtimes also have ``warm()``: the last tick's inference again, result dropped, which
the companion runs just before a tick so that the tick finds the weights in the CPU caches.

Backends: ``"onnx"`` imports only onnxruntime (no torch, no policies package) and is what a drone
runs; ``"onnx-int8"`` is the same with the int8-weight graphs of :data:`skydodge.skywire.models.INT8_ARTIFACTS`
(the DDM: a shorter tick); ``"torch"`` loads the ``.pt`` state dicts into torch modules. This package
provides only the onnx backends; ``torch`` comes from :mod:`skydodge.policies.torch_runtime` through the
``skydodge.runtimes`` entry point, so ``companion`` imports neither torch nor ``policies``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from skydodge.skywire.config import ConfigError
from skydodge.skywire.contract import FEATURE_DIM, IMAGE_HW
from skydodge.skywire.models import (
    ACTION_METADATA,
    ACTIONS,
    POLICIES,
    RUNTIMES,
    VISION_POLICIES,
    onnx_file,
    pipeline_of,
)

log = logging.getLogger(__name__)


def default_zoo() -> Path:
    """The shipped weights folder, found beside this package (no import of ``policies``)."""
    return Path(__file__).resolve().parent.parent / "policies" / "zoo"


class Model(Protocol):
    def __call__(self, **inputs: np.ndarray) -> dict[str, np.ndarray]: ...


class ModelFileError(ValueError):
    """A model file that exists but does not load (corrupt, truncated, not a model)."""


def corrupt(path: Path, exc: BaseException) -> ModelFileError:
    detail = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__
    return ModelFileError(f"model {path.name} in {path.parent} is corrupt or truncated ({detail})")


class ActionMismatch(ConfigError):
    """A policy asked to fly in an action space it was not trained for (a CTBR policy's outputs taken as
    rotor commands, or the other way round): never flown, refused with both named."""


def check_action(policy: Any, action: str, given: str, hint: str = "") -> None:
    """Refuse ``policy`` where ``action`` is asked for (``given``: who asks, for the message) and it commands
    another action space (its ``commands``, from its file; a policy without one, the scripted, flies any)."""
    own = getattr(policy, "commands", None)
    if own is not None and own != action:
        raise ActionMismatch(f"{given} asks for action {action}, but policy {getattr(policy, 'name', '?')} commands "
                             f"{own} (its {getattr(policy, 'source', 'file')} says so)" + (f"; {hint}" if hint else ""))


class OnnxModel:
    """An onnxruntime session with named float32 inputs/outputs, single-threaded by default.

    ``batch`` fixes the graphs' dynamic batch axis (onboard, one sample per tick: 1), so that
    onnxruntime folds the shape arithmetic away at load time; ``None`` keeps it dynamic.
    ``commands``: what the graph's action output commands (its metadata's, :data:`ACTION_METADATA`;
    a graph exported before the CTBR action has none: rotors).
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
        try:
            self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own types (InvalidProtobuf, Fail, ...)
            raise corrupt(path, exc) from None
        self.outputs = [o.name for o in self.session.get_outputs()]
        self.history_len = history_len({i.name: i.shape for i in self.session.get_inputs()})
        self.source = str(path)
        self.commands = self.session.get_modelmeta().custom_metadata_map.get(ACTION_METADATA, "rotors")
        if self.commands not in ACTIONS:
            raise ModelFileError(f"model {path.name} in {path.parent} records action {self.commands!r}, "
                                 f"not one of {ACTIONS}")

    def __call__(self, **inputs: np.ndarray) -> dict[str, np.ndarray]:
        feed = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in inputs.items()}
        return dict(zip(self.outputs, self.session.run(None, feed)))


RUNTIME_ENTRY_POINTS = "skydodge.runtimes"  # group of the backends other packages provide (torch: policies)


def _backend(runtime: str) -> Callable[[str, Path, int], Model]:
    """The loader of a backend that another package provides (found by entry point, not imported by name)."""
    from importlib.metadata import entry_points

    found = [ep for ep in entry_points(group=RUNTIME_ENTRY_POINTS) if ep.name == runtime]
    if not found:
        raise RuntimeError(f"the {runtime} runtime is not installed: pip install 'skydodge[train]' "
                           "(or fly --runtime onnx)")
    try:
        return found[0].load()
    except ImportError as exc:
        raise RuntimeError(f"the {runtime} runtime cannot load ({exc}): pip install 'skydodge[train]'") from None


def load_model(name: str, runtime: str = "onnx", zoo: Path | None = None, threads: int = 1) -> Model:
    """The artifact ``name`` of ``zoo`` on ``runtime``: onnxruntime here, other backends by entry point."""
    if runtime not in RUNTIMES:
        raise ValueError(f"runtime must be one of {RUNTIMES}, got {runtime!r}")
    zoo = zoo or default_zoo()
    if runtime != "torch":
        return OnnxModel(zoo / onnx_file(name, runtime), threads)
    return _backend(runtime)(name, zoo, threads)


def history_len(input_shapes: dict[str, Any]) -> int | None:
    """The history length k a graph reads, from its inputs' shapes: ``history`` (B, k, d) or a
    pipeline's ``past`` (B, k - 1, d); None for a graph without a history."""
    for name, extra in (("history", 0), ("past", 1)):
        shape = input_shapes.get(name)
        if shape is not None and len(shape) == 3 and isinstance(shape[1], int):
            return shape[1] + extra
    return None


def _file_fields(runtime: Any, model: Any) -> None:
    """A runtime's ``commands`` (what its outputs command) and ``source`` (the file that says so): its model's."""
    runtime.commands = getattr(model, "commands", "rotors")
    runtime.source = getattr(model, "source", "model")


class TeacherRuntime:
    """The privileged teacher: reads the SITL-only privileged vector. Not for a real drone.

    ``commands``: what it commands (``rotors`` or ``ctbr``, a world's ``action``), from its file (``source``)."""

    privileged = True
    needs_camera = False
    name = "teacher"

    def __init__(self, runtime: str = "onnx", zoo: Path | None = None, threads: int = 1) -> None:
        self.model = load_model("teacher", runtime, zoo, threads)
        _file_fields(self, self.model)
        self._last: dict[str, np.ndarray] | None = None

    def reset(self) -> None:
        pass

    def warm(self) -> None:
        """Run the network once on the last tick's inputs, result dropped (the companion's warm-up)."""
        if self._last is not None:
            self.model(**self._last)

    def act(self, state: np.ndarray, privileged: np.ndarray | None, frame: Any | None) -> np.ndarray:
        if privileged is None:
            raise ValueError("the teacher needs the privileged vector (SITL ground truth)")
        self._last = {"state": state[None], "privileged": privileged[None]}
        out = self.model(**self._last)
        return np.clip(out["action"][0], -1.0, 1.0)


DETECTOR_HW = IMAGE_HW


def image_tensor(frame: Any) -> np.ndarray:
    """Camera frame (``.rgb`` or an array, H x W x 3 uint8) -> (1, 3, 120, 160) float32 in [0, 1]."""
    rgb = np.asarray(getattr(frame, "rgb", frame))
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] == 0 or rgb.shape[1] == 0:
        raise ValueError(f"expected an H x W x 3 RGB frame, got shape {rgb.shape}")
    if rgb.shape[:2] != DETECTOR_HW:
        import cv2

        rgb = cv2.resize(rgb, (DETECTOR_HW[1], DETECTOR_HW[0]), interpolation=cv2.INTER_AREA)
    return (rgb.transpose(2, 0, 1)[None].astype(np.float32)) * (1.0 / 255.0)


class VisionRuntime:
    """Camera + IMU only, one graph per tick (the policy's pipeline, :data:`skydodge.skywire.models.PIPELINE_IO`):
    detector embedding -> k-step history -> the student's action, or the DDM's z -> the head's action.
    The history lives here as the graph's ``past``: the k - 1 steps before this one."""

    privileged = False
    needs_camera = True

    def __init__(self, kind: str, runtime: str = "onnx", zoo: Path | None = None, threads: int = 1) -> None:
        if kind not in VISION_POLICIES:
            raise ValueError(f"unknown vision policy {kind!r}")
        self.kind = self.name = kind
        # The pipeline holds the detector its policy was trained on (the export and the torch build refuse another).
        self.pipeline = load_model(pipeline_of(kind), runtime, zoo, threads)
        _file_fields(self, self.pipeline)
        from skydodge.companion.telemetry import TickTimer

        k = self.pipeline.history_len or 12
        self.past = np.zeros((1, k - 1, FEATURE_DIM), np.float32)
        self.fresh = _FRESH
        self._last: dict[str, np.ndarray] | None = None
        # Per-stage compute of each act() (s): frame to tensor, then the graph.
        self.stages = {"image": TickTimer(), "pipeline": TickTimer()}

    def reset(self) -> None:
        self.fresh = _FRESH

    def warm(self) -> None:
        """Run the pipeline once on the last tick's inputs, result dropped (the companion's warm-up);
        the history is left as it was."""
        if self._last is not None:
            self.pipeline(**self._last)

    def stage_ms(self) -> dict[str, dict[str, float | int]]:
        """p50/p99/max ms of each stage of act(): frame to tensor, the pipeline graph."""
        return {k: t.summary_ms() for k, t in self.stages.items()}

    def act(self, state: np.ndarray, privileged: np.ndarray | None, frame: Any | None) -> np.ndarray:
        if frame is None:
            raise ValueError(f"{self.kind} needs a camera frame every tick")
        clock = time.perf_counter
        t0 = clock()
        image = image_tensor(frame)
        t1 = clock()
        self._last = {"image": image, "state": np.asarray(state, np.float32)[None], "past": self.past,
                      "fresh": self.fresh}
        out = self.pipeline(**self._last)
        self.past, self.fresh = out["next_past"], _NOT_FRESH
        self.stages["image"].add(t1 - t0)
        self.stages["pipeline"].add(clock() - t1)
        return np.clip(out["action"][0], -1.0, 1.0)


_FRESH, _NOT_FRESH = np.ones((1, 1), np.float32), np.zeros((1, 1), np.float32)




def make_policy(name: str, runtime: str = "onnx", zoo: Path | None = None, threads: int = 1):  # noqa: ANN201
    """A runtime for a shipped policy by name; its ``commands`` says what its outputs command (its file's)."""
    if name == "teacher":
        return TeacherRuntime(runtime, zoo, threads)
    if name in VISION_POLICIES:
        return VisionRuntime(name, runtime, zoo, threads)
    raise ValueError(f"unknown policy {name!r}; choose from {POLICIES}")
