"""The source paper's evaluation protocol, for any policy with the small rollout interface.

Protocol: ``layouts`` fixed layout seeds (``seed_base + i``); on each, episodes are flown back to
back on the same course until ``seconds`` of simulated time have been used (the episode running at
that moment is flown to its end, so no episode is cut short); each episode starts from the start pad
with the seed's own start noise and projectile stream, on the PyBullet engine.

Metrics: mean gates passed per episode (of ``n_gates``); mean time between consecutive gate passes;
mean projectiles encountered (fired at the drone) per episode; success rate (all gates); crash
causes (counts of episodes by how they ended).
"""

from __future__ import annotations

import logging
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from simbridge.config import WorldConfig
from simbridge.course import generate_courses
from simbridge.plotting import FlightTrace, plot_trace
from simbridge.rewards import RewardConfig
from simbridge.rollout import EpisodeResult, Policy, run_episode
from simbridge.sim import CRASH_CAUSES

log = logging.getLogger(__name__)

OUTCOMES = ("success", "timeout") + CRASH_CAUSES[1:]


class EvalConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    layouts: int = Field(20, ge=1, le=10_000)
    seconds: float = Field(30.0, gt=0.0, description="simulated time per layout")
    seed_base: int = Field(0, ge=0)
    projectiles: bool = True


def layout_course(world: WorldConfig, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The course of a layout seed (the same seed always gives the same gates)."""
    c, y = generate_courses(world.course, np.random.default_rng(seed), 1)
    return c[0], y[0]


def outcome(ep: EpisodeResult) -> str:
    if ep.success:
        return "success"
    return "timeout" if ep.crash_cause == "none" else ep.crash_cause


def summarize(episodes: list[EpisodeResult], n_gates: int) -> dict[str, Any]:
    intervals = [dt for ep in episodes for dt in ep.gate_intervals_s]
    counts = Counter(outcome(ep) for ep in episodes)
    return {
        "gates_passed_mean": float(np.mean([ep.gates_passed for ep in episodes])),
        "gates_total": n_gates,
        "time_to_gate_mean_s": float(np.mean(intervals)) if intervals else None,
        "projectiles_encountered_mean": float(np.mean([ep.projectiles_fired for ep in episodes])),
        "success_rate": float(np.mean([ep.success for ep in episodes])),
        "episodes": len(episodes),
        "crash_causes": {k: counts.get(k, 0) for k in OUTCOMES},
        "gate_in_view_fraction": (sum(ep.gate_in_view_steps for ep in episodes) / steps
                                  if (steps := sum(ep.steps for ep in episodes)) else None),
    }


def evaluate(policy: Policy, world: WorldConfig, cfg: EvalConfig, plot_dir: str | Path | None = None,
             progress: bool = False) -> dict[str, Any]:
    """Fly ``policy`` through the protocol on the PyBullet engine; returns the metrics dict."""
    from simbridge.world import PyBulletWorld

    world = world.with_projectiles(cfg.projectiles)
    sim = PyBulletWorld(world, RewardConfig.for_phase(3 if cfg.projectiles else 2))
    episodes: list[EpisodeResult] = []
    per_layout: list[dict[str, Any]] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.layouts, desc="layouts", unit="layout", dynamic_ncols=True)
    try:
        for i in range(cfg.layouts):
            seed = cfg.seed_base + i
            course = layout_course(world, seed)
            rng = np.random.default_rng(seed)
            eps: list[EpisodeResult] = []
            elapsed = 0.0
            while elapsed < cfg.seconds:
                ep = run_episode(sim, policy, rng, course, record=plot_dir is not None)
                eps.append(ep)
                elapsed += ep.duration_s
            episodes.extend(eps)
            row = summarize(eps, world.course.n_gates)
            row["seed"] = seed
            per_layout.append(row)
            if plot_dir is not None:
                _plot_layout(eps, course, world, seed, Path(plot_dir))
            if bar is not None:
                bar.update(1)
                bar.set_postfix(gates=f"{np.mean([e.gates_passed for e in episodes]):.2f}")
    finally:
        sim.close()
        if bar is not None:
            bar.close()
    result = summarize(episodes, world.course.n_gates)
    result.update({"layouts": cfg.layouts, "seconds_per_layout": cfg.seconds, "seed_base": cfg.seed_base,
                   "projectiles": cfg.projectiles, "per_layout": per_layout})
    return result


def _plot_layout(eps: list[EpisodeResult], course, world: WorldConfig, seed: int, plot_dir: Path) -> None:  # noqa: ANN001
    half = world.course.gate_opening_m / 2 + world.course.gate_frame_width_m
    crashes = [ep.path[-1] for ep in eps if outcome(ep) not in ("success", "timeout")]
    tracks = [t for ep in eps for t in ep.projectile_tracks]
    gates = np.mean([ep.gates_passed for ep in eps])
    trace = FlightTrace(course[0], course[1], half, [ep.path for ep in eps], tracks, crashes,
                        title=f"layout seed {seed}: {len(eps)} episodes, {gates:.2f} gates per episode")
    plot_trace(trace, plot_dir / f"layout_{seed:04d}.png")


def _pct(v: float | None) -> str:
    return "n/a" if v is None else f"{100 * v:.1f} %"


def format_table(result: dict[str, Any], name: str = "") -> str:
    """A human-readable metrics table."""
    t = result.get("time_to_gate_mean_s")
    lines = [
        f"policy            {name}",
        f"projectiles       {'on' if result.get('projectiles') else 'off'}",
        f"layouts x seconds {result.get('layouts')} x {result.get('seconds_per_layout')}",
        f"episodes          {result['episodes']}",
        f"gates passed      {result['gates_passed_mean']:.2f} / {result['gates_total']}",
        f"time to gate      {'n/a' if t is None else f'{t:.2f} s'}",
        f"projectiles       {result['projectiles_encountered_mean']:.2f} per episode",
        f"success rate      {100 * result['success_rate']:.1f} %",
        f"gate in view      {_pct(result.get('gate_in_view_fraction'))} of control steps",
        "outcomes          " + ", ".join(f"{k} {v}" for k, v in result["crash_causes"].items() if v),
    ]
    return "\n".join(lines)
