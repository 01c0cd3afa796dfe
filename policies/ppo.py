"""Batched PPO for the teacher: the curriculum on the numpy engine with arrays end to end (no SB3).

One module, read top to bottom (in the spirit of CleanRL's ``ppo_continuous_action.py``):

1. :class:`PPOConfig`: :class:`~skydodge.policies.teacher.TrainConfig` with this learner's defaults,
   sized for two CPU cores (more envs per step, fewer gradient passes per env step).
2. :class:`ActorCritic`: the same networks as the SB3 teacher (:class:`~skydodge.policies.teacher._TeacherExtractor`:
   :class:`~skydodge.policies.networks.TeacherPolicy` as the actor, the (256, 256) critic), SB3's initialisation, and
   SB3's gSDE (on tanh of the actor's 16-d latent) or a plain diagonal Gaussian.
3. :class:`Envs`: ``n_envs`` drones on :class:`~skydodge.simbridge.sim.GateDodgeSim`, auto-reset like
   :class:`~skydodge.policies.vec_env.GateDodgeVecEnv`, episode statistics kept as arrays.
4. :func:`gae`, :func:`collect` (one rollout), :func:`update` (clipped surrogate, value loss, entropy, grad
   clipping, minibatch epochs).
5. :func:`train`: the phases in order, each from the previous phase's weights, writing ``phase{N}.pt``,
   ``teacher.pt``, ``log.csv``, ``curves.png`` and ``summary.json`` as the SB3 path
   (:func:`~skydodge.policies.teacher.train_teacher`) does.

The loss is SB3's PPO's: per-minibatch normalised advantages, ratio clipping, a plain MSE value loss,
``ent_coef`` · -entropy, Adam (eps 1e-5), global grad-norm clipping, an optional ``target_kl`` stop, and
timeouts bootstrapped with the value of the last observation.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import time
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from pydantic import Field, field_validator
from skydodge.policies.networks import PRIV_DIM, PRIV_SCALE, STATE_DIM, STATE_SCALE, Scale, TeacherPolicy
from skydodge.policies.teacher import (
    LOG_FIELDS,
    TrainConfig,
    _TeacherExtractor,
    drop_log_rows_from_phase,
    load_teacher,
    plot_curves,
)
from skydodge.simbridge.envs import world_for
from skydodge.simbridge.rewards import TERM_NAMES
from skydodge.simbridge.sim import CRASH_CAUSES, GateDodgeSim, random_start_gates
from torch import nn

log = logging.getLogger(__name__)


# --- 1. config ---------------------------------------------------------------------------------------

class PPOConfig(TrainConfig):
    """The batched learner's defaults; every other field (rewards, γ per phase, gSDE, world) is TrainConfig's.

    Per update: ``n_envs × n_steps`` env steps, ``n_epochs`` passes over them in minibatches of
    ``batch_size``. On two cores the gradient passes cost most, so: one pass in small minibatches (more
    gradient steps per sample for a fifth of SB3's compute) while hovering and navigating, two passes
    at a lower step size in phase 3 (the projectiles and the larger crash penalty move the value function
    most, and one pass did not follow: 1.0 gates after 2 M steps against 2.4 after 1 M with three; two
    passes from the same phase-2 weights flew as well as three, in 0.7x the time);
    rewards divided by the running std of the return, so the value loss does not take over the shared
    gradient-norm clip; a (128, 128) tanh critic, 3.5x cheaper than SB3's (256, 256) GELU one (the critic
    is training-only: the actor, which ships, is the teacher's network unchanged).
    """

    phase_steps: tuple[int, int, int] = Field((2_000_000, 6_000_000, 3_000_000),
                                              description="environment steps per curriculum phase")
    n_envs: int = Field(2048, ge=1, le=65536)
    n_steps: int = Field(16, ge=2, description="rollout length per env per update")
    batch_size: int = Field(1024, ge=32)
    n_epochs: int | tuple[int, int, int] = Field((1, 1, 2), description="passes over each rollout, one for "
                                                  "every phase or one per phase")
    learning_rate: float | tuple[float, float, float] = Field(
        (1e-3, 1e-3, 3e-4), description="Adam's step size, one for every phase or one per phase")
    lr_schedule: Literal["constant", "adaptive"] = Field(
        "constant", description="adaptive: after each minibatch, lr ÷ 1.5 when approx_kl > 2·desired_kl, "
        "× 1.5 when < desired_kl / 2, within [lr_min, lr_max] (rsl_rl's schedule for massively parallel PPO)")
    desired_kl: float = Field(0.01, gt=0.0)
    lr_min: float = Field(1e-5, gt=0.0)
    lr_max: float = Field(1e-2, gt=0.0)
    scale_rewards: bool = Field(True, description="divide rewards by the running std of the discounted return "
                                "(per phase; SB3's VecNormalize(norm_reward=True)), so value targets are O(1)")
    critic_hidden: tuple[int, ...] = Field((128, 128), min_length=1, description="the critic MLP's widths "
                                           "(training only: the shipped actor does not include it)")
    critic_activation: Literal["gelu", "tanh"] = "tanh"
    phase_log_std: tuple[float | None, float | None, float | None] = Field(
        (None, -1.5, None), description="per phase: the gSDE log-std the phase starts from (None: carry the "
        "previous phase's). Phase 2 re-opens exploration: from a phase-1 policy that hovers well, its noise "
        "(std about e^-2.6) kept it hovering in front of the first gate, paid by the perception term")
    extrinsics_from: str | None = Field(
        None, description="a teacher.pt whose extrinsics encoder mu the actor takes and keeps frozen: only the "
        "head (and the critic) train. A teacher for another action space on the same z, so a DDM trained to "
        "predict that teacher's z carries over to it (RMA's split: the encoder is the environment's, the head "
        "the policy's)")
    # One torch thread: the engine's numpy runs in the same thread, so a second one only helps the update,
    # and on a busy 2-core machine two OpenMP threads wait on each other (measured: the update 7x slower).
    torch_threads: int = Field(1, ge=1)


    @field_validator("learning_rate", "n_epochs")
    @classmethod
    def _positive(cls, v: float | tuple[float, ...]) -> float | tuple[float, ...]:
        if any(x <= 0 for x in (v if isinstance(v, tuple) else (v,))):
            raise ValueError("must be > 0 (each phase's)")
        return v


def per_phase(value: float | Sequence[float], phase: int) -> float:
    """A setting given once for every phase, or as one value per phase (1-based)."""
    return value[phase - 1] if isinstance(value, Sequence) else value


# --- 2. the networks ---------------------------------------------------------------------------------

def _init(module: nn.Module, gain: float) -> None:
    """SB3's ``ActorCriticPolicy.init_weights``: orthogonal weights, zero biases."""
    if isinstance(module, nn.Linear):
        nn.init.orthogonal_(module.weight, gain=gain)
        module.bias.data.fill_(0.0)


def _critic(hidden: Sequence[int], activation: str) -> nn.Sequential:
    """The critic MLP on the scaled observation; the last layer's activation is kept (SB3's layout)."""
    act = {"gelu": nn.GELU, "tanh": nn.Tanh}[activation]
    layers: list[nn.Module] = [Scale(STATE_SCALE + PRIV_SCALE)]
    width = STATE_DIM + PRIV_DIM
    for h in hidden:
        layers += [nn.Linear(width, h), act()]
        width = h
    return nn.Sequential(*layers)


class ActorCritic(nn.Module):
    """SB3's ``TeacherActorCriticPolicy`` without SB3; its state dict uses the same names (an SB3 zip loads).

    The actor is the teacher module (its last layer is ``action_net``); the critic is ``mlp_extractor.critic``
    and ``value_net``. ``log_std`` is (16, 4) with gSDE (SB3's ``full_std``), (4,) without.
    """

    def __init__(self, log_std_init: float = -2.0, use_sde: bool = True,
                 critic_hidden: Sequence[int] = (256, 256), critic_activation: str = "gelu") -> None:
        super().__init__()
        self.use_sde = use_sde
        self.mlp_extractor = _TeacherExtractor()
        if tuple(critic_hidden) != (256, 256) or critic_activation != "gelu":  # SB3's critic is (256, 256) GELU
            self.mlp_extractor.critic = _critic(critic_hidden, critic_activation)
        self.action_net = nn.Linear(self.mlp_extractor.latent_dim_pi, 4)
        self.value_net = nn.Linear(critic_hidden[-1], 1)
        shape = (self.mlp_extractor.latent_dim_pi, 4) if use_sde else (4,)
        self.log_std = nn.Parameter(torch.full(shape, float(log_std_init)))
        # SB3's ortho_init gains: sqrt(2) for the extractor, 0.01 for the action layer, 1 for the value layer.
        self.mlp_extractor.apply(partial(_init, gain=math.sqrt(2)))
        self.action_net.apply(partial(_init, gain=0.01))
        self.value_net.apply(partial(_init, gain=1.0))
        self.mlp_extractor.teacher.head.out = self.action_net  # the teacher module is the complete actor

    @property
    def teacher(self) -> TeacherPolicy:
        return self.mlp_extractor.teacher

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(actor latent (B, 16), action mean (B, 4), value (B,))."""
        latent = self.mlp_extractor.forward_actor(obs)
        return latent, self.action_net(latent), self.value(obs)

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.value_net(self.mlp_extractor.forward_critic(obs)).squeeze(-1)

    def std(self, latent: torch.Tensor) -> torch.Tensor:
        """The Gaussian's std (B, 4): gSDE's sqrt(tanh(latent)² · exp(log_std)² + 1e-6), or exp(log_std)."""
        if not self.use_sde:
            return self.log_std.exp().expand(latent.shape[0], -1)
        feat = torch.tanh(latent.detach())  # SB3 detaches gSDE's features (learn_features=False)
        return torch.sqrt(feat.square() @ self.log_std.exp().square() + 1e-6)

    def exploration(self, n: int, gen: torch.Generator | None = None) -> torch.Tensor:
        """gSDE's per-env noise matrices (n, 16, 4) ~ N(0, exp(log_std)), held for ``sde_sample_freq`` steps."""
        std = self.log_std.detach().exp()
        return torch.randn((n, *std.shape), generator=gen) * std

    def noise(self, latent: torch.Tensor, matrices: torch.Tensor | None,
              gen: torch.Generator | None = None) -> torch.Tensor:
        """One step's action noise (B, 4): tanh(latent) · matrix per env (gSDE), or iid N(0, std)."""
        if matrices is None:
            return torch.randn(latent.shape[0], 4, generator=gen) * self.log_std.detach().exp()
        return torch.bmm(torch.tanh(latent).unsqueeze(1), matrices).squeeze(1)


def model_for(cfg: PPOConfig) -> ActorCritic:
    """The actor-critic a config asks for (its critic's shape included)."""
    return ActorCritic(cfg.log_std_init, cfg.use_sde, cfg.critic_hidden, cfg.critic_activation)


def freeze_extrinsics(model: ActorCritic, teacher_path: str | Path) -> None:
    """Load ``teacher_path``'s extrinsics encoder mu into the actor and stop its gradients (``extrinsics_from``)."""
    source, _ = load_teacher(teacher_path)
    model.teacher.mu.load_state_dict(source.mu.state_dict())
    model.teacher.mu.requires_grad_(False)


_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


def log_prob(actions: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """Diagonal Gaussian log-density summed over the 4 action dimensions."""
    return (-0.5 * ((actions - mean) / std).square() - std.log() - _LOG_SQRT_2PI).sum(-1)


def entropy(std: torch.Tensor) -> torch.Tensor:
    return (0.5 + _LOG_SQRT_2PI + std.log()).sum(-1)


# --- 3. the environments -------------------------------------------------------------------------------

class Envs:
    """``cfg.n_envs`` drones of one curriculum phase, auto-reset, as arrays (GateDodgeVecEnv's semantics).

    :meth:`step` returns the next observations (a finished env's first one), rewards, dones, and for
    the finished envs their last observation (for timeout bootstrapping) and episode statistics.
    """

    def __init__(self, cfg: TrainConfig, phase: int, seed: int) -> None:
        self.n = cfg.n_envs
        self.world = world_for(cfg.world, phase == 3, phase)
        self.reward_cfg = cfg.reward(phase)
        self.random_start_gate = cfg.random_start_gate
        self.sim = GateDodgeSim(self.world, self.n, self.reward_cfg)
        self.rng = np.random.default_rng(seed)
        self.ep_return = np.zeros(self.n)
        self.ep_len = np.zeros(self.n, dtype=np.int64)
        self.ep_terms = np.zeros((self.n, len(TERM_NAMES)))

    def _start_gates(self, m: int) -> np.ndarray | None:
        return random_start_gates(self.rng, m, self.random_start_gate, self.world.course.n_gates,
                                  self.reward_cfg.phase)

    def reset(self) -> np.ndarray:
        self.sim.reset(self.rng, start_gate=self._start_gates(self.n))
        self.ep_return[:], self.ep_len[:], self.ep_terms[:] = 0.0, 0, 0.0
        return self.sim.observe()

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                 dict[str, np.ndarray] | None]:
        """(obs, reward, done, truncated, finished): ``finished`` holds the done envs' ``last_obs`` and stats."""
        obs, reward, term, trunc, events = self.sim.step(actions, self.rng)
        self.ep_return += reward
        self.ep_len += 1
        for j, t in enumerate(TERM_NAMES):
            if t in events.terms:
                self.ep_terms[:, j] += events.terms[t]
        done = term | trunc
        idx = np.flatnonzero(done)
        finished = None
        if idx.size:
            finished = {"idx": idx, "last_obs": obs[idx], "return": self.ep_return[idx].copy(),
                        "len": self.ep_len[idx].copy(), "terms": self.ep_terms[idx].copy(),
                        "gates": self.sim.gates_passed[idx].copy(), "cause": events.crash_cause[idx].copy(),
                        "success": events.success[idx].copy()}
            self.sim.reset(self.rng, idx, start_gate=self._start_gates(idx.size))
            obs = obs.copy()
            obs[idx] = self.sim.observe()[idx]
            self.ep_return[idx], self.ep_len[idx], self.ep_terms[idx] = 0.0, 0, 0.0
        return obs, reward.astype(np.float32), done, trunc, finished


# --- 4. rollout and update -------------------------------------------------------------------------------

def gae(rewards: torch.Tensor, values: torch.Tensor, dones: torch.Tensor, last_values: torch.Tensor,
        gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimation over a rollout (T, N); ``dones[t]``: the episode ended at step t.

    Returns (advantages, returns = advantages + values); ``last_values`` (N,) bootstraps the step after T.
    """
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(last_values)
    for t in reversed(range(rewards.shape[0])):
        next_v = last_values if t == rewards.shape[0] - 1 else values[t + 1]
        alive = 1.0 - dones[t]
        delta = rewards[t] + gamma * next_v * alive - values[t]
        last = delta + gamma * lam * alive * last
        adv[t] = last
    return adv, adv + values


@dataclass
class Rollout:
    obs: torch.Tensor       # (T, N, 33)
    actions: torch.Tensor   # (T, N, 4), unclipped (as sampled)
    log_probs: torch.Tensor  # (T, N)
    values: torch.Tensor    # (T, N)
    advantages: torch.Tensor
    returns: torch.Tensor
    episodes: list[dict[str, np.ndarray]]  # the ``finished`` dicts of the rollout's steps


class RewardScaler:
    """Running variance of each env's discounted return (Welford over batches); rewards ÷ its std."""

    def __init__(self, n: int, gamma: float) -> None:
        self.gamma, self.ret = gamma, np.zeros(n)
        self.count, self.mean, self.var = 1e-4, 0.0, 1.0

    def __call__(self, reward: np.ndarray, done: np.ndarray) -> np.ndarray:
        self.ret = self.ret * self.gamma + reward
        m, v, k = self.ret.mean(), self.ret.var(), self.ret.size
        delta, total = m - self.mean, self.count + k
        self.var = (self.var * self.count + v * k + delta ** 2 * self.count * k / total) / total
        self.mean, self.count = self.mean + delta * k / total, total
        self.ret[done] = 0.0
        return (reward / math.sqrt(self.var + 1e-8)).astype(np.float32)


def collect(model: ActorCritic, envs: Envs, obs: np.ndarray, n_steps: int, gamma: float, lam: float,
            sde_sample_freq: int, gen: torch.Generator,
            scaler: RewardScaler | None = None) -> tuple[Rollout, np.ndarray]:
    """One rollout of ``n_steps`` steps of every env; returns it and the observations to continue from."""
    n = envs.n
    b_obs = torch.zeros((n_steps, n, obs.shape[1]))
    b_act = torch.zeros((n_steps, n, 4))
    b_logp, b_val, b_rew, b_done = (torch.zeros((n_steps, n)) for _ in range(4))
    episodes: list[dict[str, np.ndarray]] = []
    matrices = None
    with torch.inference_mode():
        for t in range(n_steps):
            if model.use_sde and (t == 0 or (sde_sample_freq > 0 and t % sde_sample_freq == 0)):
                matrices = model.exploration(n, gen)
            o = torch.from_numpy(obs)
            latent, mean, value = model(o)
            action = mean + model.noise(latent, matrices, gen)
            b_obs[t], b_act[t], b_val[t] = o, action, value
            b_logp[t] = log_prob(action, mean, model.std(latent))
            obs, reward, done, trunc, finished = envs.step(action.clamp(-1.0, 1.0).numpy())
            rew = torch.from_numpy(scaler(reward, done) if scaler is not None else reward)
            if finished is not None:
                episodes.append(finished)
                timeout = trunc[finished["idx"]]
                if timeout.any():  # bootstrap a time limit with the value of the state it cut off
                    cut = torch.from_numpy(finished["last_obs"][timeout])
                    rew[finished["idx"][timeout]] += gamma * model.value(cut)
            b_rew[t], b_done[t] = rew, torch.from_numpy(done.astype(np.float32))
        last_values = model.value(torch.from_numpy(obs))
    adv, ret = gae(b_rew, b_val, b_done, last_values, gamma, lam)
    return Rollout(b_obs, b_act, b_logp, b_val, adv, ret, episodes), obs


def adapt_lr(opt: torch.optim.Optimizer, kl: float, cfg: PPOConfig) -> None:
    """rsl_rl's KL-adaptive step size: shrink it when a minibatch moved the policy too far, grow it when too little."""
    for group in opt.param_groups:
        if kl > 2.0 * cfg.desired_kl:
            group["lr"] = max(cfg.lr_min, group["lr"] / 1.5)
        elif kl < 0.5 * cfg.desired_kl:
            group["lr"] = min(cfg.lr_max, group["lr"] * 1.5)


def update(model: ActorCritic, opt: torch.optim.Optimizer, ro: Rollout, cfg: PPOConfig,
           gen: torch.Generator, n_epochs: int) -> dict[str, float]:
    """``n_epochs`` passes over the rollout in shuffled minibatches (SB3's PPO loss); returns the last epoch's means."""
    obs, act = ro.obs.reshape(-1, ro.obs.shape[-1]), ro.actions.reshape(-1, 4)
    logp_old, adv_all, ret_all = ro.log_probs.reshape(-1), ro.advantages.reshape(-1), ro.returns.reshape(-1)
    total = obs.shape[0]
    stats: dict[str, list[float]] = {}
    for _ in range(n_epochs):
        stats = {"policy_loss": [], "value_loss": [], "entropy": [], "approx_kl": [], "clip_fraction": []}
        perm = torch.randperm(total, generator=gen)
        for start in range(0, total, cfg.batch_size):
            idx = perm[start:start + cfg.batch_size]
            latent, mean, value = model(obs[idx])
            std = model.std(latent)
            logp = log_prob(act[idx], mean, std)
            adv = adv_all[idx]
            if adv.numel() > 1:
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            log_ratio = logp - logp_old[idx]
            ratio = log_ratio.exp()
            policy_loss = -torch.min(adv * ratio, adv * ratio.clamp(1 - cfg.clip_range, 1 + cfg.clip_range)).mean()
            value_loss = nn.functional.mse_loss(value, ret_all[idx])
            ent = entropy(std).mean()
            loss = policy_loss + cfg.vf_coef * value_loss - cfg.ent_coef * ent
            opt.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), cfg.max_grad_norm)
            opt.step()
            with torch.no_grad():
                kl = float(((ratio - 1) - log_ratio).mean())
                stats["approx_kl"].append(kl)
                stats["clip_fraction"].append(float(((ratio - 1).abs() > cfg.clip_range).float().mean()))
            stats["policy_loss"].append(policy_loss.item())
            stats["value_loss"].append(value_loss.item())
            stats["entropy"].append(ent.item())
            if cfg.lr_schedule == "adaptive":
                adapt_lr(opt, kl, cfg)
            if cfg.target_kl is not None and kl > 1.5 * cfg.target_kl:
                return {k: float(np.mean(v)) for k, v in stats.items()}
    return {k: float(np.mean(v)) for k, v in stats.items()} | {"lr": opt.param_groups[0]["lr"]}


# --- 5. logging, checkpoints, the curriculum -----------------------------------------------------------

def log_row(phase: int, steps: int, wall_s: float, episodes: list[dict[str, np.ndarray]]) -> dict[str, float]:
    """One ``log.csv`` row (the SB3 path's columns) from a rollout's finished episodes."""
    row: dict[str, float] = {"phase": phase, "timesteps": steps, "wall_s": round(wall_s, 1),
                             "episodes": sum(len(e["idx"]) for e in episodes)}
    if episodes:  # rollouts in which no episode ended leave the statistics blank
        cat = {k: np.concatenate([e[k] for e in episodes]) for k in ("return", "len", "gates", "cause", "success",
                                                                     "terms")}
        row.update({"ep_return": float(cat["return"].mean()), "ep_len": float(cat["len"].mean()),
                    "gates": float(cat["gates"].mean()), "success": float(cat["success"].mean())})
        for i, c in enumerate(CRASH_CAUSES[1:], start=1):
            row[f"crash_{c}"] = float((cat["cause"] == i).mean())
        for j, t in enumerate(TERM_NAMES):
            row[f"term_{t}"] = float(cat["terms"][:, j].mean())
    return row


def _append_row(path: Path, row: dict[str, float]) -> None:
    new = not path.exists()
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, LOG_FIELDS)
        if new:
            w.writeheader()
        w.writerow({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()})


def save_checkpoint(path: Path, model: ActorCritic, opt: torch.optim.Optimizer, cfg: TrainConfig, phase: int) -> None:
    """``phase{N}.pt``: the whole actor-critic and the optimizer, for ``--init`` and ``--phase N+1``."""
    torch.save({"kind": "ppo", "phase": phase, "model": model.state_dict(), "optimizer": opt.state_dict(),
                "train_config": cfg.model_dump(mode="json")}, path)


def load_checkpoint(path: str | Path, model: ActorCritic, opt: torch.optim.Optimizer | None = None) -> None:
    """Weights (and the optimizer's state) from a ``phase{N}.pt``, or the policy weights of an SB3 ``.zip``."""
    path = Path(path)
    if path.suffix == ".zip":  # SB3: policy.pth is the policy's state dict, under the names ActorCritic uses
        with zipfile.ZipFile(path) as z:
            state = torch.load(io.BytesIO(z.read("policy.pth")), map_location="cpu", weights_only=True)
        ours = model.state_dict()  # a critic of another shape than SB3's starts fresh
        model.load_state_dict({k: v for k, v in state.items() if k in ours and ours[k].shape == v.shape}, strict=False)
        return
    blob = torch.load(path, map_location="cpu", weights_only=True)
    if blob.get("kind") != "ppo":
        raise ValueError(f"{path} is not a batched-PPO checkpoint (kind={blob.get('kind')!r}); "
                         "give a phase{N}.pt of this learner or an SB3 .zip")
    model.load_state_dict(blob["model"])
    if opt is not None:
        opt.load_state_dict(blob["optimizer"])


def save_teacher(path: Path, model: ActorCritic, cfg: TrainConfig, meta: dict[str, Any]) -> None:
    """The shipped artifact, the same blob as the SB3 path's: the actor's state dict plus what produced it."""
    torch.save({"kind": "teacher", "state_dict": model.teacher.state_dict(), "world": cfg.world.model_dump(mode="json"),
                "train_config": cfg.model_dump(mode="json"), "meta": meta}, path)


def torch_threads(cfg: TrainConfig) -> int:
    """``cfg.torch_threads``, but never more than the cores this process may use."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cores = os.cpu_count() or 1
    return max(1, min(cfg.torch_threads, cores))


class _PhaseLog:
    """A phase's ``log.csv`` rows, progress bar (rate, ETA) and periodic ``phase{N}_ckpt.pt``."""

    def __init__(self, out: Path, phase: int, budget: int, checkpoint_every: int,
                 checkpoint: Callable[[Path], None], progress: bool, t0: float) -> None:
        self.out, self.phase, self.budget, self.every, self.t0 = out, phase, budget, checkpoint_every, t0
        self.checkpoint = checkpoint
        self.rows: list[dict[str, float]] = []
        self.last_ckpt = 0
        drop_log_rows_from_phase(out / "log.csv", phase)
        self.bar = None
        if progress:
            from tqdm import tqdm

            self.bar = tqdm(total=budget, desc=f"phase {phase}", unit="step", unit_scale=True, dynamic_ncols=True)

    def __enter__(self) -> _PhaseLog:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.bar is not None:
            self.bar.close()

    def __call__(self, done: int, episodes: list[dict[str, np.ndarray]], stats: dict[str, float]) -> None:
        """After each update: a ``log.csv`` row, the bar, a checkpoint every ``checkpoint_every`` steps."""
        row = log_row(self.phase, done, time.time() - self.t0, episodes)
        self.rows.append(row)
        _append_row(self.out / "log.csv", row)
        if self.bar is not None:
            self.bar.update(min(done, self.budget) - self.bar.n)
            if episodes:
                self.bar.set_postfix(ret=f"{row['ep_return']:.1f}", gates=f"{row['gates']:.2f}",
                                     succ=f"{row['success']:.2f}")
        if done - self.last_ckpt >= self.every and done < self.budget:
            self.last_ckpt = done
            self.checkpoint(self.out / f"phase{self.phase}_ckpt.pt")


def train_phase(model: ActorCritic, opt: torch.optim.Optimizer, cfg: PPOConfig, phase: int, budget: int,
                on_update: Callable[[int, list[dict[str, np.ndarray]], dict[str, float]], None] | None = None) -> int:
    """``budget`` env steps of one phase (rounded up to whole rollouts); returns the steps done."""
    gen = torch.Generator().manual_seed(cfg.seed + phase)
    torch.manual_seed(cfg.seed + phase)
    envs = Envs(cfg, phase, seed=cfg.seed + 1000 * phase)
    obs = envs.reset()
    done_steps = 0
    gamma = cfg.gamma[phase - 1]
    scaler = RewardScaler(envs.n, gamma) if cfg.scale_rewards else None
    n_epochs = int(per_phase(cfg.n_epochs, phase))
    start_log_std = cfg.phase_log_std[phase - 1]
    if start_log_std is not None:
        with torch.no_grad():
            model.log_std.fill_(start_log_std)
    for group in opt.param_groups:  # the config's step size for this phase wins over a checkpoint's
        group["lr"] = per_phase(cfg.learning_rate, phase)
    while done_steps < budget:
        ro, obs = collect(model, envs, obs, cfg.n_steps, gamma, cfg.gae_lambda, cfg.sde_sample_freq, gen, scaler)
        stats = update(model, opt, ro, cfg, gen, n_epochs)
        done_steps += cfg.n_steps * envs.n
        if on_update is not None:
            on_update(done_steps, ro.episodes, stats)
    return done_steps


def train(cfg: PPOConfig, out_dir: str | Path, phases: Sequence[int] = (1, 2, 3), steps: int | None = None,
          init: str | Path | None = None, progress: bool = True) -> dict[str, Any]:
    """Run the given curriculum phases in order; returns a summary (also written to ``summary.json``).

    ``init`` is a ``phase{N}.pt`` of this learner (or an SB3 ``.zip``) to start from; by default a phase
    p > 1 run alone starts from ``out_dir/phase{p-1}.pt`` when that exists.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(torch_threads(cfg))
    (out / "train_config.json").write_text(json.dumps(cfg.model_dump(mode="json"), indent=2))
    t0 = time.time()
    torch.manual_seed(cfg.seed)
    model = model_for(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=per_phase(cfg.learning_rate, phases[0]), eps=1e-5)
    if init is None and phases[0] > 1 and (out / f"phase{phases[0] - 1}.pt").exists():
        init = out / f"phase{phases[0] - 1}.pt"
    if init is not None:
        log.info("phase %d starts from %s", phases[0], init)
        load_checkpoint(init, model, opt)
    if cfg.extrinsics_from is not None:  # after --init: the frozen encoder is the named teacher's
        freeze_extrinsics(model, cfg.extrinsics_from)
    summary: dict[str, Any] = {"learner": "batched", "phases": {}}
    for phase in phases:
        budget = steps if steps is not None else cfg.phase_steps[phase - 1]
        t_phase = time.time()
        checkpoint = partial(save_checkpoint, model=model, opt=opt, cfg=cfg, phase=phase)
        with _PhaseLog(out, phase, budget, cfg.checkpoint_every, checkpoint, progress, t0) as on_update:
            done = train_phase(model, opt, cfg, phase, budget, on_update)
        rows = on_update.rows
        save_checkpoint(out / f"phase{phase}.pt", model, opt, cfg, phase)
        last = [r for r in rows if r["episodes"]][-5:]
        summary["phases"][phase] = {
            "steps": done, "wall_s": round(time.time() - t_phase, 1),
            "final_ep_return": float(np.mean([r["ep_return"] for r in last])) if last else None,
            "final_gates": float(np.mean([r["gates"] for r in last])) if last else None,
            "final_success": float(np.mean([r["success"] for r in last])) if last else None,
        }
        log.info("phase %d done: %s", phase, summary["phases"][phase])
    summary["wall_s"] = round(time.time() - t0, 1)
    save_teacher(out / "teacher.pt", model, cfg, {"summary": summary, "learner": "batched"})
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    plot_curves(out / "log.csv", out / "curves.png")
    return summary
