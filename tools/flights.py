"""Plain functions behind the flying commands (tests call these too)."""

from __future__ import annotations

import numpy as np
from skydodge.simbridge.config import WorldConfig
from skydodge.simbridge.plotting import FlightTrace, plot_trace
from skydodge.simbridge.protocol import layout_course
from skydodge.simbridge.rewards import RewardConfig
from skydodge.simbridge.rollout import EpisodeResult, ObsPolicy, run_episode
from skydodge.simbridge.scripted import ScriptedController
from skydodge.skywire.config import load_config


def fly_scripted(seed: int = 0, gui: bool = False, projectiles: bool = True, out: str | None = "run.png",
                 config_path: str | None = None, overrides: tuple[str, ...] = ()) -> tuple[EpisodeResult, str | None]:
    from skydodge.simbridge.world import PyBulletWorld

    world = load_config(WorldConfig, config_path, overrides).with_projectiles(projectiles)
    sim = PyBulletWorld(world, RewardConfig.for_phase(3 if projectiles else 2), gui=gui)
    try:
        course = layout_course(world, seed)
        res = run_episode(sim, ObsPolicy(ScriptedController(world.airframe)), np.random.default_rng(seed), course,
                          record=True)
    finally:
        sim.close()
    path = None
    if out:
        crashes = [res.path[-1]] if res.crash_cause != "none" else []
        trace = FlightTrace(course[0], course[1], world.course.gate_opening_m / 2 + world.course.gate_frame_width_m,
                            [res.path], res.projectile_tracks, crashes,
                            title=f"scripted controller, seed {seed}: {res.gates_passed}/{world.course.n_gates} gates")
        path = str(plot_trace(trace, out))
    return res, path
