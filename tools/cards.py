"""Model cards for policies/zoo: rendered from the measured JSON files, never typed by hand.

``python -m tools.cards policies/zoo`` rewrites ``<name>.md`` for every ``<name>.card.yaml`` there:
the yaml holds what a person knows (the command, the data, notes), the numbers come from the
``<name>.eval*.json`` files written by ``skydodge eval --json`` (or training reports it names).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import yaml


def _fmt(v: Any) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 100 else f"{v:.1f}"
    return str(v)


def _pct(v: float | None) -> str:
    return "n/a" if v is None else f"{100 * v:.0f} %"


def eval_table(evals: dict[str, dict[str, Any]]) -> str:
    rows = ["| setting | gates passed (of 5) | time to gate (s) | projectiles / episode | success | gate in view "
            "| episodes | outcomes |", "|---|---|---|---|---|---|---|---|"]
    for label, r in evals.items():
        outcomes = ", ".join(f"{k} {v}" for k, v in r["crash_causes"].items() if v)
        rows.append(f"| {label} | {r['gates_passed_mean']:.2f} | {_fmt(r['time_to_gate_mean_s'])} | "
                    f"{r['projectiles_encountered_mean']:.2f} | {100 * r['success_rate']:.1f} % | "
                    f"{_pct(r.get('gate_in_view_fraction'))} | {r['episodes']} | {outcomes} |")
    return "\n".join(rows)


def render(zoo: Path, name: str) -> str:
    spec = yaml.safe_load((zoo / f"{name}.card.yaml").read_text())
    lines = [f"# {spec['title']}", "", spec.get("summary", "").strip(), "", "## How it was made", ""]
    for step in spec.get("commands", []):
        lines.append(f"```\n{step}\n```")
    lines += ["", f"- data: {spec.get('data', 'n/a')}", f"- wall time: {spec.get('wall_time', 'n/a')}",
              f"- machine: {spec.get('machine', '2-core CPU, no GPU')}"]
    for extra in spec.get("facts", []):
        lines.append(f"- {extra}")
    evals = {}
    for label, file in (spec.get("evals") or {}).items():
        evals[label] = json.loads((zoo / file).read_text())
    if evals:
        lines += ["", "## Scores", "", spec.get("eval_command", "").strip(), "", eval_table(evals)]
    for title, file in (spec.get("reports") or {}).items():
        rep = json.loads((zoo / file).read_text())
        lines += ["", f"## {title}", "", "```json", json.dumps(rep, indent=1)[:3000], "```"]
    if spec.get("notes"):
        lines += ["", "## Notes", "", spec["notes"].strip()]
    return "\n".join(lines) + "\n"


def main(argv: list[str]) -> None:
    zoo = Path(argv[0] if argv else "policies/zoo")
    for spec in sorted(zoo.glob("*.card.yaml")):
        name = spec.name[: -len(".card.yaml")]
        (zoo / f"{name}.md").write_text(render(zoo, name))
        print(f"wrote {zoo / (name + '.md')}")


if __name__ == "__main__":
    main(sys.argv[1:])
