"""``skydodge sweep FILE``: a grid or random search over the teacher's training settings on Ray Tune.

Each trial trains a teacher (``train teacher``'s SB3 learner, :func:`skydodge.policies.teacher.train_teacher`)
with the file's fixed settings plus the trial's sampled ones, for the file's phases and steps, and is scored by
the evaluation protocol (:func:`skydodge.policies.evaluate.evaluate`, the file's layouts × seconds from its
seed base, the teacher on the torch runtime). Trials run in parallel on Ray Tune (``cpus_per_trial`` each, on
this machine or a cluster: ``--ray``); one that fails is run again once (Tune's ``max_failures``). The result
is one table (a row per trial, best first) and one JSON object (also written to ``OUT/sweep.json``).

The file (YAML or JSON, :class:`SweepConfig`)::

    phases: [1]
    steps: 4096                 # env steps per phase
    train: {n_envs: 8, n_steps: 64, batch_size: 128}   # TrainConfig fields every trial shares
    search:                     # TrainConfig fields the trials vary: grid, choice, uniform, loguniform, randint
      learning_rate: {grid: [1.0e-4, 3.0e-4]}
      n_epochs: {choice: [1, 2, 4]}
    samples: 1                  # draws of the random parameters (each over the whole grid)
    eval: {layouts: 2, seconds: 2.0, seed_base: 1000, projectiles: false}
    metric: gates_passed_mean   # of the protocol's result; or final_ep_return (training's last episodes)
    mode: max
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

log = logging.getLogger(__name__)

SPACES = ("grid", "choice", "uniform", "loguniform", "randint")
METRICS = ("gates_passed_mean", "success_rate", "time_to_gate_mean_s", "final_ep_return")


class SweepEval(BaseModel):
    """The protocol each trial is scored by (a small budget: a sweep flies it once per trial)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    layouts: int = Field(2, ge=1, le=1000)
    seconds: float = Field(5.0, gt=0.0)
    seed_base: int = Field(1000, ge=0)
    projectiles: bool = False


class SweepConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    phases: tuple[int, ...] = Field((1,), min_length=1, description="curriculum phases each trial trains, in order")
    steps: int = Field(4096, ge=1, description="env steps per phase")
    train: dict[str, Any] = Field(default_factory=dict, description="TrainConfig fields every trial shares")
    search: dict[str, dict[str, list[Any]]] = Field(..., min_length=1,
                                                    description="TrainConfig field -> {space: values}")
    samples: int = Field(1, ge=1, le=10_000, description="Tune's num_samples")
    eval: SweepEval = SweepEval()
    metric: Literal["gates_passed_mean", "success_rate", "time_to_gate_mean_s", "final_ep_return"] = \
        "gates_passed_mean"
    mode: Literal["max", "min"] = "max"
    cpus_per_trial: float = Field(1.0, gt=0.0)
    seed: int = Field(0, description="the random search's generator (and every trial's training seed)")

    @model_validator(mode="after")
    def _check(self) -> SweepConfig:
        from skydodge.policies.teacher import TrainConfig

        if any(p not in (1, 2, 3) for p in self.phases):
            raise ValueError(f"phases must be among 1, 2, 3, got {list(self.phases)}")
        fields = set(TrainConfig.model_fields)
        for name in [*self.train, *self.search]:
            if name not in fields:
                raise ValueError(f"{name!r} is not a TrainConfig field")
        for name, space in self.search.items():
            if len(space) != 1 or next(iter(space)) not in SPACES:
                raise ValueError(f"search.{name}: one of {', '.join(SPACES)} with its values, got {space}")
            kind, values = next(iter(space.items()))
            if kind in ("uniform", "loguniform", "randint") and len(values) != 2:
                raise ValueError(f"search.{name}.{kind}: [low, high], got {values}")
            if not values:
                raise ValueError(f"search.{name}.{kind}: no values")
        TrainConfig(**self.train)  # a bad shared value fails before any trial
        return self


def _space(kind: str, values: list[Any]):  # noqa: ANN202 - a Tune search space
    from ray import tune

    if kind == "grid":
        return tune.grid_search(values)
    if kind == "choice":
        return tune.choice(values)
    if kind == "uniform":
        return tune.uniform(*values)
    if kind == "loguniform":
        return tune.loguniform(*values)
    return tune.randint(*values)


def _trial(params: dict[str, Any], sweep: dict[str, Any]) -> dict[str, Any]:
    """One trial, in a Tune worker: train, then fly the protocol; reports (and returns) its metrics."""
    import tempfile

    import torch
    from ray import tune
    from skydodge.policies.evaluate import EvalConfig, evaluate
    from skydodge.policies.teacher import TrainConfig, train_teacher
    from skydodge.tools.policies import build_policy

    cfg = SweepConfig.model_validate(sweep)
    threads = max(1, math.floor(cfg.cpus_per_trial))
    torch.set_num_threads(threads)
    train = TrainConfig(**(cfg.train | {"torch_threads": threads, "seed": cfg.seed} | params))
    with tempfile.TemporaryDirectory(prefix="skydodge-trial-") as out:
        summary = train_teacher(train, out, phases=cfg.phases, steps=cfg.steps, progress=False)
        policy = build_policy("teacher", "torch", out, train.world)
        res = evaluate(policy, train.world, EvalConfig(**cfg.eval.model_dump()))
    last = summary["phases"][cfg.phases[-1]]
    metrics = {k: res[k] for k in ("gates_passed_mean", "success_rate", "time_to_gate_mean_s", "episodes")}
    metrics |= {"final_ep_return": last["final_ep_return"], "train_wall_s": summary["wall_s"]}
    if metrics[cfg.metric] is None:  # e.g. no gate passed twice: no time between gates
        metrics[cfg.metric] = -math.inf if cfg.mode == "max" else math.inf
    tune.report(metrics)
    return metrics


def run_sweep(cfg: SweepConfig, out_dir: str | Path, ray_address: str = "auto") -> dict[str, Any]:
    """Every trial of ``cfg`` on Ray Tune; returns (and writes to ``out_dir/sweep.json``) the results, best first."""
    import os

    # Tune's newer console output prints its experiment box on stdout even at verbose=0; the older one is silent.
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")
    try:
        from ray import tune
        from ray.tune.search.basic_variant import BasicVariantGenerator
    except ImportError as exc:  # ray without its tune dependencies raises a plain ImportError
        raise ModuleNotFoundError(f"Ray Tune is not installed ({exc})", name="ray.tune") from None
    from skydodge.policies.pool import ray_init

    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    started = ray_init(ray_address)
    try:
        space = {name: _space(*next(iter(s.items()))) for name, s in cfg.search.items()}
        trainable = tune.with_resources(tune.with_parameters(_trial, sweep=cfg.model_dump(mode="json")),
                                        {"cpu": cfg.cpus_per_trial})
        tuner = tune.Tuner(
            trainable, param_space=space,
            tune_config=tune.TuneConfig(num_samples=cfg.samples, metric=cfg.metric, mode=cfg.mode,
                                        search_alg=BasicVariantGenerator(random_state=cfg.seed)),
            run_config=tune.RunConfig(name="tune", storage_path=str(out), verbose=0,
                                      failure_config=tune.FailureConfig(max_failures=1)))
        grid = tuner.fit()
        rows = []
        for r in grid:
            row: dict[str, Any] = {"params": {k: r.config[k] for k in cfg.search}}
            if r.error is not None:
                row["error"] = str(r.error).strip().splitlines()[-1][:200]
            else:
                row["metrics"] = {k: _finite(r.metrics.get(k)) for k in (*METRICS, "episodes", "train_wall_s")}
            rows.append(row)
    finally:
        if started:
            import ray

            ray.shutdown()
    sign = 1.0 if cfg.mode == "max" else -1.0
    rows.sort(key=lambda row: math.inf if row.get("metrics", {}).get(cfg.metric) is None
              else -sign * row["metrics"][cfg.metric])
    result = {"metric": cfg.metric, "mode": cfg.mode, "phases": list(cfg.phases), "steps": cfg.steps,
              "eval": cfg.eval.model_dump(), "trials": rows,
              "best": next((row for row in rows if "metrics" in row), None), "tune_dir": str(out / "tune")}
    (out / "sweep.json").write_text(json.dumps(result, indent=2, default=str))
    return result


def _finite(v: Any) -> Any:
    return None if isinstance(v, float) and not math.isfinite(v) else v


def format_sweep(result: dict[str, Any]) -> str:
    """The trials as one table, best first."""
    names = list(result["trials"][0]["params"]) if result["trials"] else []
    cols = ["gates_passed_mean", "success_rate", "time_to_gate_mean_s", "final_ep_return"]
    head = [*names, *[c.replace("_mean", "") for c in cols]]
    table = [head]
    for row in result["trials"]:
        cells = [_cell(row["params"][n]) for n in names]
        if "metrics" in row:
            cells += [_cell(row["metrics"].get(c)) for c in cols]
        else:
            cells += ["failed: " + row["error"]]
        table.append(cells)
    widths = [max(len(r[i]) for r in table if i < len(r)) for i in range(len(head))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in table]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines + [f"metric: {result['metric']} ({result['mode']}); "
                              f"{result['eval']['layouts']} layouts x {result['eval']['seconds']:g} s"])


def _cell(v: Any) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{v:.4g}" if isinstance(v, float) else str(v)
