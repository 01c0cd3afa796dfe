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
    from tools.flights import fly_scripted

    result, path = fly_scripted(seed=seed, gui=gui, projectiles=projectiles, out=out, config_path=config_path,
                                overrides=overrides)
    click.echo(f"seed {seed}: {result.gates_passed} gates passed in {result.duration_s:.2f} s, "
               f"crash: {result.crash_cause}, projectiles fired {result.projectiles_fired}, "
               f"avoided {result.projectiles_avoided}")
    click.echo(f"plot written to {path}")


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
