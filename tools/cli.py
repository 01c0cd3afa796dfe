"""The `skydodge` command line. Commands are thin: parse options, call a library function, print."""

from __future__ import annotations

import json
import logging
import sys

import click


def _echo_json(data: dict) -> None:
    click.echo(json.dumps(data, indent=None, sort_keys=False))


class _Group(click.Group):
    """Turns expected errors (bad config, bad input) into a clean message and exit code 2."""

    def invoke(self, ctx: click.Context):  # noqa: ANN201
        from skywire.config import ConfigError

        try:
            return super().invoke(ctx)
        except (ConfigError, FileNotFoundError) as exc:
            raise click.UsageError(str(exc)) from None


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("-v", "--verbose", count=True, help="More log output (-v info, -vv debug).")
def main(verbose: int) -> None:
    """skydodge: fly a quadrotor through gates while dodging projectiles, from a camera and an IMU."""
    level = logging.WARNING - 10 * min(verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)


@main.command()
@click.option("--seed", default=0, show_default=True, help="Course (layout) seed.")
@click.option("--gui/--no-gui", default=False, show_default=True, help="Open PyBullet's window.")
@click.option("--projectiles/--no-projectiles", default=True, show_default=True)
@click.option("--out", type=click.Path(dir_okay=False), default="run.png", show_default=True,
              help="Where to write the top-down + side-view plot.")
@click.option("--config", "config_path", type=click.Path(exists=True, dir_okay=False), default=None,
              help="WorldConfig YAML/JSON file.")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Override a WorldConfig field.")
def sim(seed: int, gui: bool, projectiles: bool, out: str, config_path: str | None, overrides: tuple[str, ...]) -> None:
    """Fly one course with the scripted controller (aims at gates, ignores projectiles) and plot it."""
    from tools.flights import fly_scripted  # noqa: I001

    result, path = fly_scripted(seed=seed, gui=gui, projectiles=projectiles, out=out, config_path=config_path,
                                overrides=overrides)
    click.echo(f"seed {seed}: {result.gates_passed} gates passed in {result.duration_s:.2f} s, "
               f"crash: {result.crash_cause}, projectiles fired {result.projectiles_fired}, "
               f"avoided {result.projectiles_avoided}")
    click.echo(f"plot written to {path}")


POLICY_CHOICES = ["teacher", "scripted"]


def _world_options(f):  # noqa: ANN001, ANN201 - click decorator
    f = click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
                     help="Override a WorldConfig field, e.g. --set ctrl_hz=48.")(f)
    f = click.option("--config", "config_path", type=click.Path(exists=True, dir_okay=False), default=None,
                     help="WorldConfig YAML/JSON file.")(f)
    return f


@main.command("eval")
@click.option("--policy", "policy_name", type=click.Choice(POLICY_CHOICES), default="teacher", show_default=True)
@click.option("--runtime", type=click.Choice(["torch", "onnx"]), default="torch", show_default=True)
@click.option("--zoo", type=click.Path(file_okay=False), default=None, help="Weights folder (default: shipped zoo).")
@click.option("--projectiles/--no-projectiles", default=True, show_default=True)
@click.option("--layouts", default=20, show_default=True, help="Number of fixed layout seeds.")
@click.option("--seconds", default=30.0, show_default=True, help="Simulated seconds per layout.")
@click.option("--seed-base", default=0, show_default=True, help="First layout seed.")
@click.option("--plot", "plot_dir", type=click.Path(file_okay=False), default=None,
              help="Write a trajectory plot per layout into this folder.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of a table.")
@_world_options
def eval_cmd(policy_name: str, runtime: str, zoo: str | None, projectiles: bool, layouts: int, seconds: float,
             seed_base: int, plot_dir: str | None, as_json: bool, config_path: str | None,
             overrides: tuple[str, ...]) -> None:
    """Score a policy with the paper's protocol (layouts x seconds on the PyBullet engine)."""
    from policies.evaluate import EvalConfig, evaluate, format_table
    from simbridge.config import WorldConfig
    from skywire.config import build_config, load_config
    from tools.policies import build_policy

    world = load_config(WorldConfig, config_path, overrides)
    cfg = build_config(EvalConfig, {"layouts": layouts, "seconds": seconds, "seed_base": seed_base,
                                    "projectiles": projectiles})
    policy = build_policy(policy_name, runtime, zoo, world)
    res = evaluate(policy, world, cfg, plot_dir=plot_dir, progress=not as_json)
    res["policy"], res["runtime"] = policy_name, runtime
    if as_json:
        _echo_json({k: v for k, v in res.items() if k != "per_layout"} | {"per_layout": res["per_layout"]})
    else:
        click.echo(format_table(res, f"{policy_name} ({runtime})"))


@main.group()
def train() -> None:
    """Training: the teacher's PPO curriculum (and, later, the vision models)."""


@train.command("teacher")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True, help="Output folder.")
@click.option("--phase", type=click.IntRange(1, 3), default=None,
              help="Train only this phase (from OUT/phase{N-1}.zip when present). Default: all three.")
@click.option("--steps", type=click.IntRange(min=1), default=None, help="Env steps per phase (overrides config).")
@click.option("--seed", type=int, default=None, help="Training seed.")
@click.option("--config", "config_path", type=click.Path(exists=True, dir_okay=False), default=None,
              help="TrainConfig YAML/JSON file.")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Override a TrainConfig field.")
@click.option("--progress/--no-progress", default=True, show_default=True)
def train_teacher_cmd(out_dir: str, phase: int | None, steps: int | None, seed: int | None,
                      config_path: str | None, overrides: tuple[str, ...], progress: bool) -> None:
    """PPO teacher with the 3-phase curriculum (hover, navigate, evade + navigate)."""
    from policies.teacher import TrainConfig, train_teacher
    from skywire.config import load_config

    extra = (f"seed={seed}",) if seed is not None else ()
    cfg = load_config(TrainConfig, config_path, overrides + extra)
    phases = (phase,) if phase else (1, 2, 3)
    summary = train_teacher(cfg, out_dir, phases=phases, steps=steps, progress=progress)
    click.echo(json.dumps(summary, indent=2))


@main.group()
def bench() -> None:
    """Benchmarks (each prints one JSON object with --json)."""


@bench.command("env")
@click.option("--seconds", default=3.0, show_default=True, help="Measuring time per configuration.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def bench_env_cmd(seconds: float, as_json: bool) -> None:
    """Simulator throughput: PyBullet env with/without camera and the batched VecEnv."""
    from tools.bench import bench_env

    res = bench_env(seconds=seconds)
    if as_json:
        _echo_json(res)
    else:
        for k, v in res.items():
            click.echo(f"{k:32s} {v}")


if __name__ == "__main__":
    main()
