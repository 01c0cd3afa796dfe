"""Camera effects (issue 32): latency exact in ticks, blur, gain/contrast in closed form, noise statistics, the
mounting error on the camera's pose, ideal frames unchanged."""

import math

import numpy as np
import pytest
from skydodge.simbridge.config import WorldConfig
from skydodge.simbridge.realism import CameraEffects, CameraEffectsConfig, FrameStream, camera_turn, photometric
from skydodge.simbridge.rewards import RewardConfig
from skydodge.simbridge.scripted import ScriptedController
from skydodge.simbridge.world import PyBulletWorld


def test_frame_stream_delivers_frames_whole_ticks_late():
    stream = FrameStream(2, 0.0)
    frames = [np.full((4, 4, 3), k, np.uint8) for k in range(6)]
    assert [int(stream.push(f)[0, 0, 0]) for f in frames] == [0, 0, 0, 1, 2, 3]
    stream.reset()
    assert int(stream.push(frames[5])[0, 0, 0]) == 5  # a new episode: nothing of the last one


def test_blur_blends_the_previous_rendered_frame():
    stream = FrameStream(0, 0.25)
    a, b = np.full((2, 2, 3), 100, np.uint8), np.full((2, 2, 3), 200, np.uint8)
    assert stream.push(a)[0, 0, 0] == 100
    assert stream.push(b)[0, 0, 0] == 175  # 0.75·200 + 0.25·100
    assert stream.push(b)[0, 0, 0] == 200  # blended with the raw frame before, not the blurred one


def test_gain_and_contrast_in_closed_form_and_noise_statistics():
    x = np.array([[[0, 128, 200]]], np.uint8)
    out = photometric(x, 1.1, 0.9, 0.0, None)
    np.testing.assert_array_equal(out, [[[np.rint(1.1 * (128 - 0.9 * 128)), np.rint(1.1 * 128), 212]]])
    grey = np.full((240, 320, 3), 128, np.uint8)
    noisy = photometric(grey, 1.0, 1.0, 5.0, np.random.default_rng(0)).astype(float) - 128
    assert abs(noisy.mean()) < 0.05
    assert noisy.std() == pytest.approx(math.sqrt(25 + 1 / 12), rel=0.02)  # rounding adds 1/12
    row = noisy.reshape(-1, 3)
    assert abs(np.corrcoef(row[:-1, 0], row[1:, 0])[0, 1]) < 0.02  # white: neighbours independent


def test_per_episode_draws_stay_in_their_ranges():
    cfg = CameraEffectsConfig(gain_pct=20, contrast_pct=10, mount_pitch_sigma_deg=1.0, mount_yaw_sigma_deg=2.0)
    fx = CameraEffects(cfg, 5000)
    fx.reset(np.arange(5000), np.random.default_rng(1))
    assert 0.8 <= fx.gain.min() < 0.81 and 1.19 < fx.gain.max() <= 1.2
    assert 0.9 <= fx.contrast.min() and fx.contrast.max() <= 1.1
    np.testing.assert_allclose(np.degrees(fx.mount_rad.std(axis=0)), [1.0, 2.0], rtol=0.05)


def test_the_mounting_error_turns_the_optical_axis_by_its_angle():
    p, y = math.radians(1.5), math.radians(-2.0)
    turn = camera_turn(p, y)
    np.testing.assert_allclose(turn @ turn.T, np.eye(3), atol=1e-12)
    assert math.degrees(math.acos(turn[2, 2])) == pytest.approx(math.degrees(math.acos(math.cos(p) * math.cos(y))))
    # a point straight ahead of the actual camera appears, in the nominal camera, up (v < 0) for a tilt up (p > 0)
    ahead_nominal = turn @ np.array([0.0, 0.0, 1.0])
    assert ahead_nominal[1] == pytest.approx(-math.sin(p) * math.cos(y))


def _ticks(world, n=8, seed=4):
    w = PyBulletWorld(world.with_projectiles(False), RewardConfig.for_phase(2))
    try:
        rng = np.random.default_rng(seed)
        w.reset(rng)
        ctl, obs, frames, raw = ScriptedController(w.world.airframe), w.observe(), [], []
        for _ in range(n):
            raw.append(w.bullet.render(w.world))
            frames.append(w.camera_rgb())
            obs = w.step(ctl(obs), rng)[0]
        return frames, raw, w
    finally:
        w.close()


def test_pybullet_camera_latency_is_exact_and_ideal_frames_are_untouched():
    ideal, ideal_raw, w0 = _ticks(WorldConfig())
    assert w0.stream is None and w0.camera_fx is None and w0.bullet.camera_turn is None
    for f, r in zip(ideal, ideal_raw):
        np.testing.assert_array_equal(f, r)  # ideal: the render itself, bit for bit
    late, _, _ = _ticks(WorldConfig(realism={"camera": {"latency_s": 2 / 24}}))
    for k in range(len(late)):
        np.testing.assert_array_equal(late[k], ideal[max(0, k - 2)], err_msg=f"tick {k}")
    assert any((ideal[k] != ideal[k - 1]).any() for k in range(1, len(ideal)))  # frames did change


def test_real_camera_frames_are_noisy_and_deterministic_for_a_seed():
    world = WorldConfig(profile="real")
    a, raw, w = _ticks(world, n=4)
    b, _, _ = _ticks(world, n=4)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    fx = w.camera_fx
    diff = a[0].astype(float) - photometric(raw[0], fx.gain[0], fx.contrast[0], 0.0, None)
    sat = (a[0] == 0) | (a[0] == 255)
    assert diff[~sat].std() == pytest.approx(math.sqrt(3.0**2 + 1 / 12), rel=0.1)
