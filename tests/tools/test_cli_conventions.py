"""First-run conventions of the command line: --version, -v anywhere, one line for a missing extra, fly's checks."""

import logging

import pytest
from click.testing import CliRunner
from skydodge.tools.cli import main


def test_version():
    from importlib.metadata import version

    res = CliRunner().invoke(main, ["--version"])
    assert res.exit_code == 0 and res.output.strip() == f"skydodge {version('skydodge')}"


@pytest.mark.parametrize("args", [["-v", "eval"], ["eval", "-v"]])
def test_verbose_before_or_after_the_subcommand(args, monkeypatch):
    levels = []
    monkeypatch.setattr("skydodge.policies.evaluate.evaluate",
                        lambda *a, **k: levels.append(logging.getLogger().level) or _no_result())
    res = CliRunner().invoke(main, args + ["--policy", "scripted", "--layouts", "1", "--seconds", "1", "--json"])
    assert res.exit_code == 0, res.output
    assert levels == [logging.INFO]


def _no_result():
    return {"per_layout": []}


def test_every_subcommand_takes_verbose():
    def walk(group, path):
        for name, cmd in group.commands.items():
            yield path + [name], cmd
            if hasattr(cmd, "commands"):
                yield from walk(cmd, path + [name])

    for path, cmd in walk(main, []):
        assert any(p.name == "verbose" for p in cmd.params), path


def test_a_missing_extra_is_one_line(monkeypatch):
    def no_torch(*a, **k):
        raise ModuleNotFoundError("No module named 'torch'", name="torch")

    monkeypatch.setattr("skydodge.tools.policies.build_policy", no_torch)
    res = CliRunner().invoke(main, ["eval", "--policy", "teacher", "--layouts", "1"])
    assert res.exit_code == 1
    assert res.output.strip() == ("Error: `skydodge eval` needs the train extra (no module 'torch'): "
                                  "pip install 'skydodge[train]'")


def test_an_unknown_missing_module_is_not_hidden(monkeypatch):
    def gone(*a, **k):
        raise ModuleNotFoundError("No module named 'nosuchthing'", name="nosuchthing")

    monkeypatch.setattr("skydodge.tools.policies.build_policy", gone)
    res = CliRunner().invoke(main, ["eval", "--policy", "teacher", "--layouts", "1"])
    assert isinstance(res.exception, ModuleNotFoundError)


def test_fly_checks_its_policy_and_camera_before_starting_anything(monkeypatch):
    started = []
    monkeypatch.setattr("skydodge.tools.sitl.fly", lambda *a, **k: started.append(a))
    res = CliRunner().invoke(main, ["fly", "--policy", "nosuch"])
    assert res.exit_code == 2 and "nosuch" in res.output
    res = CliRunner().invoke(main, ["fly", "--policy", "ddmp", "--no-camera"])
    assert res.exit_code == 2 and "flies on the camera" in res.output
    assert started == []


def test_eval_flies_onnx_by_default():
    opt = next(p for p in main.commands["eval"].params if p.name == "runtime")
    assert opt.default == "onnx"


@pytest.mark.multiprocess
def test_sitl_says_where_it_listens():
    res = CliRunner().invoke(main, ["sitl", "--seed", "3", "--port", "0", "--connect-timeout", "0.3"])
    assert res.exit_code == 4
    assert "listening on tcp:127.0.0.1:" in res.output and "waiting for a companion" in res.output


@pytest.mark.multiprocess
def test_fly_stops_at_once_when_the_companion_fails_to_start(tmp_path, monkeypatch):
    import time
    from types import SimpleNamespace

    (tmp_path / "empty").mkdir()
    args = ["fly", "--zoo", str(tmp_path / "empty"), "--layouts", "1", "--seconds", "1"]
    res = CliRunner().invoke(main, args)  # fly loads the policy first (its action space): nothing starts
    assert res.exit_code == 2 and "model not found" in res.output and "companion exited" not in res.output
    # A companion that fails to start all the same (here: fly's own load skipped) ends the flight at once.
    monkeypatch.setattr("skydodge.tools.policies.build_policy", lambda *a, **k: SimpleNamespace(commands="rotors"))
    t0 = time.monotonic()
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 1 and "companion exited" in res.output and "model not found" in res.output
    assert time.monotonic() - t0 < 30  # not after the bridge's 60 s connect timeout
