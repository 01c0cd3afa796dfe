"""Model cards of a zoo: ``<model>.md`` rendered from the record ``<model>.json`` (:mod:`skydodge.policies.cards`).

    python -m tools.cards policies/zoo            # render every card from its record
    python -m tools.cards policies/zoo --check    # fail if a card is not its record's render
    python -m tools.cards policies/zoo --eval [MODEL ...]   # rerun the records' scores, then render

``--eval`` runs each record's ``evaluation`` and ``benchmarks`` commands (``skydodge eval … --json``,
``skydodge bench detector … --json``; the full protocol: hours for the whole zoo) and stores what
they print as the results (``make zoo-eval``).
"""

from __future__ import annotations

import argparse
import json
import logging
import shlex
import subprocess
import sys
from pathlib import Path

from skydodge.policies.cards import load_record, render, render_zoo, save_record
from skydodge.tools import cli_argv

log = logging.getLogger(__name__)


def records(zoo: Path) -> list[str]:
    """The models with a record in ``zoo``."""
    return sorted(p.stem for p in zoo.glob("*.json") if "model" in json.loads(p.read_text()))


def stale_cards(zoo: Path) -> list[str]:
    """The cards that differ from their record's render (or are missing)."""
    out = []
    for model in records(zoo):
        card = zoo / f"{model}.md"
        if not card.is_file() or card.read_text() != render(load_record(zoo, model)):
            out.append(card.name)
    return out


def run_json(command: str) -> dict:
    """Run one ``skydodge … --json`` command line through this interpreter; its printed JSON."""
    argv = shlex.split(command)
    if argv[:1] != ["skydodge"]:
        raise ValueError(f"not a skydodge command: {command}")
    out = subprocess.run(cli_argv(*argv[1:]), check=True, capture_output=True, text=True)
    return json.loads(out.stdout)


def refresh(zoo: Path, model: str) -> None:
    """Rerun a record's evaluation and benchmark commands and store their results."""
    record = load_record(zoo, model)
    entries = list(((record.get("evaluation") or {}).get("settings") or {}).items())
    entries += list((record.get("benchmarks") or {}).items())
    for label, entry in entries:
        log.info("%s, %s: %s", model, label, entry["command"])
        entry["result"] = run_json(entry["command"])
        save_record(zoo, record)  # after each, so an interrupted refresh keeps what it measured


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.cards", description=__doc__.splitlines()[0])
    parser.add_argument("zoo", nargs="?", default="policies/zoo", type=Path)
    parser.add_argument("--check", action="store_true", help="fail if a card is not its record's render")
    parser.add_argument("--eval", nargs="*", metavar="MODEL", default=None,
                        help="rerun these models' scores (all records when none is named), then render")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.check:
        stale = stale_cards(args.zoo)
        for name in stale:
            print(f"{args.zoo / name}: differs from its record's render (python -m tools.cards {args.zoo})")
        return 1 if stale else 0
    if args.eval is not None:
        known = records(args.zoo)
        unknown = [m for m in args.eval if m not in known]
        if unknown:
            parser.error(f"no record for {', '.join(unknown)} in {args.zoo} (records: {', '.join(known)})")
        for model in args.eval or known:
            refresh(args.zoo, model)
    for card in render_zoo(args.zoo):
        print(f"wrote {card}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
