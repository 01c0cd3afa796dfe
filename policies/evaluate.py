"""Evaluation: fly a policy through the source paper's protocol in process, on the PyBullet engine.

The protocol (layout seeds, seconds per layout, episodes back to back) and its metrics live once, in
:mod:`skydodge.simbridge.protocol`; the SITL bridge flies the same protocol over the wire. Each episode here is
:func:`skydodge.simbridge.rollout.run_episode` on :class:`skydodge.simbridge.world.PyBulletWorld`.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
from skydodge.simbridge.config import WorldConfig
from skydodge.simbridge.plotting import FlightTrace, plot_trace
from skydodge.simbridge.protocol import (  # noqa: F401 - the protocol's names, re-exported for eval's callers
    OUTCOMES,
    LayoutRun,
    ProtocolConfig,
    fly_protocol,
    format_table,
    layout_course,
    outcome,
    profile_fields,
    protocol_result,
    summarize,
)
from skydodge.simbridge.rewards import RewardConfig
from skydodge.simbridge.rollout import EpisodeResult, Policy, run_episode

log = logging.getLogger(__name__)

EvalConfig = ProtocolConfig  # the protocol's settings, as eval names them


def policy_world(policy: Policy, world: WorldConfig) -> WorldConfig:
    """The world ``policy`` flies in: its action space is the policy's own (``policy.commands``, from its file:
    a CTBR teacher's outputs go through the flight controller, a rotor one's to the rotors). A world that sets
    ``action`` itself (``--set action=…``, a config file, a world read back from JSON) must agree, else
    :class:`~skydodge.companion.runtime.ActionMismatch`. A policy without ``commands`` (the scripted)
    flies the world as it is."""
    from skydodge.companion.runtime import check_action

    own = getattr(policy, "commands", None)
    if own is None or own == world.action:
        return world
    if "action" in world.model_fields_set:
        check_action(policy, world.action, "the world config (--set action=… or --config)",
                     f"leave action unset to fly the policy's own, or give --set action={own}")
    return world.model_copy(update={"action": own})


def evaluate(policy: Policy, world: WorldConfig, cfg: EvalConfig, plot_dir: str | Path | None = None,
             progress: bool = False) -> dict[str, Any]:
    """Fly ``policy`` through the protocol on the PyBullet engine (in its action space: :func:`policy_world`);
    returns the metrics dict, which names the world's profile and action."""
    world = policy_world(policy, world)
    runs = fly_layouts(policy, world, cfg, plot_dir, progress)
    return protocol_result(runs, cfg, world.course.n_gates) | profile_fields(world)


def fly_layouts(policy: Policy, world: WorldConfig, cfg: EvalConfig, plot_dir: str | Path | None = None,
                progress: bool = False) -> list[LayoutRun]:
    """The protocol's layouts flown by ``policy``, each on its own seed: a layout's episodes depend on its
    seed only, not on the layouts flown before it (so layouts may be flown apart and gathered). The world's
    action space is the policy's (:func:`policy_world`)."""
    from skydodge.simbridge.world import PyBulletWorld

    world = policy_world(policy, world).with_projectiles(cfg.projectiles)
    sim = PyBulletWorld(world, RewardConfig.for_phase(3 if cfg.projectiles else 2))
    record = plot_dir is not None
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.layouts, desc="layouts", unit="layout", dynamic_ncols=True)
    gates: list[int] = []

    def fly_episode(rng: np.random.Generator, course, run: LayoutRun) -> EpisodeResult:  # noqa: ANN001
        return run_episode(sim, policy, rng, course, record=record)

    def after_layout(run: LayoutRun) -> None:
        if plot_dir is not None:
            _plot_layout(run.episodes, run.course, world, run.seed, Path(plot_dir))
        if bar is not None:
            gates.extend(ep.gates_passed for ep in run.episodes)
            bar.update(1)
            bar.set_postfix(gates=f"{np.mean(gates):.2f}")

    try:
        return fly_protocol(cfg, world, fly_episode, after_layout)
    finally:
        sim.close()
        if bar is not None:
            bar.close()


def _plot_layout(eps: list[EpisodeResult], course, world: WorldConfig, seed: int, plot_dir: Path) -> None:  # noqa: ANN001
    half = world.course.gate_opening_m / 2 + world.course.gate_frame_width_m
    crashes = [ep.path[-1] for ep in eps if outcome(ep) not in ("success", "timeout")]
    tracks = [t for ep in eps for t in ep.projectile_tracks]
    gates = np.mean([ep.gates_passed for ep in eps])
    trace = FlightTrace(course[0], course[1], half, [ep.path for ep in eps], tracks, crashes,
                        title=f"layout seed {seed}: {len(eps)} episodes, {gates:.2f} gates per episode")
    plot_trace(trace, plot_dir / f"layout_{seed:04d}.png")
