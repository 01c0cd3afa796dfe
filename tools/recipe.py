"""Recipes: a shipped training chain as data (``recipes/*.yaml``), run step by step.

A recipe is an ordered list of named steps. Each step is one ``skydodge`` command (an argv list
or a string), the files it ``makes``, and the zoo files it ``ships`` (``{zoo file: made file}``,
copied into the zoo once the step has run; a made file inside the zoo ships as it is). A step may
also fold JSON reports it makes into a model's record (``reports: {model: {label: file}}``): the
card's training reports (:mod:`skydodge.policies.cards`). Shipping a model's weights names the step in that
model's record (``made_by``).

Inside a command, ``@name`` stands for the argv of the preset ``name`` (``presets:``, which may
use other presets), and ``{runs}`` / ``{zoo}`` for the recipe's folders (``paths:``). A budget
(``budgets: {tiny: {paths: …, args: {"train detector": [--epochs, "1"]}}}``) points the folders
elsewhere and appends its args to every step whose command starts with the given words (a later
option wins), so that the whole chain can be tried in minutes without touching the shipped zoo.

:func:`run_recipe` is resumable: a step whose outputs all exist is skipped (once a step has run,
every later step runs too, since it may read what that step remade); ``from_step`` runs a step
and every one after it, ``only`` one step alone. Each step's wall time is kept in
``{runs}/<recipe>/recipe_log.json``.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shlex
import shutil
import subprocess
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError
from skydodge.skywire.config import ConfigError, read_mapping
from skydodge.tools import cli_argv

log = logging.getLogger(__name__)

STEP_NAME = r"^[a-z0-9][a-z0-9-]*$"
_PLACEHOLDER = re.compile(r"\{(\w+)\}")


class RecipeError(ValueError):
    """A recipe that cannot be read or run; the message is one line."""


# ------------------------------------------------------------------------------------- the file's schema

class _StepSpec(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = Field(pattern=STEP_NAME)
    about: str = ""
    run: list[str] | str
    makes: list[str] = []
    stdout: str | None = Field(None, description="write the command's stdout to this file (made once it succeeds)")
    ships: dict[str, str] = {}
    reports: dict[str, dict[str, str]] = {}


class _BudgetSpec(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    about: str = ""
    paths: dict[str, str] = {}
    args: dict[str, list[str]] = {}


class _RecipeSpec(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str | None = None
    about: str = ""
    paths: dict[str, str] = {"runs": "runs", "zoo": "policies/zoo"}
    requires: dict[str, str] = Field({}, description="file -> what makes it (another recipe)")
    presets: dict[str, list[str]] = {}
    budgets: dict[str, _BudgetSpec] = {}
    steps: list[_StepSpec] = Field(min_length=1)


# ------------------------------------------------------------------------------------ the loaded recipe

@dataclass(frozen=True)
class Step:
    """One step with presets, budget args and folders filled in."""

    name: str
    argv: tuple[str, ...]
    makes: tuple[str, ...]
    stdout: str | None = None
    ships: Mapping[str, str] = field(default_factory=dict)
    reports: Mapping[str, Mapping[str, str]] = field(default_factory=dict)
    about: str = ""

    @property
    def command(self) -> str:
        return shlex.join(self.argv)


@dataclass(frozen=True)
class Recipe:
    name: str
    path: Path
    runs: Path
    zoo: Path
    requires: Mapping[str, str]
    steps: tuple[Step, ...]
    budget: str | None = None

    @property
    def log_path(self) -> Path:
        return self.runs / self.name / "recipe_log.json"

    def step(self, name: str) -> int:
        """The index of step ``name``."""
        for i, s in enumerate(self.steps):
            if s.name == name:
                return i
        raise RecipeError(f"{self.path}: no step named {name!r} (steps: {', '.join(s.name for s in self.steps)})")


def _one_line(exc: ValidationError) -> str:
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
    more = f" (and {exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
    return f"{loc}: {err['msg']}{more}"


def _read_spec(path: Path) -> _RecipeSpec:
    if not path.is_file():
        raise RecipeError(f"recipe file not found: {path}")
    try:
        data = read_mapping(path)
    except ConfigError as exc:
        raise RecipeError(str(exc)) from None
    try:
        return _RecipeSpec.model_validate(data)
    except ValidationError as exc:
        raise RecipeError(f"{path}: {_one_line(exc)}") from None


def _expand(argv: list[str], presets: Mapping[str, list[str]], where: str, seen: tuple[str, ...] = ()) -> list[str]:
    out: list[str] = []
    for arg in argv:
        if not arg.startswith("@"):
            out.append(arg)
            continue
        name = arg[1:]
        if name not in presets:
            raise RecipeError(f"{where}: unknown preset {arg} (presets: {', '.join(presets) or 'none'})")
        if name in seen:
            raise RecipeError(f"{where}: preset {arg} uses itself")
        out += _expand(presets[name], presets, where, seen + (name,))
    return out


def load_recipe(path: str | Path, budget: str | None = None) -> Recipe:
    """Read and check a recipe file; ``budget`` names one of its budgets (e.g. ``tiny``)."""
    path = Path(path)
    spec = _read_spec(path)
    paths, extra = dict(spec.paths), {}
    if budget is not None:
        if budget not in spec.budgets:
            raise RecipeError(f"{path}: no budget named {budget!r} (budgets: {', '.join(spec.budgets) or 'none'})")
        paths |= spec.budgets[budget].paths
        extra = spec.budgets[budget].args
    for key in ("runs", "zoo"):
        if key not in paths:
            raise RecipeError(f"{path}: paths.{key} is missing")

    def fill(text: str, where: str) -> str:
        for key in _PLACEHOLDER.findall(text):
            if key not in paths:
                raise RecipeError(f"{where}: unknown folder {{{key}}} in {text!r} (folders: {', '.join(paths)})")
        return _PLACEHOLDER.sub(lambda m: paths[m.group(1)], text)

    steps, names = [], set()
    for s in spec.steps:
        where = f"{path}: step {s.name}"
        if s.name in names:
            raise RecipeError(f"{where}: a second step of that name")
        names.add(s.name)
        argv = _expand(shlex.split(s.run) if isinstance(s.run, str) else list(s.run), spec.presets, where)
        if not argv or argv[0] != "skydodge":
            raise RecipeError(f"{where}: a step runs one skydodge command, not {argv[:1]}")
        for words, args in extra.items():
            if argv[1:1 + len(words.split())] == words.split():
                argv += args
        argv = [fill(a, where) for a in argv]
        stdout = fill(s.stdout, where) if s.stdout else None
        makes = [fill(m, where) for m in s.makes] + ([stdout] if stdout else [])
        if not makes:
            raise RecipeError(f"{where}: makes nothing (list the files it writes under 'makes')")
        ships = {name: fill(src, where) for name, src in s.ships.items()}
        reports = {model: {label: fill(f, where) for label, f in rep.items()} for model, rep in s.reports.items()}
        for src in list(ships.values()) + [f for rep in reports.values() for f in rep.values()]:
            if src not in makes:
                raise RecipeError(f"{where}: ships or reports {src}, which it does not make")
        steps.append(Step(s.name, tuple(argv), tuple(makes), stdout, ships, reports, s.about.strip()))
    requires = {fill(f, f"{path}: requires"): what for f, what in spec.requires.items()}
    return Recipe(spec.name or path.stem, path, Path(paths["runs"]), Path(paths["zoo"]), requires, tuple(steps),
                  budget)


# ------------------------------------------------------------------------------------------- running

def shipped(step: Step, zoo: Path) -> list[str]:
    """The zoo files a step ships: its copies and what it writes straight into the zoo."""
    inside = [Path(m).name for m in step.makes if os.path.normpath(Path(m).parent) == os.path.normpath(zoo)]
    return sorted(set(step.ships) | set(inside))


def _argv(step: Step) -> list[str]:
    """The process to start: ``skydodge …`` through this interpreter (the venv the runner runs in)."""
    return cli_argv(*step.argv[1:])


def _missing(step: Step, cwd: Path) -> list[str]:
    return [m for m in step.makes if not (cwd / m).exists()]


def _write_log(path: Path, entries: dict[str, Any], recipe: Recipe) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"recipe": str(recipe.path), "budget": recipe.budget, "steps": entries}, indent=1)
                    + "\n")


def _shown(path: Path, cwd: Path) -> str:
    """``path`` as the record names it: relative to the folder the recipe runs in, when it lies there."""
    try:
        return path.resolve().relative_to(cwd.resolve()).as_posix()
    except ValueError:
        return path.as_posix()


def _ship(recipe: Recipe, step: Step, cwd: Path) -> None:
    """Copy the step's shipped files into the zoo; fold its reports into the records."""
    from skydodge.policies.cards import load_record, save_record

    zoo = cwd / recipe.zoo
    for name, src in step.ships.items():
        if (cwd / src).resolve() != (zoo / name).resolve():
            zoo.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(cwd / src, zoo / name)
    models = {Path(n).stem for n in step.ships if n.endswith(".pt")} | set(step.reports)
    for model in sorted(models):
        record = load_record(zoo, model)
        if f"{model}.pt" in step.ships:
            record["made_by"] = {"recipe": _shown(recipe.path, cwd), "step": step.name}
        training = record.setdefault("training", {})
        reports = training.setdefault("reports", {})
        for label, file in step.reports.get(model, {}).items():
            reports[label] = {"file": file, "report": json.loads((cwd / file).read_text())}
        save_record(zoo, record)


def run_recipe(recipe: Recipe, *, dry_run: bool = False, from_step: str | None = None, only: str | None = None,
               cwd: str | Path | None = None, say: Callable[[str], None] = log.info) -> list[dict[str, Any]]:
    """Run (or with ``dry_run`` only list) the recipe's steps; returns one entry per step considered:
    ``{"step", "command", "status"}`` with status ``ran``, ``skipped`` or, dry, ``would run`` /
    ``would skip``, and ``wall_s`` for a step that ran. ``say`` gets one line per step."""
    if from_step and only:
        raise RecipeError("give --from or --only, not both")
    cwd = Path(cwd or Path.cwd())
    first = recipe.step(from_step or only) if (from_step or only) else 0
    last = first + 1 if only else len(recipe.steps)
    if not dry_run:
        missing = [f"{f} ({what})" for f, what in recipe.requires.items() if not (cwd / f).exists()]
        if missing:
            raise RecipeError(f"{recipe.path} needs {', '.join(missing)}")
    log_path = cwd / recipe.log_path
    entries: dict[str, Any] = json.loads(log_path.read_text())["steps"] if log_path.is_file() else {}
    forced = bool(from_step or only)
    results = []
    for i in range(first, last):
        step = recipe.steps[i]
        head = f"[{i + 1}/{len(recipe.steps)}] {step.name}"
        done = not _missing(step, cwd)
        skip = done and not forced
        if dry_run:
            ships = shipped(step, recipe.zoo)
            say(f"{head}: {'outputs exist, would skip' if skip else 'would run'}"
                + (f"; ships {', '.join(ships)}" if ships else ""))
            say(f"  {step.command}")
            results.append({"step": step.name, "command": step.command,
                            "status": "would skip" if skip else "would run"})
            if not skip:
                forced = True  # what follows may read what this step would remake
            continue
        if skip:
            say(f"{head}: outputs exist, skipped")
            results.append({"step": step.name, "command": step.command, "status": "skipped"})
            continue
        forced = True
        say(f"{head}: {step.command}")
        t0, started = time.monotonic(), datetime.now(timezone.utc).isoformat(timespec="seconds")
        for m in step.makes:
            (cwd / m).parent.mkdir(parents=True, exist_ok=True)
        rc = _run(step, cwd)
        wall = round(time.monotonic() - t0, 1)
        entries[step.name] = {"command": step.command, "started": started, "wall_s": wall, "returncode": rc}
        _write_log(log_path, entries, recipe)
        if rc != 0:
            raise RecipeError(f"step {step.name} failed (exit {rc}) after {wall:.0f} s: {step.command}")
        if missing := _missing(step, cwd):
            raise RecipeError(f"step {step.name} exited 0 but did not make {', '.join(missing)}")
        _ship(recipe, step, cwd)
        say(f"{head}: done in {wall:.1f} s" + (f", shipped {', '.join(shipped(step, recipe.zoo))}"
                                               if shipped(step, recipe.zoo) else ""))
        results.append({"step": step.name, "command": step.command, "status": "ran", "wall_s": wall})
    return results


def _run(step: Step, cwd: Path) -> int:
    """Run the step's command; with ``stdout`` its output lands in that file only if it succeeds."""
    if step.stdout is None:
        return subprocess.run(_argv(step), cwd=cwd, check=False).returncode
    out = cwd / step.stdout
    partial = out.with_name(out.name + ".partial")
    with partial.open("wb") as f:
        rc = subprocess.run(_argv(step), cwd=cwd, stdout=f, check=False).returncode
    if rc == 0:
        partial.replace(out)
    else:
        partial.unlink(missing_ok=True)
    return rc
