"""A policy flies in its own action space (issue 33): what its file says (the checkpoint's training world, the
graph's metadata), unless the user sets one, which must then agree. Random teachers, 1 layout of 2 s."""

import json

import onnx
import pytest
from click.testing import CliRunner
from skydodge.companion.runtime import ActionMismatch, make_policy
from skydodge.policies.evaluate import EvalConfig, evaluate, policy_world
from skydodge.simbridge.config import WorldConfig
from skydodge.skywire.config import load_config
from skydodge.tools.cli import main

TINY = ["--layouts", "1", "--seconds", "2", "--no-projectiles", "--json"]


def _eval(zoo, runtime, *extra):
    return CliRunner().invoke(main, ["eval", "--policy", "teacher", "--runtime", runtime, "--zoo", str(zoo), *TINY,
                                     *extra])


@pytest.mark.parametrize("runtime", ["torch", "onnx"])
def test_a_ctbr_teacher_flies_as_ctbr_without_being_told(ctbr_teacher_zoo, teacher_zoo, runtime):
    res = _eval(ctbr_teacher_zoo, runtime)
    assert res.exit_code == 0, res.output
    auto = json.loads(res.output)
    assert auto["action"] == "ctbr"
    told = _eval(ctbr_teacher_zoo, runtime, "--set", "action=ctbr")  # a setting that agrees changes nothing
    assert told.exit_code == 0, told.output
    assert json.loads(told.output) == auto
    rotors = _eval(teacher_zoo, runtime)
    assert rotors.exit_code == 0 and json.loads(rotors.output)["action"] == "rotors"
    table = CliRunner().invoke(main, ["eval", "--policy", "teacher", "--runtime", runtime, "--zoo",
                                      str(ctbr_teacher_zoo), *TINY[:-1]])
    assert "action            ctbr (collective thrust + body rates" in table.output


@pytest.mark.parametrize("zoo_name, given, own", [("ctbr_teacher_zoo", "rotors", "ctbr"),
                                                  ("teacher_zoo", "ctbr", "rotors")])
def test_a_contradicting_action_is_a_usage_error_naming_both(request, zoo_name, given, own):
    res = _eval(request.getfixturevalue(zoo_name), "onnx", "--set", f"action={given}")
    assert res.exit_code == 2, res.output
    assert f"asks for action {given}, but policy teacher commands {own}" in res.output
    assert "teacher.onnx" in res.output and f"--set action={own}" in res.output


def test_the_files_say_what_the_policy_commands(ctbr_teacher_zoo, teacher_zoo):
    for zoo, action in ((ctbr_teacher_zoo, "ctbr"), (teacher_zoo, "rotors")):
        for graph in ("teacher.onnx", "teacher-head.onnx"):
            props = {p.key: p.value for p in onnx.load(str(zoo / graph)).metadata_props}
            assert props["action"] == action, graph
            assert json.loads((zoo / "teacher.json").read_text())["export"][graph]["action"] == action
        assert f"- action: `{action}`" in (zoo / "teacher.md").read_text()
        assert {make_policy("teacher", rt, zoo).commands for rt in ("torch", "onnx")} == {action}


def test_the_world_follows_the_policy_unless_it_was_set(ctbr_teacher_zoo):
    policy = make_policy("teacher", "onnx", ctbr_teacher_zoo)
    assert policy_world(policy, WorldConfig()).action == "ctbr"
    assert policy_world(policy, load_config(WorldConfig, None, ["profile=real"])).action == "ctbr"
    with pytest.raises(ActionMismatch, match="asks for action rotors, but policy teacher commands ctbr"):
        policy_world(policy, load_config(WorldConfig, None, ["action=rotors"]))
    with pytest.raises(ActionMismatch):  # a world read back from JSON sets every field (a worker's)
        policy_world(policy, WorldConfig.model_validate(WorldConfig().model_dump(mode="json")))
    cfg = EvalConfig(layouts=1, seconds=0.5, projectiles=False)
    assert evaluate(policy, WorldConfig(), cfg)["action"] == "ctbr"


def test_workers_and_robustness_fly_the_policys_action(ctbr_teacher_zoo):
    from skydodge.tools.robustness import sweep
    from skydodge.tools.workers import evaluate_in_workers

    cfg = EvalConfig(layouts=1, seconds=0.5, projectiles=False)
    res = evaluate_in_workers("teacher", "onnx", str(ctbr_teacher_zoo), WorldConfig(), cfg, workers=1)
    assert res["action"] == "ctbr"
    with pytest.raises(ActionMismatch):
        evaluate_in_workers("teacher", "onnx", str(ctbr_teacher_zoo), WorldConfig(action="rotors"), cfg, workers=1)
    out = sweep(["teacher"], "onnx", str(ctbr_teacher_zoo), "ideal", {"latency_ms": (0.0,)}, layouts=1, seconds=0.5,
                projectiles=False)
    assert out["factors"]["latency_ms"]["teacher"][0]["action"] == "ctbr"


def test_the_rotor_wire_refuses_a_ctbr_policy_before_it_flies(ctbr_teacher_zoo, tmp_path):
    from skydodge.companion.app import EXIT_SETUP, run_companion
    from skydodge.companion.config import CompanionConfig

    # The companion loads its policy before it connects: nothing listens on this port, and it never asks.
    code, stats = run_companion(CompanionConfig(zoo=str(ctbr_teacher_zoo), connect="tcp:127.0.0.1:9",
                                                connect_timeout_s=0.5))
    assert code == EXIT_SETUP and "policy teacher commands ctbr" in stats["exit_reason"]
    res = CliRunner().invoke(main, ["fly", "--policy", "teacher", "--zoo", str(ctbr_teacher_zoo), "--layouts", "1",
                                    "--seconds", "1"])
    assert res.exit_code == 2 and "commands ctbr" in res.output and "rotor commands" in res.output
    res = CliRunner().invoke(main, ["fly", "--policy", "teacher", "--zoo", str(ctbr_teacher_zoo), "--set",
                                    "action=rotors"])
    assert res.exit_code == 2 and "asks for action rotors, but policy teacher commands ctbr" in res.output
    res = CliRunner().invoke(main, ["sitl", "--set", "action=ctbr", "--port", "0", "--connect-timeout", "0.1"])
    assert res.exit_code == 2 and "sitl --fc px4" in res.output


def test_datasets_fly_the_teachers_action_space_and_refuse_another(ctbr_teacher_zoo, tmp_path):
    """dataset policy / detector and DAgger fly their teacher in its own action space (teacher_world)."""
    import numpy as np

    teacher = str(ctbr_teacher_zoo / "teacher.pt")
    arrays = []
    for name, extra in (("auto", []), ("told", ["--set", "action=ctbr"])):
        out = tmp_path / f"{name}.npz"
        res = CliRunner().invoke(main, ["dataset", "policy", "--steps", "12", "--seed", "4", "--teacher", teacher,
                                        "--out", str(out), "--no-progress", *extra])
        assert res.exit_code == 0, res.output
        arrays.append(np.load(out)["state"])
    np.testing.assert_array_equal(arrays[0], arrays[1])  # unset = the teacher's own ctbr, bit for bit
    for cmd in (["dataset", "policy", "--steps", "12", "--out", str(tmp_path / "x.npz")],
                ["dataset", "detector", "--frames", "4", "--out", str(tmp_path / "frames")]):
        res = CliRunner().invoke(main, [*cmd, "--teacher", teacher, "--set", "action=rotors", "--no-progress"])
        assert res.exit_code == 2 and "commands ctbr" in res.output, res.output
    from skydodge.policies.teacher import teacher_world

    blob = {"world": {"action": "ctbr"}}
    assert teacher_world(WorldConfig(), blob).action == "ctbr"
    assert teacher_world(WorldConfig(), {}).action == "rotors"  # a file from before CTBR: rotors
    with pytest.raises(ActionMismatch):
        teacher_world(load_config(WorldConfig, None, ("action=rotors",)), blob)
