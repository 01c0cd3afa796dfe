"""Projectile launch: the ballistic intercept velocity really intercepts."""

import numpy as np
import pytest
from skydodge.simbridge.config import CameraConfig, ProjectileConfig
from skydodge.simbridge.projectiles import (
    ProjectileState,
    ballistic_position,
    closest_approach,
    intercept_velocity,
    launch,
)
from skydodge.skywire.frames import rpy_to_quat


@pytest.mark.parametrize("t", [0.5, 1.0, 1.7])
def test_intercept_meets_constant_velocity_drone_at_t(t):
    p0 = np.array([4.0, -1.0, 0.4])
    pd, vd = np.array([0.0, 0.5, 1.2]), np.array([2.0, -0.3, 0.1])
    v0 = intercept_velocity(p0, pd, vd, np.array(t))
    np.testing.assert_allclose(ballistic_position(p0, v0, np.array(t)), pd + vd * t, atol=1e-12)


def test_paper_z_term_would_miss():
    """The paper's (0, 0, g t^2 / 2) z-term misses by g t^2 (t/2 - 1/2)... our g t / 2 hits."""
    p0, pd, vd, t = np.array([3.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0]), np.zeros(3), 1.5
    wrong = (pd - p0) / t + vd + np.array([0.0, 0.0, 9.81 * t**2 / 2])
    miss = np.linalg.norm(ballistic_position(p0, wrong, np.array(t)) - pd)
    assert miss > 1.0


def test_launched_projectile_passes_within_radius_of_unevading_drone():
    cfg, cam = ProjectileConfig(fire_prob_per_step=1.0), CameraConfig()
    n = 64
    rng = np.random.default_rng(3)
    state = ProjectileState.empty(n, 2)
    pos = np.column_stack([rng.uniform(0, 5, n), rng.uniform(-1, 1, n), rng.uniform(1.0, 2.0, n)])
    vel = rng.uniform(-2, 2, (n, 3)) * [1, 0.5, 0.2]
    quat = rpy_to_quat(np.column_stack([np.zeros(n), rng.uniform(-0.3, 0.1, n), rng.uniform(-0.5, 0.5, n)]))
    fired = launch(state, cfg, cam, rng, np.zeros(n), pos, quat, vel)
    assert fired.all() and state.active[:, 0].all() and not state.active[:, 1].any()
    t_hit = state.t_hit[:, 0]
    assert np.all((t_hit >= cfg.intercept_time_min_s) & (t_hit <= cfg.intercept_time_max_s))
    # Sample both trajectories finely up to t_hit and measure the miss distance.
    ts = np.linspace(0, 1, 200)[None, :] * t_hit[:, None]
    drone = pos[:, None] + vel[:, None] * ts[..., None]
    proj = ballistic_position(state.p0[:, :1, None], state.v0[:, :1, None], ts[:, None])
    miss = closest_approach(drone, proj)[:, 0]
    assert np.all(miss < cfg.radius_m)
    # Launch points lie at the configured range (the height clamp only raises them).
    rng_m = np.linalg.norm(state.p0[:, 0] - pos, axis=1)
    assert np.all((rng_m > cfg.launch_distance_min_m - 0.1) & (rng_m < cfg.launch_distance_max_m + 2.0))


def test_at_most_max_airborne():
    cfg, cam = ProjectileConfig(fire_prob_per_step=1.0), CameraConfig()
    state = ProjectileState.empty(1, 2)
    args = (np.zeros(1), np.array([[0.0, 0, 1.5]]), np.array([[0.0, 0, 0, 1]]), np.zeros((1, 3)))
    rng = np.random.default_rng(0)
    assert launch(state, cfg, cam, rng, *args)[0]
    assert launch(state, cfg, cam, rng, *args)[0]
    assert not launch(state, cfg, cam, rng, *args)[0]
    assert state.active.sum() == 2


def test_closest_approach_catches_fast_crossing_between_samples():
    drone = np.array([[[0.0, 0, 0], [0.0, 0, 0]]])
    proj = np.array([[[[-1.0, 0.02, 0], [1.0, 0.02, 0]]]])  # passes 2 cm away between the samples
    assert closest_approach(drone, proj)[0, 0] == pytest.approx(0.02)
