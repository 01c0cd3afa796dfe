"""Same weights, same scores: moving code must not move a number.

The pinned file is ``skydodge eval --policy ddmp --runtime onnx --layouts 2 --seconds 8 --seed-base 1000
--json`` as commit 70ea1b8 printed it (before the evaluation protocol moved to ``simbridge.protocol``).
Seeds 1000+ are not the results table's. It reads the shipped zoo, so a retrained DDM re-pins it.
"""

import json
from pathlib import Path

import pytest
from click.testing import CliRunner
from skydodge.tools.cli import main

PIN = Path(__file__).parent.parent / "data" / "eval_pin_ddmp_70ea1b8.json"


@pytest.mark.slow
@pytest.mark.zoo
def test_eval_short_run_matches_pinned_scores():
    args = ["eval", "--policy", "ddmp", "--runtime", "onnx", "--layouts", "2", "--seconds", "8",
            "--seed-base", "1000", "--json"]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 0, res.output
    got = json.loads(res.output[res.output.index("{"):])
    want = json.loads(PIN.read_text())
    assert _rounded({k: got[k] for k in want}) == _rounded(want)


def _rounded(v):  # noqa: ANN001, ANN202 - JSON values, floats to 12 significant digits
    if isinstance(v, dict):
        return {k: _rounded(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_rounded(x) for x in v]
    return float(f"{v:.12g}") if isinstance(v, float) else v
