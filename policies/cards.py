"""Model cards of a zoo folder: one JSON record per model, one markdown page rendered from it.

A model ``M`` ships as ``M.pt`` (its weights), the ONNX graphs built from it and two files about
it: ``M.json``, the record, and ``M.md``, the card, which :func:`render` makes from the record and
nothing else (so every number on a card is one of its record's). The record's sections:

- ``title``, ``summary``: what the model is;
- ``made_by``: ``{"recipe": "recipes/vision.yaml", "step": "ddm"}``, the recipe step whose command
  wrote the weights (``skydodge train --recipe FILE --only STEP``);
- ``data``, ``training``: what it learned from; ``{"wall_time", "machine", "reports": {label:
  {"file": the run's report, "report": its JSON}}}``;
- ``export``: per graph file (``M.onnx``, ``M.int8.onnx``, the pipelines) the parity record
  :mod:`skydodge.policies.export` writes there when it exports the graph;
- ``evaluation``: ``{"about": text, "settings": {label: {"command", "result"}}}``, each result the
  JSON the command printed (``skydodge eval … --json``); ``benchmarks``: ``{label: {"command",
  "result"}}`` likewise (``skydodge bench detector … --json``);
- ``figures`` (``{file: caption}``), ``facts`` (list), ``notes``, ``history``: text.

Every section is optional: an export into an empty folder makes a record with ``export`` alone.
This module needs neither torch nor onnx (``python -m tools.cards`` renders a zoo without them).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from skydodge.skywire.models import PIPELINE_PARTS, checkpoint_of

SCHEMA = 1


def model_of(graph: str) -> str:
    """The model whose card holds a graph: ``ddm.int8.onnx`` -> ``ddm``, ``teacher-head.onnx`` ->
    ``teacher``, a pipeline -> its policy's network (``ddmp-pipeline.onnx`` -> ``ddm``)."""
    name = graph.removesuffix(".onnx").removesuffix(".int8")
    if name in PIPELINE_PARTS:
        name = PIPELINE_PARTS[name][1]  # (detector, the policy's own network, …)
    return checkpoint_of(name)


def record_path(zoo: str | Path, model: str) -> Path:
    return Path(zoo) / f"{model}.json"


def load_record(zoo: str | Path, model: str) -> dict[str, Any]:
    """``zoo/<model>.json``, or a new record when there is none."""
    path = record_path(zoo, model)
    if not path.is_file():
        return {"schema": SCHEMA, "model": model}
    return json.loads(path.read_text())


def save_record(zoo: str | Path, record: Mapping[str, Any]) -> Path:
    """Write ``zoo/<model>.json`` and render its card ``zoo/<model>.md``; returns the card's path."""
    zoo = Path(zoo)
    record_path(zoo, record["model"]).write_text(json.dumps(record, indent=1, ensure_ascii=False) + "\n")
    card = zoo / f"{record['model']}.md"
    card.write_text(render(record))
    return card


def _graph_order(model: str, graph: str) -> tuple[int, str, bool]:
    """The model's own graph first, then its head, then its pipeline; each float graph before its int8 one."""
    base = graph.removesuffix(".onnx").removesuffix(".int8")
    return (0 if base == model else 2 if base.endswith("-pipeline") else 1, base, ".int8." in graph)


def put_export(zoo: str | Path, entry: Mapping[str, Any]) -> Path:
    """Record one exported graph's parity (``entry["file"]``) in its model's record; re-render the card."""
    model = model_of(entry["file"])
    record = load_record(zoo, model)
    export = dict(record.get("export") or {})
    export[entry["file"]] = dict(entry)
    record["export"] = {g: export[g] for g in sorted(export, key=lambda g: _graph_order(model, g))}
    return save_record(zoo, record)


# ----------------------------------------------------------------------------------------------- render

def _fmt(v: Any) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 100 else f"{v:.1f}"
    return str(v)


def _pct(v: float | None) -> str:
    return "n/a" if v is None else f"{100 * v:.0f} %"


def eval_table(settings: Mapping[str, Mapping[str, Any]]) -> str:
    """One row per setting from its ``result`` (the JSON of ``skydodge eval --json``)."""
    rows = ["| setting | gates passed (of 5) | time to gate (s) | projectiles / episode | success | gate in view "
            "| episodes | outcomes |", "|---|---|---|---|---|---|---|---|"]
    for label, s in settings.items():
        r = s["result"]
        outcomes = ", ".join(f"{k} {v}" for k, v in r["crash_causes"].items() if v)
        rows.append(f"| {label} | {r['gates_passed_mean']:.2f} | {_fmt(r['time_to_gate_mean_s'])} | "
                    f"{r['projectiles_encountered_mean']:.2f} | {100 * r['success_rate']:.1f} % | "
                    f"{_pct(r.get('gate_in_view_fraction'))} | {r['episodes']} | {outcomes} |")
    return "\n".join(rows)


def _io(rows: list[Mapping[str, Any]]) -> str:
    return ", ".join(f"`{r['name']}` {tuple(r['shape'])}" for r in rows)


_COMMANDS = {"rotors": "the four rotor speeds",
             "ctbr": "collective thrust + body rates, tracked by the flight controller's rate loop and mixer"}


def export_lines(entry: Mapping[str, Any]) -> list[str]:
    """A graph's export record as a few markdown lines."""
    p = entry["parity"]
    lines = [
        f"### `{entry['file']}`",
        "",
        f"- sha256 `{entry['onnx_sha256'][:16]}…`, opset {entry['opset']}, {entry['exporter']}",
        f"- inputs: {_io(entry['inputs'])}; outputs: {_io(entry['outputs'])}; float32, dynamic batch axis",
        f"- parity: {p.get('against', 'torch')} vs this graph in onnxruntime, max abs diff "
        f"**{p['max_abs_diff']:.2e}** (tolerance {p['tolerance']:g}, batches {p['batches']}, {p['inputs']}; "
        f"{p.get('ties_set_aside', 0)} set aside as argmax ties)",
        f"- clipping: {entry['clipping']}",
        f"- checker: {entry['checker']}",
    ]
    if "action" in entry:  # what the action output commands (the graph's metadata says it to the runtimes)
        lines.append(f"- action: `{entry['action']}`, {_COMMANDS.get(entry['action'], entry['action'])} "
                     "(ONNX metadata `action`: the runtimes fly it so)")
    if "quantisation" in entry:
        q = entry["quantisation"]
        lines.append(f"- int8: {q['int8_matmuls']} weight MatMuls with {q['weights']} weights and {q['activations']} "
                     f"activations; kept float: {', '.join(q['float'])}")
    if "source" in entry:
        lines.append(f"- source: `{entry['source']['file']}` (sha256 `{entry['source']['sha256'][:16]}…`)")
    lines += [f"- `{r['name']}`: {r['meaning']}" for r in entry["inputs"] if r.get("meaning")]
    return lines


def _dump(value: Any, indent: int = 0, width: int = 110) -> str:
    """JSON that keeps short objects and lists on one line (a report reads as a table, not a column)."""
    flat = json.dumps(value, ensure_ascii=False)
    if len(flat) + indent <= width or not isinstance(value, dict | list) or not value:
        return flat
    pad = " " * (indent + 1)
    if isinstance(value, dict):
        rows = [f"{pad}{json.dumps(k, ensure_ascii=False)}: {_dump(v, indent + 1, width)}" for k, v in value.items()]
        return "{\n" + ",\n".join(rows) + "\n" + " " * indent + "}"
    rows = [pad + _dump(v, indent + 1, width) for v in value]
    return "[\n" + ",\n".join(rows) + "\n" + " " * indent + "]"


def _json_block(data: Any) -> list[str]:
    return ["```json", _dump(data), "```"]


def render(record: Mapping[str, Any]) -> str:
    """The card (markdown) of one record: only the record's own text and numbers."""
    model = record["model"]
    lines = [f"# {record.get('title', model)}", ""]
    if record.get("summary"):
        lines += [record["summary"].strip(), ""]
    made = record.get("made_by")
    training = record.get("training") or {}
    if made or record.get("data") or training:
        lines += ["## How it was made", ""]
        if made:
            lines.append(f"- recipe: `{made['recipe']}`, step `{made['step']}` "
                         f"(`skydodge train --recipe {made['recipe']} --only {made['step']}`; "
                         f"`--dry-run` prints every step's command)")
        if record.get("data"):
            lines.append(f"- data: {record['data']}")
        if training.get("wall_time"):
            lines.append(f"- training wall time: {training['wall_time']}")
        if training.get("machine"):
            lines.append(f"- machine: {training['machine']}")
        lines += [f"- {fact}" for fact in record.get("facts", [])]
        lines.append("")
    for file, caption in (record.get("figures") or {}).items():
        lines += [f"![{caption}]({file})", ""]
    evaluation = record.get("evaluation") or {}
    if evaluation.get("settings"):
        lines += ["## Scores", ""]
        if evaluation.get("about"):
            lines += [evaluation["about"].strip(), ""]
        lines += [eval_table(evaluation["settings"]), ""]
        lines += [f"- {label}: `{s['command']}`" for label, s in evaluation["settings"].items()]
        lines.append("")
    for label, bench in (record.get("benchmarks") or {}).items():
        lines += [f"## {label}", "", f"`{bench['command']}`", "", *_json_block(bench["result"]), ""]
    if record.get("export"):
        lines += ["## Export (ONNX)", ""]
        for entry in record["export"].values():
            lines += [*export_lines(entry), ""]
    for label, rep in (training.get("reports") or {}).items():
        lines += [f"## {label}", "", f"From `{rep['file']}`.", "", *_json_block(rep["report"]), ""]
    for key, title in (("notes", "Notes"), ("history", "History")):
        if record.get(key):
            lines += [f"## {title}", "", record[key].strip(), ""]
    return "\n".join(lines).rstrip("\n") + "\n"


def render_zoo(zoo: str | Path) -> list[Path]:
    """Re-render ``<model>.md`` from ``<model>.json`` for every record in ``zoo``; returns the cards."""
    zoo = Path(zoo)
    cards = []
    for path in sorted(zoo.glob("*.json")):
        record = json.loads(path.read_text())
        if not isinstance(record, dict) or "model" not in record:
            continue  # not a record (e.g. a refused export's report, <graph>.rejected.json)
        card = zoo / f"{record['model']}.md"
        card.write_text(render(record))
        cards.append(card)
    return cards
