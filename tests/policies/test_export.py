"""ONNX export: fixed names, pinned opset, checker, torch vs onnxruntime parity, records, Transformers."""

import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from skydodge.policies.export import DEFAULT_TOL, ExportError, export_model, export_module
from skydodge.policies.networks import EMBED_DIM, STATE_DIM, TransformerEncoder
from skydodge.skywire.models import IO_NAMES, ONNX_OPSET
from torch import nn


def test_teacher_export_card_and_parity(teacher_zoo, tmp_path):
    card = export_model("teacher", teacher_zoo / "teacher.pt", tmp_path)
    model = onnx.load(str(tmp_path / "teacher.onnx"))
    onnx.checker.check_model(model, full_check=True)
    assert {o.domain or "ai.onnx": o.version for o in model.opset_import}["ai.onnx"] == ONNX_OPSET
    sess = ort.InferenceSession(str(tmp_path / "teacher.onnx"), providers=["CPUExecutionProvider"])
    assert tuple(i.name for i in sess.get_inputs()) == IO_NAMES["teacher"][0]
    assert tuple(o.name for o in sess.get_outputs()) == IO_NAMES["teacher"][1]
    assert all(i.shape[0] == "batch" for i in sess.get_inputs())
    action, z = sess.run(None, {"state": np.zeros((5, 13), np.float32), "privileged": np.zeros((5, 20), np.float32)})
    assert action.shape == (5, 4) and z.shape == (5, 8)
    assert card["parity"]["passed"] and card["parity"]["max_abs_diff"] <= 1e-5
    on_disk = json.loads((tmp_path / "teacher.json").read_text())["export"]["teacher.onnx"]  # the model's record
    assert on_disk["opset"] == ONNX_OPSET and "not in the graph" in on_disk["clipping"]
    assert on_disk["source"]["file"] == "teacher.pt"
    assert "max abs diff" in (tmp_path / "teacher.md").read_text()  # its card, rendered from the record


class _Student(nn.Module):
    """A Transformer student shaped like the paper's: history -> encoder -> mean pool -> action."""

    def __init__(self, encoder: nn.Module) -> None:
        super().__init__()
        self.encoder = encoder
        self.head = nn.Linear(128, 4)

    def forward(self, history: torch.Tensor) -> torch.Tensor:
        return self.head(self.encoder(history).mean(dim=1))


class _TorchEncoder(nn.Module):
    """nn.TransformerEncoder: has a fused fast path in eval mode, which export must not meet."""

    def __init__(self) -> None:
        super().__init__()
        self.embed = nn.Linear(STATE_DIM + EMBED_DIM, 128)
        layer = nn.TransformerEncoderLayer(128, 4, 256, dropout=0.0, batch_first=True, norm_first=True)
        self.enc = nn.TransformerEncoder(layer, 2, enable_nested_tensor=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.enc(self.embed(x))


@pytest.mark.parametrize("encoder", ["ours", "torch"])
def test_transformer_student_exports_with_parity(tmp_path, encoder):
    torch.manual_seed(0)
    enc = TransformerEncoder(STATE_DIM + EMBED_DIM, 12) if encoder == "ours" else _TorchEncoder()
    card = export_module(_Student(enc), "student-transformer", tmp_path, {"history": (12, STATE_DIM + EMBED_DIM)},
                         parity_batch=32)
    assert card["parity"]["max_abs_diff"] <= 1e-5
    assert card["inputs"][0]["name"] == "history" and card["outputs"][0]["shape"] == ["batch", 4]


def test_parity_failure_is_an_error_and_leaves_no_graph_to_fly(teacher_zoo, tmp_path):
    with pytest.raises(ExportError, match="max abs diff .* teacher.onnx not written"):
        export_model("teacher", teacher_zoo / "teacher.pt", tmp_path, tol=-1.0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["teacher.rejected.json"]
    assert not json.loads((tmp_path / "teacher.rejected.json").read_text())["parity"]["passed"]
    # A good graph, then a refused one: the good one and its record and card stay as they were.
    export_model("teacher", teacher_zoo / "teacher.pt", tmp_path)
    assert not (tmp_path / "teacher.rejected.json").exists()  # the refusal's report no longer holds
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    with pytest.raises(ExportError, match="teacher.onnx not written"):
        export_model("teacher", teacher_zoo / "teacher.pt", tmp_path, tol=-1.0)
    assert {n: (tmp_path / n).read_bytes() for n in before} == before
    from skydodge.policies.export import INPUT_SHAPES, quantize_int8

    with pytest.raises(ExportError, match="int8 vs float graph max abs diff .* teacher.int8.onnx not written"):
        quantize_int8("teacher", tmp_path, INPUT_SHAPES["teacher"], tol=-1.0)
    assert not list(tmp_path.glob("teacher.int8.onnx*")) and (tmp_path / "teacher.int8.rejected.json").is_file()
    assert quantize_int8("teacher", tmp_path, INPUT_SHAPES["teacher"], tol=1.0)["parity"]["passed"]
    assert (tmp_path / "teacher.int8.onnx").is_file() and not list(tmp_path.glob("*.partial"))


def test_unknown_names_are_rejected(tmp_path):
    with pytest.raises(ValueError):
        export_module(nn.Linear(2, 2), "nope", tmp_path, {"x": (2,)})


SHIPPED = ["teacher", "teacher-head", "detector", "student-tcn", "student-transformer", "ddm", "ddm-head"]
SHIPPED_CTBR = ["teacher", "teacher-head"]  # policies/zoo/ctbr: the CTBR teacher's zoo


@pytest.mark.slow
@pytest.mark.parametrize("sub, name", [(".", n) for n in SHIPPED] + [("ctbr", n) for n in SHIPPED_CTBR])
def test_every_shipped_model_exports_with_parity_and_matches_its_onnx(sub, name, tmp_path):
    from skydodge.companion.runtime import default_zoo
    from skydodge.policies.cards import load_record, model_of
    from skydodge.policies.export import input_shapes_for, random_inputs
    from skydodge.skywire.models import checkpoint_action, checkpoint_of

    zoo = default_zoo() / sub
    pt = zoo / f"{checkpoint_of(name)}.pt"
    if not pt.exists():
        pytest.fail(f"shipped checkpoint missing: {pt}")
    # The tolerance its record names (the CTBR teacher's raw actions are large: 1e-4, see its card)
    tol = load_record(zoo, model_of(f"{name}.onnx"))["export"][f"{name}.onnx"]["parity"]["tolerance"]
    assert tol <= 1e-4
    card = export_model(name, pt, tmp_path, tol=tol)
    assert card["parity"]["passed"] and card["parity"]["max_abs_diff"] <= tol
    blob = torch.load(pt, map_location="cpu", weights_only=True)
    if "action" in IO_NAMES[name][1]:  # what the action output commands: the checkpoint's, in graph and record
        props = {p.key: p.value for p in onnx.load(str(tmp_path / f"{name}.onnx")).metadata_props}
        assert props["action"] == card["action"] == checkpoint_action(blob) == ("ctbr" if sub == "ctbr" else "rotors")
    # The shipped .onnx is the export of the shipped .pt (not a stale file).
    shipped = ort.InferenceSession(str(zoo / f"{name}.onnx"), providers=["CPUExecutionProvider"])
    fresh = ort.InferenceSession(str(tmp_path / f"{name}.onnx"), providers=["CPUExecutionProvider"])
    feed = random_inputs(input_shapes_for(name, blob), 4, np.random.default_rng(0))
    for a, b in zip(shipped.run(None, feed), fresh.run(None, feed)):
        # a stale graph differs by far more; a re-export by other onnx / onnxruntime builds by a few 1e-6
        np.testing.assert_allclose(a, b, atol=DEFAULT_TOL, rtol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["ddmp", "student-tcn", "student-transformer"])
def test_every_shipped_pipeline_exports_with_parity_and_matches_its_onnx(policy, tmp_path):
    from skydodge.companion.runtime import default_zoo
    from skydodge.policies.export import export_pipeline, pipeline_shapes, random_inputs
    from skydodge.skywire.models import pipeline_of

    card = export_pipeline(policy, default_zoo(), tmp_path)
    assert card["parity"]["passed"] and card["parity"]["max_abs_diff"] <= 1e-5
    name = pipeline_of(policy)
    shipped = ort.InferenceSession(str(default_zoo() / f"{name}.onnx"), providers=["CPUExecutionProvider"])
    fresh = ort.InferenceSession(str(tmp_path / f"{name}.onnx"), providers=["CPUExecutionProvider"])
    feed = random_inputs(pipeline_shapes(card["history"]), 4, np.random.default_rng(0))
    for a, b in zip(shipped.run(None, feed), fresh.run(None, feed)):
        # a stale graph differs by far more; a re-export by other onnx / onnxruntime builds by a few 1e-6
        np.testing.assert_allclose(a, b, atol=DEFAULT_TOL)


@pytest.mark.parametrize("name", ["detector", "ddm", "ddmp-pipeline"])
def test_onboard_session_with_a_fixed_batch_matches_the_dynamic_graph(name):
    from skydodge.companion.runtime import OnnxModel, default_zoo
    from skydodge.policies.export import INPUT_SHAPES, random_inputs

    path = default_zoo() / f"{name}.onnx"
    fixed, dynamic = OnnxModel(path, batch=1), OnnxModel(path, batch=None)
    feed = random_inputs(INPUT_SHAPES[name], 1, np.random.default_rng(3))
    a, b = fixed(**feed), dynamic(**feed)
    for k in a:
        np.testing.assert_allclose(a[k], b[k], atol=1e-6)
    with pytest.raises(Exception, match="(?i)dimension|shape"):  # the onboard session takes one sample
        fixed(**random_inputs(INPUT_SHAPES[name], 2, np.random.default_rng(3)))
    assert len(dynamic(**random_inputs(INPUT_SHAPES[name], 2, np.random.default_rng(3)))[next(iter(a))]) == 2


@pytest.mark.parametrize("name", ["ddm", "student-transformer", "ddmp-pipeline", "student-transformer-pipeline"])
def test_int8_graph_is_the_quantised_shipped_graph_and_keeps_its_input_projection_float(name, tmp_path):
    import shutil

    from skydodge.companion.runtime import default_zoo
    from skydodge.policies.export import INPUT_SHAPES, INT8_PIPELINE_TOL, INT8_TOL, quantize_int8, random_inputs
    from skydodge.skywire.models import PIPELINE_PARTS, checkpoint_of

    zoo = default_zoo()
    if not (zoo / f"{name}.int8.onnx").is_file():
        pytest.skip(f"no shipped int8 {name}")
    shutil.copy(zoo / f"{name}.onnx", tmp_path / f"{name}.onnx")
    card = quantize_int8(name, tmp_path, INPUT_SHAPES[name])
    tol = INT8_PIPELINE_TOL if name in PIPELINE_PARTS else INT8_TOL
    assert card["parity"]["passed"] and 0.0 < card["parity"]["max_abs_diff"] <= tol  # quantised, and close
    graph = onnx.load(str(tmp_path / f"{name}.int8.onnx")).graph
    # The history model's first MatMul (a pipeline's detector may hold MatMuls of its own before it:
    # the ranked detector's context layer) is its input projection, and stays float.
    within = "/model/" if name in PIPELINE_PARTS else ""
    first = next(n for n in graph.node
                 if n.op_type in ("MatMul", "MatMulInteger", "Gemm") and n.name.startswith(within))
    assert first.op_type == "MatMul" and card["quantisation"]["float"] == [first.name]
    # A pipeline's detector and head stay float: only its history model (/model/…) is quantised.
    assert not any(n.op_type in ("ConvInteger", "DynamicQuantizeLinear", "MatMulInteger")
                   and not n.name.startswith("/model/") for n in graph.node if name in PIPELINE_PARTS)
    # Every encoder layer's four MatMuls (qkv, projection, feed-forward in and out) are int8.
    from skydodge.policies.networks import history_spec
    from skydodge.policies.students import load_checkpoint

    model = PIPELINE_PARTS[name][1] if name in PIPELINE_PARTS else name
    layers = history_spec(load_checkpoint(zoo / f"{checkpoint_of(model)}.pt")["model"])["layers"]
    assert card["quantisation"]["int8_matmuls"] == sum(n.op_type == "MatMulInteger" for n in graph.node) >= 4 * layers
    from skydodge.policies.cards import model_of

    assert "int8" in (tmp_path / f"{model_of(name + '.int8.onnx')}.md").read_text()
    # The shipped int8 graph is this quantisation of the shipped float graph (not a stale file).
    feed = random_inputs(INPUT_SHAPES[name], 8, np.random.default_rng(1))
    shipped = ort.InferenceSession(str(zoo / f"{name}.int8.onnx"), providers=["CPUExecutionProvider"])
    fresh = ort.InferenceSession(str(tmp_path / f"{name}.int8.onnx"), providers=["CPUExecutionProvider"])
    np.testing.assert_allclose(shipped.run(None, feed)[0], fresh.run(None, feed)[0], atol=1e-6)


def test_onnx_file_picks_the_int8_graph_only_where_one_ships():
    from skydodge.skywire.models import INT8_ARTIFACTS, onnx_file

    assert onnx_file("ddm", "onnx-int8") == "ddm.int8.onnx" and "ddm" in INT8_ARTIFACTS
    assert onnx_file("detector", "onnx-int8") == "detector.onnx"
    assert onnx_file("ddm", "onnx") == "ddm.onnx"
    assert onnx_file("ddmp-pipeline", "onnx-int8") == "ddmp-pipeline.int8.onnx"
    assert onnx_file("student-tcn-pipeline", "onnx-int8") == "student-tcn-pipeline.onnx"
    with pytest.raises(ValueError, match="onnx runtime"):
        onnx_file("ddm", "torch")


@pytest.mark.parametrize("wrong_every", [128, 1])
def test_parity_sets_aside_a_few_argmax_ties_but_not_a_wrong_graph(wrong_every):
    from skydodge.policies.export import TIE_FRACTION, _parity

    def reference(feed):
        return [feed["x"] * 2.0]

    def candidate(feed):  # differs on one sample in ``wrong_every``
        out = feed["x"] * 2.0
        out[::wrong_every] += 1.0
        return [out]

    args = ("toy", reference, candidate, ("y",), {"x": (3,)}, (1, 256), np.random.default_rng(0), "torch", 1e-5)
    if wrong_every * TIE_FRACTION > 1:  # 3 of 257 samples: ties, for a graph with an argmax
        diffs, _, ties = _parity(*args, ties_allowed=True)
        assert ties == 3 and diffs["y"] < 1e-5
        diffs, _, ties = _parity(*args, ties_allowed=False)  # no argmax: nothing set aside
        assert ties == 0 and diffs["y"] == pytest.approx(1.0)
    else:
        with pytest.raises(ExportError, match="257 of 257 random samples differ"):
            _parity(*args, ties_allowed=True)
