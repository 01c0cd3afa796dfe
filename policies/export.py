"""ONNX export of the shipped networks, with a parity check recorded on each model's card.

:func:`export_model` loads ``<name>.pt``, builds the module with
:func:`skydodge.policies.networks.build_exportable` (the runtime's calling convention), and writes
``<name>.onnx`` with the fixed input/output names of :data:`skydodge.skywire.models.IO_NAMES`, opset
:data:`skydodge.skywire.models.ONNX_OPSET` and a dynamic batch axis on every input and output. Then:

- ``onnx.checker`` (full check, with shape inference) must pass;
- torch and onnxruntime (CPU, 1 thread) must agree to ``tol`` (1e-5) max abs on random inputs, at
  batch 1 and a larger batch (in a graph with an argmax inside, the detector's and the pipelines',
  up to :data:`TIE_FRACTION` of the samples may differ at ties: set aside and counted in its record);
- its export entry (opset, I/O names and shapes, the parity numbers, the source checkpoint's hash,
  and where clipping lives: **not in the graph** — the graph returns the raw action mean, the
  runtimes clip to [-1, 1]) goes into the ``export`` section of its model's record, ``<model>.json``
  beside it, and the model's card ``<model>.md`` is rendered again (:mod:`skydodge.policies.cards`; a graph's
  model: :func:`skydodge.policies.cards.model_of`, e.g. ``ddmp-pipeline.int8.onnx`` -> ``ddm``).

The graph is written under a temporary name and takes its own only once every check has passed, so
a graph that fails one never lies where the runtimes load it, and the graph and record from before
stay as they were. A failed parity check still leaves its report: ``<name>.rejected.json``.

A graph with an ``action`` output also records what that output commands, ``rotors`` or ``ctbr``
(:data:`skydodge.skywire.models.ACTIONS`), in its ONNX metadata (``action``) and its entry: the
checkpoint's training world's (:func:`skydodge.skywire.models.checkpoint_action`). The onnx runtimes read it,
so a CTBR policy flies as CTBR without torch or its checkpoint (a graph without it: rotors).

Adding a network is one line in :data:`INPUT_SHAPES` (per-sample shapes of its inputs) once
``build_exportable`` knows its name. The TorchScript exporter is used (the dynamo exporter needs
onnxscript, which is not a dependency); PyTorch's fused multi-head-attention fast path is switched
off during export and parity so a Transformer exports as the same maths it trains with.

int8: :func:`quantize_int8` writes ``<name>.int8.onnx`` beside the float graph for the artifacts of
:data:`skydodge.skywire.models.INT8_ARTIFACTS` (``--runtime onnx-int8``): onnxruntime's dynamic
quantisation, int8 weights per output channel, activations quantised per call. The input
projection (the graph's first MatMul) stays float: its input mixes the state and the embedding,
and one per-tensor activation scale for both raised the DDM's z error against the float graph
from 7e-5 to 8e-3 (MSE on flown states). A pipeline quantises only its history model's MatMuls
(the same ones, its first kept float); the detector and the head stay float. Its parity is against
the float graph, to :data:`INT8_TOL` (a pipeline's action: :data:`INT8_PIPELINE_TOL`), and has its
own entry in the record (``<name>.int8.onnx``).

Pipelines: a vision policy also ships as one graph, ``<policy>-pipeline.onnx``
(:func:`export_pipeline`, :class:`skydodge.policies.networks.VisionPipeline`): detector, history and policy,
so an onboard tick is one onnxruntime call. By hand, detector + DDM + head with a 6-ms pause
between ticks: 0.94-1.01 ms at the median as one graph, against 1.08-1.18 ms as three.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from skydodge.policies.cards import put_export
from skydodge.policies.networks import EMBED_DIM, PRIV_DIM, STATE_DIM, Z_DIM, build_exportable, load_pipeline
from skydodge.skywire.contract import HISTORY_STEPS, IMAGE_HW, INPUT_MEANINGS
from skydodge.skywire.models import (
    ACTION_METADATA,
    INT8_ARTIFACTS,
    IO_NAMES,
    ONNX_OPSET,
    PIPELINE_PARTS,
    VISION_POLICIES,
    checkpoint_action,
    checkpoint_of,
    pipeline_of,
)
from torch import nn

log = logging.getLogger(__name__)

DEFAULT_TOL = 1e-5
INT8_TOL = 0.02  # max abs, int8 graph vs float graph on random inputs (the DDM: z in units of the teacher's z)
# A pipeline's int8 graph against its float graph: its output is the action, through the DDMP's head,
# which is steep in some directions of z. On random inputs (batch 256, 4 seeds, by hand) the shipped
# DDMP's pipeline reads 0.031-0.061 with 7-bit weights, and 0.149-0.176 with saturating 8-bit ones on
# this AVX2 machine (the failure the tolerance is for: the comment at quantize_int8's reduce_range).
INT8_PIPELINE_TOL = 0.08
HISTORY = HISTORY_STEPS

# Per-sample input shapes (no batch axis) of each artifact; a blob may override them with
# blob["meta"]["input_shapes"] = {input name: shape}.
INPUT_SHAPES: dict[str, dict[str, tuple[int, ...]]] = {
    "teacher": {"state": (STATE_DIM,), "privileged": (PRIV_DIM,)},
    "teacher-head": {"state": (STATE_DIM,), "z": (Z_DIM,)},
    "ddm-head": {"state": (STATE_DIM,), "z": (Z_DIM,)},
    "detector": {"image": (3, *IMAGE_HW)},
    "student-tcn": {"history": (HISTORY, STATE_DIM + EMBED_DIM)},
    "student-transformer": {"history": (HISTORY, STATE_DIM + EMBED_DIM)},
    "ddm": {"history": (HISTORY, STATE_DIM + EMBED_DIM)},
}


def pipeline_shapes(history: int = HISTORY, embed_dim: int = EMBED_DIM) -> dict[str, tuple[int, ...]]:
    """Per-sample input shapes of a vision policy's pipeline graph (:data:`skydodge.skywire.models.PIPELINE_IO`)."""
    return {"image": INPUT_SHAPES["detector"]["image"], "state": (STATE_DIM,),
            "past": (history - 1, STATE_DIM + embed_dim), "fresh": (1,)}


INPUT_SHAPES.update({pipeline_of(p): pipeline_shapes() for p in VISION_POLICIES})
# Random test inputs per input name (images live in [0, 1]; the rest are SI-ish values).
_SAMPLERS: dict[str, Callable[[np.random.Generator, tuple[int, ...]], np.ndarray]] = {
    "image": lambda rng, shape: rng.uniform(0.0, 1.0, shape),
    "fresh": lambda rng, shape: rng.integers(0, 2, shape),  # an episode's first step or not
}


class ExportError(RuntimeError):
    """The exported graph fails the checker or disagrees with torch."""


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@contextlib.contextmanager
def _no_fused_attention():
    """PyTorch's MHA fast path is a fused kernel; keep it out of export and parity."""
    mha = getattr(torch.backends, "mha", None)
    if mha is None or not hasattr(mha, "set_fastpath_enabled"):
        yield
        return
    before = mha.get_fastpath_enabled()
    mha.set_fastpath_enabled(False)
    try:
        yield
    finally:
        mha.set_fastpath_enabled(before)


def random_inputs(shapes: Mapping[str, tuple[int, ...]], batch: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    out = {}
    for name, shape in shapes.items():
        sampler = _SAMPLERS.get(name, lambda r, s: r.normal(0.0, 2.0, s))
        out[name] = sampler(rng, (batch,) + tuple(shape)).astype(np.float32)
    return out


def _torch_outputs(module: nn.Module, inputs: Mapping[str, np.ndarray], names: tuple[str, ...]) -> list[np.ndarray]:
    with torch.no_grad():
        out = module(*[torch.from_numpy(inputs[n]) for n in names])
    out = out if isinstance(out, tuple) else (out,)
    return [o.numpy() for o in out]


def export_module(module: nn.Module, name: str, out_dir: str | Path, input_shapes: Mapping[str, tuple[int, ...]],
                  tol: float = DEFAULT_TOL, parity_batch: int = 256, seed: int = 0,
                  extra_entry: Mapping[str, Any] | None = None, action: str = "rotors") -> dict[str, Any]:
    """Export ``module`` as ``out_dir/<name>.onnx`` with the names of ``IO_NAMES[name]``; check it; record it
    (the module docstring). ``action``: what its ``action`` output commands (metadata and entry; a graph
    without that output records none). Returns the graph's export entry."""
    import onnx

    if name not in IO_NAMES:
        raise ValueError(f"no I/O names for {name!r} in skywire.models.IO_NAMES")
    in_names, out_names = IO_NAMES[name]
    commands = {"action": action} if "action" in out_names else {}
    if set(input_shapes) != set(in_names):
        raise ValueError(f"{name}: input shapes given for {sorted(input_shapes)}, expected {list(in_names)}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    final_path = out_dir / f"{name}.onnx"
    onnx_path = _partial(final_path)
    module = module.eval()
    rng = np.random.default_rng(seed)
    example = random_inputs(input_shapes, 2, rng)
    dynamic = {n: {0: "batch"} for n in in_names + out_names}
    with _removed_on_failure(onnx_path):
        with _no_fused_attention(), warnings.catch_warnings():
            # The TorchScript exporter announces its deprecation; it is the one that needs no onnxscript.
            warnings.filterwarnings("ignore", category=DeprecationWarning)
            warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
            torch.onnx.export(module, tuple(torch.from_numpy(example[n]) for n in in_names), str(onnx_path),
                              input_names=list(in_names), output_names=list(out_names), opset_version=ONNX_OPSET,
                              dynamic_axes=dynamic, do_constant_folding=True, dynamo=False)
        model = onnx.load(str(onnx_path))
        _write_meanings(model, in_names, onnx_path, commands)
        try:
            onnx.checker.check_model(model, full_check=True)
        except onnx.checker.ValidationError as exc:
            raise ExportError(f"{name}: onnx.checker failed: {exc}") from None
        opsets = {o.domain or "ai.onnx": o.version for o in model.opset_import}
        if opsets.get("ai.onnx") != ONNX_OPSET:
            raise ExportError(f"{name}: exported opset {opsets} != {ONNX_OPSET}")

        sess = _session(onnx_path)
        if (tuple(i.name for i in sess.get_inputs()) != in_names
                or tuple(o.name for o in sess.get_outputs()) != out_names):
            raise ExportError(f"{name}: graph I/O names differ from {IO_NAMES[name]}")
        with _no_fused_attention():
            diffs, out_shapes, ties = _parity(name, lambda feed: _torch_outputs(module, feed, in_names),
                                              lambda feed: sess.run(list(out_names), feed), out_names, input_shapes,
                                              (1, parity_batch), rng, "torch", tol, _has_argmax(model.graph))
    max_diff = max(diffs.values())
    entry = {
        "name": name,
        "file": final_path.name,
        "onnx_sha256": _sha256(onnx_path),
        "opset": ONNX_OPSET,
        "exporter": f"torch.onnx (TorchScript) {torch.__version__}",
        "inputs": [{"name": n, "shape": ["batch"] + list(input_shapes[n]), "dtype": "float32",
                    "meaning": INPUT_MEANINGS.get(n, "")} for n in in_names],
        "outputs": [{"name": n, "shape": out_shapes[n], "dtype": "float32"} for n in out_names],
        "dynamic_axes": "axis 0 (batch) of every input and output",
        "checker": "onnx.checker.check_model(full_check=True) passed",
        "parity": {"max_abs_diff": max_diff, "per_output": diffs, "tolerance": tol,
                   "batches": [1, parity_batch], "inputs": f"random, seed {seed}",
                   "reference": "torch (eval, no_grad) vs onnxruntime CPU, 1 thread", "ties_set_aside": ties,
                   "passed": max_diff <= tol},
        "clipping": "not in the graph: the graph returns raw outputs; the runtimes clip actions to [-1, 1]",
    } | commands | dict(extra_entry or {})
    log.info("exported %s: opset %d, max abs diff %.2e", final_path, ONNX_OPSET, max_diff)
    return _record_graph(entry, out_dir / name, "torch vs onnxruntime", final_path)


def _write_meanings(model: Any, in_names: tuple[str, ...], path: Path, commands: Mapping[str, str]) -> None:
    """Write each input's fields, units and normalisation into the graph's metadata (``input.<name>``), and
    what its action output commands (``action``: rotors or ctbr) where it has one."""
    import onnx

    props = {p.key: p.value for p in model.metadata_props}
    props |= {f"input.{n}": INPUT_MEANINGS[n] for n in in_names if n in INPUT_MEANINGS}
    props |= {ACTION_METADATA: commands["action"]} if commands else {}
    onnx.helper.set_model_props(model, props)
    onnx.save(model, str(path))


def _session(path: Path) -> Any:
    """An onnxruntime CPU session on 1 thread, dynamic batch (for parity checks)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


# A graph with an argmax inside (the detector's geometry slots, and everything downstream of them)
# jumps where two candidates tie, and float rounding can put torch and onnxruntime on either side:
# on uniform-noise images the shipped detector's projectile confidences saturate (0.9999992 against
# 0.9999988 in the next cell), and its embedding differed beyond 1e-5 on 20 of 5,120 images (by
# hand), so with a fixed seed the export passed or failed by luck (3 of 6 seeds failed). For such a
# graph, up to this share of the random samples may differ (set aside as ties, and counted on the
# record); a graph that is wrong differs on most of them.
TIE_FRACTION = 0.02


def _has_argmax(graph: Any) -> bool:
    """Whether an ONNX graph selects by an argmax (its outputs then jump at ties)."""
    return any(n.op_type in ("ArgMax", "ArgMin", "TopK") for n in graph.node)


def _parity(name: str, reference: Callable[[dict], list], candidate: Callable[[dict], list], out_names: tuple[str, ...],
            input_shapes: Mapping[str, tuple[int, ...]], batches: tuple[int, ...], rng: np.random.Generator,
            ref_label: str, tol: float, ties_allowed: bool) -> tuple[dict[str, float], dict[str, list[int | str]], int]:
    """Max abs difference per output between two implementations on random inputs, the output
    shapes, and the number of samples set aside as ties (``ties_allowed``: at most
    :data:`TIE_FRACTION` of them, else the check fails)."""
    diffs = {n: 0.0 for n in out_names}
    shapes: dict[str, list[int | str]] = {}
    ties = total = 0
    for batch in batches:
        feed = random_inputs(input_shapes, batch, rng)
        ref = [r.astype(np.float64) for r in reference(feed)]
        got = [g.astype(np.float64) for g in candidate(feed)]
        for n, r, g in zip(out_names, ref, got):
            if r.shape != g.shape:
                raise ExportError(f"{name}: output {n} has shape {g.shape} in onnxruntime, {r.shape} in {ref_label}")
            shapes[n] = ["batch"] + list(r.shape[1:])
        per_sample = np.max([np.abs(r - g).reshape(batch, -1).max(axis=1) for r, g in zip(ref, got)], axis=0)
        keep = per_sample <= tol if ties_allowed else np.ones(batch, bool)
        ties += int(batch - keep.sum())
        total += batch
        for n, r, g in zip(out_names, ref, got):
            if keep.any():
                diffs[n] = max(diffs[n], float(np.max(np.abs(r[keep] - g[keep]))))
    if ties > TIE_FRACTION * total:
        raise ExportError(f"{name}: {ties} of {total} random samples differ from {ref_label} beyond {tol:g} "
                          f"(more than the {TIE_FRACTION:.0%} an argmax's ties explain)")
    return diffs, shapes, ties


def _partial(final: Path) -> Path:
    """Where a graph is written until its checks pass (then it is renamed to ``final``)."""
    return final.with_name(final.name + ".partial")


@contextlib.contextmanager
def _removed_on_failure(partial: Path):
    """The checks of a graph written under a temporary name: it goes if one of them fails."""
    try:
        yield
    except BaseException:
        partial.unlink(missing_ok=True)
        raise


def _record_graph(entry: dict[str, Any], stem: Path, what: str, final: Path) -> dict[str, Any]:
    """The checked graph (at ``_partial(final)``) becomes ``final`` and its entry goes into its model's
    record (:func:`skydodge.policies.cards.put_export`), if its parity is within its tolerance. Else the graph
    goes, its entry is written as ``<stem>.rejected.json``, ``final`` and the record stay as they were,
    and this fails."""
    p = entry["parity"]
    rejected = stem.with_name(stem.name + ".rejected.json")
    with _removed_on_failure(_partial(final)):
        if not p["passed"]:
            rejected.write_text(json.dumps(entry, indent=1))
            raise ExportError(f"{entry['name']}: {what} max abs diff {p['max_abs_diff']:.3e} > "
                              f"{p['tolerance']:g}; {final.name} not written (report: {rejected.name})")
    _partial(final).replace(final)
    put_export(final.parent, entry)
    rejected.unlink(missing_ok=True)  # an earlier refusal's report no longer holds
    return entry


def input_shapes_for(name: str, blob: Mapping[str, Any]) -> dict[str, tuple[int, ...]]:
    meta_shapes = (blob.get("meta") or {}).get("input_shapes") if isinstance(blob.get("meta"), dict) else None
    if meta_shapes:
        return {k: tuple(int(x) for x in v) for k, v in meta_shapes.items()}
    model = blob.get("model")
    if isinstance(model, dict) and "history" in model and IO_NAMES.get(name, ((),))[0] == ("history",):
        # students / DDM: their own history length
        return {"history": (int(model["history"]), STATE_DIM + int(model.get("embed_dim", EMBED_DIM)))}
    if name not in INPUT_SHAPES:
        raise ValueError(f"no input shapes known for {name!r}; add it to policies.export.INPUT_SHAPES")
    return dict(INPUT_SHAPES[name])


def export_model(name: str, pt_path: str | Path, out_dir: str | Path, tol: float = DEFAULT_TOL) -> dict[str, Any]:
    """Export one shipped artifact from its ``.pt`` checkpoint; returns its export entry."""
    pt_path = Path(pt_path)
    if not pt_path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {pt_path}")
    blob = torch.load(pt_path, map_location="cpu", weights_only=True)
    module = build_exportable(name, blob)
    extra = {"source": {"file": pt_path.name, "sha256": _sha256(pt_path), "kind": blob.get("kind")},
             "meta": blob.get("meta", {})}
    # Which detector's embedding the graph makes (the detector) or was trained on (a vision policy,
    # when its checkpoint records it): the runtimes refuse a zoo whose two disagree.
    if name == "detector":
        from skydodge.policies.detector import fingerprint

        extra["detector_fingerprint"] = fingerprint(module)
    elif blob.get("detector"):
        extra["detector_fingerprint"] = blob["detector"]
    return export_module(module, name, out_dir, input_shapes_for(name, blob), tol=tol, extra_entry=extra,
                         action=checkpoint_action(blob))


class _DropMessage(logging.Filter):
    def __init__(self, prefix: str) -> None:
        super().__init__()
        self.prefix = prefix

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith(self.prefix)


def quantize_int8(name: str, out_dir: str | Path, input_shapes: Mapping[str, tuple[int, ...]],
                  tol: float | None = None, parity_batch: int = 256, seed: int = 0) -> dict[str, Any]:
    """``out_dir/<name>.onnx`` -> ``out_dir/<name>.int8.onnx`` (module docstring); check it against the
    float graph to ``tol`` (default :data:`INT8_TOL`, a pipeline's :data:`INT8_PIPELINE_TOL`); record it."""
    import onnx
    import onnxruntime as ort
    from onnxruntime.quantization import QuantType, quantize_dynamic

    out_dir = Path(out_dir)
    tol = tol if tol is not None else INT8_PIPELINE_TOL if name in PIPELINE_PARTS else INT8_TOL
    src, final = out_dir / f"{name}.onnx", out_dir / f"{name}.int8.onnx"
    dst = _partial(final)
    graph = onnx.load(str(src)).graph
    # A pipeline quantises its history model only (the torch exporter names its nodes /model/…): the
    # same MatMuls as that model's own int8 graph; its detector and head stay float as they do there.
    within = "/model/" if name in PIPELINE_PARTS else ""
    matmuls = [n.name for n in graph.node if n.op_type in ("MatMul", "Gemm") and n.name.startswith(within)]
    # (the quantiser first rewrites each Gemm as a MatMul named <Gemm's name>_MatMul: exclude both names)
    outside = [m for n in graph.node if not n.name.startswith(within)
               for m in ((n.name, f"{n.name}_MatMul") if n.op_type == "Gemm" else (n.name,))]
    if not matmuls:
        raise ExportError(f"{name}: no MatMul or Gemm to quantise")
    with _removed_on_failure(dst):
        root, hint = logging.getLogger(), _DropMessage("Please consider to run pre-processing")
        root.addFilter(hint)  # the quantiser's advice for image models, logged on the root logger
        try:
            # reduce_range: 7-bit weights. On x86 without VNNI (AVX2, AVX-512F) onnxruntime multiplies u8
            # activations by s8 weights with a saturating 16-bit add (vpmaddubsw), which full-range weights
            # overflow: the graph then depends on the CPU (an AVX2-only machine flew it at 1.8 gates of 4).
            quantize_dynamic(str(src), str(dst), weight_type=QuantType.QInt8, per_channel=True, reduce_range=True,
                             nodes_to_exclude=matmuls[:1] + outside)
        finally:
            root.removeFilter(hint)
        quantised = onnx.load(str(dst))
        props = {p.key: p.value for p in onnx.load(str(src), load_external_data=False).metadata_props}
        if props and {p.key: p.value for p in quantised.metadata_props} != props:
            onnx.helper.set_model_props(quantised, props)  # what it reads and commands: the float graph's
            onnx.save(quantised, str(dst))
        n_int8 = sum(n.op_type == "MatMulInteger" for n in quantised.graph.node)
        try:
            onnx.checker.check_model(quantised, full_check=True)
        except onnx.checker.ValidationError as exc:
            raise ExportError(f"{name}: onnx.checker failed on the int8 graph: {exc}") from None
        ref, got = _session(src), _session(dst)
        out_names = IO_NAMES[name][1]
        diffs, _, ties = _parity(name, lambda feed: ref.run(list(out_names), feed),
                                 lambda feed: got.run(list(out_names), feed), out_names, input_shapes,
                                 (1, parity_batch), np.random.default_rng(seed), "the float graph", tol,
                                 # the detector runs as the same float ops in both: no ties to set aside, and a
                                 # saturating int8 graph exceeds the tolerance on only 1-5 % of the samples
                                 ties_allowed=False)
    max_diff = max(diffs.values())
    entry = {
        "name": f"{name}.int8",
        "file": final.name,
        "onnx_sha256": _sha256(dst),
        "opset": ONNX_OPSET,
        "exporter": f"onnxruntime.quantization.quantize_dynamic {ort.__version__} of {src.name}",
        "inputs": [{"name": i.name, "shape": ["batch"] + list(input_shapes[i.name]), "dtype": "float32"}
                   for i in got.get_inputs()],
        "outputs": [{"name": o.name, "shape": o.shape, "dtype": "float32"} for o in got.get_outputs()],
        "quantisation": {"weights": "int8, symmetric, per output channel", "activations": "uint8, per call",
                         "float": matmuls[:1], "int8_matmuls": n_int8},
        "checker": "onnx.checker.check_model(full_check=True) passed",
        "parity": {"max_abs_diff": max_diff, "per_output": diffs, "tolerance": tol, "batches": [1, parity_batch],
                   "inputs": f"random, seed {seed}", "against": f"the float graph {src.name}",
                   "reference": "onnxruntime CPU, 1 thread, both graphs", "ties_set_aside": ties,
                   "passed": max_diff <= tol},
        "clipping": "not in the graph: the graph returns raw outputs; the runtimes clip actions to [-1, 1]",
    } | ({"action": props[ACTION_METADATA]} if ACTION_METADATA in props else {})
    log.info("quantised %s: %d MatMuls int8, max abs diff %.2e vs float", final, n_int8, max_diff)
    return _record_graph(entry, out_dir / f"{name}.int8", "int8 vs float graph", final)


def export_pipeline(policy: str, zoo: str | Path, out_dir: str | Path, tol: float = DEFAULT_TOL) -> dict[str, Any]:
    """Export a vision policy's whole tick as one graph, ``<policy>-pipeline.onnx``
    (:class:`skydodge.policies.networks.VisionPipeline`, from ``zoo``'s checkpoints); returns its export entry."""
    module = load_pipeline(policy, zoo)  # refuses a detector the policy was not trained on
    name = pipeline_of(policy)
    sources = sorted({checkpoint_of(part) for part in PIPELINE_PARTS[name]})
    paths = [Path(zoo) / f"{c}.pt" for c in sources]
    from skydodge.policies.detector import fingerprint

    extra = {"source": {"file": ", ".join(p.name for p in paths), "sha256": _sha256_files(paths), "kind": "pipeline"},
             "parts": list(PIPELINE_PARTS[name]), "detector_fingerprint": fingerprint(module.detector),
             "history": module.history}
    shapes = pipeline_shapes(module.history, module.model.embed_dim)
    return export_module(module, name, out_dir, shapes, tol=tol, extra_entry=extra, action=module.commands)


def _sha256_files(paths: list[Path]) -> str:
    """One hash of several files' bytes, in the given order."""
    h = hashlib.sha256()
    for p in paths:
        h.update(p.read_bytes())
    return h.hexdigest()


def export_policy(policy: str, zoo: str | Path, out_dir: str | Path, tol: float = DEFAULT_TOL) -> list[dict[str, Any]]:
    """Export every artifact a policy needs from ``zoo`` into ``out_dir``; returns their export entries.

    A vision policy: its parts' graphs (the detector, the student or the DDM and its head, which
    the benchmark times one by one) and its pipeline, the one graph its runtimes fly."""
    if policy in VISION_POLICIES:
        artifacts = list(PIPELINE_PARTS[pipeline_of(policy)])
    else:
        artifacts = ["teacher", "teacher-head"] if policy == "teacher" else [policy]
    entries: list[dict[str, Any]] = []

    def add(entry: dict[str, Any]) -> None:  # a float graph's entry, then its int8 graph's if it has one
        entries.append(entry)
        if entry["name"] in INT8_ARTIFACTS:
            shapes = {i["name"]: tuple(i["shape"][1:]) for i in entry["inputs"]}
            entries.append(quantize_int8(entry["name"], out_dir, shapes))

    for a in artifacts:
        add(export_model(a, Path(zoo) / f"{checkpoint_of(a)}.pt", out_dir, tol))
    if policy in VISION_POLICIES:
        add(export_pipeline(policy, zoo, out_dir, tol))
    return entries
