"""Smoke tests of the `skydodge` entry points of the world (tiny budgets)."""

import json

from click.testing import CliRunner
from skydodge.tools.cli import main


def test_help_lists_commands():
    res = CliRunner().invoke(main, ["--help"])
    assert res.exit_code == 0
    for cmd in ("sim", "bench"):
        assert cmd in res.output


def test_sim_flies_and_writes_plot(tmp_path):
    out = tmp_path / "run.png"
    res = CliRunner().invoke(main, ["sim", "--seed", "2", "--no-projectiles", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "5 gates passed" in res.output
    assert out.stat().st_size > 10_000


def test_sim_rejects_bad_config_with_field_name(tmp_path):
    res = CliRunner().invoke(main, ["sim", "--set", "ctrl_hz=7", "--out", str(tmp_path / "x.png")])
    assert res.exit_code != 0
    assert "ctrl_hz" in str(res.exception) + res.output


def test_bench_env_json():
    res = CliRunner().invoke(main, ["bench", "env", "--seconds", "0.05", "--json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.output)
    for key in ("pybullet_steps_per_s", "pybullet_camera_steps_per_s", "batched_steps_per_s", "batched_n"):
        assert data[key] > 0
