"""The shipped teacher over the wire (two processes, MAVLink) scores like the in-process evaluator."""

import pytest
from skydodge.companion.runtime import TeacherRuntime, default_zoo
from skydodge.policies.evaluate import EvalConfig, evaluate
from skydodge.simbridge.config import WorldConfig
from skydodge.tools.sitl import fly

pytestmark = [pytest.mark.slow, pytest.mark.multiprocess]


@pytest.mark.parametrize("projectiles", [False, True])
def test_teacher_over_mavlink_within_two_tenths_of_a_gate(projectiles):
    if not (default_zoo() / "teacher.onnx").exists():
        pytest.fail("policies/zoo/teacher.onnx is missing")
    cfg = EvalConfig(layouts=3, seconds=30.0, seed_base=200, projectiles=projectiles)
    wire = fly("teacher", "onnx", cfg)
    local = evaluate(TeacherRuntime("onnx"), WorldConfig(), cfg)
    assert abs(wire["gates_passed_mean"] - local["gates_passed_mean"]) <= 0.2, (wire, local)
    assert wire["episodes"] >= 3
