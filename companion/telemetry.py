"""Companion telemetry: control-tick timings and the process's memory."""

from __future__ import annotations

import resource
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np


class TickTimer:
    """Durations (s) of something done once per control tick (the tick's compute, the wait for its frame)."""

    def __init__(self) -> None:
        self.durations: list[float] = []

    def add(self, seconds: float) -> None:
        self.durations.append(seconds)

    def summary_ms(self, skip_first: int = 1) -> dict[str, float | int]:
        """p50/p99/max in ms, without the first tick(s) (warm-up)."""
        d = np.asarray(self.durations[skip_first:] if len(self.durations) > skip_first else self.durations) * 1e3
        if d.size == 0:
            return {"n": 0}
        return {"n": int(d.size), "p50": round(float(np.percentile(d, 50)), 4),
                "p99": round(float(np.percentile(d, 99)), 4), "max": round(float(d.max()), 4)}


def call_latency_ms(fn: Callable[[], object], n: int, warmup: int) -> dict[str, float]:
    """p50/p99 ms of ``n`` back-to-back calls of ``fn`` after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    timer = TickTimer()
    for _ in range(n):
        t = time.perf_counter()
        fn()
        timer.add(time.perf_counter() - t)
    s = timer.summary_ms(skip_first=0)
    return {"p50": s["p50"], "p99": s["p99"]}


def rss_mb() -> dict[str, float]:
    """Resident memory now and at its peak (MiB), from /proc when available."""
    out: dict[str, float] = {}
    status = Path("/proc/self/status")
    if status.is_file():
        for line in status.read_text().splitlines():
            if line.startswith(("VmRSS:", "VmHWM:")):
                key = "rss_mb" if line.startswith("VmRSS") else "peak_rss_mb"
                out[key] = round(int(line.split()[1]) / 1024.0, 1)
    if "peak_rss_mb" not in out:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        out["peak_rss_mb"] = round(peak / (1024.0 * 1024.0 if sys.platform == "darwin" else 1024.0), 1)
    return out
