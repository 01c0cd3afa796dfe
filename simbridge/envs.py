"""Gymnasium environment ``skydodge/GateDodge-v0`` and a Stable-Baselines3 VecEnv over the batched engine.

``gymnasium.make("skydodge/GateDodge-v0", phase=1|2|3, projectiles=True|False)`` gives one drone on
the PyBullet engine (``engine="numpy"`` for the batched engine with one env). Observations are the
33-d privileged vector of :mod:`simbridge.sim`; actions are 4 normalised rotor commands in [-1, 1]
(:mod:`simbridge.airframe`). ``info`` carries each reward term (``reward/<name>``), gate passes, the
crash cause and projectile counts. Seeding goes only through ``reset(seed=...)``.

:class:`GateDodgeVecEnv` steps ``num_envs`` drones as arrays and auto-resets finished ones, following
SB3's VecEnv conventions (``terminal_observation``, ``TimeLimit.truncated``).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvStepReturn

from simbridge.config import WorldConfig
from simbridge.rewards import RewardConfig
from simbridge.sim import CRASH_CAUSES, OBS_HIGH, OBS_LOW, GateDodgeSim, StepEvents

ENV_ID = "skydodge/GateDodge-v0"

OBSERVATION_SPACE = gym.spaces.Box(OBS_LOW, OBS_HIGH, dtype=np.float32)
ACTION_SPACE = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)


def _world_for(world: WorldConfig | None, projectiles: bool | None, phase: int) -> WorldConfig:
    world = world or WorldConfig()
    if projectiles is None:
        projectiles = phase == 3
    return world.with_projectiles(projectiles)


def event_info(events: StepEvents, i: int) -> dict[str, Any]:
    """Plain-python info for env ``i`` of a step."""
    info: dict[str, Any] = {f"reward/{k}": float(v[i]) for k, v in events.terms.items()}
    info["gate_passed"] = bool(events.gate_passed[i])
    info["crash_cause"] = CRASH_CAUSES[int(events.crash_cause[i])]
    info["success"] = bool(events.success[i])
    info["projectiles_fired"] = int(events.fired[i])
    info["projectiles_avoided"] = int(events.avoided[i])
    return info


class GateDodgeEnv(gym.Env):
    """One drone, gates and projectiles, privileged observation."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 24}

    def __init__(self, phase: int = 2, projectiles: bool | None = None, engine: str = "pybullet",
                 world: WorldConfig | None = None, reward: RewardConfig | None = None,
                 render_mode: str | None = None, random_start_gate: bool = False) -> None:
        if phase not in (1, 2, 3):
            raise ValueError(f"phase must be 1, 2 or 3, got {phase!r}")
        if engine not in ("pybullet", "numpy"):
            raise ValueError(f"engine must be 'pybullet' or 'numpy', got {engine!r}")
        if render_mode is not None and (render_mode not in self.metadata["render_modes"] or engine != "pybullet"):
            raise ValueError(f"render_mode {render_mode!r} needs engine='pybullet' and one of "
                             f"{self.metadata['render_modes']}")
        self.world = _world_for(world, projectiles, phase)
        self.reward_cfg = reward or RewardConfig.for_phase(phase)
        self.engine = engine
        self.render_mode = render_mode
        self.random_start_gate = random_start_gate
        self.observation_space = OBSERVATION_SPACE
        self.action_space = ACTION_SPACE
        modes = self.metadata["render_modes"] if engine == "pybullet" else []
        self.metadata = {**self.metadata, "render_modes": modes, "render_fps": self.world.ctrl_hz}
        self._sim: GateDodgeSim | None = None  # built lazily: no I/O (PyBullet session) in the constructor

    @property
    def sim(self) -> GateDodgeSim:
        if self._sim is None:
            if self.engine == "pybullet":
                from simbridge.world import PyBulletWorld

                self._sim = PyBulletWorld(self.world, self.reward_cfg)
            else:
                self._sim = GateDodgeSim(self.world, 1, self.reward_cfg)
        return self._sim

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        options = options or {}
        start_gate = options.get("start_gate")
        if start_gate is None and self.random_start_gate:
            start_gate = int(self.np_random.integers(0, self.world.course.n_gates))
        courses = options.get("course")
        self.sim.reset(self.np_random, courses=courses,
                       start_gate=None if start_gate is None else np.array([start_gate]))
        return self.sim.observe()[0], {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        obs, reward, term, trunc, events = self.sim.step(action, self.np_random)
        return obs[0], float(reward[0]), bool(term[0]), bool(trunc[0]), event_info(events, 0)

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return self.sim.bullet.render(self.world)  # type: ignore[attr-defined]

    def close(self) -> None:
        if self._sim is not None and hasattr(self._sim, "close"):
            self._sim.close()
        self._sim = None


class GateDodgeVecEnv(VecEnv):
    """``num_envs`` drones on the batched numpy engine, auto-reset, for SB3."""

    def __init__(self, num_envs: int, phase: int = 2, projectiles: bool | None = None,
                 world: WorldConfig | None = None, reward: RewardConfig | None = None,
                 random_start_gate: float = 0.0, seed: int | None = None) -> None:
        self.render_mode = None  # read by VecEnv.__init__ through get_attr
        super().__init__(num_envs, OBSERVATION_SPACE, ACTION_SPACE)
        self.world = _world_for(world, projectiles, phase)
        self.reward_cfg = reward or RewardConfig.for_phase(phase)
        self.random_start_gate = random_start_gate
        self.sim = GateDodgeSim(self.world, num_envs, self.reward_cfg)
        self._rng = np.random.default_rng(seed)
        self._actions = np.zeros((num_envs, 4))
        self._obs: np.ndarray | None = None
        # Running episode statistics, reported at episode ends like SB3's Monitor.
        self._ep_return = np.zeros(num_envs)
        self._ep_len = np.zeros(num_envs, dtype=np.int64)
        self._ep_terms = {}

    def seed(self, seed: int | None = None) -> list[int | None]:
        self._rng = np.random.default_rng(seed)
        return [seed] * self.num_envs

    def _start_gates(self, m: int) -> np.ndarray | None:
        if self.random_start_gate <= 0.0 or self.reward_cfg.phase == 1:
            return None
        k = self._rng.integers(0, self.world.course.n_gates, m)
        return np.where(self._rng.random(m) < self.random_start_gate, k, 0)

    def reset(self) -> np.ndarray:
        self.sim.reset(self._rng, start_gate=self._start_gates(self.num_envs))
        self._ep_return[:] = 0.0
        self._ep_len[:] = 0
        self._ep_terms = {}
        self._obs = self.sim.observe()
        return self._obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        obs, reward, term, trunc, events = self.sim.step(self._actions, self._rng)
        self._ep_return += reward
        self._ep_len += 1
        for k, v in events.terms.items():
            self._ep_terms[k] = self._ep_terms.get(k, 0.0) + v
        done = term | trunc
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        idx = np.flatnonzero(done)
        if idx.size:
            for i in idx:
                info = infos[i]
                info["terminal_observation"] = obs[i]
                info["TimeLimit.truncated"] = bool(trunc[i])
                info["episode"] = {"r": float(self._ep_return[i]), "l": int(self._ep_len[i])}
                info["episode_terms"] = {k: float(v[i]) for k, v in self._ep_terms.items()}
                info["gates_passed"] = int(self.sim.gates_passed[i])
                info["crash_cause"] = CRASH_CAUSES[int(events.crash_cause[i])]
                info["success"] = bool(events.success[i])
            self.sim.reset(self._rng, idx, start_gate=self._start_gates(idx.size))
            obs = obs.copy()
            obs[idx] = self.sim.observe()[idx]
            self._ep_return[idx] = 0.0
            self._ep_len[idx] = 0
            for v in self._ep_terms.values():
                v[idx] = 0.0
        self._obs = obs
        return obs, reward.astype(np.float32), done, infos

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        return [getattr(self, attr_name)] * len(self._get_indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any) -> list[Any]:
        raise NotImplementedError("GateDodgeVecEnv is one batched simulator; it has no per-env methods")

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        return [False] * len(self._get_indices(indices))
