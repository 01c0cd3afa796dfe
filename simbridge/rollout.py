"""Flying one policy through episodes of a world, with what evaluation and plots need recorded.

A policy is anything with the small :class:`Policy` interface: it is told when an episode starts,
then gets, each control step, the 13-d drone state, the 20-d privileged vector only if it declares
``privileged = True``, and a camera :class:`~skydodge.simbridge.world.Frame` only if it declares
``needs_camera = True``; it keeps whatever history it wants and returns 4 rotor actions.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from skydodge.simbridge.sim import CRASH_CAUSES, PRIV_SLICE, STATE_SLICE, GateDodgeSim


class Policy(Protocol):
    privileged: bool
    needs_camera: bool

    def reset(self) -> None: ...

    def act(self, state: np.ndarray, privileged: np.ndarray | None, frame: object | None) -> np.ndarray: ...


class ObsPolicy:
    """Adapter for a function of the full privileged observation (n, 33) -> (n, 4), e.g. scripted."""

    privileged = True
    needs_camera = False

    def __init__(self, fn) -> None:  # noqa: ANN001 - any callable
        self.fn = fn

    def reset(self) -> None:
        pass

    def act(self, state: np.ndarray, privileged: np.ndarray | None, frame: object | None) -> np.ndarray:
        return np.asarray(self.fn(np.concatenate([state, privileged])[None]))[0]


@dataclass
class EpisodeResult:
    gates_passed: int
    gate_times_s: list[float]
    crash_cause: str  # "none" when it finished or ran out of time
    success: bool
    duration_s: float
    projectiles_fired: int
    projectiles_avoided: int
    path: np.ndarray | None = None  # (T, 3) when recorded
    projectile_tracks: list[np.ndarray] = field(default_factory=list)
    steps: int = 0  # control steps flown
    gate_in_view_steps: int = 0  # of which the current gate was inside the camera's view

    @property
    def gate_intervals_s(self) -> list[float]:
        """Times between consecutive gate passes."""
        return list(np.diff(self.gate_times_s)) if len(self.gate_times_s) > 1 else []


def run_episode(sim: GateDodgeSim, policy: Policy, rng: np.random.Generator,
                course: tuple[np.ndarray, np.ndarray] | None = None, record: bool = False) -> EpisodeResult:
    """Reset env 0 of ``sim`` (on ``course`` if given) and fly until the episode ends."""
    if sim.n != 1:
        raise ValueError("run_episode flies one drone; use a sim with n == 1")
    sim.reset(rng, courses=None if course is None else (course[0][None], course[1][None]))
    policy.reset()
    obs = sim.observe()[0]
    gate_times: list[float] = []
    path = [sim.physics.pos_m[0].copy()] if record else None
    tracks: dict[tuple[int, float], list[np.ndarray]] = {}  # keyed by projectile: (slot, launch time)
    finished: list[np.ndarray] = []
    avoided = 0
    render = getattr(sim, "camera_frame", None)  # the PyBullet world's camera, as a policy gets it
    steps = in_view = 0
    while True:
        steps += 1
        in_view += int(sim.current_gate_in_view()[0])
        frame = render() if policy.needs_camera and render is not None else None
        if policy.needs_camera and render is None:
            raise ValueError("this policy needs a camera; fly it in the PyBullet world")
        action = policy.act(obs[STATE_SLICE], obs[PRIV_SLICE] if policy.privileged else None, frame)
        o, _, term, trunc, ev = sim.step(np.asarray(action)[None], rng)
        obs = o[0]
        avoided += int(ev.avoided[0])
        if ev.gate_passed[0]:
            gate_times.append(float(sim.t_s[0]))
        if record:
            path.append(sim.physics.pos_m[0].copy())
            _record_projectiles(sim, tracks, finished)
        if term[0] or trunc[0]:
            break
    finished.extend(np.array(t) for t in tracks.values())
    return EpisodeResult(
        gates_passed=int(sim.gates_passed[0]), gate_times_s=gate_times,
        crash_cause=CRASH_CAUSES[int(ev.crash_cause[0])], success=bool(ev.success[0]),
        duration_s=float(sim.t_s[0]), projectiles_fired=int(sim.fired_total[0]), projectiles_avoided=avoided,
        path=np.array(path) if record else None, projectile_tracks=finished, steps=steps,
        gate_in_view_steps=in_view,
    )


def _record_projectiles(sim: GateDodgeSim, tracks: dict[tuple[int, float], list[np.ndarray]],
                        finished: list[np.ndarray]) -> None:
    """Append env 0's airborne projectiles to their tracks; a track ends when its projectile does.

    A slot freed and refilled between two steps holds a new projectile (another launch time), so
    it starts a new track instead of joining the old one.
    """
    active, t0 = sim.proj.active[0], sim.proj.t0[0]
    pp = sim.projectile_positions()[0]
    live = {(k, float(t0[k])) for k in range(active.size) if active[k]}
    for key in [key for key in tracks if key not in live]:
        finished.append(np.array(tracks.pop(key)))
    for key in sorted(live):
        tracks.setdefault(key, []).append(pp[key[0]].copy())
