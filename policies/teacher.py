"""Privileged teacher: PPO (Stable-Baselines3) on the batched engine with the 3-phase curriculum.

Read top to bottom: the SB3 policy that wraps :class:`~skydodge.policies.networks.TeacherPolicy`, the
training config, the logging callback, then :func:`train_teacher` which runs the phases in order,
each starting from the previous phase's weights.
"""

from __future__ import annotations

import csv
import json
import logging
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field
from skydodge.policies.networks import PRIV_SCALE, STATE_DIM, STATE_SCALE, Scale, TeacherPolicy, mlp
from skydodge.policies.vec_env import GateDodgeVecEnv
from skydodge.simbridge.config import WorldConfig
from skydodge.simbridge.rewards import TERM_NAMES, RewardConfig
from skydodge.simbridge.sim import CRASH_CAUSES
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.distributions import StateDependentNoiseDistribution
from stable_baselines3.common.policies import ActorCriticPolicy
from torch import nn

log = logging.getLogger(__name__)


# --- the SB3 policy -----------------------------------------------------------------------------------

class _TeacherExtractor(nn.Module):
    """Actor latent = the teacher's head up to its 16-d layer; critic = an MLP on the full observation."""

    latent_dim_pi = 16
    latent_dim_vf = 256

    def __init__(self) -> None:
        super().__init__()
        self.teacher = TeacherPolicy()
        self.critic = nn.Sequential(Scale(STATE_SCALE + PRIV_SCALE), mlp([STATE_DIM + 20, 256, 256], last_act=True))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.forward_actor(obs), self.forward_critic(obs)

    def forward_actor(self, obs: torch.Tensor) -> torch.Tensor:
        t = self.teacher
        return t.head.latent(obs[:, :STATE_DIM], t.mu(obs[:, STATE_DIM:]))

    def forward_critic(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs)


class TeacherActorCriticPolicy(ActorCriticPolicy):
    """SB3 policy whose actor is exactly :class:`TeacherPolicy` (its last layer is SB3's ``action_net``)."""

    def _build_mlp_extractor(self) -> None:
        self.mlp_extractor = _TeacherExtractor()

    def _build(self, lr_schedule) -> None:  # noqa: ANN001 - SB3 signature
        super()._build(lr_schedule)
        # Share the action layer, so the teacher module is the complete actor.
        self.mlp_extractor.teacher.head.out = self.action_net

    def _get_action_dist_from_latent(self, latent_pi: torch.Tensor):  # noqa: ANN202 - SB3 signature
        if isinstance(self.action_dist, StateDependentNoiseDistribution):
            # gSDE's noise is linear in the features it is given; the raw latent can grow without
            # bound during training (seen: norms of 70, i.e. rotor noise of std 8 and a collapsed
            # hover), so the noise sees tanh of the latent and stays bounded. The mean is unchanged.
            mean_actions = self.action_net(latent_pi)
            return self.action_dist.proba_distribution(mean_actions, self.log_std, torch.tanh(latent_pi))
        return super()._get_action_dist_from_latent(latent_pi)

    @property
    def teacher(self) -> TeacherPolicy:
        return self.mlp_extractor.teacher


# --- config -----------------------------------------------------------------------------------------

class TrainConfig(BaseModel):
    """PPO hyperparameters and the curriculum budget."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    phase_steps: tuple[int, int, int] = Field((4_000_000, 12_000_000, 24_000_000),
                                              description="environment steps per curriculum phase")
    n_envs: int = Field(1024, ge=1, le=65536)
    n_steps: int = Field(32, ge=2, description="rollout length per env per update")
    batch_size: int = Field(8192, ge=32)
    n_epochs: int = Field(5, ge=1)
    learning_rate: float = Field(3e-4, gt=0.0)
    gamma: tuple[float, float, float] = Field((0.99, 0.99, 0.98), description="discount per phase; phase 3's "
                                              "shorter horizon trades a little caution for speed between gates")
    gae_lambda: float = Field(0.95, gt=0.0, le=1.0)
    clip_range: float = Field(0.2, gt=0.0)
    ent_coef: float = Field(0.0, ge=0.0)
    vf_coef: float = Field(0.5, ge=0.0)
    max_grad_norm: float = Field(0.5, gt=0.0)
    target_kl: float | None = Field(None, gt=0.0)
    log_std_init: float = Field(-2.0, le=1.0)
    # Generalised state-dependent exploration: iid per-step rotor noise flips a 27 g quadrotor in
    # well under a second, while gSDE's noise is a smooth function of the state held for a few steps.
    use_sde: bool = True
    sde_sample_freq: int = Field(4, ge=-1)
    random_start_gate: float = Field(0.5, ge=0.0, le=1.0, description="fraction of resets started mid-course")
    # Perception-aware teacher: per step, perception · cos(angle between the optical axis and the
    # current gate), phases 2 and 3. Without it the teacher flies with the gate out of the forward
    # camera's view 35 % of the time (measured), which no vision student can imitate.
    perception: float = Field(0.3, ge=0.0, description="reward for keeping the gate near the optical axis")
    smooth: float = Field(0.0, ge=0.0, description="phases 2-3: penalty per squared rotor-command change per step")
    seed: int = 0
    torch_threads: int = Field(2, ge=1)
    checkpoint_every: int = Field(2_000_000, ge=1, description="env steps between checkpoints")
    world: WorldConfig = WorldConfig()

    def reward(self, phase: int) -> RewardConfig:
        return RewardConfig.for_phase(phase, perception=self.perception if phase > 1 else 0.0,
                                      smooth=self.smooth if phase > 1 else 0.0)


# --- logging ----------------------------------------------------------------------------------------

LOG_FIELDS = ["phase", "timesteps", "wall_s", "episodes", "ep_return", "ep_len", "gates", "success"] + \
    [f"crash_{c}" for c in CRASH_CAUSES[1:]] + [f"term_{t}" for t in TERM_NAMES]


def drop_log_rows_from_phase(path: Path, phase: int) -> None:
    """A rerun of a phase replaces its rows (and later phases') in ``log.csv`` (both learners)."""
    if not path.exists():
        return
    with path.open() as f:
        rows = [r for r in csv.DictReader(f) if int(r["phase"]) < phase]
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, LOG_FIELDS)
        w.writeheader()
        w.writerows(rows)


class CurriculumLogger(BaseCallback):
    """Aggregates finished episodes per rollout into ``log.csv``, checkpoints, and drives a progress bar."""

    def __init__(self, phase: int, out_dir: Path, total: int, checkpoint_every: int, progress: bool,
                 t_start: float) -> None:
        super().__init__()
        self.phase, self.out_dir, self.total = phase, out_dir, total
        self.checkpoint_every = checkpoint_every
        self.progress, self.t_start = progress, t_start
        self._episodes: list[dict[str, Any]] = []
        self._start_steps = 0
        self._last_ckpt = 0
        self._bar = None
        self.rows: list[dict[str, float]] = []

    def _on_training_start(self) -> None:
        self._start_steps = self.model.num_timesteps
        drop_log_rows_from_phase(self.out_dir / "log.csv", self.phase)
        if self.progress:
            from tqdm import tqdm

            self._bar = tqdm(total=self.total, desc=f"phase {self.phase}", unit="step", unit_scale=True,
                             dynamic_ncols=True)

    def _on_step(self) -> bool:
        dones = self.locals["dones"]
        if dones.any():
            infos = self.locals["infos"]
            self._episodes.extend(infos[i] for i in np.flatnonzero(dones))
        return True

    def _on_rollout_end(self) -> None:
        done_steps = self.model.num_timesteps - self._start_steps
        if self._bar is not None:
            self._bar.n = min(done_steps, self.total)
            self._bar.refresh()
        eps, self._episodes = self._episodes, []
        row: dict[str, float] = {"phase": self.phase, "timesteps": done_steps,
                                 "wall_s": round(time.time() - self.t_start, 1), "episodes": len(eps)}
        if eps:  # rollouts in which no episode ended leave the statistics blank
            row.update({
                "ep_return": float(np.mean([e["episode"]["r"] for e in eps])),
                "ep_len": float(np.mean([e["episode"]["l"] for e in eps])),
                "gates": float(np.mean([e["gates_passed"] for e in eps])),
                "success": float(np.mean([e["success"] for e in eps])),
            })
            causes = [e["crash_cause"] for e in eps]
            for c in CRASH_CAUSES[1:]:
                row[f"crash_{c}"] = causes.count(c) / len(eps)
            for t in TERM_NAMES:
                row[f"term_{t}"] = float(np.mean([e["episode_terms"].get(t, 0.0) for e in eps]))
        self.rows.append(row)
        path = self.out_dir / "log.csv"
        new = not path.exists()
        with path.open("a", newline="") as f:
            w = csv.DictWriter(f, LOG_FIELDS)
            if new:
                w.writeheader()
            w.writerow({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()})
        if self._bar is not None and eps:
            self._bar.set_postfix(ret=f"{row['ep_return']:.1f}", gates=f"{row['gates']:.2f}",
                                  succ=f"{row['success']:.2f}")
        if done_steps - self._last_ckpt >= self.checkpoint_every:
            self._last_ckpt = done_steps
            self.model.save(self.out_dir / f"phase{self.phase}_ckpt.zip")

    def _on_training_end(self) -> None:
        if self._bar is not None:
            self._bar.n = self.total
            self._bar.close()


# --- training -----------------------------------------------------------------------------------------

def ppo_hyperparameters(cfg: TrainConfig, phase: int) -> dict[str, Any]:
    return {"learning_rate": cfg.learning_rate, "n_steps": cfg.n_steps, "batch_size": cfg.batch_size,
            "n_epochs": cfg.n_epochs, "gamma": cfg.gamma[phase - 1], "gae_lambda": cfg.gae_lambda,
            "clip_range": cfg.clip_range,
            "ent_coef": cfg.ent_coef, "vf_coef": cfg.vf_coef, "max_grad_norm": cfg.max_grad_norm,
            "target_kl": cfg.target_kl, "sde_sample_freq": cfg.sde_sample_freq}


def make_ppo(cfg: TrainConfig, venv: GateDodgeVecEnv, phase: int = 1) -> PPO:
    return PPO(
        TeacherActorCriticPolicy, venv, learning_rate=cfg.learning_rate, n_steps=cfg.n_steps,
        batch_size=cfg.batch_size, n_epochs=cfg.n_epochs, gamma=cfg.gamma[phase - 1], gae_lambda=cfg.gae_lambda,
        clip_range=cfg.clip_range, ent_coef=cfg.ent_coef, vf_coef=cfg.vf_coef, max_grad_norm=cfg.max_grad_norm,
        target_kl=cfg.target_kl, policy_kwargs={"log_std_init": cfg.log_std_init}, use_sde=cfg.use_sde,
        sde_sample_freq=cfg.sde_sample_freq, seed=cfg.seed, device="cpu",
        verbose=0,
    )


def phase_env(cfg: TrainConfig, phase: int, seed: int) -> GateDodgeVecEnv:
    return GateDodgeVecEnv(cfg.n_envs, phase=phase, projectiles=phase == 3, world=cfg.world,
                           reward=cfg.reward(phase), random_start_gate=cfg.random_start_gate, seed=seed)


def save_teacher(model: PPO, path: Path, cfg: TrainConfig, meta: dict[str, Any]) -> None:
    """The shipped artifact: the actor's state dict plus what produced it."""
    teacher: TeacherPolicy = model.policy.teacher
    torch.save({"kind": "teacher", "state_dict": teacher.state_dict(), "world": cfg.world.model_dump(mode="json"),
                "train_config": cfg.model_dump(mode="json"), "meta": meta}, path)


def load_teacher(path: str | Path) -> tuple[TeacherPolicy, dict[str, Any]]:
    blob = torch.load(path, map_location="cpu", weights_only=True)
    if blob.get("kind") != "teacher":
        raise ValueError(f"{path} is not a teacher checkpoint (kind={blob.get('kind')!r})")
    net = TeacherPolicy()
    net.load_state_dict(blob["state_dict"])
    net.eval()
    return net, blob


def teacher_world(world: WorldConfig, blob: dict[str, Any], source: str = "the teacher") -> WorldConfig:
    """The world a teacher flies and labels in (datasets, DAgger): its own action space, that of its training
    world (a file without one predates CTBR: rotors). A world that sets ``action`` itself must agree, else
    :class:`~skydodge.companion.runtime.ActionMismatch` (a CTBR teacher's outputs are no rotor commands)."""
    own = blob.get("world", {}).get("action", "rotors")
    if own == world.action:
        return world
    if "action" in world.model_fields_set:
        from skydodge.companion.runtime import ActionMismatch

        raise ActionMismatch(f"the world config asks for action {world.action}, but {source} commands {own} "
                             f"(its training world); leave action unset or give action={own}")
    return world.model_copy(update={"action": own})


def train_teacher(cfg: TrainConfig, out_dir: str | Path, phases: Sequence[int] = (1, 2, 3),
                  steps: int | None = None, init: str | Path | None = None, progress: bool = True) -> dict[str, Any]:
    """Run the given curriculum phases in order; returns a summary (also written to ``summary.json``).

    ``init`` is an SB3 checkpoint to start from; by default a phase p > 1 run alone starts from
    ``out_dir/phase{p-1}.zip`` when that exists.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.torch_threads)
    (out / "train_config.json").write_text(json.dumps(cfg.model_dump(mode="json"), indent=2))
    t0 = time.time()
    model: PPO | None = None
    if init is None and phases[0] > 1 and (out / f"phase{phases[0] - 1}.zip").exists():
        init = out / f"phase{phases[0] - 1}.zip"
    summary: dict[str, Any] = {"phases": {}}
    all_rows: list[dict[str, float]] = []
    for phase in phases:
        budget = steps if steps is not None else cfg.phase_steps[phase - 1]
        venv = phase_env(cfg, phase, seed=cfg.seed + 1000 * phase)
        if model is None and init is not None:
            log.info("phase %d starts from %s", phase, init)
            # The config's hyperparameters win over the ones stored in the checkpoint.
            model = PPO.load(init, env=venv, device="cpu", custom_objects=ppo_hyperparameters(cfg, phase))
        elif model is None:
            model = make_ppo(cfg, venv, phase)
        else:
            model.set_env(venv)
            model.gamma = model.rollout_buffer.gamma = cfg.gamma[phase - 1]
        # Seed each phase, so `--phase N` from the previous phase's checkpoint equals a full run.
        model.set_random_seed(cfg.seed + phase)
        t_phase = time.time()
        cb = CurriculumLogger(phase, out, budget, cfg.checkpoint_every, progress, t0)
        model.learn(budget, callback=cb, reset_num_timesteps=True, progress_bar=False)
        model.save(out / f"phase{phase}.zip")
        last = [r for r in cb.rows if r["episodes"]][-5:]
        summary["phases"][phase] = {
            "steps": budget, "wall_s": round(time.time() - t_phase, 1),
            "final_ep_return": float(np.mean([r["ep_return"] for r in last])) if last else None,
            "final_gates": float(np.mean([r["gates"] for r in last])) if last else None,
            "final_success": float(np.mean([r["success"] for r in last])) if last else None,
        }
        all_rows.extend(cb.rows)
        log.info("phase %d done: %s", phase, summary["phases"][phase])
    assert model is not None
    summary["wall_s"] = round(time.time() - t0, 1)
    save_teacher(model, out / "teacher.pt", cfg, {"summary": summary})
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    plot_curves(out / "log.csv", out / "curves.png")
    return summary


def plot_curves(log_csv: str | Path, out_png: str | Path) -> Path | None:
    """Reward curves per phase (return, gates passed, and the reward terms) from ``log.csv``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    log_csv = Path(log_csv)
    if not log_csv.exists():
        return None
    with log_csv.open() as f:
        rows = list(csv.DictReader(f))
    phases = sorted({int(r["phase"]) for r in rows})
    fig, axes = plt.subplots(2, len(phases), figsize=(5 * len(phases), 6), squeeze=False)
    for j, ph in enumerate(phases):
        rs = [r for r in rows if int(r["phase"]) == ph and r["ep_return"] != ""]
        x = np.array([float(r["timesteps"]) for r in rs]) / 1e6
        ax = axes[0, j]
        ax.plot(x, [float(r["ep_return"]) for r in rs], label="episode return")
        ax2 = ax.twinx()
        ax2.plot(x, [float(r["gates"]) for r in rs], color="tab:orange", label="gates passed")
        ax.set_title(f"phase {ph}")
        ax.set_xlabel("env steps (M)")
        ax.set_ylabel("episode return")
        ax2.set_ylabel("gates passed", color="tab:orange")
        ax = axes[1, j]
        for t in TERM_NAMES:
            vals = [float(r.get(f"term_{t}", 0.0) or 0.0) for r in rs]
            if any(abs(v) > 1e-9 for v in vals):
                ax.plot(x, vals, label=t)
        ax.set_xlabel("env steps (M)")
        ax.set_ylabel("per-episode sum")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return Path(out_png)
