"""The shipped zoos: every graph and weights file has one card, and every card is its record's render.

The shipped zoo is ``policies/zoo`` (rotor policies) and the zoos of other action spaces in its sub-folders
(``ctbr/``), each a zoo of its own with the same rules (``--zoo policies/zoo/ctbr``)."""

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
# Each shipped zoo (relative to policies/zoo) and its models.
MODELS = {".": {"teacher", "detector", "ddm", "student-tcn", "student-transformer"}, "ctbr": {"teacher"}}
ZOOS = {name: ZOO / name for name in MODELS}


def _records(zoo: Path = ZOO) -> dict[str, dict]:
    out = {}
    for path in sorted(zoo.glob("*.json")):
        record = json.loads(path.read_text())
        assert record.get("model") == path.stem, f"{path.name} is not a model's record"
        out[path.stem] = record
    return out


@pytest.mark.zoo
@pytest.mark.parametrize("zoo_name", MODELS)
def test_every_shipped_file_belongs_to_one_model_and_every_graph_has_its_export_record(zoo_name):
    zoo = ZOOS[zoo_name]
    records = _records(zoo)
    assert set(records) == MODELS[zoo_name]
    figures = {f for r in records.values() for f in r.get("figures", {})}
    for path in zoo.iterdir():
        name = path.name
        if path.is_dir():  # a zoo of another action space, one level down (v1/ left at commit 70ea1b8)
            assert zoo == ZOO and name in ZOOS, f"{name}/: not a shipped zoo ({', '.join(ZOOS)})"
            continue
        if name.endswith(".onnx"):
            holders = [m for m, r in records.items() if name in r.get("export", {})]
            assert holders == [model_of(name)], f"{name}: recorded by {holders}, belongs to {model_of(name)}"
        elif name.endswith((".pt", ".json", ".md")):
            assert path.stem in records, f"{name}: no record {path.stem}.json"
        else:
            assert name in figures, f"{name}: neither weights, a graph, a record, a card nor a card's figure"
    for model, record in records.items():
        assert (zoo / f"{model}.pt").is_file() and (zoo / f"{model}.md").is_file()
        for graph, entry in record.get("export", {}).items():
            assert (zoo / graph).is_file(), f"{model}.json records {graph}, which does not ship"
            assert entry["file"] == graph and entry["parity"]["passed"]
        assert all((zoo / f).is_file() for f in record.get("figures", {}))


@pytest.mark.zoo
@pytest.mark.parametrize("zoo_name", MODELS)
def test_every_card_is_its_records_render_and_its_scores_are_the_records(zoo_name):
    zoo = ZOOS[zoo_name]
    for model, record in _records(zoo).items():
        card = (zoo / f"{model}.md").read_text()
        assert card == render(record), f"{model}.md is not its record's render: python -m tools.cards {zoo}"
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
            if zoo != ZOO:  # another zoo's scores are its own models' (the command names the zoo)
                assert Path(opt["--zoo"]) == zoo.relative_to(ROOT), f"{model}, {label}"
    assert cards_main([str(zoo), "--check"]) == 0


@pytest.mark.zoo
def test_each_model_names_the_recipe_step_that_made_it_and_the_recipes_ship_the_whole_zoo():
    made = {}  # (zoo, file) -> the recipe step that ships it
    for path in RECIPES:
        recipe = load_recipe(path)
        for step in recipe.steps:
            for name in shipped(step, recipe.zoo):
                where = (ROOT / recipe.zoo, name)
                assert where not in made, f"{name} shipped by {made[where]} and {path.name}:{step.name}"
                made[where] = f"{path.name}:{step.name}"
    for zoo in ZOOS.values():
        for model, record in _records(zoo).items():
            recipe = load_recipe(ROOT / record["made_by"]["recipe"])
            step = recipe.steps[recipe.step(record["made_by"]["step"])]
            assert ROOT / recipe.zoo == zoo, f"{model}: {recipe.path} ships into {recipe.zoo}, not {zoo}"
            assert f"{model}.pt" in shipped(step, recipe.zoo), f"{model}: step {step.name} does not ship {model}.pt"
    weights_and_graphs = {(zoo, p.name) for zoo in ZOOS.values() for p in zoo.iterdir()
                          if p.suffix in (".pt", ".onnx", ".png")}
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
