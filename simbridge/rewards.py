"""Curriculum rewards (batched), one term per name so each is reported in ``info``.

Phase 1 — hover/stabilise: fly to and hold a target point (given in the gate slot of the
privileged vector). ``alive`` per step, ``position`` = -k·distance, ``progress`` = λ·(d_prev - d),
``rate`` = -k·|ω|, ``crashed`` = -R_crashed on a crash.

Phase 2 — navigate (paper's constants): ``passed`` = +R_passed (100) per gate, ``crashed`` =
-R_crashed (5), ``progress`` = λ_dist (10) · decrease of the distance to the current gate's centre.

Phase 3 — evade + navigate: phase 2 with R_crashed = 50 and ``projectile`` = -R_projectile (2) per
airborne projectile, weighted by its proximity ``max(0, 1 - gap/danger_m)`` (``gap`` = distance between
the spheres). The paper gives only "2 per airborne projectile"; a flat per-step penalty would reward
ending the episode early, so it is scaled by the threat instead and the crash penalty stays dominant.

``smooth`` (off by the paper's recipe) = -k·|a_t - a_{t-1}|², summed over the rotors: penalises
bang-bang rotor switching, which a vision policy that must imitate the teacher cannot reproduce.

``perception`` (all phases, off by the paper's recipe) rewards keeping the current gate near the
camera's optical axis: λ_perc · cos(angle between axis and gate direction).
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

TERM_NAMES = ("alive", "position", "progress", "passed", "crashed", "projectile", "rate", "perception", "smooth")


class RewardConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    phase: int = Field(2, ge=1, le=3)
    passed: float = Field(100.0, ge=0.0, description="R_passed")
    crashed: float = Field(5.0, ge=0.0, description="R_crashed")
    dist: float = Field(10.0, ge=0.0, description="λ_dist, per metre of progress")
    projectile: float = Field(0.0, ge=0.0, description="R_projectile, per airborne projectile")
    projectile_danger_m: float = Field(1.0, gt=0.0)
    alive: float = Field(0.0, ge=0.0)
    position: float = Field(0.0, ge=0.0)
    rate: float = Field(0.0, ge=0.0, description="per rad/s of body rate")
    perception: float = Field(0.0, ge=0.0)
    smooth: float = Field(0.0, ge=0.0, description="per unit of squared rotor-command change per step")

    @classmethod
    def for_phase(cls, phase: int, **overrides: float) -> RewardConfig:
        """The curriculum's constants (paper's where it gives them)."""
        base: dict[str, float] = {
            1: dict(phase=1, passed=0.0, crashed=5.0, dist=10.0, alive=1.0, position=0.5, rate=0.02),
            2: dict(phase=2, passed=100.0, crashed=5.0, dist=10.0),
            3: dict(phase=3, passed=100.0, crashed=50.0, dist=10.0, projectile=2.0),
        }[phase]
        return cls(**{**base, **overrides})


def reward_terms(cfg: RewardConfig, *, progress_m: np.ndarray, dist_m: np.ndarray, passed: np.ndarray,
                 crashed: np.ndarray, proj_gap_m: np.ndarray, proj_active: np.ndarray,
                 omega_b_rad_s: np.ndarray, gate_cos: np.ndarray,
                 action_delta: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Per-env reward terms (n,) for one control step; the reward is their sum."""
    threat = np.where(proj_active, np.clip(1.0 - proj_gap_m / cfg.projectile_danger_m, 0.0, 1.0), 0.0)
    n = progress_m.shape[0]
    return {
        "alive": np.full(n, cfg.alive),
        "position": -cfg.position * dist_m,
        "progress": cfg.dist * progress_m,
        "passed": cfg.passed * passed,
        "crashed": -cfg.crashed * crashed,
        "projectile": -cfg.projectile * threat.sum(axis=1),
        "rate": -cfg.rate * np.linalg.norm(omega_b_rad_s, axis=1),
        "perception": cfg.perception * gate_cos,
        "smooth": np.zeros(n) if action_delta is None else -cfg.smooth * np.sum(action_delta ** 2, axis=1),
    }
