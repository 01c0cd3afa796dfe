"""Python's garbage collector kept out of the control ticks (companion.gcpause)."""

import gc
import weakref

import pytest
from skydodge.companion.app import Companion
from skydodge.companion.config import CompanionConfig
from skydodge.companion.gcpause import GcBetweenTicks

from tests.companion.test_companion import FakePolicy, SilentLink, _msgs


class Node:
    def __init__(self):
        self.other = self


@pytest.fixture
def low_threshold():
    """A young-generation threshold small enough to cross on purpose; the process's restored after."""
    old = gc.get_threshold()
    gc.set_threshold(50, old[1], old[2])
    yield 50
    gc.set_threshold(*old)


def test_automatic_collection_is_off_inside_and_restored_after():
    assert gc.isenabled()
    with GcBetweenTicks():
        assert not gc.isenabled()
        assert gc.get_freeze_count() > 0  # what existed before the flight is out of the collector's way
    assert gc.isenabled() and gc.get_freeze_count() == 0


def test_a_disabled_collector_stays_disabled_after():
    gc.disable()
    try:
        with GcBetweenTicks():
            pass
        assert not gc.isenabled()
    finally:
        gc.enable()


def test_collect_runs_only_once_the_young_threshold_is_crossed(low_threshold):
    with GcBetweenTicks() as pause:
        cycle = Node()
        dead = weakref.ref(cycle)
        del cycle  # unreachable, but a cycle: only the collector frees it
        assert pause.collect() is None and dead() is not None  # below the threshold: nothing runs
        keep = [Node() for _ in range(2 * low_threshold)]  # tracked objects that stay alive
        assert not gc.isenabled() and dead() is not None  # crossing it ran nothing by itself
        assert pause.collect() == 0
        assert dead() is None and pause.passes == [1, 0, 0]
        assert gc.get_count()[0] < low_threshold
        del keep


def test_collect_picks_the_oldest_generation_that_is_due(low_threshold):
    with GcBetweenTicks() as pause:
        young_passes = gc.get_threshold()[1] + 1  # as CPython does: past its threshold, not at it
        for _ in range(young_passes + 1):
            keep = [Node() for _ in range(2 * low_threshold)]  # fresh objects: no free list
            pause.collect()
            del keep
        assert pause.passes == [young_passes, 1, 0]


@pytest.mark.parametrize("between", [True, False])
def test_the_companion_collects_between_ticks_only_when_asked(between):
    cfg = CompanionConfig(imu_timeout_s=0.05, link_timeout_s=0.2, gc_between_ticks=between)
    seen = []

    class Watching(FakePolicy):
        def act(self, state, privileged, frame):
            seen.append(gc.isenabled())
            return super().act(state, privileged, frame)

    comp = Companion(cfg, policy=Watching(), link=SilentLink(_msgs(0, episode=True)))
    comp.run()
    assert seen == [not between]  # one tick, flown with the automatic collector off iff asked
    assert gc.isenabled()
    stats = comp.stats()["gc_between_ticks"]
    assert (stats is not None) == between
