"""Flying over the wire: ``skydodge fly`` and ``skydodge bench sitl`` as plain functions.

:func:`fly` starts ``skydodge sitl`` and ``skydodge companion`` as two OS processes (each in its
own session, so only this function signals them), flies the evaluator's protocol over MAVLink,
and returns the same result dict as :func:`skydodge.policies.evaluate.evaluate` plus a ``wire`` section
(bridge and companion statistics). Both processes are shut down on every path out: normal end,
error, timeout or Ctrl-C.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from skydodge.companion.runtime import VISION_POLICIES
from skydodge.policies.evaluate import EvalConfig
from skydodge.simbridge.protocol import LayoutRun, ProtocolConfig, protocol_result
from skydodge.simbridge.rollout import EpisodeResult
from skydodge.skywire.affinity import format_cpus, sitl_split
from skydodge.skywire.models import PIPELINE_PARTS, RUNTIMES, onnx_file, pipeline_of
from skydodge.tools import cli_argv

log = logging.getLogger(__name__)

EPISODE_FIELDS = ("gates_passed", "gate_times_s", "crash_cause", "success", "duration_s", "projectiles_fired",
                  "projectiles_avoided", "steps", "gate_in_view_steps")


class SitlError(RuntimeError):
    """A flight over the wire did not complete; the message says which side failed and why."""


def _tail(path: Path, n: int = 25) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return ""


def _stop(proc: subprocess.Popen | None, grace_s: float = 5.0) -> None:
    """Terminate a child (and its session) if it still runs; kill it after ``grace_s``."""
    if proc is None or proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
    except (ProcessLookupError, PermissionError):
        proc.terminate()
    try:
        proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            proc.kill()
        proc.wait(grace_s)


def _raise_on_sigterm():  # noqa: ANN202 - the previous handler
    """Turn SIGTERM into KeyboardInterrupt while flying, so the children are stopped on the way out."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum, frame):  # noqa: ANN001, ARG001
        raise KeyboardInterrupt("SIGTERM")

    return signal.signal(signal.SIGTERM, handler)


def episodes_from_bridge(res: dict[str, Any]) -> list[EpisodeResult]:
    return [EpisodeResult(**{k: ep[k] for k in EPISODE_FIELDS}) for ep in res["episodes"]]


def metrics_from_bridge(res: dict[str, Any]) -> dict[str, Any]:
    """The evaluator's result dict (:func:`skydodge.simbridge.protocol.protocol_result`) from the bridge's episodes."""
    cfg = ProtocolConfig(layouts=res["layouts"], seconds=res["seconds_per_layout"], seed_base=res["seed_base"],
                         projectiles=res["projectiles"])
    runs = [LayoutRun(i, seed, course=(np.zeros((0, 3)), np.zeros(0))) for i, seed in enumerate(cfg.seeds())]
    for ep, raw in zip(episodes_from_bridge(res), res["episodes"]):
        runs[raw["layout"]].episodes.append(ep)
    return protocol_result(runs, cfg, res["n_gates"]) | {"profile": res.get("profile", "ideal"),
                                                         "realism_overrides": res.get("realism_overrides", {}),
                                                         "action": res.get("action", "rotors")}


@dataclass(frozen=True)
class LinkOptions:
    """How ``fly`` runs the two processes and links them (the protocol and the policy are fly's own arguments).

    ``spin_s`` > 0 makes both processes poll that long for the other's message before blocking
    (bridge ``--spin``, companion ``spin_s``). ``pin`` puts the companion alone on the last allowed
    core and the bridge on the others (:func:`skydodge.skywire.affinity.sitl_split`; no pinning with
    one core). ``progress`` shows a bar over the protocol's simulated seconds (on a terminal).
    ``timeout_s`` None: 120 s plus twice the protocol's sim time (four times with the camera).
    """

    camera: bool = False
    record: str | None = None
    signing_key: str | None = None
    port: int = 0
    tlog: str | None = None
    companion_timeout_s: float = 5.0
    timeout_s: float | None = None
    workdir: str | Path | None = None
    verbose: int = 0
    companion_overrides: tuple[str, ...] = ()
    spin_s: float = 0.001
    pin: bool = False
    progress: bool = False


class _Files:
    """The files the two processes and fly exchange, in one work folder."""

    def __init__(self, wd: Path) -> None:
        self.wd = wd
        self.ready, self.results, self.stats = wd / "ready.json", wd / "bridge.json", wd / "companion.json"
        self.progress, self.key = wd / "progress.json", wd / "signing.key"
        self.sitl_log, self.comp_log = wd / "sitl.log", wd / "companion.log"


def fly(policy: str = "teacher", runtime: str = "onnx", cfg: EvalConfig | None = None, zoo: str | Path | None = None,
        config_path: str | None = None, overrides: tuple[str, ...] = (), link: LinkOptions | None = None,
        **link_fields: Any) -> dict[str, Any]:
    """Fly ``policy`` through the evaluator's protocol over MAVLink between two processes.

    ``link`` (or its fields as keywords) says how the processes run and are linked (:class:`LinkOptions`).
    Returns :func:`skydodge.policies.evaluate.evaluate`'s dict (plus ``wire``); raises :class:`SitlError`
    when either side fails (with both processes' log tails).
    """
    from skydodge.companion.app import check_writable
    from skydodge.simbridge.config import WorldConfig
    from skydodge.skywire.config import load_config

    cfg = cfg or EvalConfig()
    link = replace(link or LinkOptions(), **link_fields)
    for path, what in ((link.tlog, "--tlog"), (link.record, "--record")):
        if path:
            check_writable(path, what)  # before anything flies, not after the flight
    if policy in VISION_POLICIES and not link.camera:  # a vision policy flies on the camera stream
        link = replace(link, camera=True)
    world = load_config(WorldConfig, config_path, overrides)  # fails here, not in a child, on a bad config
    # The world in the policy's action space (a contradicting --set fails here); the wire carries rotor commands.
    from skydodge.policies.evaluate import policy_world
    from skydodge.tools.policies import build_policy

    world = policy_world(build_policy(policy, runtime, zoo, world), world)
    if world.action != "rotors":
        raise ValueError(f"fly flies PX4's simulator protocol, which carries rotor commands (HIL_ACTUATOR_CONTROLS), "
                         f"but policy {policy} ({Path(zoo) if zoo else 'the shipped zoo'}) commands {world.action}: "
                         f"score it in process (skydodge eval --policy {policy}"
                         + (f" --zoo {zoo}" if zoo else "") + "); over the wire a CTBR policy needs a flight "
                         "controller's link (`sitl --fc px4` and `companion --fc px4`)")
    tmp = tempfile.TemporaryDirectory(prefix="skydodge-fly-") if link.workdir is None else None
    files = _Files(Path(tmp.name if tmp is not None else link.workdir))
    try:
        files.wd.mkdir(parents=True, exist_ok=True)
        for f in (files.ready, files.results, files.stats, files.progress):
            f.unlink(missing_ok=True)
        key_args = _signing_key_args(link.signing_key, files)
        split = sitl_split() if link.pin else None
        sitl_cmd = _sitl_command(cfg, link, files, key_args, split, config_path, overrides)
        t0 = time.monotonic()
        bridge_res, comp_stats, comp_exit = _run_pair(
            sitl_cmd, lambda info: _companion_command(policy, runtime, zoo, world, link, files, key_args, split, info),
            cfg, link, files, t0)
    finally:
        if tmp is not None:
            tmp.cleanup()
    out = metrics_from_bridge(bridge_res)
    out["policy"], out["runtime"] = policy, runtime
    out["wire"] = {"bridge": bridge_res["stats"], "companion": comp_stats, "companion_exit": comp_exit,
                   "wall_s": round(time.monotonic() - t0, 2)}
    return out


def _signing_key_args(signing_key: str | None, files: _Files) -> list[str]:
    """Both sides read the key from a private file (never from the command line, which ps shows)."""
    if signing_key is None:
        return []
    from skydodge.skywire.mavlink import parse_signing_key

    files.key.write_text(parse_signing_key(signing_key).hex())
    files.key.chmod(0o600)
    return ["--signing-key", str(files.key)]


def _verbosity_flags(link: LinkOptions) -> list[str]:
    return ["-" + "v" * link.verbose] if link.verbose else []


def _sitl_command(cfg: EvalConfig, link: LinkOptions, files: _Files, key_args: list[str],
                  split: tuple[tuple[int, ...], tuple[int, ...]] | None, config_path: str | None,
                  overrides: tuple[str, ...]) -> list[str]:
    cmd = cli_argv(*_verbosity_flags(link)) + [
        "sitl", "--port", str(link.port), "--camera-port", "0", "--layouts", str(cfg.layouts),
        "--seconds", str(cfg.seconds), "--seed-base", str(cfg.seed_base),
        "--projectiles" if cfg.projectiles else "--no-projectiles", "--results-json", str(files.results),
        "--ready-file", str(files.ready), "--progress-file", str(files.progress),
        "--companion-timeout", str(link.companion_timeout_s),
        "--camera" if link.camera else "--no-camera", "--spin", str(link.spin_s)] + key_args
    if split:
        cmd += ["--cpus", format_cpus(split[0])]
    if link.record:
        cmd += ["--record", str(link.record)]
    if config_path:
        cmd += ["--config", str(config_path)]
    for o in overrides:
        cmd += ["--set", o]
    return cmd


def _companion_command(policy: str, runtime: str, zoo: str | Path | None, world: Any, link: LinkOptions,
                       files: _Files, key_args: list[str], split: tuple[tuple[int, ...], tuple[int, ...]] | None,
                       info: dict[str, Any]) -> list[str]:
    """The companion's command line, once the bridge has said where it listens (``info``)."""
    # The companion's action -> rotor command map depends on the airframe (rates travel in SKYDODGE_EPISODE).
    # A world with a state estimate (the real profile): the companion may read nothing but the estimate.
    source = "estimate" if world.realism.estimator.active else "auto"
    sets = (f"thrust_to_weight={world.airframe.thrust_to_weight}", f"spin_s={link.spin_s}", f"state_source={source}",
            *link.companion_overrides)
    cmd = cli_argv(*_verbosity_flags(link)) + [
        "companion", "--connect", f"tcp:{info['host']}:{info['port']}", "--policy", policy,
        "--runtime", runtime, "--stats-json", str(files.stats)] + key_args
    if split:
        cmd += ["--cpus", format_cpus(split[1])]
    if zoo:
        cmd += ["--zoo", str(zoo)]
    if link.camera:
        cmd += ["--camera", f"sim:tcp:{info['host']}:{info['camera_port']}"]
    if link.tlog:
        cmd += ["--tlog", str(link.tlog)]
    for o in sets:
        cmd += ["--set", o]
    return cmd


def _run_pair(sitl_cmd: list[str], companion_cmd: Callable[[dict[str, Any]], list[str]], cfg: EvalConfig,
              link: LinkOptions, files: _Files, t0: float) -> tuple[dict[str, Any], dict[str, Any] | None, int | None]:
    """Start the bridge, then the companion once the bridge listens; wait for the flight; stop both on every
    way out. Returns (the bridge's results, the companion's statistics, the companion's exit code)."""
    timeout_s = link.timeout_s
    if timeout_s is None:
        timeout_s = 120.0 + 2.0 * cfg.layouts * cfg.seconds * (4.0 if link.camera or link.record else 1.0)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    sitl = comp = None
    old_term = _raise_on_sigterm()
    try:
        with open(files.sitl_log, "wb") as so:
            sitl = subprocess.Popen(sitl_cmd, stdout=so, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    env=env, start_new_session=True)
        while not files.ready.is_file():
            if sitl.poll() is not None:
                raise SitlError(f"sitl exited ({sitl.returncode}) before listening:\n{_tail(files.sitl_log)}")
            if time.monotonic() - t0 > 120:
                raise SitlError(f"sitl did not start listening within 120 s:\n{_tail(files.sitl_log)}")
            time.sleep(0.05)
        with open(files.comp_log, "wb") as co:
            comp = subprocess.Popen(companion_cmd(json.loads(files.ready.read_text())), stdout=co,
                                    stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                                    start_new_session=True)
        try:
            _wait_with_progress(sitl, timeout_s - (time.monotonic() - t0), files.progress,
                                cfg.layouts * cfg.seconds if link.progress else None, comp, files.comp_log)
        except subprocess.TimeoutExpired:
            raise SitlError(f"flight did not finish within {timeout_s:.0f} s\n--- sitl:\n{_tail(files.sitl_log)}\n"
                            f"--- companion:\n{_tail(files.comp_log)}") from None
        try:
            comp.wait(10.0)
        except subprocess.TimeoutExpired:
            log.warning("companion still running 10 s after the bridge ended; stopping it")
        bridge_res = json.loads(files.results.read_text()) if files.results.is_file() else None
        comp_stats = json.loads(files.stats.read_text()) if files.stats.is_file() else None
        if sitl.returncode != 0 or bridge_res is None or bridge_res.get("error"):
            why = bridge_res.get("error") if bridge_res else "no results"
            raise SitlError(f"sitl failed (exit {sitl.returncode}): {why}; companion exit {comp.poll()}"
                            f"\n--- sitl:\n{_tail(files.sitl_log)}\n--- companion:\n{_tail(files.comp_log)}")
    finally:
        _stop(comp)
        _stop(sitl)
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
    return bridge_res, comp_stats, comp.returncode


def _wait_with_progress(sitl: subprocess.Popen, timeout_s: float, progress_file: Path, total_s: float | None,
                        comp: subprocess.Popen, comp_log: Path) -> None:
    """Wait for the bridge to end; with ``total_s``, a bar over the protocol's simulated seconds.

    A companion that fails (exits non-zero) while the bridge still runs ends the wait at once with
    its message, instead of after the bridge's connect or companion timeout.
    """
    from tqdm import tqdm

    deadline = time.monotonic() + max(1.0, timeout_s)
    with tqdm(total=total_s, desc="fly", unit="sim s", disable=total_s is None or None, dynamic_ncols=True,
              bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} sim s [{elapsed}<{remaining}{postfix}]") as bar:
        while True:
            try:
                sitl.wait(min(0.5, max(0.0, deadline - time.monotonic())))
                return
            except subprocess.TimeoutExpired:
                if time.monotonic() >= deadline:
                    raise
            if comp.poll() not in (None, 0):
                raise SitlError(f"companion exited ({comp.returncode}) during the flight:\n{_tail(comp_log)}")
            if total_s is not None and progress_file.is_file():
                try:
                    p = json.loads(progress_file.read_text())
                except (OSError, ValueError):
                    continue
                bar.update(p["protocol_s"] - bar.n)
                bar.set_postfix(episodes=p["episodes"], gates=f"{p['gates_passed'] / max(1, p['episodes']):.2f}")


def _bench_zoo(zoo: str | Path | None, workdir: Path) -> tuple[Path, str]:
    """A zoo with teacher.onnx and teacher.pt: the given/shipped one, else a randomly initialised teacher."""
    from skydodge.companion.runtime import default_zoo

    z = Path(zoo) if zoo else default_zoo()
    if (z / "teacher.onnx").is_file() and (z / "teacher.pt").is_file():
        return z, "shipped" if zoo is None else str(z)
    import torch
    from skydodge.policies.export import export_policy
    from skydodge.policies.networks import TeacherPolicy

    torch.manual_seed(0)
    out = workdir / "zoo"
    out.mkdir(parents=True, exist_ok=True)
    torch.save({"kind": "teacher", "state_dict": TeacherPolicy().state_dict(), "world": {}, "train_config": {},
                "meta": {"note": "random init for benchmarking"}}, out / "teacher.pt")
    export_policy("teacher", out, out)
    return out, "random-init (no trained teacher found)"


def graph_latency_ms(zoo: Path, names: tuple[str, ...], n: int = 500,
                     runtime: str = "onnx") -> dict[str, dict[str, float]]:
    """Each onboard onnx graph on its own (the file ``runtime`` loads), back to back in this process
    (1 thread, batch 1, random inputs): p50/p99 ms. Set beside the in-flight tick, it shows what the
    loop around the graphs costs."""
    import numpy as np
    from skydodge.companion.runtime import OnnxModel
    from skydodge.companion.telemetry import call_latency_ms
    from skydodge.policies.export import INPUT_SHAPES, random_inputs

    out = {}
    rng = np.random.default_rng(0)
    for name in names:
        model = OnnxModel(zoo / onnx_file(name, runtime))
        feed = random_inputs(INPUT_SHAPES[name], 1, rng)
        out[name] = call_latency_ms(lambda m=model, f=feed: m(**f), n, warmup=50)
    return out


def bench_sitl(seconds: float = 30.0, zoo: str | Path | None = None, pin: bool = False) -> dict[str, Any]:
    """Lockstep throughput with and without the camera, companion tick latency and memory per runtime.

    The real-time factors fly the teacher (no perception), both processes polling 1 ms for each
    other's message before they block (:func:`fly`'s ``spin_s``); ``realtime_factor_no_spin`` is the
    same flight with both blocking at once. ``tick_ms`` and ``companion_rss_mb`` are
    measured on the DDMP when the zoo ships it (one tick = detector on the camera frame + DDM +
    teacher head, one graph: the DDMP's pipeline), else on the teacher; ``tick_policy`` says which. A
    tick is compute only: the wait for its camera frame (the bridge rendering and sending it) is
    ``frame_wait_ms``; ``tick_stages_ms`` splits a vision tick into frame to tensor and the pipeline
    graph; ``graph_ms_onnx`` times the tick policy's onnx graphs alone, back to back
    (:func:`graph_latency_ms`): the pipeline and, for comparison, its three parts. When the zoo has
    the int8 graphs, the DDMP flies once more on ``onnx-int8`` (its tick, stages, RSS) and
    ``graph_ms_onnx_int8`` times the int8 DDM and pipeline alone. ``warm_ups_late``: per runtime, the
    ticks whose sample waited for the companion's warm-up (their ``tick_ms`` counts it; null: no
    warm-up). ``pin`` flies every run with the bridge and the companion on separate cores
    (:func:`fly`); ``cpus`` says which the kernel gave each (null: unpinned).
    """
    with tempfile.TemporaryDirectory(prefix="skydodge-bench-") as tmp:
        z, weights = _bench_zoo(zoo, Path(tmp))
        cfg = EvalConfig(layouts=1, seconds=seconds, seed_base=0, projectiles=True)
        vision = (z / f"{pipeline_of('ddmp')}.onnx").is_file() and all((z / f"{n}.pt").is_file()
                                                                        for n in ("detector", "ddm"))
        tick_policy = "ddmp" if vision else "teacher"
        graphs = graph_latency_ms(z, PIPELINE_PARTS[pipeline_of("ddmp")] + (pipeline_of("ddmp"),) if vision
                                  else ("teacher",))

        def flight(name: str, policy: str, runtime: str, **kw: Any) -> dict[str, Any]:
            return fly(policy, runtime, cfg, zoo=z, workdir=Path(tmp) / name, pin=pin, **kw)

        runs = {
            "teacher_onnx": flight("t_onnx", "teacher", "onnx"),
            "teacher_onnx_no_spin": flight("t_block", "teacher", "onnx", spin_s=0.0),
            "teacher_onnx_camera": flight("t_cam", "teacher", "onnx", camera=True),
            "onnx": flight("onnx", tick_policy, "onnx", camera=vision),
            "torch": flight("torch", tick_policy, "torch", camera=vision),
        }
        int8 = vision and all((z / onnx_file(n, "onnx-int8")).is_file() for n in ("ddm", pipeline_of("ddmp")))
        if int8:
            runs["onnx-int8"] = flight("int8", tick_policy, "onnx-int8", camera=True)
            graphs_int8 = graph_latency_ms(z, ("ddm", pipeline_of("ddmp")), runtime="onnx-int8")

    tick_runtimes = [rt for rt in RUNTIMES if rt in runs]

    def comp(name: str) -> dict[str, Any]:
        return runs[name]["wire"]["companion"] or {}

    def rf(name: str) -> float:
        return runs[name]["wire"]["bridge"]["realtime_factor"]

    return {
        "realtime_factor": rf("teacher_onnx"),
        "realtime_factor_no_spin": rf("teacher_onnx_no_spin"),
        "realtime_factor_camera": rf("teacher_onnx_camera"),
        "realtime_factor_vision": rf("onnx") if vision else None,
        "tick_ms": {rt: {k: comp(rt)["tick_ms"].get(k) for k in ("p50", "p99")} for rt in tick_runtimes},
        "tick_max_ms": {rt: comp(rt)["tick_ms"].get("max") for rt in tick_runtimes},
        "warm_ups_late": {rt: (comp(rt).get("warm_before_tick") or {}).get("late") for rt in tick_runtimes},
        "frame_wait_ms": {rt: {k: comp(rt).get("frame_wait_ms", {}).get(k) for k in ("p50", "p99")}
                          for rt in tick_runtimes},
        "tick_policy": tick_policy,
        "tick_stages_ms": {rt: {k: {q: v.get(q) for q in ("p50", "p99")}
                                for k, v in comp(rt).get("stage_ms", {}).items()} for rt in tick_runtimes},
        "graph_ms_onnx": graphs,
        "graph_ms_onnx_int8": graphs_int8 if int8 else None,
        "companion_rss_mb": {rt: comp(rt).get("peak_rss_mb") for rt in tick_runtimes},
        "sim_seconds": seconds,
        "spin_s": runs["teacher_onnx"]["wire"]["bridge"].get("spin_s"),
        "cpus": {"bridge": runs["onnx"]["wire"]["bridge"].get("cpus"), "companion": comp("onnx").get("cpus")},
        "ticks": {name: comp(name)["tick_ms"].get("n") for name in runs},
        "episodes": {name: runs[name]["episodes"] for name in runs},
        "gates_passed_mean": {name: runs[name]["gates_passed_mean"] for name in runs},
        "camera": {"frames": comp("teacher_onnx_camera").get("camera_frames"), "px": "160x120 RGB8"},
        "weights": weights,
        "cpu_count": os.cpu_count(),
    }
