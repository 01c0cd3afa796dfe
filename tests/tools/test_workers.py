"""eval --workers: layouts flown in local processes give the serial run's numbers bit for bit."""


from click.testing import CliRunner
from skydodge.tools.cli import main

from tests.helpers import json_tail

ARGS = ["eval", "--layouts", "3", "--seconds", "4", "--seed-base", "1000", "--json"]


def test_two_workers_give_the_serial_numbers(teacher_zoo):
    for policy in (["--policy", "scripted"], ["--policy", "teacher", "--zoo", str(teacher_zoo)]):
        serial = CliRunner().invoke(main, ARGS + policy)
        assert serial.exit_code == 0, serial.output
        parallel = CliRunner().invoke(main, ARGS + policy + ["--workers", "2"])
        assert parallel.exit_code == 0, parallel.output
        res = json_tail(parallel.output)
        assert res.pop("pool") == {"backend": "local", "workers": 2, "tasks": 3, "retries": 0, "failures": []}
        assert res == json_tail(serial.output)
        assert len(json_tail(serial.output)["per_layout"]) == 3


def test_a_dying_worker_loses_no_layout_and_is_reported(monkeypatch):
    serial = json_tail(CliRunner().invoke(main, ARGS + ["--policy", "scripted"]).output)
    monkeypatch.setenv("SKYDODGE_POOL_FAULT", "die:2")
    r = CliRunner().invoke(main, ARGS + ["--policy", "scripted", "--workers", "2"])
    assert r.exit_code == 0, r.output
    res = json_tail(r.output)
    pool = res.pop("pool")
    assert res == serial and pool["retries"] == 1 and pool["failures"][0]["task"] == 2


def test_ray_without_the_cluster_extra_says_which_extra(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_ray(name, *args, **kwargs):
        if name == "ray" or name.startswith("ray."):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    r = CliRunner().invoke(main, ARGS + ["--policy", "scripted", "--ray", "auto"])
    assert r.exit_code == 1 and "needs the cluster extra" in r.output and "skydodge[cluster]" in r.output


def test_plots_need_one_worker(tmp_path):
    r = CliRunner().invoke(main, ARGS + ["--policy", "scripted", "--workers", "2", "--plot", str(tmp_path)])
    assert r.exit_code == 2 and "--plot needs --workers 1" in r.output


def test_bench_eval_reports_both_rates_and_equal_results():
    r = CliRunner().invoke(main, ["bench", "eval", "--policy", "scripted", "--layouts", "2", "--seconds", "2",
                                  "--no-ray", "--json"])
    assert r.exit_code == 0, r.output
    res = json_tail(r.output)
    assert res["same_results"] is True and res["episodes"] >= 2
    assert res["serial_episodes_per_s"] > 0 and res["workers_2_episodes_per_s"] > 0 and res["speedup_workers_2"] > 0
    assert 0 < res["workers_2_start_s"] < res["workers_2_s"] and "ray_episodes_per_s" not in res
