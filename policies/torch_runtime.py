"""The companion's ``torch`` runtime backend: the shipped ``.pt`` state dicts in torch modules.

The companion package itself imports neither torch nor ``policies``: it finds this backend through
the ``skydodge.runtimes`` entry point (pyproject.toml), so a drone with only the ``onboard`` extra
never loads torch, and a development machine with the ``train`` extra flies the same policies on
torch. :func:`load_torch_model` returns a model with the named-array interface of the onnx backend.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from skydodge.companion.runtime import corrupt
from skydodge.policies.networks import build_exportable, load_pipeline
from skydodge.skywire.models import IO_NAMES, VISION_POLICIES, checkpoint_action, checkpoint_of, pipeline_of


class TorchModel:
    """A :mod:`skydodge.policies.networks` module behind the same named-array interface as the onnx backend.

    ``commands``: what its outputs command, from its checkpoint (``source``): :func:`checkpoint_action`."""

    def __init__(self, module: Any, name: str, threads: int = 1, commands: str = "rotors",
                 source: str = "") -> None:
        torch.set_num_threads(threads)
        self.module = module.eval()
        self.inputs, self.outputs = IO_NAMES[name]
        self.history_len = getattr(self.module, "history", None)
        self.commands, self.source = commands, source or name

    def __call__(self, **inputs: np.ndarray) -> dict[str, np.ndarray]:
        with torch.inference_mode():
            args = [torch.as_tensor(np.asarray(inputs[k], dtype=np.float32)) for k in self.inputs]
            out = self.module(*args)
        out = out if isinstance(out, tuple) else (out,)
        return {k: v.numpy() for k, v in zip(self.outputs, out)}


def load_torch_model(name: str, zoo: Path, threads: int = 1) -> TorchModel:
    """The artifact ``name`` (a network or a vision policy's pipeline) of ``zoo`` on torch."""
    policy = next((p for p in VISION_POLICIES if pipeline_of(p) == name), None)
    if policy is not None:
        pipeline = load_pipeline(policy, zoo)
        return TorchModel(pipeline, name, threads, pipeline.commands, pipeline.source)
    path = zoo / f"{checkpoint_of(name)}.pt"
    if not path.is_file():
        raise FileNotFoundError(f"model not found: {path}")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # a truncated zip, a pickle that is not a state dict, ...
        raise corrupt(path, exc) from None
    return TorchModel(build_exportable(name, blob), name, threads, checkpoint_action(blob), str(path))
