"""--ray: tasks on a local Ray started here (one per module) give the serial numbers bit for bit; a dead or
hung Ray worker is retried once and reported."""

import math

import pytest
from click.testing import CliRunner
from skydodge.policies.pool import FAULT_ENV, PoolConfig, PoolReport, run_tasks
from skydodge.tools.cli import main

from tests.helpers import json_tail

ray = pytest.importorskip("ray")
pytestmark = [pytest.mark.multiprocess, pytest.mark.slow]
TASKS = [1.0, 4.0, 9.0, 16.0]
EVAL = ["eval", "--layouts", "2", "--seconds", "3", "--seed-base", "1000", "--json"]


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield
    ray.shutdown()


def test_eval_on_ray_gives_the_serial_numbers(teacher_zoo):
    for policy in (["--policy", "scripted"], ["--policy", "teacher", "--zoo", str(teacher_zoo)]):
        serial = CliRunner().invoke(main, EVAL + policy)
        assert serial.exit_code == 0, serial.output
        on_ray = CliRunner().invoke(main, EVAL + policy + ["--ray", "auto"])
        assert on_ray.exit_code == 0, on_ray.output
        res = json_tail(on_ray.output)
        assert res.pop("pool") == {"backend": "ray", "workers": 2, "tasks": 2, "retries": 0, "failures": []}
        assert res == json_tail(serial.output)


# 20 s: the tasks after a killed worker wait for a fresh one, which starts slowly on a busy 2-core machine
# (with 8 s the task after the hung one timed out too, beside a training run)
@pytest.mark.parametrize("fault,timeout_s", [("die:1", None), ("hang:2", 20.0)])
def test_a_dead_or_hung_ray_worker_is_retried_once_and_reported(monkeypatch, fault, timeout_s):
    monkeypatch.setenv(FAULT_ENV, fault)
    rep = PoolReport("ray", 2)
    assert run_tasks(math.sqrt, TASKS, PoolConfig(ray="auto", task_timeout_s=timeout_s), report=rep) == [1, 2, 3, 4]
    assert rep.retries == 1 and [(f["task"], f["attempt"]) for f in rep.failures] == [(int(fault[-1]), 0)]
    assert rep.failures[0]["error"].startswith("timed out" if timeout_s else "worker died")


def test_eval_on_ray_with_a_dying_worker_loses_no_layout(monkeypatch):
    serial = json_tail(CliRunner().invoke(main, EVAL + ["--policy", "scripted"]).output)
    monkeypatch.setenv(FAULT_ENV, "die:0")
    r = CliRunner().invoke(main, EVAL + ["--policy", "scripted", "--ray", "auto"])
    assert r.exit_code == 0, r.output
    res = json_tail(r.output)
    assert res.pop("pool")["retries"] == 1 and res == serial


def test_the_tasks_own_error_comes_back_as_itself():
    with pytest.raises(ValueError, match="math domain error"):
        run_tasks(math.sqrt, [1.0, -1.0], PoolConfig(ray="auto"))


def test_policy_data_shares_on_ray_are_the_in_process_data(tmp_path, teacher_zoo):
    from tests.policies.test_collect_pool import _collect, _same, make_detector

    detector = make_detector(tmp_path / "detector.pt")
    _same(_collect(tmp_path, "ray", teacher_zoo, detector, PoolConfig(ray="auto")),
          _collect(tmp_path, "serial", teacher_zoo, detector, PoolConfig()))


def test_bench_eval_reports_ray_its_cost_per_task_and_a_projection():
    r = CliRunner().invoke(main, ["bench", "eval", "--policy", "scripted", "--layouts", "2", "--seconds", "2",
                                  "--json"])
    assert r.exit_code == 0, r.output
    res = json_tail(r.output)
    assert res["same_results"] is True and res["same_results_ray"] is True and res["ray_cpus"] == 2
    assert res["ray_episodes_per_s"] > 0 and 0 < res["ray_task_overhead_s"] < res["episode_s"]
    assert res["ray_overhead_fraction_of_episode"] == pytest.approx(res["ray_task_overhead_s"] / res["episode_s"],
                                                                    abs=1e-3)
    shapes = [(p["nodes"], p["cores_per_node"]) for p in res["projection"]]
    rates = [p["episodes_per_s"] for p in res["projection"]]
    assert shapes[0] == (1, 2) and rates == sorted(rates) and rates[-1] > rates[0]


def test_dataset_shares_on_ray_are_the_in_process_data(tmp_path, teacher_zoo):
    """`dataset policy` / `dataset detector --shares 2` on Ray write the arrays of the same shares rendered in
    this process; one share on Ray is the library function's single stream (the plain seed)."""
    import numpy as np
    from skydodge.policies.datasets import collect_detector_frames, collect_policy_data
    from skydodge.policies.detector_data import load_frames
    from skydodge.policies.networks import load_detector
    from skydodge.policies.teacher import load_teacher
    from skydodge.simbridge.config import WorldConfig

    from tests.policies.test_collect_pool import make_detector
    from tests.tools.test_dataset_shares import FRAMES, SEED, STEPS, detector_frames, policy_data, same_arrays

    detector = make_detector(tmp_path / "detector.pt")
    serial = policy_data(tmp_path / "serial.npz", teacher_zoo, detector, "--shares", "2", "--workers", "1")
    on_ray = policy_data(tmp_path / "ray.npz", teacher_zoo, detector, "--shares", "2", "--ray", "auto")
    assert on_ray[0] == serial[0]
    same_arrays(on_ray[1], serial[1])
    same_arrays(on_ray[2], serial[2])
    frames = detector_frames(tmp_path / "serial", teacher_zoo, "--shares", "2", "--workers", "1")
    frames_ray = detector_frames(tmp_path / "ray", teacher_zoo, "--shares", "2", "--ray", "auto")
    assert frames_ray[0] == frames[0] and frames_ray[2] == frames[2]
    same_arrays(frames_ray[1], frames[1])

    teacher, _ = load_teacher(teacher_zoo / "teacher.pt")
    one = policy_data(tmp_path / "one.npz", teacher_zoo, detector, "--ray", "auto")
    collect_policy_data(WorldConfig(), teacher, load_detector(detector), STEPS, tmp_path / "lib.npz", seed=SEED,
                        progress=False, store_frames=True)
    same_arrays(one[1], dict(np.load(tmp_path / "lib.npz")))
    one = detector_frames(tmp_path / "one", teacher_zoo, "--ray", "auto")
    info = collect_detector_frames(WorldConfig(), teacher, FRAMES, tmp_path / "lib", seed=SEED, progress=False)
    assert one[0] == info | {"shares": 1}
    same_arrays(one[1], load_frames(tmp_path / "lib"))
