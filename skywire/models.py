"""Names of the shipped model artifacts and of their inputs/outputs (the contract between export and runtimes).

Every network ships as ``policies/zoo/<name>.pt`` (torch state dict + metadata) and
``policies/zoo/<name>.onnx`` (opset :data:`ONNX_OPSET`); both take and return float32 arrays with
these names and shapes (B = batch, k = history length). A vision policy's pipeline
(``<policy>-pipeline.onnx``, :data:`PIPELINE_PARTS`) is the one graph its runtimes fly: its parts'
networks in one, built from their checkpoints (it has no ``.pt`` of its own). The artifacts of
:data:`INT8_ARTIFACTS` also ship as ``<name>.int8.onnx``: the same graph with int8 weights
(``--runtime onnx-int8``).
"""

from __future__ import annotations

ONNX_OPSET = 17

# name -> (input names, output names)
IO_NAMES: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    # state (B, 13), privileged (B, 20) -> action (B, 4), extrinsics z (B, 8)
    "teacher": (("state", "privileged"), ("action", "z")),
    # image (B, 3, H, W) in [0, 1] -> detection maps, embedding (B, 128)
    "detector": (("image",), ("detections", "embedding")),
    # history (B, k, 13 + 128) -> action (B, 4)
    "student-tcn": (("history",), ("action",)),
    "student-transformer": (("history",), ("action",)),
    # history (B, k, 13 + 128) -> z (B, 8); the teacher's head then maps (state, z) to the action
    "ddm": (("history",), ("z",)),
    "teacher-head": (("state", "z"), ("action",)),
    # the DDMP's head: the teacher head the DDM was trained through, shipped inside ddm.pt
    "ddm-head": (("state", "z"), ("action",)),
}
# A vision policy's whole control tick in one graph (:class:`skydodge.policies.networks.VisionPipeline`): the
# detector, the history and the policy, so an onboard tick is one onnxruntime call, not three.
# image (B, 3, H, W) in [0, 1], state (B, 13), past (B, k - 1, 13 + 128): the history before this
# step, fresh (B, 1): 1 at an episode's first step (the history is then this step repeated), else 0
# -> action (B, 4), next_past (B, k - 1, 13 + 128): the past to feed the next tick.
PIPELINE_IO = (("image", "state", "past", "fresh"), ("action", "next_past"))
VISION_POLICIES = ("student-tcn", "student-transformer", "ddmp")
POLICIES = ("teacher",) + VISION_POLICIES  # what the companion flies; the vision policies: camera + IMU only


def pipeline_of(policy: str) -> str:
    """The one-graph artifact of a vision policy: ``<policy>-pipeline``."""
    if policy not in VISION_POLICIES:
        raise ValueError(f"not a vision policy: {policy!r} (choose from {VISION_POLICIES})")
    return f"{policy}-pipeline"


IO_NAMES.update({pipeline_of(p): PIPELINE_IO for p in VISION_POLICIES})
# the networks each pipeline is built from (their checkpoints), in graph order
PIPELINE_PARTS: dict[str, tuple[str, ...]] = {
    pipeline_of("ddmp"): ("detector", "ddm", "ddm-head"),
    pipeline_of("student-tcn"): ("detector", "student-tcn"),
    pipeline_of("student-transformer"): ("detector", "student-transformer"),
}

# artifact -> the checkpoint (``<name>.pt``) it is built from, where that is not its own name
CHECKPOINT_OF: dict[str, str] = {"teacher-head": "teacher", "ddm-head": "ddm"}


def checkpoint_of(artifact: str) -> str:
    return CHECKPOINT_OF.get(artifact, artifact)


# Runtimes: torch (the .pt), onnx (float32 graphs), onnx-int8 (float32 graphs except those below)
RUNTIMES = ("torch", "onnx", "onnx-int8")
# artifacts with an int8-weight graph ``<name>.int8.onnx`` (dynamic quantisation of their MatMuls,
# :func:`skydodge.policies.export.quantize_int8`); the other artifacts run their float32 graph on every onnx runtime
INT8_ARTIFACTS: tuple[str, ...] = ("ddm", "student-transformer",
                                   pipeline_of("ddmp"), pipeline_of("student-transformer"))


def onnx_file(artifact: str, runtime: str = "onnx") -> str:
    """The file a runtime loads for an artifact: ``<name>.int8.onnx`` or ``<name>.onnx``."""
    if runtime not in RUNTIMES[1:]:
        raise ValueError(f"not an onnx runtime: {runtime!r} (choose from {RUNTIMES[1:]})")
    return f"{artifact}.int8.onnx" if runtime == "onnx-int8" and artifact in INT8_ARTIFACTS else f"{artifact}.onnx"


# What a policy's four outputs command (the world's ``action``): ``rotors``, the rotor speeds, or ``ctbr``,
# collective thrust + body rates that a flight controller's rate loop and mixer track. A policy's files say
# which: a checkpoint as ``blob["world"]["action"]`` (the training world), an exported graph as its ONNX
# metadata ``action`` (:data:`ACTION_METADATA`). A file that says neither predates the CTBR action: rotors.
ACTIONS = ("rotors", "ctbr")
ACTION_METADATA = "action"


def checkpoint_action(blob: object) -> str:
    """The action space a checkpoint's policy commands (its training world's ``action``; rotors if unrecorded)."""
    world = blob.get("world") if isinstance(blob, dict) else None
    action = world.get("action", "rotors") if isinstance(world, dict) else "rotors"
    if action not in ACTIONS:
        raise ValueError(f"checkpoint records action {action!r}, not one of {ACTIONS}")
    return action
