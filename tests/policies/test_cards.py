"""The shipped zoo: every graph and weights file has one card, and every card is its record's render."""

import json
import shlex
from pathlib import Path

import pytest
from skydodge.policies.cards import eval_table, load_record, model_of, put_export, render, save_record
from skydodge.tools.cards import main as cards_main
from skydodge.tools.recipe import load_recipe, shipped

ROOT = Path(__file__).resolve().parents[2]
ZOO = ROOT / "policies" / "zoo"
RECIPES = sorted((ROOT / "recipes").glob("*.yaml"))


def _records() -> dict[str, dict]:
    out = {}
    for path in sorted(ZOO.glob("*.json")):
        record = json.loads(path.read_text())
        assert record.get("model") == path.stem, f"{path.name} is not a model's record"
        out[path.stem] = record
    return out


@pytest.mark.zoo
def test_every_shipped_file_belongs_to_one_model_and_every_graph_has_its_export_record():
    records = _records()
    assert set(records) == {"teacher", "detector", "ddm", "student-tcn", "student-transformer"}
    figures = {f for r in records.values() for f in r.get("figures", {})}
    for path in ZOO.iterdir():
        name = path.name
        assert path.is_file(), f"{name}: the zoo holds files only (v1/ left it at commit 70ea1b8)"
        if name.endswith(".onnx"):
            holders = [m for m, r in records.items() if name in r.get("export", {})]
            assert holders == [model_of(name)], f"{name}: recorded by {holders}, belongs to {model_of(name)}"
        elif name.endswith((".pt", ".json", ".md")):
            assert path.stem in records, f"{name}: no record {path.stem}.json"
        else:
            assert name in figures, f"{name}: neither weights, a graph, a record, a card nor a card's figure"
    for model, record in records.items():
        assert (ZOO / f"{model}.pt").is_file() and (ZOO / f"{model}.md").is_file()
        for graph, entry in record.get("export", {}).items():
            assert (ZOO / graph).is_file(), f"{model}.json records {graph}, which does not ship"
            assert entry["file"] == graph and entry["parity"]["passed"]
        assert all((ZOO / f).is_file() for f in record.get("figures", {}))


@pytest.mark.zoo
def test_every_card_is_its_records_render_and_its_scores_are_the_records():
    for model, record in _records().items():
        card = (ZOO / f"{model}.md").read_text()
        assert card == render(record), f"{model}.md is not its record's render: python -m tools.cards policies/zoo"
        settings = (record.get("evaluation") or {}).get("settings") or {}
        if settings:
            assert eval_table(settings) in card  # the score table, freshly rendered from the record's results
        for label, s in settings.items():  # each result is what its command measures
            argv, r = shlex.split(s["command"]), s["result"]
            opt = {a: argv[i + 1] for i, a in enumerate(argv[:-1]) if a.startswith("--")}
            assert argv[:2] == ["skydodge", "eval"] and "--json" in argv, label
            assert (opt["--policy"], opt["--runtime"], int(opt["--layouts"]), float(opt["--seconds"]),
                    int(opt["--seed-base"])) == (r["policy"], r["runtime"], r["layouts"], r["seconds_per_layout"],
                                                 r["seed_base"]), f"{model}, {label}"
            assert ("--projectiles" in argv) == r["projectiles"] != ("--no-projectiles" in argv), f"{model}, {label}"
    assert cards_main([str(ZOO), "--check"]) == 0


@pytest.mark.zoo
def test_each_model_names_the_recipe_step_that_made_it_and_the_recipes_ship_the_whole_zoo():
    made = {}
    for path in RECIPES:
        recipe = load_recipe(path)
        for step in recipe.steps:
            for name in shipped(step, recipe.zoo):
                assert name not in made, f"{name} shipped by {made[name]} and {path.name}:{step.name}"
                made[name] = f"{path.name}:{step.name}"
    for model, record in _records().items():
        recipe = load_recipe(ROOT / record["made_by"]["recipe"])
        step = recipe.steps[recipe.step(record["made_by"]["step"])]
        assert f"{model}.pt" in shipped(step, recipe.zoo), f"{model}: step {step.name} does not ship {model}.pt"
    weights_and_graphs = {p.name for p in ZOO.iterdir() if p.suffix in (".pt", ".onnx", ".png")}
    assert set(made) == weights_and_graphs


@pytest.mark.parametrize("graph, model", [
    ("teacher.onnx", "teacher"), ("teacher-head.onnx", "teacher"), ("ddm.int8.onnx", "ddm"),
    ("ddm-head.onnx", "ddm"), ("ddmp-pipeline.int8.onnx", "ddm"), ("detector.onnx", "detector"),
    ("student-tcn-pipeline.onnx", "student-tcn"), ("student-transformer-pipeline.int8.onnx", "student-transformer"),
])
def test_a_graph_is_recorded_on_its_models_card(graph, model):
    assert model_of(graph) == model


def test_a_record_renders_to_its_card_and_the_check_finds_a_card_edited_by_hand(tmp_path):
    entry = {"name": "ddm-head", "file": "ddm-head.onnx", "onnx_sha256": "ab" * 32, "opset": 17, "exporter": "x",
             "inputs": [{"name": "state", "shape": ["batch", 13]}],
             "outputs": [{"name": "action", "shape": ["batch", 4]}],
             "checker": "passed", "clipping": "not in the graph",
             "parity": {"max_abs_diff": 1.5e-7, "tolerance": 1e-5, "batches": [1, 256], "inputs": "random, seed 0"}}
    put_export(tmp_path, entry)  # a new record: export alone
    assert load_record(tmp_path, "ddm")["export"] == {"ddm-head.onnx": entry}
    record = load_record(tmp_path, "ddm") | {"title": "ddm", "notes": "4.47 gates"}
    save_record(tmp_path, record)
    card = (tmp_path / "ddm.md").read_text()
    assert "1.50e-07" in card and "4.47 gates" in card and card == render(record)
    assert cards_main([str(tmp_path), "--check"]) == 0
    (tmp_path / "ddm.md").write_text(card.replace("4.47", "4.74"))
    assert cards_main([str(tmp_path), "--check"]) == 1
    assert cards_main([str(tmp_path)]) == 0 and (tmp_path / "ddm.md").read_text() == card
