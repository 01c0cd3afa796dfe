"""What a recorded episode keeps for its plot: one track per projectile, one colour per episode."""

from types import SimpleNamespace

import numpy as np

from simbridge.plotting import episode_colours
from simbridge.rollout import _record_projectiles


def _sim(active, t0, pos):
    proj = SimpleNamespace(active=np.array([active]), t0=np.array([t0], float))
    return SimpleNamespace(proj=proj, projectile_positions=lambda: np.array([pos], float))


def test_a_refilled_slot_starts_a_new_track():
    tracks, finished = {}, []
    _record_projectiles(_sim([True, False], [1.0, 0.0], [[1, 0, 0], [0, 0, 0]]), tracks, finished)
    _record_projectiles(_sim([True, False], [1.0, 0.0], [[2, 0, 0], [0, 0, 0]]), tracks, finished)
    # slot 0 freed and refilled between two steps: another launch time, another projectile
    _record_projectiles(_sim([True, True], [3.0, 3.0], [[9, 9, 9], [5, 5, 5]]), tracks, finished)
    assert len(finished) == 1 and finished[0].tolist() == [[1, 0, 0], [2, 0, 0]]
    _record_projectiles(_sim([False, False], [3.0, 3.0], [[0, 0, 0], [0, 0, 0]]), tracks, finished)
    assert tracks == {} and [t.tolist() for t in finished[1:]] == [[[9, 9, 9]], [[5, 5, 5]]]


def test_each_episode_gets_its_own_colour():
    colours = episode_colours(5)
    assert len(set(colours)) == 5
    assert len(episode_colours(1)) == 1
