"""Camera effects on detector datasets (issue 32): the batched renderer's frames get what PyBullet's get, with the
same per-episode draws (the mounting error on the pose and so on the labels; gain, contrast and the same noise
draw), and an ideal world's batched frames are the renderer's own, bit for bit."""

import numpy as np
import pytest
import torch
from skydodge.policies.datasets import _BatchedFrames, collect_detector_frames
from skydodge.policies.networks import TeacherPolicy
from skydodge.simbridge.camera import camera_pose_world
from skydodge.simbridge.config import WorldConfig
from skydodge.simbridge.realism import CameraEffects, CameraEffectsConfig
from skydodge.simbridge.render import Scenes, render_batch
from skydodge.simbridge.rewards import RewardConfig
from skydodge.simbridge.world import PyBulletWorld

N_FRAMES = 16
_OFF = {"gain_pct": 0.0, "contrast_pct": 0.0, "noise_sigma": 0.0, "mount_pitch_sigma_deg": 0.0,
        "mount_yaw_sigma_deg": 0.0}
# Three real worlds that draw the same per episode (every camera effect is drawn, used or not), so they fly the
# same episodes: none of the dataset frame's effects, only a mounting error (σ 3°: several pixels), only the
# photometric ones (real's gain, contrast and noise).
WORLDS = {"plain": _OFF, "mount": _OFF | {"mount_pitch_sigma_deg": 3.0, "mount_yaw_sigma_deg": 3.0},
          "photo": {"mount_pitch_sigma_deg": 0.0, "mount_yaw_sigma_deg": 0.0}}


def _collect(out, world: WorldConfig, renderer: str):
    torch.manual_seed(0)
    info = collect_detector_frames(world, TeacherPolicy(), N_FRAMES, out, seed=5, every=1, shard_size=N_FRAMES,
                                   progress=False, renderer=renderer)
    assert info["frames"] == N_FRAMES and info["shards"] == 1
    with np.load(out / "frames_0000.npz") as f:
        return f["images"], f["boxes"], f["classes"]


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fx")
    return {(name, r): _collect(tmp / f"{name}-{r}", WorldConfig(profile="real", realism={"camera": cam}), r)
            for name, cam in WORLDS.items() for r in ("pybullet", "batched")}


def _objects(labels):
    """{(frame, class, k-th of its class): box} of a dataset's labels."""
    out = {}
    for i, (bx, cl) in enumerate(zip(labels[1], labels[2])):
        seen: dict[int, int] = {}
        for b, c in zip(bx, cl):
            if c >= 0:
                out[i, int(c), seen.setdefault(int(c), 0)] = b
                seen[int(c)] += 1
    return out


def test_the_mounting_error_moves_the_boxes_the_same_way_in_both_renderers(frames):
    pyb, bat = _objects(frames["mount", "pybullet"]), _objects(frames["mount", "batched"])
    pyb0, bat0 = _objects(frames["plain", "pybullet"]), _objects(frames["plain", "batched"])
    both = sorted(set(pyb) & set(bat) & set(pyb0) & set(bat0))
    assert len(both) >= 10 and len(both) >= 0.8 * len(set(pyb) | set(bat))
    shift_pyb = np.array([pyb[k] - pyb0[k] for k in both])
    shift_bat = np.array([bat[k] - bat0[k] for k in both])
    assert np.abs(shift_bat).max() > 4.0  # the error moved them (σ 3° is about 6 px at this camera)
    assert np.abs(shift_pyb - shift_bat).max() <= 2.0  # and by the same pixels, within the renderers' agreement
    assert max(np.abs(pyb[k] - bat[k]).max() for k in both) <= 2.0


def test_the_photometric_effects_are_the_same_draws_in_both_renderers(frames):
    pyb, bat = frames["photo", "pybullet"][0], frames["photo", "batched"][0]
    pyb0, bat0 = frames["plain", "pybullet"][0], frames["plain", "batched"][0]
    np.testing.assert_array_equal(frames["photo", "pybullet"][1], frames["plain", "pybullet"][1])  # labels unmoved
    np.testing.assert_array_equal(frames["photo", "batched"][1], frames["plain", "batched"][1])
    assert (bat != bat0).mean() > 0.3 and (pyb != pyb0).mean() > 0.3  # the effects are on (white sky clips)
    # Where both renderers draw the same plain pixel, the effected pixels are equal: the same gain, contrast and
    # noise draw, frame after frame (an independent σ 3 draw would agree on about one pixel in seven).
    same = (pyb0 == bat0).all(axis=-1)
    assert same.mean() > 0.9
    assert (pyb == bat).all(axis=-1)[same].all()


def test_later_is_apply_with_the_same_draws():
    cfg = CameraEffectsConfig(gain_pct=20, contrast_pct=10, noise_sigma=3.0)
    a, b = CameraEffects(cfg, 2), CameraEffects(cfg, 2)
    for fx in (a, b):
        fx.reset(np.arange(2), np.random.default_rng(9))
    rgb = [np.random.default_rng(k).integers(0, 256, (6, 8, 3)).astype(np.uint8) for k in range(3)]
    now = [a.apply(x, 1) for x in rgb]
    later = [b.later(1, x.shape) for x in rgb]  # all taken before any is applied, as a shard's frames are
    for x, y, f in zip(rgb, now, later):
        np.testing.assert_array_equal(f(x), y)
    assert CameraEffects(CameraEffectsConfig(blur=0.2), 1).later(0, (6, 8, 3)) is None


def test_ideal_batched_dataset_frames_are_the_renderers_own():
    world = WorldConfig()
    sim = PyBulletWorld(world, RewardConfig.for_phase(3))
    try:
        sim.reset(np.random.default_rng(2))
        rec = _BatchedFrames(world)
        rec.record(sim)
        eye, r_wc = camera_pose_world(sim.physics.pos_m[0], sim.physics.quat_xyzw[0], world.camera)
        row = rec.rows[0]
        assert row[0].tobytes() == eye.tobytes() and row[1].tobytes() == r_wc.tobytes() and row[8] is None
        want = render_batch(Scenes(*(np.stack([c]) for c in row[:6])), world).rgb[0]
        assert rec.render()[0][0].tobytes() == want.tobytes()
    finally:
        sim.close()
