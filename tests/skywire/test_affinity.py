"""CPU pinning: the list syntax, the checks before pinning, and the kernel's answer after it."""

import os
import subprocess
import sys

import pytest
from skydodge.skywire.affinity import allowed_cpus, format_cpus, parse_cpus, pin_cpus, sitl_split

linux_only = pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="needs sched_setaffinity (Linux)")


@pytest.mark.parametrize(("text", "cores"), [("1", (1,)), ("0,2", (0, 2)), ("3-5", (3, 4, 5)),
                                             ("4, 0-1,1", (0, 1, 4))])
def test_parse_cpus(text, cores):
    assert parse_cpus(text) == cores
    assert parse_cpus(format_cpus(cores)) == cores  # what fly hands its children reads back


@pytest.mark.parametrize("text", ["", "a", "1,", "-1", "3-1", "1-", "0.5"])
def test_parse_cpus_rejects(text):
    with pytest.raises(ValueError, match="bad CPU list"):
        parse_cpus(text)


@linux_only
def test_pin_refuses_cores_this_process_may_not_use():
    with pytest.raises(ValueError, match="may use"):
        pin_cpus([max(allowed_cpus()) + 1])
    with pytest.raises(ValueError):
        pin_cpus([])


@linux_only
def test_pin_is_what_the_kernel_reports():
    # In a child process: pinning the test runner would slow every test after this one.
    core = allowed_cpus()[-1]
    code = ("import os; from skydodge.skywire.affinity import pin_cpus; "
            f"print(pin_cpus([{core}]), sorted(os.sched_getaffinity(0)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == [f"({core},)", f"[{core}]"]


@linux_only
def test_sitl_split_gives_the_companion_a_core_of_its_own():
    allowed = allowed_cpus()
    split = sitl_split()
    if len(allowed) < 2:
        assert split is None
    else:
        bridge, companion = split
        assert companion == (allowed[-1],) and bridge == allowed[:-1]
