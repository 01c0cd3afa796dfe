"""What a recorded episode keeps for its plot: one track per projectile, one colour per episode."""

from types import SimpleNamespace

import numpy as np
from skydodge.simbridge.plotting import episode_colours
from skydodge.simbridge.rollout import _record_projectiles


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


def test_overlay_writes_text_on_a_dark_band_and_leaves_the_rest():
    from skydodge.simbridge.video import overlay

    img = np.full((120, 200, 3), 128, np.uint8)
    out = overlay(img, ["t 1.00 s", "gate 2/5"])
    band = out[:30, :60]
    assert band.max() == 255 and np.median(band) < 60  # white text on a darkened band
    assert np.array_equal(out[40:], img[40:]) and np.array_equal(img, np.full_like(img, 128))  # input untouched


def test_h264_writer_pads_odd_sizes_and_writes_every_frame(tmp_path):
    import cv2
    from skydodge.simbridge.video import H264Writer

    w = H264Writer(tmp_path / "v.mp4", fps=24)
    for i in range(7):
        w.write(np.full((45, 63, 3), 30 * i, np.uint8))
    w.close()
    cap = cv2.VideoCapture(str(tmp_path / "v.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 7
    ok, frame = cap.read()
    assert ok and frame.shape == (46, 64, 3)
