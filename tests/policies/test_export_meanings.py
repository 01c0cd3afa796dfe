"""An exported graph says what it reads: each input's fields, units and normalisation in its ONNX metadata."""

import onnx
import pytest
from skydodge.policies.export import export_model
from skydodge.skywire.contract import INPUT_MEANINGS, PRIV_FIELDS, STATE_FIELDS


def test_exported_graph_names_its_inputs_fields(teacher_zoo, tmp_path):
    entry = export_model("teacher", teacher_zoo / "teacher.pt", tmp_path)
    props = {p.key: p.value for p in onnx.load(str(tmp_path / "teacher.onnx")).metadata_props}
    assert props["input.state"] == INPUT_MEANINGS["state"] and props["input.privileged"] == INPUT_MEANINGS["privileged"]
    assert all(f in props["input.state"] for f in STATE_FIELDS)
    assert all(f in props["input.privileged"] for f in PRIV_FIELDS)
    assert [i["meaning"] for i in entry["inputs"]] == [INPUT_MEANINGS["state"], INPUT_MEANINGS["privileged"]]


def test_the_contract_lists_every_value_once():
    assert len(STATE_FIELDS) == len(set(STATE_FIELDS)) == 13 and len(PRIV_FIELDS) == len(set(PRIV_FIELDS)) == 20


@pytest.mark.zoo
def test_every_shipped_graph_names_its_inputs_fields():
    from skydodge.companion.runtime import default_zoo

    graphs = sorted(default_zoo().glob("*.onnx")) + sorted(default_zoo().glob("*/*.onnx"))  # and ctbr/'s
    assert len(graphs) >= 12
    for path in graphs:
        model = onnx.load(str(path), load_external_data=False)
        props = {p.key: p.value for p in model.metadata_props}
        inputs = [i.name for i in model.graph.input]
        assert inputs and all(props.get(f"input.{n}") == INPUT_MEANINGS[n] for n in inputs), path.name
        if "action" in [o.name for o in model.graph.output]:  # what it commands: ctbr/'s say so; the rest
            want = "ctbr" if path.parent.name == "ctbr" else "rotors"  # predate the key, which means rotors
            assert props.get("action", "rotors") == want, path.name
