"""Recipes: the shipped chains load and list their steps; a tiny recipe runs end to end, resumes, dry-runs."""

import json
from pathlib import Path

import pytest
import yaml
from click.testing import CliRunner
from skydodge.tools.cli import main
from skydodge.tools.recipe import RecipeError, load_recipe, run_recipe, shipped

ROOT = Path(__file__).resolve().parents[2]


def _write(path: Path, spec: dict) -> Path:
    path.write_text(yaml.safe_dump(spec, sort_keys=False))
    return path


def _tiny(tmp_path: Path, teacher: Path) -> Path:
    """Two real skydodge steps on 8 frames: render them, train a detector one epoch on them, ship it."""
    return _write(tmp_path / "tiny.yaml", {
        "name": "tiny",
        "paths": {"runs": str(tmp_path / "runs"), "zoo": str(tmp_path / "zoo")},
        "presets": {"small": ["--set", "batch_size=4", "--no-progress"]},
        "budgets": {"elsewhere": {"paths": {"runs": str(tmp_path / "dry"), "zoo": str(tmp_path / "dry_zoo")}}},
        "steps": [
            {"name": "frames", "run": ["skydodge", "dataset", "detector", "--frames", "8", "--teacher", str(teacher),
                                       "--out", "{runs}/frames", "--no-progress"],
             "stdout": "{runs}/frames.json", "makes": ["{runs}/frames"]},
            {"name": "detector", "run": "skydodge train detector --data {runs}/frames --epochs 1 @small "
                                        "--out {runs}/det.pt",
             "makes": ["{runs}/det.pt", "{runs}/det.json"], "ships": {"detector.pt": "{runs}/det.pt"},
             "reports": {"detector": {"Training report": "{runs}/det.json"}}},
        ]})


@pytest.mark.slow
def test_a_tiny_recipe_runs_end_to_end_then_skips_what_it_made_and_dry_runs_nothing(tmp_path, teacher_zoo):
    recipe = _tiny(tmp_path, teacher_zoo / "teacher.pt")
    res = CliRunner().invoke(main, ["train", "--recipe", str(recipe)])
    assert res.exit_code == 0, res.output
    runs, zoo = tmp_path / "runs", tmp_path / "zoo"
    assert json.loads((runs / "frames.json").read_text())["frames"] == 8
    assert (zoo / "detector.pt").read_bytes() == (runs / "det.pt").read_bytes()  # shipped
    record = json.loads((zoo / "detector.json").read_text())
    assert record["made_by"] == {"recipe": str(recipe), "step": "detector"}
    assert record["training"]["reports"]["Training report"]["file"] == str(runs / "det.json")
    assert "step `detector`" in (zoo / "detector.md").read_text()
    log = json.loads((runs / "tiny" / "recipe_log.json").read_text())["steps"]
    assert set(log) == {"frames", "detector"} and all(s["wall_s"] > 0 and s["returncode"] == 0 for s in log.values())

    before = (runs / "det.pt").stat().st_mtime_ns
    res = CliRunner().invoke(main, ["train", "--recipe", str(recipe)])
    assert res.exit_code == 0, res.output
    assert res.output.count("outputs exist, skipped") == 2 and (runs / "det.pt").stat().st_mtime_ns == before

    res = CliRunner().invoke(main, ["train", "--recipe", str(recipe), "--dry-run", "--budget", "elsewhere"])
    assert res.exit_code == 0, res.output
    assert res.output.count("would run") == 2 and "ships detector.pt" in res.output
    dry = tmp_path / "dry"
    teacher = teacher_zoo / "teacher.pt"
    assert f"skydodge dataset detector --frames 8 --teacher {teacher} --out {dry}/frames" in res.output
    assert f"skydodge train detector --data {dry}/frames --epochs 1 --set batch_size=4 --no-progress" in res.output
    assert not (tmp_path / "dry").exists() and not (tmp_path / "dry_zoo").exists()  # ran nothing
    res = CliRunner().invoke(main, ["train", "--recipe", str(recipe), "--dry-run", "--only", "detector"])
    assert res.exit_code == 0 and res.output.count("would run") == 1 and "dataset detector" not in res.output


def test_presets_expand_in_place_budgets_append_and_folders_fill(tmp_path):
    path = _write(tmp_path / "r.yaml", {
        "paths": {"runs": "R", "zoo": "Z"},
        "presets": {"a": ["--data", "{runs}/a.npz"], "ab": ["@a", "--data", "{runs}/b.npz"]},
        "budgets": {"tiny": {"paths": {"runs": "T"}, "args": {"train ddm": ["--epochs", "1"]}}},
        "steps": [{"name": "fit", "run": ["skydodge", "train", "ddm", "@ab", "--data", "c.npz", "--out", "{runs}/m.pt"],
                   "makes": ["{runs}/m.pt"], "ships": {"ddm.pt": "{runs}/m.pt"}},
                  {"name": "export", "run": "skydodge export --policy ddmp --zoo {zoo} --out {zoo}",
                   "makes": ["{zoo}/ddm.onnx"]}]})
    recipe = load_recipe(path)
    assert recipe.name == "r" and recipe.log_path == Path("R/r/recipe_log.json")
    assert recipe.steps[0].command == "skydodge train ddm --data R/a.npz --data R/b.npz --data c.npz --out R/m.pt"
    assert shipped(recipe.steps[0], recipe.zoo) == ["ddm.pt"] and shipped(recipe.steps[1], recipe.zoo) == ["ddm.onnx"]
    tiny = load_recipe(path, budget="tiny")
    assert tiny.steps[0].argv[-2:] == ("--epochs", "1") and tiny.steps[0].makes == ("T/m.pt",)
    assert tiny.steps[1].command == "skydodge export --policy ddmp --zoo Z --out Z"  # no budget args for export


@pytest.mark.parametrize("spec, message", [
    ({"steps": [{"name": "a", "run": "python -c 1", "makes": ["x"]}]}, "one skydodge command"),
    ({"steps": [{"name": "a", "run": "skydodge train ddm @nope", "makes": ["x"]}]}, "unknown preset @nope"),
    ({"steps": [{"name": "a", "run": "skydodge soup x", "makes": ["x"], "ships": {"m.pt": "y"}}]}, "does not make"),
    ({"steps": [{"name": "a", "run": "skydodge soup x", "makes": ["{out}/x"]}]}, "unknown folder {out}"),
    ({"steps": [{"name": "a", "run": "skydodge soup x"}]}, "makes nothing"),
    ({"steps": [{"name": "a", "run": "skydodge soup", "makes": ["x"]}] * 2}, "a second step of that name"),
    ({"steps": [{"name": "a", "run": "skydodge soup", "makes": ["x"], "ship": {}}]}, "steps.0.ship: Extra inputs"),
    ({"steps": []}, "steps: List should have at least 1 item"),
])
def test_a_bad_recipe_is_one_clear_line(tmp_path, spec, message):
    with pytest.raises(RecipeError, match=message.replace("{", r"\{").replace("}", r"\}")) as info:
        load_recipe(_write(tmp_path / "bad.yaml", spec))
    assert "\n" not in str(info.value)


def test_cli_errors_are_usage_errors(tmp_path):
    good = _write(tmp_path / "r.yaml", {"steps": [{"name": "a", "run": "skydodge soup x --out y", "makes": ["y"]}]})
    (tmp_path / "broken.yaml").write_text("steps: [a, b\n")
    cases = [(["--recipe", str(tmp_path / "none.yaml")], "recipe file not found"),
             (["--recipe", str(tmp_path / "broken.yaml")], "not valid YAML"),
             (["--recipe", str(good), "--only", "b"], "no step named 'b' (steps: a)"),
             (["--recipe", str(good), "--budget", "tiny"], "no budget named 'tiny'"),
             (["--recipe", str(good), "--from", "a", "--only", "a"], "not both"),
             (["--dry-run"], "--dry-run needs --recipe"),
             (["--recipe", str(good), "soup", "x", "--out", "y"], "--recipe is for a recipe")]
    for args, message in cases:
        res = CliRunner().invoke(main, ["train", *args])
        assert res.exit_code == 2 and message in res.output, (args, res.output)
    assert "--recipe" in CliRunner().invoke(main, ["train"]).output  # no subcommand, no recipe: the help


@pytest.mark.parametrize("name", sorted(p.stem for p in (ROOT / "recipes").glob("*.yaml")))
@pytest.mark.parametrize("budget", [None, "tiny"])
def test_the_shipped_recipes_load_and_dry_run(name, budget):
    recipe = load_recipe(ROOT / "recipes" / f"{name}.yaml", budget)
    lines: list[str] = []
    plan = run_recipe(recipe, dry_run=True, cwd=ROOT, say=lines.append)
    assert [p["step"] for p in plan] == [s.name for s in recipe.steps]
    assert all(f"  {s.command}" in lines for s in recipe.steps)
    made = set(recipe.requires)
    for step in recipe.steps:  # every run file a step reads is one an earlier step makes
        assert all(not a.startswith("@") and "{" not in a for a in step.argv), step.command
        for before, arg in zip(step.argv, step.argv[1:]):
            path = arg.split("=", 1)[-1]  # also --set distill_from=PATH
            in_zoo = path == str(recipe.zoo) or path.startswith(f"{recipe.zoo}/")  # the tiny zoo lies in runs/tiny
            if path.startswith(f"{recipe.runs}/") and before != "--out" and not in_zoo:
                assert path in made, f"step {step.name} reads {path}, which no earlier step makes"
        made |= set(step.makes)
    if budget == "tiny":
        assert all(str(recipe.runs) in m or str(recipe.zoo) in m for s in recipe.steps for m in s.makes)
        assert str(recipe.zoo) in ("runs/tiny/zoo", "runs/tiny/zoo/ctbr")  # each zoo's tiny copy


@pytest.mark.zoo
def test_the_ctbr_recipe_pins_the_config_that_made_the_shipped_ctbr_teacher():
    """Its step writes out PPOConfig's own fields (the learner's defaults, being tuned), so that a change of those
    defaults leaves what it makes alone; with them it is the config that made the shipped CTBR teacher."""
    import torch
    from skydodge.policies.ppo import PPOConfig
    from skydodge.policies.teacher import TrainConfig
    from skydodge.skywire.config import load_config

    argv = list(load_recipe(ROOT / "recipes" / "teacher-ctbr.yaml").steps[0].argv)
    assert argv[:3] == ["skydodge", "train", "teacher"] and argv[argv.index("--action") + 1] == "ctbr"
    sets = tuple(argv[i + 1] for i, a in enumerate(argv) if a == "--set")
    pinned = {s.split("=", 1)[0] for s in sets}
    shipped = torch.load(ROOT / "policies" / "zoo" / "ctbr" / "teacher.pt", map_location="cpu",
                         weights_only=True)["train_config"]
    # PPOConfig's own fields of when it was trained (a field added since is not in its config); the adaptive
    # step-size rule's three are unused with lr_schedule=constant, which is pinned.
    own = (set(PPOConfig.model_fields) - set(TrainConfig.model_fields)) & set(shipped)
    assert own - pinned == {"desired_kl", "lr_min", "lr_max"}, own - pinned
    cfg = load_config(PPOConfig, None, ("world.action=ctbr", *sets, "seed=0")).model_dump(mode="json")

    def within(got: dict, want: dict) -> dict:  # got, cut to want's keys at every depth (fields added since)
        return {k: within(got[k], v) if isinstance(v, dict) else got[k] for k, v in want.items()}

    assert within(cfg, shipped) == shipped
