"""The `skydodge` command line. Commands are thin: parse options, call a library function, print."""

from __future__ import annotations

import functools
import json
import logging
import sys

import click
from skydodge.skywire.models import POLICIES, RUNTIMES, VISION_POLICIES


def _echo_json(data: dict) -> None:
    click.echo(json.dumps(data, indent=None, sort_keys=False))


def _echo_result(res: dict, as_json: bool) -> None:
    """A benchmark's result: one JSON object, or a ``key value`` line per entry."""
    if as_json:
        _echo_json(res)
        return
    width = max(map(len, res), default=0) + 2
    for k, v in res.items():
        click.echo(f"{k:{width}s} {v}")


# The optional extras, by the top-level module that needs them (pyproject.toml's optional-dependencies).
_EXTRA_OF_MODULE = {"pybullet": "sim", "gymnasium": "sim", "matplotlib": "sim", "torch": "train",
                    "stable_baselines3": "train", "onnx": "train", "av": "record", "ray": "cluster",
                    "ray.tune": "sweep"}


def _missing_extra(ctx: click.Context, exc: ModuleNotFoundError) -> click.ClickException | None:
    name = exc.name or ""
    extra = _EXTRA_OF_MODULE.get(name) or _EXTRA_OF_MODULE.get(name.split(".")[0])
    if extra is None:
        return None
    command = " ".join(["skydodge", *([ctx.invoked_subcommand] if ctx.invoked_subcommand else [])])
    return click.ClickException(f"`{command}` needs the {extra} extra (no module {exc.name!r}): "
                                f"pip install 'skydodge[{extra}]'")


class _Group(click.Group):
    """Turns expected errors (bad config, bad input, a missing extra) into one clean line and a non-zero exit."""

    def invoke(self, ctx: click.Context):  # noqa: ANN201
        from skydodge.policies.pool import TaskFailed
        from skydodge.skywire.config import ConfigError

        try:
            return super().invoke(ctx)
        except (ConfigError, FileNotFoundError) as exc:
            raise click.UsageError(str(exc)) from None
        except TaskFailed as exc:  # a worker died or hung on every attempt of a task
            raise click.ClickException(f"{exc} (failures: {exc.report.failures})") from None
        except ValueError as exc:
            from skydodge.companion.runtime import ModelFileError

            if not isinstance(exc, ModelFileError):
                raise
            raise click.ClickException(str(exc)) from None
        except ModuleNotFoundError as exc:
            err = _missing_extra(ctx, exc)
            if err is None:
                raise
            raise err from None


def _verbosity(ctx: click.Context, param: click.Parameter, value: int) -> int:
    """``-v`` after a subcommand counts as before it (``skydodge eval -v`` = ``skydodge -v eval``)."""
    if value:
        root = ctx.find_root()
        root.params["verbose"] = total = root.params.get("verbose", 0) + value
        logging.getLogger().setLevel(logging.WARNING - 10 * min(total, 2))
    return value


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("skydodge")
    except PackageNotFoundError:
        return "unknown (not installed)"


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("-v", "--verbose", count=True, help="More log output (-v info, -vv debug); also after a subcommand.")
@click.version_option(_version(), "--version", prog_name="skydodge", message="%(prog)s %(version)s")
def main(verbose: int) -> None:
    """skydodge: fly a quadrotor through gates while dodging projectiles, from a camera and an IMU."""
    level = logging.WARNING - 10 * min(verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    logging.getLogger().setLevel(level)  # also when a host (a test runner) configured logging first


_PROFILE_HELP = ("ideal: no sensor or actuator errors (the task's world); real: rotor lag, delay and spread, "
                 "IMU noise and bias, a late and noisy state estimate, drawn airframes, camera effects "
                 "(docs/world.md); --set realism.… overrides its values (results name them) [default: ideal].")


def _world_options(f):  # noqa: ANN001, ANN201 - click decorator
    """--config, --set and --profile (a --set profile=… before the others, so that they override it)."""
    @functools.wraps(f)
    def with_profile(*args, profile: str | None, overrides: tuple[str, ...], **kwargs):  # noqa: ANN002, ANN003, ANN202
        return f(*args, overrides=((f"profile={profile}",) if profile else ()) + tuple(overrides), **kwargs)

    g = click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
                     help="Override a WorldConfig field, e.g. --set ctrl_hz=48.")(with_profile)
    g = click.option("--profile", type=click.Choice(["ideal", "real"]), default=None, help=_PROFILE_HELP)(g)
    return click.option("--config", "config_path", type=click.Path(exists=True, dir_okay=False), default=None,
                        help="WorldConfig YAML/JSON file.")(g)


@main.command()
@click.option("--seed", default=0, show_default=True, help="Course (layout) seed.")
@click.option("--gui/--no-gui", default=False, show_default=True, help="Open PyBullet's window.")
@click.option("--projectiles/--no-projectiles", default=True, show_default=True)
@click.option("--out", type=click.Path(dir_okay=False), default="run.png", show_default=True,
              help="Where to write the top-down + side-view plot.")
@_world_options
def sim(seed: int, gui: bool, projectiles: bool, out: str, config_path: str | None, overrides: tuple[str, ...]) -> None:
    """Fly one course with the scripted controller (aims at gates, ignores projectiles) and plot it."""
    from skydodge.tools.flights import fly_scripted  # noqa: I001

    result, path = fly_scripted(seed=seed, gui=gui, projectiles=projectiles, out=out, config_path=config_path,
                                overrides=overrides)
    click.echo(f"seed {seed}: {result.gates_passed} gates passed in {result.duration_s:.2f} s, "
               f"crash: {result.crash_cause}, projectiles fired {result.projectiles_fired}, "
               f"avoided {result.projectiles_avoided}")
    click.echo(f"plot written to {path}")


_WORKERS_HELP = "Local worker processes, one task each at a time (the same numbers as one, bit for bit)."


def _pool_options(f, workers_help: str = _WORKERS_HELP):  # noqa: ANN001, ANN201 - decorator: --workers, --ray, ...
    """Where many independent tasks run (skydodge.policies.pool): local processes or a Ray cluster."""
    @functools.wraps(f)
    def with_pool(*args, workers: int, ray_address: str | None, task_timeout_s: float | None, **kwargs):  # noqa: ANN002, ANN003, ANN202
        from skydodge.policies.pool import PoolConfig

        return f(*args, pool=PoolConfig(workers=workers, ray=ray_address, task_timeout_s=task_timeout_s), **kwargs)

    g = click.option("--task-timeout", "task_timeout_s", type=click.FloatRange(min=0, min_open=True), default=None,
                     help="Seconds a task may run before its worker is killed and the task retried (once); "
                          "with --workers > 1 or --ray.")(with_pool)
    g = click.option("--ray", "ray_address", default=None, metavar="auto|local|ADDRESS",
                     help="Run the tasks on Ray (the cluster extra): auto (a running cluster, else a local one), "
                          "local (a new one on this machine) or a cluster's address (docs/cluster.md).")(g)
    return click.option("--workers", type=click.IntRange(1, 64), default=1, show_default=True, help=workers_help)(g)


def _share_options(f):  # noqa: ANN001, ANN201 - click decorator: --shares and the pool's options -> shares, pool
    """A dataset made of shares (skydodge.policies.vision.share_plan) rendered on a pool; the callee gets ``shares``
    (--shares, else --workers) and ``pool``."""
    @functools.wraps(f)
    def with_shares(*args, shares: int | None, pool, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202
        return f(*args, shares=shares or pool.workers, pool=pool, **kwargs)

    g = _pool_options(with_shares, workers_help="Local worker processes rendering the shares. Without --shares "
                      "also the number of shares, so the data change with it: give --shares to keep them.")
    return click.option("--shares", type=click.IntRange(1, 4096), default=None,
                        help="Render the dataset in K shares, share i with seed SEED*1000+i (one share: SEED "
                             "itself, the single stream of a run without --shares or --workers); the data depend "
                             "on K and --seed only, not on where the shares run (--workers, --ray) "
                             "[default: --workers; with --ray give it: a share is one task].")(g)


def _ray_options(f):  # noqa: ANN001, ANN201 - click decorator: --ray, --task-timeout (the workers: the config's)
    """Data collection's shares on Ray (the config's ``workers`` shares); the callee gets ``ray``/``task_timeout_s``."""
    f = click.option("--task-timeout", "task_timeout_s", type=click.FloatRange(min=0, min_open=True), default=None,
                     help="Seconds a share may render before its worker is killed and the share retried (once).")(f)
    return click.option("--ray", "ray_address", default=None, metavar="auto|local|ADDRESS",
                        help="Render the data's shares on Ray (the cluster extra; docs/cluster.md): the same data "
                             "as local workers.")(f)


def _collect_pool(workers: int, ray_address: str | None, task_timeout_s: float | None):  # noqa: ANN202
    from skydodge.policies.pool import PoolConfig

    if ray_address is None and task_timeout_s is None:
        return None
    return PoolConfig(workers=workers, ray=ray_address, task_timeout_s=task_timeout_s)


POLICY_CHOICES = ["teacher", "student-tcn", "student-transformer", "ddmp", "scripted"]


@main.command("eval")
@click.option("--policy", "policy_name", type=click.Choice(POLICY_CHOICES), default="teacher", show_default=True)
@click.option("--runtime", type=click.Choice(RUNTIMES), default="onnx", show_default=True,
              help="onnx as the companion flies it; torch needs the train extra.")
@click.option("--zoo", type=click.Path(file_okay=False), default=None, help="Weights folder (default: shipped zoo).")
@click.option("--projectiles/--no-projectiles", default=True, show_default=True)
@click.option("--layouts", default=20, show_default=True, help="Number of fixed layout seeds.")
@click.option("--seconds", default=30.0, show_default=True, help="Simulated seconds per layout.")
@click.option("--seed-base", default=0, show_default=True, help="First layout seed.")
@click.option("--plot", "plot_dir", type=click.Path(file_okay=False), default=None,
              help="Write a trajectory plot per layout into this folder.")
@_pool_options
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of a table.")
@_world_options
def eval_cmd(policy_name: str, runtime: str, zoo: str | None, projectiles: bool, layouts: int, seconds: float,
             seed_base: int, plot_dir: str | None, pool, as_json: bool, config_path: str | None,  # noqa: ANN001
             overrides: tuple[str, ...]) -> None:
    """Score a policy with the paper's protocol (layouts x seconds on the PyBullet engine).

    The world's action space is the policy's own, from its file (a CTBR teacher flies through the flight
    controller); a --set action=… or --config that contradicts it is an error."""
    from skydodge.policies.evaluate import EvalConfig, evaluate, format_table
    from skydodge.simbridge.config import WorldConfig
    from skydodge.skywire.config import build_config, load_config
    from skydodge.tools.policies import build_policy

    world = load_config(WorldConfig, config_path, overrides)
    cfg = build_config(EvalConfig, {"layouts": layouts, "seconds": seconds, "seed_base": seed_base,
                                    "projectiles": projectiles})
    if pool.backend != "serial":
        if plot_dir is not None:
            raise click.UsageError("--plot needs --workers 1 and no --ray (the plots are drawn where the layouts fly)")
        from skydodge.tools.workers import evaluate_in_workers

        res = evaluate_in_workers(policy_name, runtime, zoo, world, cfg, progress=not as_json, pool=pool)
    else:
        policy = build_policy(policy_name, runtime, zoo, world)
        res = evaluate(policy, world, cfg, plot_dir=plot_dir, progress=not as_json)
    res["policy"], res["runtime"] = policy_name, runtime
    if as_json:
        _echo_json({k: v for k, v in res.items() if k != "per_layout"} | {"per_layout": res["per_layout"]})
    else:
        click.echo(format_table(res, f"{policy_name} ({runtime})"))
        if res.get("pool", {}).get("failures"):
            click.echo(f"pool              {res['pool']['retries']} task(s) retried: {res['pool']['failures']}")


@main.group(invoke_without_command=True)
@click.option("--recipe", "recipe_path", type=click.Path(dir_okay=False), default=None,
              help="Run a recipe file's steps in order, e.g. recipes/vision.yaml (a step whose outputs exist "
                   "is skipped).")
@click.option("--dry-run", is_flag=True, help="With --recipe: print every step's command, run nothing.")
@click.option("--from", "from_step", metavar="STEP", default=None, help="With --recipe: run this step and the rest.")
@click.option("--only", metavar="STEP", default=None, help="With --recipe: run this one step.")
@click.option("--budget", metavar="NAME", default=None,
              help="With --recipe: one of its budgets, e.g. tiny (small steps into other folders).")
@click.pass_context
def train(ctx: click.Context, recipe_path: str | None, dry_run: bool, from_step: str | None, only: str | None,
          budget: str | None) -> None:
    """Training: the teacher's PPO curriculum, the detector, students, the DDM, the vision pipeline.

    `skydodge train --recipe recipes/vision.yaml` runs a shipped chain (recipes/*.yaml)."""
    given = [o for o, v in (("--dry-run", dry_run), ("--from", from_step), ("--only", only), ("--budget", budget)) if v]
    if ctx.invoked_subcommand is not None:
        if recipe_path or given:
            raise click.UsageError(f"{(['--recipe'] + given)[0]} is for a recipe, not with `train "
                                   f"{ctx.invoked_subcommand}`")
        return
    if recipe_path is None:
        if given:
            raise click.UsageError(f"{given[0]} needs --recipe")
        click.echo(ctx.get_help())
        return
    from skydodge.tools.recipe import RecipeError, load_recipe, run_recipe

    try:
        run_recipe(load_recipe(recipe_path, budget), dry_run=dry_run, from_step=from_step, only=only, say=click.echo)
    except RecipeError as exc:
        raise click.UsageError(str(exc)) from None


@train.command("teacher")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True, help="Output folder.")
@click.option("--phase", type=click.IntRange(1, 3), default=None,
              help="Train only this phase (from OUT/phase{N-1}.pt when present; .zip with --learner sb3). "
                   "Default: all three.")
@click.option("--steps", type=click.IntRange(min=1), default=None, help="Env steps per phase (overrides config).")
@click.option("--seed", type=int, default=None, help="Training seed.")
@click.option("--config", "config_path", type=click.Path(exists=True, dir_okay=False), default=None,
              help="TrainConfig YAML/JSON file.")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Override a TrainConfig field.")
@click.option("--init", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Start from this checkpoint instead, e.g. to fine-tune a finished phase: a phaseN.pt of the "
                   "batched learner (or an SB3 .zip's weights); with --learner sb3 an SB3 .zip.")
@click.option("--learner", type=click.Choice(["batched", "sb3"]), default="batched", show_default=True,
              help="batched: the batched PPO learner (policies/ppo.py, PPOConfig's defaults: the curriculum in "
                   "about 10 min on 2 cores); sb3: Stable-Baselines3's PPO (TrainConfig's defaults, about 31 min), "
                   "the reference, which made the shipped teacher (docs/training.md).")
@click.option("--profile", type=click.Choice(["ideal", "real"]), default=None,
              help="The training world's profile (world.profile), randomized per episode: " + _PROFILE_HELP)
@click.option("--action", type=click.Choice(["rotors", "ctbr"]), default=None,
              help="What the policy commands (world.action): rotors, or collective thrust + body rates through "
                   "the flight-controller model [default: rotors].")
@click.option("--progress/--no-progress", default=True, show_default=True)
def train_teacher_cmd(out_dir: str, phase: int | None, steps: int | None, seed: int | None,
                      config_path: str | None, overrides: tuple[str, ...], init: str | None, learner: str,
                      profile: str | None, action: str | None, progress: bool) -> None:
    """PPO teacher with the 3-phase curriculum (hover, navigate, evade + navigate)."""
    from skydodge.skywire.config import load_config

    if learner == "sb3":
        from skydodge.policies.teacher import TrainConfig, train_teacher
    else:
        from skydodge.policies.ppo import PPOConfig as TrainConfig
        from skydodge.policies.ppo import train as train_teacher

    world = tuple(f"world.{k}={v}" for k, v in (("profile", profile), ("action", action)) if v)
    extra = (f"seed={seed}",) if seed is not None else ()
    cfg = load_config(TrainConfig, config_path, world + overrides + extra)  # a --set world.… wins over --profile
    phases = (phase,) if phase else (1, 2, 3)
    summary = train_teacher(cfg, out_dir, phases=phases, steps=steps, init=init, progress=progress)
    click.echo(json.dumps(summary, indent=2))


def _zoo_file(name: str) -> str:
    from skydodge.companion.runtime import default_zoo

    return str(default_zoo() / name)


@main.group()
def dataset() -> None:
    """Datasets rendered in the PyBullet world (detector frames, policy unrolls)."""


@dataset.command("detector")
@click.option("--frames", type=click.IntRange(min=1), default=20_000, show_default=True)
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True)
@click.option("--teacher", "teacher_path", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Teacher checkpoint flown while recording [default: shipped zoo].")
@click.option("--seed", default=0, show_default=True)
@click.option("--renderer", type=click.Choice(["pybullet", "batched"]), default="pybullet", show_default=True,
              help="pybullet: TinyRenderer, the reference; batched: the batched numpy renderer "
                   "(simbridge/render.py), the same flights rendered a shard at a time.")
@click.option("--progress/--no-progress", default=True, show_default=True)
@_share_options
@_world_options
def dataset_detector_cmd(frames: int, out_dir: str, teacher_path: str | None, seed: int, renderer: str,
                         progress: bool, shares: int, pool, config_path: str | None,  # noqa: ANN001
                         overrides: tuple[str, ...]) -> None:
    """Auto-labelled camera frames (boxes from sim ground truth) while flying the teacher and scripted.

    With --shares K (or --workers N) the frames are rendered in shares, each into its own shards, merged in share
    order into OUT (frames_XXXX.npz numbered on; the printed counts summed)."""
    from skydodge.policies.datasets import collect_detector_frames
    from skydodge.policies.teacher import load_teacher, teacher_world
    from skydodge.simbridge.config import WorldConfig
    from skydodge.skywire.config import load_config

    teacher_path = teacher_path or _zoo_file("teacher.pt")
    teacher, blob = load_teacher(teacher_path)  # a missing or corrupt teacher fails here, once
    world = teacher_world(load_config(WorldConfig, config_path, overrides), blob, teacher_path)  # its actions
    if shares == 1 and pool.ray is None:  # one stream in this process, as before shares existed
        _echo_json(collect_detector_frames(world, teacher, frames, out_dir, seed=seed, progress=progress,
                                           renderer=renderer))
        return
    from skydodge.policies.vision import collect_detector_parallel

    _echo_json(collect_detector_parallel(world, shares, teacher_path, frames, out_dir, seed=seed, pool=pool,
                                         progress=progress, renderer=renderer))


@dataset.command("policy")
@click.option("--steps", type=click.IntRange(min=1), default=100_000, show_default=True)
@click.option("--out", "out_path", type=click.Path(dir_okay=False), required=True, help="Output .npz.")
@click.option("--teacher", "teacher_path", type=click.Path(exists=True, dir_okay=False), default=None)
@click.option("--detector", "detector_path", type=click.Path(exists=True, dir_okay=False), default=None)
@click.option("--seed", default=0, show_default=True)
@click.option("--store-frames", is_flag=True, help="Also keep each step's camera frame (PNG, in OUT.frames.npz), "
              "so another detector can re-embed the data (`skydodge dataset reembed`).")
@click.option("--progress/--no-progress", default=True, show_default=True)
@_share_options
@_world_options
def dataset_policy_cmd(steps: int, out_path: str, teacher_path: str | None, detector_path: str | None, seed: int,
                       store_frames: bool, progress: bool, shares: int, pool, config_path: str | None,  # noqa: ANN001
                       overrides: tuple[str, ...]) -> None:
    """Unroll the teacher with the camera: per step state, detector embedding, teacher z and action.

    With --shares K (or --workers N) the steps are rendered in shares, merged in share order into OUT (episodes
    numbered on), with a summary in OUT's .json beside it."""
    from pathlib import Path

    from skydodge.policies.datasets import collect_policy_data
    from skydodge.policies.networks import load_detector
    from skydodge.policies.teacher import load_teacher, teacher_world
    from skydodge.simbridge.config import WorldConfig
    from skydodge.skywire.config import load_config

    teacher_path = teacher_path or _zoo_file("teacher.pt")
    detector_path = detector_path or _zoo_file("detector.pt")
    teacher, blob = load_teacher(teacher_path)  # a missing or corrupt checkpoint fails here, once
    detector = load_detector(detector_path)
    world = teacher_world(load_config(WorldConfig, config_path, overrides), blob, teacher_path)  # its actions
    if shares == 1 and pool.ray is None:  # one stream in this process, as before shares existed
        _echo_json(collect_policy_data(world, teacher, detector, steps, out_path, seed=seed, progress=progress,
                                       store_frames=store_frames))
        return
    from skydodge.policies.vision import collect_parallel

    _echo_json(collect_parallel(world, shares, teacher_path, Path(detector_path), steps, Path(out_path), seed=seed,
                                progress=progress, store_frames=store_frames, pool=pool, plain_single=True))


@dataset.command("reembed")
@click.option("--data", "data_path", type=click.Path(exists=True, dir_okay=False), required=True,
              help="Policy dataset (.npz) collected with --store-frames.")
@click.option("--detector", "detector_path", type=click.Path(exists=True, dir_okay=False), required=True)
@click.option("--out", "out_path", type=click.Path(dir_okay=False), required=True, help="Output .npz.")
@click.option("--progress/--no-progress", default=True, show_default=True)
def dataset_reembed_cmd(data_path: str, detector_path: str, out_path: str, progress: bool) -> None:
    """Recompute a policy dataset's embeddings with another detector, from its stored camera frames."""
    from pathlib import Path

    from skydodge.policies.datasets import reembed_policy_data
    from skydodge.policies.networks import load_detector

    if Path(out_path).resolve() == Path(data_path).resolve():
        raise click.BadParameter("must differ from --data (the source is kept)", param_hint="--out")
    _echo_json(reembed_policy_data(data_path, load_detector(detector_path), out_path, progress=progress))


@train.command("detector")
@click.option("--data", "data_dir", type=click.Path(exists=True, file_okay=False), required=True)
@click.option("--out", "out_path", type=click.Path(dir_okay=False), required=True, help="Output .pt.")
@click.option("--epochs", type=click.IntRange(min=1), default=None)
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Override a DetectorTrainConfig field (with --distill-from: a DetectorDistillConfig field, "
                   "e.g. --set widths=[8,16,32,48,64]).")
@click.option("--distill-from", "distill_from", type=click.Path(exists=True, dir_okay=False), default=None,
              help="A detector .pt: train a narrower one that makes its embedding (policies.detector_distill), "
                   "which the vision policies trained on it then fly.")
@click.option("--onto", "onto", type=click.Path(exists=True, dir_okay=False), default=None,
              help="With --distill-from: a trained detector .pt that keeps its weights and boxes and gains an "
                   "embedding branch, trained alone to make the --distill-from detector's embedding from its "
                   "feature maps (the boxes of one detector, the embedding the policies were trained on).")
@click.option("--init", "init", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Start from this detector's weights (same design and held-out split) instead of from scratch.")
@click.option("--progress/--no-progress", default=True, show_default=True)
def train_detector_cmd(data_dir: str, out_path: str, epochs: int | None, overrides: tuple[str, ...],
                       distill_from: str | None, onto: str | None, init: str | None, progress: bool) -> None:
    """Train the one-stage detector from scratch (reports mAP@0.5 per class on a held-out split), or
    with --distill-from a smaller one that reproduces a trained detector's embedding (with --onto:
    an embedding branch on another detector)."""
    from skydodge.skywire.config import load_config

    overrides = overrides + ((f"epochs={epochs}",) if epochs else ())
    if onto and not distill_from:
        raise click.BadParameter("needs --distill-from (the detector whose embedding the branch learns)",
                                 param_hint="--onto")
    if init and distill_from:
        raise click.BadParameter("not with --distill-from (a distilled detector starts from its source's "
                                 "layers or --onto's)", param_hint="--init")
    if distill_from:
        from skydodge.policies.detector_distill import DetectorDistillConfig, distill_detector

        res = distill_detector(data_dir, distill_from, out_path, load_config(DetectorDistillConfig, None, overrides),
                               progress=progress, onto_path=onto)
    else:
        from skydodge.policies.detector_train import DetectorTrainConfig, InitMismatch, train_detector

        try:
            res = train_detector(data_dir, out_path, load_config(DetectorTrainConfig, None, overrides),
                                 progress=progress, init_path=init)
        except InitMismatch as exc:
            raise click.BadParameter(str(exc), param_hint="--init") from exc
    _echo_json({k: v for k, v in res.items() if k != "history"})


def _train_history(kind: str, data: tuple[str, ...], out_path: str, epochs: int | None, init: str | None,
                   overrides: tuple[str, ...], progress: bool, arch: str | None = None,
                   teacher_path: str | None = None, init_encoder: str | None = None,
                   distill_from: str | None = None, source_data: tuple[str, ...] = ()) -> None:
    from skydodge.policies.students import StudentTrainConfig, train_history_model
    from skydodge.skywire.config import load_config

    extra = [f"kind={kind}"] + ([f"epochs={epochs}"] if epochs else []) + ([f"arch={arch}"] if arch else [])
    cfg = load_config(StudentTrainConfig, None, tuple(extra) + overrides)
    teacher, world = None, None
    if kind == "ddm" and (teacher_path or not distill_from):  # a distilled DDM flies its source's head
        from skydodge.policies.teacher import load_teacher

        teacher, blob = load_teacher(teacher_path or _zoo_file("teacher.pt"))
        world = blob.get("world")  # its head's action space
    try:
        res = train_history_model(list(data), out_path, cfg, init=init, progress=progress, teacher=teacher,
                                  init_encoder=init_encoder, distill_from=distill_from,
                                  source_data=list(source_data), world=world)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    _echo_json({k: v for k, v in res.items() if k != "history"})


_history_options = [
    click.option("--data", multiple=True, required=True, type=click.Path(exists=True, dir_okay=False),
                 help="Policy dataset(s) (.npz from `skydodge dataset policy`); repeat to combine."),
    click.option("--out", "out_path", type=click.Path(dir_okay=False), required=True, help="Output .pt."),
    click.option("--epochs", type=click.IntRange(min=1), default=None),
    click.option("--init", type=click.Path(exists=True, dir_okay=False), default=None, help="Fine-tune from here."),
    click.option("--init-encoder", type=click.Path(exists=True, dir_okay=False), default=None,
                 help="Start the encoder (not the head) from this student/DDM of the same architecture, "
                      "e.g. a student from the DDM."),
    click.option("--distill-from", type=click.Path(exists=True, dir_okay=False), default=None,
                 help="Learn this trained model's outputs instead of the teacher's labels (a smaller model, "
                      "`--set layers=N`, that flies as a proven one does); a DDM keeps its source's head."),
    click.option("--source-data", multiple=True, type=click.Path(exists=True, dir_okay=False),
                 help="With --distill-from, across detectors: the --data steps, in the same order, embedded by "
                      "the source's detector (`skydodge dataset reembed` of the same stored frames); the source "
                      "reads these, the new model the --data embedding."),
    click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Override a StudentTrainConfig field."),
    click.option("--progress/--no-progress", default=True, show_default=True),
]


def _apply(options, f):  # noqa: ANN001, ANN202
    for opt in reversed(options):
        f = opt(f)
    return f


@train.command("student")
@click.option("--arch", type=click.Choice(["tcn", "transformer"]), required=True)
@lambda f: _apply(_history_options, f)
def train_student_cmd(arch: str, data: tuple[str, ...], out_path: str, epochs: int | None, init: str | None,
                      init_encoder: str | None, distill_from: str | None, source_data: tuple[str, ...],
                      overrides: tuple[str, ...], progress: bool) -> None:
    """Vision student: k-step history of [state ⊕ embedding] -> action, MSE to the teacher."""
    _train_history(f"student-{arch}", data, out_path, epochs, init, overrides, progress, arch=arch,
                   init_encoder=init_encoder, distill_from=distill_from, source_data=source_data)


@train.command("ddm")
@click.option("--teacher", "teacher_path", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Teacher whose frozen head scores ẑ in action space and ships inside the DDM as the "
                   "DDMP's head (default: shipped zoo).")
@lambda f: _apply(_history_options, f)
def train_ddm_cmd(teacher_path: str | None, data: tuple[str, ...], out_path: str, epochs: int | None,
                  init: str | None, init_encoder: str | None, distill_from: str | None,
                  source_data: tuple[str, ...], overrides: tuple[str, ...], progress: bool) -> None:
    """Drone Dynamics Module: history -> the teacher's extrinsics z (DDMP = teacher head on it)."""
    _train_history("ddm", data, out_path, epochs, init, overrides, progress, teacher_path=teacher_path,
                   init_encoder=init_encoder, distill_from=distill_from, source_data=source_data)


@train.command("soup")
@click.argument("checkpoints", nargs=-1, required=True, type=click.Path(exists=True, dir_okay=False))
@click.option("--out", "out_path", type=click.Path(dir_okay=False), required=True, help="Output .pt.")
def train_soup_cmd(checkpoints: tuple[str, ...], out_path: str) -> None:
    """Average the weights of fine-tunes of one student/DDM (a uniform model soup); score it after."""
    from skydodge.policies.students import average_checkpoints

    try:
        _echo_json(average_checkpoints(list(checkpoints), out_path))
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None


@train.command("rehead")
@click.option("--ddm", "ddm_path", type=click.Path(exists=True, dir_okay=False), required=True,
              help="The DDM (its ddm.pt carries the head it was trained through).")
@click.option("--teacher", "teacher_path", type=click.Path(exists=True, dir_okay=False), required=True,
              help="A teacher trained with --set extrinsics_from=T on that head's teacher T (its z encoder, "
                   "frozen), e.g. a CTBR one: its head and action space replace the DDM's.")
@click.option("--out", "out_path", type=click.Path(dir_okay=False), required=True, help="Output .pt.")
def train_rehead_cmd(ddm_path: str, teacher_path: str, out_path: str) -> None:
    """Give a DDM another teacher's head (same z): e.g. the shipped DDM's DDMP flying collective thrust + rates."""
    from skydodge.policies.students import rehead_ddm

    try:
        _echo_json(rehead_ddm(ddm_path, teacher_path, out_path))
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None


@train.command("vision")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True)
@click.option("--teacher", "teacher_path", type=click.Path(exists=True, dir_okay=False), default=None)
@click.option("--config", "config_path", type=click.Path(exists=True, dir_okay=False), default=None,
              help="VisionConfig YAML/JSON file.")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Override a VisionConfig field.")
@click.option("--progress/--no-progress", default=True, show_default=True)
@_ray_options
def train_vision_cmd(out_dir: str, teacher_path: str | None, config_path: str | None, overrides: tuple[str, ...],
                     progress: bool, ray_address: str | None, task_timeout_s: float | None) -> None:
    """The whole vision pipeline: frames -> detector -> teacher data -> DDM/students -> DAgger (resumable)."""
    from skydodge.policies.vision import VisionConfig, train_vision
    from skydodge.skywire.config import load_config

    cfg = load_config(VisionConfig, config_path, overrides)
    _echo_json(train_vision(cfg, teacher_path or _zoo_file("teacher.pt"), out_dir, progress=progress,
                            pool=_collect_pool(cfg.workers, ray_address, task_timeout_s)))


@train.command("dagger")
@click.option("--ddm", "ddm_path", type=click.Path(exists=True, dir_okay=False), default=None,
              help="The DDM whose DDMP flies the first round.")
@click.option("--student", "student_path", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Or a student that flies (and is fine-tuned) instead.")
@click.option("--data", multiple=True, type=click.Path(exists=True, dir_okay=False),
              help="Existing policy datasets to train on as well; repeat to combine.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True)
@click.option("--teacher", "teacher_path", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Teacher that labels (default: shipped zoo).")
@click.option("--detector", "detector_path", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Detector for the embeddings (default: shipped zoo); it must be the one the model and "
              "the data were made with (checked before flying).")
@click.option("--config", "config_path", type=click.Path(exists=True, dir_okay=False), default=None,
              help="DaggerConfig YAML/JSON file.")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Override a DaggerConfig field, e.g. --set rounds=4 --set lr=5e-4.")
@click.option("--progress/--no-progress", default=True, show_default=True)
@_ray_options
def train_dagger_cmd(ddm_path: str | None, student_path: str | None, data: tuple[str, ...], out_dir: str,
                     teacher_path: str | None, detector_path: str | None, config_path: str | None,
                     overrides: tuple[str, ...], progress: bool, ray_address: str | None,
                     task_timeout_s: float | None) -> None:
    """More DAgger rounds from a DDM (or a student): it flies, the teacher labels, fine-tune on all data (resumable)."""
    from skydodge.policies.vision import DaggerConfig, dagger
    from skydodge.skywire.config import load_config

    if (ddm_path is None) == (student_path is None):
        raise click.UsageError("give the model that flies: --ddm or --student (one of them)")

    cfg = load_config(DaggerConfig, config_path, overrides)
    try:
        report = dagger(cfg, teacher_path or _zoo_file("teacher.pt"), detector_path or _zoo_file("detector.pt"),
                        ddm_path or student_path, list(data), out_dir, progress=progress,
                        pool=_collect_pool(cfg.workers, ray_address, task_timeout_s))
    except ValueError as exc:  # e.g. a model, data and detector of different embeddings
        raise click.UsageError(str(exc)) from None
    _echo_json(report)


@main.command("sweep")
@click.argument("file", type=click.Path(exists=True, dir_okay=False))
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True,
              help="Folder for sweep.json and Tune's trial folders.")
@click.option("--ray", "ray_address", default="auto", show_default=True, metavar="auto|local|ADDRESS",
              help="Where the trials run (docs/cluster.md): auto (a running cluster, else a local one), local, "
                   "or a cluster's address.")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Override a SweepConfig field.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of a table.")
def sweep_cmd(file: str, out_dir: str, ray_address: str, overrides: tuple[str, ...], as_json: bool) -> None:
    """A grid or random search over the teacher's training settings on Ray Tune, each trial scored by eval."""
    from skydodge.skywire.config import load_config
    from skydodge.tools.sweep import SweepConfig, format_sweep, run_sweep

    res = run_sweep(load_config(SweepConfig, file, overrides), out_dir, ray_address)
    if as_json:
        click.echo(json.dumps(res, default=str))
    else:
        click.echo(format_sweep(res))


@main.group()
def bench() -> None:
    """Benchmarks (each prints one JSON object with --json)."""


@bench.command("env")
@click.option("--seconds", default=3.0, show_default=True, help="Measuring time per configuration.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def bench_env_cmd(seconds: float, as_json: bool) -> None:
    """Simulator throughput: PyBullet env with/without camera and the batched VecEnv."""
    from skydodge.tools.bench import bench_env

    res = bench_env(seconds=seconds)
    _echo_result(res, as_json)


@bench.command("eval")
@click.option("--policy", "policy_name", type=click.Choice(POLICY_CHOICES), default="teacher", show_default=True)
@click.option("--layouts", default=4, show_default=True, help="Layouts flown by each side.")
@click.option("--seconds", default=30.0, show_default=True, help="Simulated seconds per layout.")
@click.option("--seed-base", default=1000, show_default=True, help="First layout seed.")
@click.option("--zoo", type=click.Path(file_okay=False), default=None, help="Weights folder (default: shipped zoo).")
@click.option("--ray/--no-ray", "with_ray", default=True, show_default=True,
              help="Also on a local Ray with 2 CPUs (the cluster extra): episodes/s, cost per task, a projection.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def bench_eval_cmd(policy_name: str, layouts: int, seconds: float, seed_base: int, zoo: str | None,
                   with_ray: bool, as_json: bool) -> None:
    """eval's episodes/s serially, with --workers 2 and on a local Ray, on the same layouts in one run."""
    from skydodge.tools.bench import bench_eval

    _echo_result(bench_eval(policy_name, layouts, seconds, seed_base, zoo=zoo, ray=with_ray), as_json)


@bench.command("train")
@click.option("--steps", type=click.IntRange(min=1), default=262_144, show_default=True,
              help="Env steps per learner (each rounds up to whole rollouts).")
@click.option("--phase", type=click.IntRange(1, 3), default=3, show_default=True, help="Curriculum phase to learn.")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Override a TrainConfig field for every run, e.g. --set n_envs=64.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def bench_train_cmd(steps: int, phase: int, overrides: tuple[str, ...], as_json: bool) -> None:
    """Training throughput: SB3's PPO vs the batched learner, env + learner steps/s, in one run."""
    from skydodge.policies.teacher import TrainConfig
    from skydodge.skywire.config import apply_overrides, load_config
    from skydodge.tools.bench import bench_train

    load_config(TrainConfig, None, overrides)  # a bad field fails here, in one line
    _echo_result(bench_train(steps=steps, phase=phase, overrides=apply_overrides({}, overrides)), as_json)


# --- SITL over MAVLink ------------------------------------------------------------------------------------

def _protocol_options(f):  # noqa: ANN001, ANN201 - click decorator: the evaluator's protocol
    f = click.option("--seed-base", default=0, show_default=True, help="First layout seed.")(f)
    f = click.option("--seconds", default=30.0, show_default=True, help="Simulated seconds per layout.")(f)
    f = click.option("--layouts", default=20, show_default=True, help="Number of fixed layout seeds.")(f)
    f = click.option("--projectiles/--no-projectiles", default=True, show_default=True)(f)
    return f


def _cpus(ctx: click.Context, param: click.Parameter, value: str | None) -> tuple[int, ...] | None:
    from skydodge.skywire.affinity import parse_cpus

    try:
        return None if value is None else parse_cpus(value)
    except ValueError as exc:
        raise click.BadParameter(str(exc)) from None


_CPUS_HELP = "Pin the process to these CPU cores (Linux; 1, 0,2 or 0-3) [default: the OS schedules it]."
_PIN_HELP = ("Pin the bridge and the companion to separate cores (the companion alone on the last allowed "
             "core) when at least two are allowed, as a companion computer gives its control loop a core of its own.")


@main.command("sitl")
@click.option("--seed", type=int, default=None, help="Serve this one seeded course (= --seed-base N --layouts 1).")
@_protocol_options
@click.option("--host", default="127.0.0.1", show_default=True, help="Listen address (loopback by default).")
@click.option("--port", type=int, default=None,
              help="MAVLink port (0: a free one) [default: TCP 4560; with --fc px4, UDP 14580].")
@click.option("--fc", type=click.Choice(["px4"]), default=None,
              help="Serve a flight controller instead of PX4's simulator protocol: px4 is a PX4-like autopilot "
                   "over MAVLink/UDP in real time (offboard API on --port, sending to --offboard-port; a ground "
                   "station on --gcs-port), the world with action ctbr and a ground start (docs/flight-controller.md).")
@click.option("--offboard-port", default=14540, show_default=True, help="--fc px4: where the offboard-API link "
              "sends (MAVSDK: udpin://0.0.0.0:14540).")
@click.option("--gcs-port", default=14550, show_default=True, help="--fc px4: where the ground-station link sends "
              "(0: no ground-station link).")
@click.option("--gcs-local-port", default=18570, show_default=True, help="--fc px4: the ground-station link's own "
              "UDP port (0: a free one).")
@click.option("--duration", "duration_s", type=click.FloatRange(min=0, min_open=True), default=None,
              help="--fc px4: stop after this many simulated seconds [default: run until SIGINT/SIGTERM].")
@click.option("--camera/--no-camera", default=False, show_default=True, help="Serve the camera stream.")
@click.option("--camera-port", default=5600, show_default=True, help="Camera stream TCP port (0: a free one).")
@click.option("--jpeg-quality", type=click.IntRange(1, 100), default=None, help="JPEG camera frames (default raw).")
@click.option("--realtime", is_flag=True, help="Pace to the wall clock instead of lockstep.")
@click.option("--companion-timeout", default=2.0, show_default=True, help="Companion silence (s) that ends the run.")
@click.option("--spin", "spin_s", default=0.001, show_default=True, type=click.FloatRange(0.0, 1.0),
              help="Lockstep: poll (busy) this many seconds for each answer before blocking on the socket "
                   "(0: block at once).")
@click.option("--connect-timeout", default=60.0, show_default=True, help="Wait this long for the companion (s).")
@click.option("--start", type=click.Choice(["air", "ground"]), default=None,
              help="Where each episode starts: air (hovering height, the task's start) or ground (landed, level "
                   "and still, as PX4 boots) [default: the world config's, air].")
@click.option("--freewheel/--no-freewheel", default=None,
              help="Until the first HIL_ACTUATOR_CONTROLS, send samples paced to the wall clock with the rotors "
                   "off instead of waiting, as PX4's simulators do [default: on for a ground start].")
@click.option("--reconnect", is_flag=True,
              help="A companion lost mid-run ends its episode as link_lost; listen again (--connect-timeout) and "
                   "fly the next episode with the companion that connects.")
@click.option("--cpus", default=None, callback=_cpus, metavar="LIST", help=_CPUS_HELP)
@click.option("--signing-key", default=None, help="MAVLink 2 signing key: 64 hex characters or a file.")
@click.option("--record", type=click.Path(dir_okay=False), default=None, help="Write onboard + chase video (.mp4).")
@click.option("--results-json", type=click.Path(dir_okay=False), default=None, help="Write per-episode results here.")
@click.option("--ready-file", type=click.Path(dir_okay=False), default=None,
              help="Write the listening ports here (JSON) once bound.")
@click.option("--progress-file", type=click.Path(dir_okay=False), default=None,
              help="Write the protocol's progress here (JSON) after every episode.")
@click.option("--json", "as_json", is_flag=True, help="Print the results as one JSON object.")
@_world_options
@click.pass_context
def sitl_cmd(ctx: click.Context, seed: int | None, projectiles: bool, layouts: int, seconds: float, seed_base: int,
             host: str, port: int | None, fc: str | None, offboard_port: int, gcs_port: int, gcs_local_port: int,
             duration_s: float | None,
             camera: bool, camera_port: int, jpeg_quality: int | None, realtime: bool, companion_timeout: float,
             spin_s: float, connect_timeout: float, start: str | None, freewheel: bool | None, reconnect: bool,
             cpus: tuple[int, ...] | None, signing_key: str | None,
             record: str | None, results_json: str | None, ready_file: str | None, progress_file: str | None,
             as_json: bool,
             config_path: str | None, overrides: tuple[str, ...]) -> None:
    """Lockstep SITL bridge: serve seeded courses over MAVLink 2 (PX4 simulator protocol) to a companion.

    With --fc px4: a PX4-like autopilot endpoint (offboard API over UDP) for MAVSDK, MAVROS or a ground station."""
    from skydodge.simbridge.bridge import BridgeConfig, serve
    from skydodge.simbridge.config import WorldConfig
    from skydodge.skywire.config import build_config, load_config

    if fc == "px4":
        _sitl_px4(ctx, seed=seed, projectiles=projectiles, host=host, port=14580 if port is None else port,
                  offboard_port=offboard_port, gcs_port=gcs_port, gcs_local_port=gcs_local_port,
                  duration_s=duration_s, camera=camera, camera_port=camera_port, jpeg_quality=jpeg_quality,
                  start=start, results_json=results_json, ready_file=ready_file, as_json=as_json,
                  config_path=config_path, overrides=overrides)
        return
    port = 4560 if port is None else port
    if seed is not None:
        seed_base, layouts = seed, 1
    world = load_config(WorldConfig, config_path, overrides + ((f"start={start}",) if start else ()))
    cfg = build_config(BridgeConfig, {
        "host": host, "port": port, "camera": camera, "camera_port": camera_port, "camera_jpeg_quality": jpeg_quality,
        "realtime": realtime, "companion_timeout_s": companion_timeout, "spin_s": spin_s,
        "connect_timeout_s": connect_timeout, "cpus": cpus,
        "layouts": layouts, "seconds": seconds, "seed_base": seed_base, "projectiles": projectiles,
        "signing_key": signing_key, "record": record, "progress_file": progress_file, "freewheel": freewheel,
        "reconnect": reconnect})

    def listening(ports: dict) -> None:
        if not as_json:
            cam = f", camera stream on {ports['host']}:{ports['camera_port']}" if camera else ""
            click.echo(f"listening on tcp:{ports['host']}:{ports['port']} (MAVLink 2){cam}; waiting for a companion "
                       f"(up to {connect_timeout:g} s)", err=True)

    try:
        code, res = serve(world, cfg, results_json=results_json, ready_file=ready_file, on_ready=listening)
    except (OSError, ValueError) as exc:  # a port in use, cores this process may not use
        raise click.UsageError(str(exc)) from None
    if as_json:
        _echo_json(res)
    else:
        from skydodge.simbridge.protocol import format_table
        from skydodge.tools.sitl import metrics_from_bridge

        st = res["stats"]
        if res["episodes"]:
            click.echo(format_table(metrics_from_bridge(res), "the companion's (over MAVLink)"))
        click.echo(f"wire              {len(res['episodes'])} episodes, {st['sim_s']:.1f} sim s in "
                   f"{st['wall_s']:.1f} s ({st['realtime_factor']:.1f}x real time)"
                   + (f"; error: {res['error']}" if res["error"] else ""))
    sys.exit(code)


_NOT_PX4 = ("layouts", "seconds", "seed_base", "realtime", "companion_timeout", "spin_s", "connect_timeout",
            "freewheel", "reconnect", "cpus", "signing_key", "record", "progress_file")


def _sitl_px4(ctx: click.Context, *, seed: int | None, projectiles: bool, host: str, port: int, offboard_port: int,
              gcs_port: int, gcs_local_port: int, duration_s: float | None, camera: bool, camera_port: int,
              jpeg_quality: int | None, start: str | None, results_json: str | None, ready_file: str | None,
              as_json: bool, config_path: str | None, overrides: tuple[str, ...]) -> None:
    """``sitl --fc px4``: the autopilot endpoint (skydodge.simbridge.px4_endpoint), until stopped."""
    import signal
    import threading

    from skydodge.simbridge.autopilot import AutopilotConfig
    from skydodge.simbridge.config import WorldConfig
    from skydodge.simbridge.px4_endpoint import serve_autopilot
    from skydodge.skywire.config import build_config, load_config

    given = [p.opts[0] for p in ctx.command.params if p.name in _NOT_PX4
             and ctx.get_parameter_source(p.name) == click.core.ParameterSource.COMMANDLINE]
    if given:
        raise click.UsageError(f"{', '.join(given)} do(es) not apply to --fc px4 (a real-time autopilot endpoint)")
    if start == "air":
        raise click.UsageError("--fc px4 boots landed and disarmed: --start air does not apply")
    world = load_config(WorldConfig, config_path, ("action=ctbr", "start=ground") + tuple(overrides))
    cfg = build_config(AutopilotConfig, {
        "host": host, "port": port, "offboard_port": offboard_port, "gcs_port": gcs_port,
        "gcs_local_port": gcs_local_port, "seed": seed or 0, "projectiles": projectiles, "camera": camera,
        "camera_port": camera_port, "camera_jpeg_quality": jpeg_quality, "duration_s": duration_s})
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())

    def listening(ports: dict) -> None:
        if not as_json:
            gcs = f", ground station udp:{ports['host']}:{ports['gcs_local_port']} -> :{ports['gcs_port']}" \
                if ports["gcs_port"] else ""
            cam = f", camera stream on {ports['host']}:{ports['camera_port']}" if camera else ""
            click.echo(f"PX4-like autopilot: offboard API udp:{ports['host']}:{ports['port']} -> "
                       f"{cfg.offboard_host}:{ports['offboard_port']}{gcs}{cam}; landed, disarmed, Hold "
                       f"(Ctrl-C stops)", err=True)

    try:
        code, res = serve_autopilot(world, cfg, results_json=results_json, ready_file=ready_file, on_ready=listening,
                                    stop=stop)
    except (OSError, ValueError) as exc:  # a port in use, a world it cannot fly
        raise click.UsageError(str(exc)) from None
    if as_json:
        _echo_json(res)
    else:
        st, ap = res["stats"], res["autopilot"]
        click.echo(f"autopilot         {st['sim_s']:.1f} sim s in {st['wall_s']:.1f} s ({st['realtime_factor']:.2f}x "
                   f"real time, {st['overruns']} overruns); mode {res['mode']}, "
                   f"{'armed' if res['armed'] else 'disarmed'}, {ap['setpoints']} setpoints, "
                   f"{sum(ap['setpoints_rejected'].values())} rejected, "
                   f"{len(ap['mode_changes'])} mode changes")
    sys.exit(code)


@main.command("companion")
@click.option("--connect", default=None, help="pymavlink connection string [default: tcp:127.0.0.1:4560].")
@click.option("--policy", "policy_name", default=None, help="Policy to fly [default: teacher].")
@click.option("--runtime", type=click.Choice(RUNTIMES), default=None, help="[default: onnx]")
@click.option("--zoo", type=click.Path(file_okay=False), default=None, help="Weights folder (default: shipped zoo).")
@click.option("--camera", default=None, help="sim:tcp:HOST:PORT, an OpenCV device index, a file or an RTSP URL.")
@click.option("--failsafe", type=click.Choice(["cut", "hover"]), default=None, help="Safe action [default: cut].")
@click.option("--cpus", default=None, callback=_cpus, metavar="LIST", help=_CPUS_HELP)
@click.option("--signing-key", default=None, help="MAVLink 2 signing key: 64 hex characters or a file.")
@click.option("--tlog", type=click.Path(dir_okay=False), default=None, help="Write a .tlog of the link.")
@click.option("--stats-json", type=click.Path(dir_okay=False), default=None, help="Write statistics here at exit.")
@click.option("--json", "as_json", is_flag=True, help="Print the statistics as one JSON object at exit.")
@click.option("--config", "config_path", type=click.Path(exists=True, dir_okay=False), default=None,
              help="CompanionConfig YAML/JSON file.")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Override a CompanionConfig field.")
@click.option("--fc", type=click.Choice(["px4"]), default=None,
              help="Fly a flight controller instead of the simulator protocol: px4 streams collective thrust + body "
                   "rates (SET_ATTITUDE_TARGET) in Offboard mode to a PX4 or `skydodge sitl --fc px4` "
                   "[--connect default: udpin:0.0.0.0:14540; --set takes OffboardConfig fields; --policy: hover "
                   "(scripted, the default) or a CTBR vision policy with --camera: it takes off with the hover to "
                   "the policies' start height and hands over; a rotor policy is refused].")
def companion_cmd(connect: str | None, policy_name: str | None, runtime: str | None, zoo: str | None,
                  camera: str | None, failsafe: str | None, cpus: tuple[int, ...] | None, signing_key: str | None,
                  tlog: str | None, stats_json: str | None, as_json: bool, config_path: str | None,
                  overrides: tuple[str, ...], fc: str | None) -> None:
    """Onboard companion: decode the link, run the policy at the control rate, command the rotors.

    With --fc px4: a companion of a real flight controller, flying CTBR setpoints in Offboard mode: the scripted
    hover, or a CTBR vision policy (--policy ddmp --zoo ZOO --camera sim:tcp:HOST:PORT) from the camera and the
    autopilot's estimate (docs/flight-controller.md)."""
    from skydodge.companion.app import run_companion
    from skydodge.companion.config import CompanionConfig
    from skydodge.skywire.config import build_config, read_mapping

    data = read_mapping(config_path) if config_path else {}
    if fc == "px4":
        from skydodge.companion.offboard import OffboardConfig, run_offboard
        from skydodge.skywire.config import apply_overrides

        unused = [n for n, v in (("--failsafe", failsafe), ("--cpus", cpus), ("--signing-key", signing_key),
                                 ("--tlog", tlog)) if v is not None]
        if unused:
            raise click.UsageError(f"{', '.join(unused)} do(es) not apply to --fc px4 (the autopilot's failsafe "
                                   "takes over when the companion stops streaming)")
        vision_only = [n for n, v in (("--runtime", runtime), ("--zoo", zoo), ("--camera", camera)) if v is not None]
        if policy_name in (None, "hover") and vision_only:
            raise click.UsageError(f"{', '.join(vision_only)} do(es) not apply to the scripted hover (they are a "
                                   "vision policy's: --policy ddmp --zoo ZOO --camera sim:tcp:HOST:PORT)")
        given = {"connect": connect, "stats_json": stats_json, "policy": policy_name, "runtime": runtime, "zoo": zoo,
                 "camera": camera}
        data.update({k: v for k, v in given.items() if v is not None})
        code, stats = run_offboard(build_config(OffboardConfig, apply_overrides(data, overrides)))
        if as_json:
            _echo_json(stats)
        else:
            ticks = f", {stats['policy_ticks']} policy ticks" if stats["policy"] != "hover" else ""
            click.echo(f"companion --fc px4: {stats['exit_reason']} ({stats['setpoints_sent']} setpoints{ticks}, "
                       f"{stats['flight_s']:.1f} s of flight, up to {stats['max_height_m']:.2f} m)", err=True)
        sys.exit(code)
    given = {"connect": connect, "policy": policy_name, "runtime": runtime, "zoo": zoo, "camera": camera,
             "failsafe": failsafe, "cpus": cpus, "signing_key": signing_key, "tlog": tlog, "stats_json": stats_json}
    data.update({k: v for k, v in given.items() if v is not None})
    from skydodge.skywire.config import apply_overrides

    cfg = build_config(CompanionConfig, apply_overrides(data, overrides))
    code, stats = run_companion(cfg)
    if as_json:
        _echo_json(stats)
    sys.exit(code)


@main.command("fly")
@click.option("--policy", "policy_name", type=click.Choice(POLICIES), default="teacher", show_default=True,
              help="Policy the companion flies (a vision policy flies on the camera stream).")
@click.option("--runtime", type=click.Choice(RUNTIMES), default="onnx", show_default=True)
@click.option("--zoo", type=click.Path(file_okay=False), default=None, help="Weights folder (default: shipped zoo).")
@_protocol_options
@click.option("--camera/--no-camera", default=None,
              help="Stream the camera to the companion [default: on for a vision policy, off for the teacher].")
@click.option("--record", type=click.Path(dir_okay=False), default=None,
              help="Write an mp4 of the onboard camera beside a chase view.")
@click.option("--port", default=0, show_default=True, help="MAVLink TCP port (0: a free one).")
@click.option("--signing-key", default=None, help="Sign the link (MAVLink 2): 64 hex characters or a file.")
@click.option("--tlog", type=click.Path(dir_okay=False), default=None, help="The companion writes a .tlog here.")
@click.option("--spin", "spin_s", default=0.001, show_default=True, type=click.FloatRange(0.0, 1.0),
              help="Both processes poll (busy) this many seconds for the other's message before blocking: "
                   "a shorter lockstep round trip for two cores kept awake; 0 blocks at once.")
@click.option("--pin/--no-pin", default=False, show_default=True, help=_PIN_HELP)
@click.option("--fc", type=click.Choice(["px4"]), default=None,
              help="Fly a flight controller instead: per layout, `sitl --fc px4 --seed SEED` (the PX4-like autopilot, "
                   "real time) and `companion --fc px4` (heartbeat, setpoints, arm, Offboard, take-off to the "
                   "policies' start height, handover) fly a CTBR vision policy (--policy ddmp --zoo "
                   "policies/zoo/ctbr); a layout scores its first episode: handover to the first crash, the last "
                   "gate or min(--seconds, episode_s) (docs/flight-controller.md).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of a table.")
@_world_options
@click.pass_context
def fly_cmd(ctx: click.Context, policy_name: str, runtime: str, zoo: str | None, projectiles: bool, layouts: int,
            seconds: float, seed_base: int, camera: bool | None, record: str | None, port: int,
            signing_key: str | None,
            tlog: str | None, spin_s: float, pin: bool, fc: str | None, as_json: bool, config_path: str | None,
            overrides: tuple[str, ...]) -> None:
    """Fly seeded courses over the wire: `sitl` and `companion` as two processes, the `eval` metrics.

    With --fc px4: a CTBR vision policy through the PX4-like autopilot endpoint, one layout at a time."""
    from skydodge.policies.evaluate import EvalConfig, format_table
    from skydodge.skywire.config import build_config
    from skydodge.tools.sitl import SitlError, fly

    if camera is False and policy_name in VISION_POLICIES:
        raise click.UsageError(f"--no-camera: {policy_name} flies on the camera (camera + IMU); drop --no-camera")
    cfg = build_config(EvalConfig, {"layouts": layouts, "seconds": seconds, "seed_base": seed_base,
                                    "projectiles": projectiles})
    if fc == "px4":
        _fly_px4(ctx, policy_name, runtime, zoo, cfg, as_json, config_path, overrides)
        return
    try:
        res = fly(policy_name, runtime, cfg, zoo=zoo, config_path=config_path, overrides=overrides,
                  camera=bool(camera), record=record, signing_key=signing_key, port=port, tlog=tlog, spin_s=spin_s,
                  pin=pin, verbose=ctx.find_root().params.get("verbose", 0), progress=not as_json)
    except SitlError as exc:
        click.echo(f"fly failed: {exc}", err=True)
        sys.exit(1)
    except ValueError as exc:  # an output that cannot be written, a bad signing key
        raise click.UsageError(str(exc)) from None
    if as_json:
        _echo_json(res)
    else:
        click.echo(format_table(res, f"{policy_name} ({runtime}, over MAVLink)"))
        w = res["wire"]["bridge"]
        click.echo(f"wire              {w['steps']} physics steps, {w['realtime_factor']:.1f}x real time")
        if record:
            click.echo(f"video written to {record}")


_NOT_FLY_PX4 = ("camera", "record", "port", "signing_key", "tlog", "spin_s", "pin")


def _fly_px4(ctx: click.Context, policy_name: str, runtime: str, zoo: str | None, cfg: object, as_json: bool,
             config_path: str | None, overrides: tuple[str, ...]) -> None:
    """``fly --fc px4``: skydodge.tools.fly_px4."""
    from skydodge.policies.evaluate import format_table
    from skydodge.tools.fly_px4 import fly_px4
    from skydodge.tools.sitl import SitlError

    given = [p.opts[0] for p in ctx.command.params if p.name in _NOT_FLY_PX4
             and ctx.get_parameter_source(p.name) == click.core.ParameterSource.COMMANDLINE]
    if given:
        raise click.UsageError(f"{', '.join(given)} do(es) not apply to --fc px4 (the companion always flies on the "
                               "camera stream, over UDP on loopback)")
    if ctx.get_parameter_source("policy_name") != click.core.ParameterSource.COMMANDLINE:
        raise click.UsageError("--fc px4 needs --policy: a CTBR vision policy (ddmp, student-tcn, "
                               "student-transformer; the teacher reads the simulator's privileged vector)")
    try:
        res = fly_px4(policy_name, runtime, cfg, zoo=zoo, config_path=config_path, overrides=overrides,
                      verbose=ctx.find_root().params.get("verbose", 0), progress=not as_json)
    except SitlError as exc:
        click.echo(f"fly --fc px4 failed: {exc}", err=True)
        sys.exit(1)
    except (ValueError, FileNotFoundError) as exc:  # a rotor or privileged policy, a missing model, a bad world
        raise click.UsageError(str(exc)) from None
    if as_json:
        _echo_json(res)
        return
    click.echo(format_table(res, f"{policy_name} ({runtime}, companion --fc px4 through the autopilot endpoint)"))
    rt = [w["endpoint"]["realtime_factor"] for w in res["wire"]["layouts"]]
    hz = [w["companion"]["policy_hz"] for w in res["wire"]["layouts"] if w["companion"]["policy_hz"]]
    click.echo(f"scoring           {res['scoring']}")
    click.echo(f"wire              {len(rt)} layouts in {res['wire']['wall_s']:.0f} s; endpoint {min(rt):.2f}-"
               f"{max(rt):.2f}x real time, policy at {sum(hz) / len(hz) if hz else float('nan'):.1f} Hz")


@main.command("replay")
@click.argument("log_path", metavar="LOG", type=click.Path(exists=True, dir_okay=False))
@click.option("--policy", "policy_name", type=click.Choice(["teacher"]), default=None,
              help="Recompute every tick with this policy and compare (a .tlog holds no camera frames, so only "
                   "the teacher can be recomputed).")
@click.option("--runtime", type=click.Choice(RUNTIMES), default="onnx", show_default=True)
@click.option("--zoo", type=click.Path(file_okay=False), default=None, help="Weights folder (default: shipped zoo).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def replay_cmd(log_path: str, policy_name: str | None, runtime: str, zoo: str | None, as_json: bool) -> None:
    """Feed a recorded .tlog back through the companion's decode path and report what it decoded."""
    from pathlib import Path

    from skydodge.companion.app import replay
    from skydodge.companion.config import CompanionConfig

    policy = None
    cfg = CompanionConfig(runtime=runtime)
    if policy_name:
        from skydodge.companion.runtime import make_policy

        policy = make_policy(policy_name, runtime, Path(zoo) if zoo else None)
        cfg = CompanionConfig(policy=policy_name, runtime=runtime)
    try:
        rep = replay(log_path, cfg, policy)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    if as_json:
        _echo_json(rep)
    else:
        for k, v in rep.items():
            click.echo(f"{k:22s} {v}")
    if not rep["messages"]:
        click.echo(f"Error: no MAVLink message decoded from {log_path}", err=True)
        sys.exit(1)


@main.command("export")
@click.option("--policy", "policy_name", default="teacher", show_default=True, help="Policy whose networks to export.")
@click.option("--zoo", type=click.Path(file_okay=False), default=None,
              help="Folder holding the .pt checkpoints (default: shipped zoo).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True, help="Where to write ONNX + cards.")
@click.option("--tol", default=1e-5, show_default=True, help="Max abs torch vs onnxruntime difference allowed.")
@click.option("--json", "as_json", is_flag=True, help="Print the cards as one JSON object.")
def export_cmd(policy_name: str, zoo: str | None, out_dir: str, tol: float, as_json: bool) -> None:
    """Export a policy's networks to ONNX (fixed I/O names, pinned opset), with parity check and card.

    A vision policy's networks are also exported as one graph, <policy>-pipeline.onnx (detector,
    history and policy: one onnxruntime call per control tick), which its onnx runtimes fly."""
    from skydodge.companion.runtime import default_zoo
    from skydodge.policies.export import ExportError, export_policy

    try:
        cards = export_policy(policy_name, zoo or default_zoo(), out_dir, tol)
    except (ExportError, ValueError, FileNotFoundError) as exc:
        raise click.ClickException(str(exc)) from None
    if as_json:
        _echo_json({c["name"]: c for c in cards})
    else:
        for c in cards:
            against = c["parity"].get("against", "torch")
            click.echo(f"{c['name']:14s} -> {out_dir}/{c['file']}  opset {c['opset']}  "
                       f"max abs diff {c['parity']['max_abs_diff']:.2e} (vs {against})")


@bench.command("detector")
@click.option("--data", "data_dir", type=click.Path(exists=True, file_okay=False), required=True,
              help="Frames from `skydodge dataset detector`.")
@click.option("--zoo", type=click.Path(file_okay=False), default=None, help="Weights folder (default: shipped zoo).")
@click.option("--all-frames", is_flag=True,
              help="Score every frame, not the held-out split of training (frames rendered with another seed).")
@click.option("--latency-calls", "n", type=click.IntRange(min=1), default=300, show_default=True,
              help="Timed calls per latency measurement (after 20 warm-up calls).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def bench_detector_cmd(data_dir: str, zoo: str | None, all_frames: bool, n: int, as_json: bool) -> None:
    """Detector: mAP@0.5 per class on labelled frames, and CPU latency at the camera resolution."""
    from skydodge.tools.bench import bench_detector

    res = bench_detector(data_dir, zoo=zoo, all_frames=all_frames, n=n)
    _echo_result(res, as_json)


@bench.command("render")
@click.option("--frames", "n", type=click.IntRange(min=1), default=200, show_default=True,
              help="Scenes rendered by each renderer.")
@click.option("--seed", default=0, show_default=True, help="Seed of the scenes.")
@click.option("--threads", type=click.IntRange(min=1), default=1, show_default=True,
              help="Threads of the batched renderer (more pay off on idle cores only).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def bench_render_cmd(n: int, seed: int, threads: int, as_json: bool) -> None:
    """Camera rendering: TinyRenderer vs the batched renderer, frames/s and agreement on the same scenes."""
    from skydodge.tools.bench import bench_render

    _echo_result(bench_render(n=n, seed=seed, threads=threads), as_json)


def _factor(ctx: click.Context, param: click.Parameter, value: tuple[str, ...]) -> dict[str, tuple[float, ...]]:
    out = {}
    for item in value:
        name, _, raw = item.partition("=")
        try:
            out[name] = tuple(float(v) for v in raw.split(",") if v.strip())
        except ValueError:
            raise click.BadParameter(f"{item!r}: expected NAME=V1,V2,… with numbers") from None
        if not out[name]:
            raise click.BadParameter(f"{item!r}: no values")
    return out


@bench.command("robustness")
@click.option("--policy", "policies", type=click.Choice(POLICY_CHOICES), multiple=True, required=True,
              help="A policy to sweep (repeat the option for several, side by side).")
@click.option("--runtime", type=click.Choice(RUNTIMES), default="onnx", show_default=True)
@click.option("--zoo", type=click.Path(file_okay=False), default=None, help="Weights folder (default: shipped zoo).")
@click.option("--around", type=click.Choice(["ideal", "real"]), default="real", show_default=True,
              help="The profile every point starts from; the factors move one at a time.")
@click.option("--factor", "factors", multiple=True, callback=_factor, metavar="NAME=V1,V2,…",
              help="Sweep only these factors at these values (latency_ms, noise_scale, motor_tau_scale, "
                   "spread_scale, mass_offset_pct, camera_latency_ms; scales are ×the real profile's value; "
                   "noise_scale scales the IMU's noise, bias and bias walk and the state estimate's velocity and "
                   "attitude noise and bias, not its delay or the camera) [default: the issue's grid of all].")
@click.option("--layouts", default=4, show_default=True, help="Layouts per point.")
@click.option("--seconds", default=30.0, show_default=True, help="Simulated seconds per layout.")
@click.option("--seed-base", default=1000, show_default=True, help="First layout seed (not the results table's).")
@click.option("--projectiles/--no-projectiles", default=True, show_default=True)
@_pool_options
@click.option("--plot", "plot_path", type=click.Path(dir_okay=False), default=None, help="Write the curves here (PNG).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def bench_robustness_cmd(policies: tuple[str, ...], runtime: str, zoo: str | None, around: str,
                         factors: dict[str, tuple[float, ...]], layouts: int, seconds: float, seed_base: int,
                         projectiles: bool, pool, plot_path: str | None, as_json: bool) -> None:  # noqa: ANN001
    """Gates passed as one factor at a time moves around a profile (latency, noise, motor lag, spread, mass,
    camera latency)."""
    from skydodge.tools.robustness import plot, sweep

    try:
        res = sweep(list(policies), runtime, zoo, around, factors or None, layouts, seconds, seed_base, projectiles,
                    progress=not as_json, pool=pool)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    if plot_path is not None:
        res["plot"] = str(plot(res, plot_path))
    if as_json:
        _echo_json(res)
        return
    for name, per_policy in res["factors"].items():
        for policy, points in per_policy.items():
            row = "  ".join(f"{p['value']:g}: {p['gates_passed_mean']:.2f}" for p in points)
            click.echo(f"{name:16s} {policy:20s} {row}")


@bench.command("sitl")
@click.option("--seconds", default=30.0, show_default=True,
              help="Simulated seconds per measured flight (30 s: 720 control ticks for the p99).")
@click.option("--zoo", type=click.Path(file_okay=False), default=None,
              help="Weights folder (default: shipped zoo; a random teacher when it has none).")
@click.option("--pin/--no-pin", default=False, show_default=True, help=_PIN_HELP)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def bench_sitl_cmd(seconds: float, zoo: str | None, pin: bool, as_json: bool) -> None:
    """SITL over MAVLink: lockstep real-time factor, companion tick latency and memory per runtime."""
    from skydodge.tools.sitl import bench_sitl

    res = bench_sitl(seconds=seconds, zoo=zoo, pin=pin)
    _echo_result(res, as_json)

def _add_verbose_option(group: click.Group) -> None:
    """Every subcommand takes ``-v`` too (counted with the one before it)."""
    for cmd in group.commands.values():
        if not any(p.name == "verbose" for p in cmd.params):
            cmd.params.append(click.Option(["-v", "--verbose"], count=True, expose_value=False, callback=_verbosity,
                                           help="More log output (-v info, -vv debug)."))
        if isinstance(cmd, click.Group):
            _add_verbose_option(cmd)


_add_verbose_option(main)


if __name__ == "__main__":
    main()
