"""Reward terms on hand-made transitions."""

import numpy as np
import pytest
from skydodge.simbridge.rewards import RewardConfig, reward_terms


def _terms(cfg, **kw):
    base = dict(progress_m=np.zeros(1), dist_m=np.zeros(1), passed=np.zeros(1, bool), crashed=np.zeros(1, bool),
                proj_gap_m=np.full((1, 2), 5.0), proj_active=np.zeros((1, 2), bool), omega_b_rad_s=np.zeros((1, 3)),
                gate_cos=np.ones(1))
    base.update(kw)
    return {k: float(v[0]) for k, v in reward_terms(cfg, **base).items()}


def test_paper_constants():
    p2, p3 = RewardConfig.for_phase(2), RewardConfig.for_phase(3)
    assert (p2.passed, p2.crashed, p2.dist, p2.projectile) == (100.0, 5.0, 10.0, 0.0)
    assert (p3.passed, p3.crashed, p3.dist, p3.projectile) == (100.0, 50.0, 10.0, 2.0)


def test_progress_and_gate_pass():
    t = _terms(RewardConfig.for_phase(2), progress_m=np.array([0.1]), passed=np.array([True]))
    assert t["progress"] == pytest.approx(1.0)
    assert t["passed"] == 100.0
    assert sum(t.values()) == pytest.approx(101.0)


def test_moving_away_is_negative_progress():
    assert _terms(RewardConfig.for_phase(2), progress_m=np.array([-0.2]))["progress"] == pytest.approx(-2.0)


@pytest.mark.parametrize("phase, penalty", [(1, -5.0), (2, -5.0), (3, -50.0)])
def test_crash_penalty_per_phase(phase, penalty):
    assert _terms(RewardConfig.for_phase(phase), crashed=np.array([True]))["crashed"] == penalty


def test_projectile_penalty_scales_with_threat_and_counts_airborne_only():
    cfg = RewardConfig.for_phase(3)
    gap = np.array([[0.25, 0.0]])
    both = _terms(cfg, proj_gap_m=gap, proj_active=np.array([[True, True]]))["projectile"]
    one = _terms(cfg, proj_gap_m=gap, proj_active=np.array([[True, False]]))["projectile"]
    none = _terms(cfg, proj_gap_m=gap, proj_active=np.array([[False, False]]))["projectile"]
    far = _terms(cfg, proj_gap_m=np.array([[3.0, 3.0]]), proj_active=np.array([[True, True]]))["projectile"]
    assert one == pytest.approx(-2.0 * 0.75)
    assert both == pytest.approx(-2.0 * 0.75 - 2.0)
    assert none == 0.0 and far == 0.0
    assert _terms(RewardConfig.for_phase(2), proj_gap_m=gap, proj_active=np.array([[True, True]]))["projectile"] == 0


def test_hover_phase_rewards_being_at_the_target():
    cfg = RewardConfig.for_phase(1)
    at = sum(_terms(cfg, dist_m=np.array([0.0])).values())
    away = sum(_terms(cfg, dist_m=np.array([1.0]), omega_b_rad_s=np.array([[1.0, 0, 0]])).values())
    assert at > away


def test_smooth_term_penalises_squared_rotor_command_change():
    cfg = RewardConfig.for_phase(3, smooth=0.05)
    assert RewardConfig.for_phase(3).smooth == 0.0  # off in the paper's recipe
    assert _terms(cfg)["smooth"] == 0.0
    assert _terms(cfg, action_delta=np.zeros((1, 4)))["smooth"] == 0.0
    flip = _terms(cfg, action_delta=np.array([[2.0, -2.0, 0.0, 0.0]]))["smooth"]
    assert flip == pytest.approx(-0.05 * 8.0)
