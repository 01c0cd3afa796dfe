"""Worker processes of the parallel data collection do not outlive a killed parent."""

import os
import signal
import subprocess
import sys
import time

import pytest

from tests.helpers import alive

PARENT = """
import multiprocessing as mp, os, time
from concurrent.futures import ProcessPoolExecutor
from skydodge.policies.vision import die_with_parent

if __name__ == "__main__":
    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"), initializer=die_with_parent,
                             initargs=(os.getpid(),)) as pool:
        pid = pool.submit(os.getpid).result()  # returns once the worker has run its initializer
        pool.submit(time.sleep, 60)  # a long task, like rendering a share of a dataset
        print(pid, flush=True)
        time.sleep(60)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="parent-death signal is Linux-only")
def test_a_killed_parent_takes_its_render_workers_with_it(tmp_path):
    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                              cwd=os.path.dirname(os.path.dirname(os.path.dirname(__file__))))
    try:
        worker = int(parent.stdout.readline())
        assert alive(worker)
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + 10
        while alive(worker) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not alive(worker), "render worker outlived its killed parent"
    finally:
        parent.kill()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="parent-death signal is Linux-only")
def test_a_worker_whose_parent_is_already_gone_exits():
    code = ("import os, sys; from skydodge.policies.vision import die_with_parent; "
            "die_with_parent(os.getppid() + 1); sys.exit(0)")  # as if the parent had died before this ran
    assert subprocess.run([sys.executable, "-c", code], timeout=120).returncode == 1
    code = ("import os, sys; from skydodge.policies.vision import die_with_parent; die_with_parent(os.getppid()); "
            "sys.exit(0)")
    assert subprocess.run([sys.executable, "-c", code], timeout=120).returncode == 0
