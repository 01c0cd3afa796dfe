"""The evaluation protocol of the source paper, written once: `eval`, the SITL bridge and `fly` call it.

Protocol: ``layouts`` fixed layout seeds (``seed_base + i``); on each, episodes are flown back to
back on the same course with the layout seed's own generator until ``seconds`` of simulated time
have been used (the episode running at that moment is flown to its end, so no episode is cut short).

Metrics (:func:`summarize`): mean gates passed per episode (of ``n_gates``); mean time between
consecutive gate passes; mean projectiles encountered (fired at the drone) per episode; success rate
(all gates); outcomes (episodes counted by how they ended); share of control steps with the current
gate in the camera's view.

How an episode is flown is the caller's: in process (:func:`skydodge.simbridge.rollout.run_episode`) or over
the wire (:class:`skydodge.simbridge.bridge.SitlBridge`). This module only loops and counts.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from skydodge.simbridge.config import WorldConfig
from skydodge.simbridge.course import generate_courses
from skydodge.simbridge.realism import profile_overrides
from skydodge.simbridge.rollout import EpisodeResult
from skydodge.simbridge.sim import CRASH_CAUSES

OUTCOMES = ("success", "timeout") + CRASH_CAUSES[1:]

Course = tuple[np.ndarray, np.ndarray]  # gate centres (n, 3) m ENU, gate yaws (n,) rad


class ProtocolConfig(BaseModel):
    """Which layouts, how long on each, with or without projectiles."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    layouts: int = Field(20, ge=1, le=10_000)
    seconds: float = Field(30.0, gt=0.0, description="simulated time per layout")
    seed_base: int = Field(0, ge=0)
    projectiles: bool = True

    def seeds(self) -> range:
        return range(self.seed_base, self.seed_base + self.layouts)


@dataclass
class LayoutRun:
    """The episodes flown on one layout seed."""

    index: int
    seed: int
    course: Course
    episodes: list[EpisodeResult] = field(default_factory=list)


# fly_episode(rng, course, layout_run) -> the next episode on that layout (len(layout_run.episodes) is its index)
FlyEpisode = Callable[[np.random.Generator, Course, LayoutRun], EpisodeResult]


def layout_course(world: WorldConfig, seed: int) -> Course:
    """The course of a layout seed (the same seed always gives the same gates)."""
    c, y = generate_courses(world.course, np.random.default_rng(seed), 1)
    return c[0], y[0]


def fly_protocol(cfg: ProtocolConfig, world: WorldConfig, fly_episode: FlyEpisode,
                 on_layout: Callable[[LayoutRun], None] | None = None) -> list[LayoutRun]:
    """Fly every layout of the protocol with ``fly_episode``; ``on_layout`` is called after each layout."""
    runs: list[LayoutRun] = []
    for i, seed in enumerate(cfg.seeds()):
        run = LayoutRun(i, seed, layout_course(world, seed))
        rng = np.random.default_rng(seed)
        elapsed_s = 0.0
        while elapsed_s < cfg.seconds:
            ep = fly_episode(rng, run.course, run)
            run.episodes.append(ep)
            elapsed_s += ep.duration_s
        runs.append(run)
        if on_layout is not None:
            on_layout(run)
    return runs


def outcome(ep: EpisodeResult) -> str:
    if ep.success:
        return "success"
    return "timeout" if ep.crash_cause == "none" else ep.crash_cause


def summarize(episodes: list[EpisodeResult], n_gates: int) -> dict[str, Any]:
    """The protocol's metrics over some episodes."""
    intervals = [dt for ep in episodes for dt in ep.gate_intervals_s]
    counts = Counter(outcome(ep) for ep in episodes)
    steps = sum(ep.steps for ep in episodes)
    return {
        "gates_passed_mean": float(np.mean([ep.gates_passed for ep in episodes])),
        "gates_total": n_gates,
        "time_to_gate_mean_s": float(np.mean(intervals)) if intervals else None,
        "projectiles_encountered_mean": float(np.mean([ep.projectiles_fired for ep in episodes])),
        "success_rate": float(np.mean([ep.success for ep in episodes])),
        "episodes": len(episodes),
        # Outcomes beyond the task's (the bridge's link_lost) only where they happened.
        "crash_causes": {k: counts.get(k, 0) for k in OUTCOMES} | {k: n for k, n in counts.items()
                                                                   if k not in OUTCOMES},
        "gate_in_view_fraction": sum(ep.gate_in_view_steps for ep in episodes) / steps if steps else None,
    }


def protocol_result(runs: list[LayoutRun], cfg: ProtocolConfig, n_gates: int) -> dict[str, Any]:
    """The metrics over every episode, the protocol's settings and one row of metrics per layout."""
    per_layout = []
    for run in runs:
        if run.episodes:
            per_layout.append(summarize(run.episodes, n_gates) | {"seed": run.seed})
    result = summarize([ep for run in runs for ep in run.episodes], n_gates)
    result.update({"layouts": cfg.layouts, "seconds_per_layout": cfg.seconds, "seed_base": cfg.seed_base,
                   "projectiles": cfg.projectiles, "per_layout": per_layout})
    return result


def profile_fields(world: WorldConfig) -> dict[str, Any]:
    """What a result names of its world: ``profile``, ``realism_overrides`` (the realism values set off that
    profile's: dotted field -> value; empty for the profile as it is) and ``action``, what the policy's outputs
    commanded (rotors, or ctbr through the flight controller)."""
    return {"profile": world.profile, "realism_overrides": profile_overrides(world.profile, world.realism),
            "action": world.action}


def _world_line(result: dict[str, Any]) -> str:
    over = result.get("realism_overrides") or {}
    return result.get("profile", "ideal") + ("" if not over else " with " + ", ".join(
        f"realism.{k}={v:g}" for k, v in over.items()))


_ACTIONS = {"rotors": "rotors (the policy commands the four rotor speeds)",
            "ctbr": "ctbr (collective thrust + body rates, through the flight controller's rate loop)"}


def _pct(v: float | None) -> str:
    return "n/a" if v is None else f"{100 * v:.1f} %"


def format_table(result: dict[str, Any], name: str = "") -> str:
    """A human-readable metrics table (what each line counts is written in it)."""
    t = result.get("time_to_gate_mean_s")
    lines = [
        f"policy            {name}",
        f"projectiles       {'on' if result.get('projectiles') else 'off'}",
        f"world profile     {_world_line(result)}",
        f"action            {_ACTIONS.get(result.get('action', 'rotors'), result.get('action'))}",
        f"layouts x seconds {result.get('layouts')} x {result.get('seconds_per_layout')} "
        "(episodes flown back to back on each layout)",
        f"episodes          {result['episodes']}",
        f"gates passed      {result['gates_passed_mean']:.2f} / {result['gates_total']} per episode",
        f"time to gate      {'n/a' if t is None else f'{t:.2f} s'} between consecutive gates",
        f"projectiles       {result['projectiles_encountered_mean']:.2f} encountered (fired at the drone) "
        "per episode",
        f"success rate      {100 * result['success_rate']:.1f} % of episodes passed every gate",
        f"gate in view      {_pct(result.get('gate_in_view_fraction'))} of control steps",
        "outcomes          " + ", ".join(f"{k} {v}" for k, v in result["crash_causes"].items() if v)
        + "  (gate = hit a gate frame; missed = flew past the current gate)",
    ]
    return "\n".join(lines)
