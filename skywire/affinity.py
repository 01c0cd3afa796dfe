"""Pinning a process to CPU cores (Linux ``sched_setaffinity``).

A companion computer gives its control loop a core of its own (``isolcpus``, ``taskset``): the loop's
weights and activations then stay in that core's caches between ticks. In lockstep SITL the bridge and
the companion take turns; unpinned, the scheduler often wakes the companion on the core the bridge has
just rendered a frame on, and the tick starts with cold caches (its slow tail). Shared by both
processes and :func:`skydodge.tools.sitl.fly`, which gives the companion the last allowed core and the bridge
the rest.
"""

from __future__ import annotations

import os
from collections.abc import Iterable


def allowed_cpus() -> tuple[int, ...] | None:
    """The cores this process may run on, or None where the OS has no affinity API (macOS, Windows)."""
    if not hasattr(os, "sched_getaffinity"):
        return None
    return tuple(sorted(os.sched_getaffinity(0)))


def parse_cpus(text: str) -> tuple[int, ...]:
    """``"1"``, ``"0,2"`` or ``"0-3"`` (taskset's list syntax) -> sorted distinct core numbers."""
    cores: set[int] = set()
    for part in text.replace(" ", "").split(","):
        lo, sep, hi = part.partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise ValueError(f"bad CPU list {text!r}: expected core numbers such as 1, 0,2 or 0-3")
        first, last = int(lo), int(hi) if sep else int(lo)
        if last < first:
            raise ValueError(f"bad CPU list {text!r}: range {part} runs backwards")
        cores.update(range(first, last + 1))
    return tuple(sorted(cores))


def format_cpus(cpus: Iterable[int]) -> str:
    """Cores as the list :func:`parse_cpus` reads (``"0,2"``): for a child process's ``--cpus``."""
    return ",".join(str(c) for c in sorted(set(cpus)))


def pin_cpus(cpus: Iterable[int]) -> tuple[int, ...]:
    """Restrict the calling process to ``cpus`` (call it before threads are started: they inherit it).

    Returns the cores the kernel reports afterwards. Raises ValueError for cores this process may not
    use and OSError where the OS cannot pin.
    """
    want = tuple(sorted(set(cpus)))
    allowed = allowed_cpus()
    if allowed is None:
        raise OSError("CPU pinning needs os.sched_setaffinity (Linux); leave the CPU list unset here")
    if not want or not set(want) <= set(allowed):
        raise ValueError(f"cannot pin to cores {list(want)}: this process may use {list(allowed)}")
    os.sched_setaffinity(0, want)
    return tuple(sorted(os.sched_getaffinity(0)))


def sitl_split() -> tuple[tuple[int, ...], tuple[int, ...]] | None:
    """(bridge cores, companion cores) for a SITL flight on this machine: the companion alone on the
    last allowed core, the bridge on the others; None with fewer than two cores or no affinity API."""
    allowed = allowed_cpus()
    if allowed is None or len(allowed) < 2:
        return None
    return allowed[:-1], allowed[-1:]
