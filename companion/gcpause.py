"""Python's cyclic garbage collector kept out of the control ticks.

CPython runs a collection whenever container allocations cross a threshold, wherever that
happens, so in flight some land inside a control tick: a DDMP flight of 30 simulated seconds on
the SITL bridge ran 63 young-generation passes (up to 0.3 ms each) and 6 middle-generation ones
(up to 1.1 ms), by hand with ``gc.callbacks``. :class:`GcBetweenTicks` turns the automatic
collector off for the flight and runs the same generational passes at a safe point the loop
chooses: right after a command has gone out, while the other side is busy with it. Objects made
before the flight (weights, sessions, the dialect) are frozen out of the collector first, so a
full pass walks only what the flight allocated. The process's gc state is restored on exit.
"""

from __future__ import annotations

import gc
import time
from types import TracebackType


class GcBetweenTicks:
    """Context manager: automatic gc off inside it; :meth:`collect` at the loop's safe points."""

    def __init__(self) -> None:
        self.passes = [0, 0, 0]  # collections run, per generation
        self.max_s = 0.0  # longest one
        self._was_enabled = True

    def __enter__(self) -> GcBetweenTicks:
        self._was_enabled = gc.isenabled()
        gc.collect()
        gc.freeze()
        gc.disable()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        gc.unfreeze()
        if self._was_enabled:
            gc.enable()

    def collect(self) -> int | None:
        """Run the pass CPython's automatic collector would have run by now, if any: the oldest
        generation whose count is over its threshold. Returns that generation, or None."""
        counts, thresholds = gc.get_count(), gc.get_threshold()
        if thresholds[0] == 0 or counts[0] <= thresholds[0]:  # a zero threshold: collection switched off
            return None
        generation = max(g for g in range(3) if counts[g] > thresholds[g])
        t0 = time.perf_counter()
        gc.collect(generation)
        self.max_s = max(self.max_s, time.perf_counter() - t0)
        self.passes[generation] += 1
        return generation

    def stats(self) -> dict[str, object]:
        return {"passes": list(self.passes), "max_ms": round(self.max_s * 1e3, 3)}
