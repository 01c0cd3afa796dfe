"""skydodge sweep: a tiny grid on Ray Tune on this machine, each trial trained and scored by the protocol."""

import json

import pytest
from click.testing import CliRunner
from skydodge.tools.cli import main

pytest.importorskip("ray.tune")
pytestmark = [pytest.mark.multiprocess, pytest.mark.slow]

SWEEP = """
phases: [1]
steps: 512
train: {n_envs: 8, n_steps: 32, batch_size: 64, n_epochs: 1}
search:
  learning_rate: {grid: [1.0e-4, 1.0e-3]}
eval: {layouts: 1, seconds: 2.0, seed_base: 1000, projectiles: false}
metric: final_ep_return
"""


def test_a_grid_sweep_trains_and_scores_every_trial(tmp_path):
    (tmp_path / "sweep.yaml").write_text(SWEEP)
    r = CliRunner().invoke(main, ["sweep", str(tmp_path / "sweep.yaml"), "--out", str(tmp_path / "out"),
                                  "--ray", "local", "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output)  # nothing else on stdout
    assert sorted(t["params"]["learning_rate"] for t in res["trials"]) == [1e-4, 1e-3]
    returns = [t["metrics"]["final_ep_return"] for t in res["trials"]]
    assert returns == sorted(returns, reverse=True) and res["best"] == res["trials"][0]  # best first
    for t in res["trials"]:
        m = t["metrics"]
        assert m["episodes"] >= 1 and 0.0 <= m["gates_passed_mean"] <= 5.0 and 0.0 <= m["success_rate"] <= 1.0
    assert json.loads((tmp_path / "out" / "sweep.json").read_text())["trials"] == res["trials"]


def test_a_bad_sweep_file_names_the_field(tmp_path):
    (tmp_path / "s.yaml").write_text("search: {learning_rat: {grid: [1.0e-4]}}\n")
    r = CliRunner().invoke(main, ["sweep", str(tmp_path / "s.yaml"), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "'learning_rat' is not a TrainConfig field" in r.output
    (tmp_path / "s.yaml").write_text("search: {learning_rate: {normal: [1.0e-4]}}\n")
    r = CliRunner().invoke(main, ["sweep", str(tmp_path / "s.yaml"), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "one of grid, choice, uniform, loguniform, randint" in r.output
