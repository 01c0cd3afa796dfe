"""The pool behind --workers: results in task order; a worker that dies or hangs is retried once and reported."""

import math
import os
import signal
import subprocess
import sys
import time

import pytest
from skydodge.policies.pool import (
    FAULT_ENV,
    PoolConfig,
    PoolReport,
    TaskFailed,
    pack_folder,
    run_tasks,
    unpacked_folder,
)

from tests.helpers import alive

pytestmark = pytest.mark.multiprocess
TASKS = [1.0, 4.0, 9.0, 16.0, 25.0]


def test_results_come_back_in_task_order_on_any_backend():
    serial, rep = run_tasks(math.sqrt, TASKS), PoolReport("local", 2)
    assert serial == [1.0, 2.0, 3.0, 4.0, 5.0]
    assert run_tasks(math.sqrt, TASKS, PoolConfig(workers=2), report=rep) == serial
    assert rep.as_dict() == {"backend": "local", "workers": 2, "tasks": 5, "retries": 0, "failures": []}


@pytest.mark.parametrize("fault,timeout_s,error", [("die:1", None, "worker died (exit code 3)"),
                                                   ("hang:2", 3.0, "timed out after 3 s (worker killed)")])
def test_a_dead_or_hung_worker_is_retried_once_and_reported(monkeypatch, fault, timeout_s, error):
    monkeypatch.setenv(FAULT_ENV, fault)
    rep = PoolReport("local", 2)
    t0 = time.monotonic()
    out = run_tasks(math.sqrt, TASKS, PoolConfig(workers=2, task_timeout_s=timeout_s), report=rep)
    assert out == [1.0, 2.0, 3.0, 4.0, 5.0]  # nothing lost, nothing twice
    assert rep.retries == 1 and rep.failures == [{"task": int(fault[-1]), "attempt": 0, "error": error}]
    assert time.monotonic() - t0 < 30


def test_a_task_that_fails_every_attempt_stops_the_run(monkeypatch):
    monkeypatch.setenv(FAULT_ENV, "die:0")
    with pytest.raises(TaskFailed, match="task 0 failed 1 times") as info:
        run_tasks(math.sqrt, TASKS, PoolConfig(workers=2, retries=0))
    assert info.value.report.failures[0]["error"].startswith("worker died")


def test_the_tasks_own_error_is_raised_not_retried():
    rep = PoolReport("local", 2)
    with pytest.raises(ValueError, match="math domain error"):
        run_tasks(math.sqrt, [1.0, -1.0], PoolConfig(workers=2), report=rep)
    assert rep.retries == 0


def test_a_bad_fault_spec_is_refused(monkeypatch):
    monkeypatch.setenv(FAULT_ENV, "explode:1")
    with pytest.raises(ValueError, match="die:INDEX or hang:INDEX"):
        run_tasks(math.sqrt, TASKS, PoolConfig(workers=2))


def test_a_packed_folder_is_written_out_once_per_process(tmp_path):
    (tmp_path / "teacher.onnx").write_bytes(b"graph")
    (tmp_path / "notes.md").write_text("not shipped")
    packed = pack_folder(tmp_path)
    assert set(packed["files"]) == {"teacher.onnx"}
    where = unpacked_folder(packed)
    assert unpacked_folder(packed) == where and open(os.path.join(where, "teacher.onnx"), "rb").read() == b"graph"


PARENT = """
import os, sys, time
from skydodge.policies.pool import PoolConfig, run_tasks

if __name__ == "__main__":
    os.environ["SKYDODGE_POOL_FAULT"] = "hang:0"
    run_tasks(time.sleep, [0, 0], PoolConfig(workers=2))  # task 0 hangs, task 1 sleeps 0 s
"""


def _children(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout
    return [int(p) for p in out.split()]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="parent-death signal is Linux-only")
@pytest.mark.parametrize("how", [signal.SIGINT, signal.SIGKILL])
def test_ctrl_c_or_a_killed_parent_leaves_no_worker(tmp_path, how):
    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    parent = subprocess.Popen([sys.executable, str(script)], stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while len(workers := [p for p in _children(parent.pid) if alive(p)]) < 2 and time.monotonic() < deadline:
            time.sleep(0.2)
        time.sleep(3.0)  # the workers have started and run their tasks: one hangs
        workers = [p for p in _children(parent.pid) if alive(p)]
        assert workers, "no workers started"
        parent.send_signal(how)
        parent.wait(20)
        deadline = time.monotonic() + 10
        while any(alive(p) for p in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(alive(p) for p in workers), "a worker outlived its stopped parent"
    finally:
        parent.kill()
