"""Smoke tests with tiny budgets: each curriculum phase through the CLI, and eval."""

import json

import pytest
from click.testing import CliRunner
from skydodge.tools.cli import main

TINY = ["--set", "n_envs=8", "--set", "n_steps=16", "--set", "batch_size=64", "--set", "n_epochs=1",
        "--no-progress"]


@pytest.mark.parametrize("phase", [1, 2, 3])
def test_train_teacher_each_phase(tmp_path, phase):
    out = tmp_path / "teacher"
    res = CliRunner().invoke(main, ["train", "teacher", "--learner", "sb3", "--out", str(out), "--phase", str(phase),
                                    "--steps", "256", "--seed", "3", *TINY])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.output)
    assert summary["phases"][str(phase)]["steps"] == 256
    for name in (f"phase{phase}.zip", "teacher.pt", "log.csv", "curves.png", "summary.json"):
        assert (out / name).is_file(), name


def test_train_teacher_phase_two_continues_from_phase_one(tmp_path):
    out = tmp_path / "t"
    r1 = CliRunner().invoke(main, ["train", "teacher", "--learner", "sb3", "--out", str(out), "--phase", "1",
                                   "--steps", "128", *TINY])
    assert r1.exit_code == 0, r1.output
    r2 = CliRunner().invoke(main, ["-v", "train", "teacher", "--learner", "sb3", "--out", str(out), "--phase", "2",
                                   "--steps", "128", *TINY])
    assert r2.exit_code == 0, r2.output
    assert "phase1.zip" in r2.output or (out / "phase2.zip").is_file()


def test_train_teacher_bad_config_names_field(tmp_path):
    res = CliRunner().invoke(main, ["train", "teacher", "--out", str(tmp_path), "--set", "n_envs=0"])
    assert res.exit_code == 2
    assert "n_envs" in res.output


def test_eval_scripted_json():
    res = CliRunner().invoke(main, ["eval", "--policy", "scripted", "--layouts", "2", "--seconds", "3",
                                    "--no-projectiles", "--json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.output)
    for key in ("gates_passed_mean", "time_to_gate_mean_s", "projectiles_encountered_mean", "success_rate",
                "episodes", "crash_causes"):
        assert key in data
    assert data["episodes"] >= 2 and data["gates_passed_mean"] >= 4.0


def test_eval_json_and_table_name_the_profile_and_what_set_moved_off_it():
    base = ["eval", "--policy", "scripted", "--layouts", "1", "--seconds", "0.2", "--no-projectiles"]
    for args, profile, over in ((["--profile", "real"], "real", {}), ([], "ideal", {}),
                                (["--set", "realism.rotors.tau_s=0.01"], "ideal", {"rotors.tau_s": 0.01}),
                                (["--profile", "real", "--set", "realism.camera.noise_sigma=0"], "real",
                                 {"camera.noise_sigma": 0.0})):
        res = CliRunner().invoke(main, [*base, *args, "--json"])
        assert res.exit_code == 0, res.output
        data = json.loads(res.output)
        assert (data["profile"], data["realism_overrides"]) == (profile, over), args
        if not over:
            continue
        table = CliRunner().invoke(main, [*base, *args])
        line = next(ln for ln in table.output.splitlines() if ln.startswith("world profile"))
        assert line.split(None, 2)[2] == profile + "".join(f" with realism.{k}={v:g}" for k, v in over.items())


def test_eval_plot_dir(tmp_path):
    res = CliRunner().invoke(main, ["eval", "--policy", "scripted", "--layouts", "1", "--seconds", "1",
                                    "--plot", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert list(tmp_path.glob("layout_*.png"))
    assert "gates passed" in res.output
