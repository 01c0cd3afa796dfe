"""``skydodge fly --fc px4``: a CTBR vision policy flown by the companion through the PX4-like autopilot endpoint.

Per layout seed of the protocol, :func:`fly_px4` starts ``skydodge sitl --fc px4 --seed SEED --camera`` and
``skydodge companion --fc px4 --policy P --camera sim:tcp:…`` as two OS processes (each in its own session,
on loopback ports: the endpoint's own are free ones it reports, the companion's UDP port a free one chosen
here), waits for the companion to fly its sequence (heartbeat, setpoint stream, arm, Offboard, take-off with
the scripted hover to the policies' start height, handover, ``seconds`` of the policy, Land, disarm), stops
the endpoint (SIGTERM: it writes its results) and scores the layout from the endpoint's task events.

**A layout's score is its first episode.** ``skydodge eval`` flies each layout ``seconds`` of simulated time
with episodes back to back, each from the air start, restarted after a crash. The endpoint cannot restart
an episode: it is a vehicle in real time that boots on the pad and flies one course until stopped; a
crash there is logged and ends nothing. So each layout is flown once, and its one episode is what eval's
first episode on that layout is: from the handover (the policy's first tick, at the air start's height)
until the first crash, the last gate (success) or ``min(seconds, episode_s)`` of flight (eval truncates
an episode at ``episode_s``, 20 s; a longer ``--seconds`` adds nothing here). Times are the autopilot's
(simulated time since boot, the estimate messages' ``time_boot_ms`` at the policy's first and last tick).
Gates passed, crashes and projectiles fired inside that window count; those before the handover (the
take-off) do not (counted apart: ``crashes_before_handover``). A companion that stops streaming during the
policy's flight (its own failure) ends the episode as ``stopped_streaming`` unless a crash came first.
What the wire does not carry is left out: the share of steps with the gate in view (``n/a``) and the
projectiles avoided (0).

The metrics are :func:`skydodge.simbridge.protocol.protocol_result`'s (``gates_passed_mean``,
``success_rate``, ``time_to_gate_mean_s``, …) with ``profile``, ``action``, ``policy``, ``runtime``,
``fc: px4``, and a ``wire`` section (per layout: both processes' statistics and exit codes).
"""

from __future__ import annotations

import json
import logging
import socket
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from skydodge.policies.evaluate import EvalConfig
from skydodge.simbridge.config import WorldConfig
from skydodge.simbridge.protocol import LayoutRun, profile_fields, protocol_result
from skydodge.simbridge.rollout import EpisodeResult
from skydodge.skywire.models import VISION_POLICIES
from skydodge.tools import cli_argv
from skydodge.tools.sitl import SitlError, _raise_on_sigterm, _stop, _tail

log = logging.getLogger(__name__)

# companion --fc px4 exit codes (skydodge.companion.offboard) after which the layout is scored
EXIT_OK, EXIT_STOPPED_STREAMING, EXIT_NOT_LANDED = 0, 5, 7
LAND_TIMEOUT_S = 15.0  # the companion waits this long for the disarm after Land (a crashed vehicle may not)
SCORING = ("first episode per layout: from the handover (the policy's first tick) to the first crash, the last "
           "gate or min(seconds, episode_s) of flight; the endpoint restarts no episode")


def _free_udp_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def px4_world(config_path: str | None = None, overrides: tuple[str, ...] = ()) -> WorldConfig:
    """The world ``sitl --fc px4`` builds from these options (action ctbr, ground start, then the overrides)."""
    from skydodge.skywire.config import load_config

    world = load_config(WorldConfig, config_path, ("action=ctbr", "start=ground") + tuple(overrides))
    if world.action != "ctbr" or world.start != "ground":
        raise ValueError(f"fly --fc px4 flies a flight controller from the pad: the world needs action ctbr and "
                         f"start ground (got action {world.action}, start {world.start})")
    return world


def check_policy(policy: str, runtime: str, zoo: str | Path | None) -> str:
    """Load the policy as the companion will and refuse one that cannot fly a flight controller; its action."""
    from skydodge.companion.runtime import check_action, make_policy

    if policy not in VISION_POLICIES:
        why = ("reads the simulator's privileged vector, which an autopilot does not send" if policy == "teacher"
               else "is not a vision policy")
        raise ValueError(f"fly --fc px4 flies a CTBR vision policy ({', '.join(VISION_POLICIES)}) from the camera and "
                         f"the autopilot's estimate; {policy} {why}")
    check_action(make_policy(policy, runtime, Path(zoo) if zoo else None), "ctbr",
                 "fly --fc px4 (a flight controller: collective thrust + body rates)",
                 "a rotor policy cannot fly a flight controller; fly it with `skydodge fly` (the simulator "
                 "protocol) or score it with `skydodge eval`")
    return "ctbr"  # what its files say (check_action refused anything else)


def companion_sets(world: WorldConfig, seconds: float) -> list[str]:
    """The companion's settings that make it fly the world's CTBR action as the simulator does."""
    from skydodge.simbridge.flight_controller import RateController

    fc = RateController(world.rate_control, world.airframe, 1, world.physics_hz)
    rc = world.rate_control
    return [f"seconds={seconds!r}", f"policy_hz={world.ctrl_hz}", f"hover_thrust={fc.hover_thrust_n!r}",
            f"rate_max_deg_s=[{rc.MC_ACRO_R_MAX!r}, {rc.MC_ACRO_P_MAX!r}, {rc.MC_ACRO_Y_MAX!r}]",
            f"handover_height_m={world.course.start_height_m - world.airframe.collision_radius_m!r}",
            f"land_timeout_s={LAND_TIMEOUT_S}"]


def layout_episode(endpoint: dict[str, Any], companion: dict[str, Any], companion_exit: int, n_gates: int,
                   ctrl_hz: float) -> tuple[EpisodeResult, int]:
    """One layout's episode from the endpoint's task events and the companion's policy window (module docstring);
    and the crashes before the handover."""
    start_ms, end_ms = companion["policy_time_boot_ms"]
    t0, t_end = start_ms / 1000.0, end_ms / 1000.0 + 1.0 / ctrl_hz  # the last setpoint holds one tick
    gates: list[float] = []
    cause, fired, before = "none", 0, 0
    for ev in endpoint["stats"]["task_events"]:
        t = ev["t_s"]
        if t < t0:
            before += ev["event"] == "crash"
            continue
        if t > t_end:
            break
        if ev["event"] == "crash":
            cause, t_end = ev["cause"], t
            break
        if ev["event"] == "gate_passed":
            gates.append(round(t - t0, 3))
            if len(gates) == n_gates:
                t_end = t
                break
        elif ev["event"] == "projectile_fired":
            fired += 1
    if cause == "none" and len(gates) < n_gates and companion_exit == EXIT_STOPPED_STREAMING:
        cause = "stopped_streaming"
    ep = EpisodeResult(gates_passed=len(gates), gate_times_s=gates, crash_cause=cause, success=len(gates) == n_gates,
                       duration_s=round(t_end - t0, 3), projectiles_fired=fired, projectiles_avoided=0, steps=0)
    return ep, before


def fly_px4(policy: str, runtime: str = "onnx", cfg: EvalConfig | None = None, zoo: str | Path | None = None,
            config_path: str | None = None, overrides: tuple[str, ...] = (), workdir: str | Path | None = None,
            verbose: int = 0, progress: bool = False, layout_timeout_s: float | None = None) -> dict[str, Any]:
    """Fly ``policy`` (a CTBR vision policy) through the autopilot endpoint on each layout of ``cfg``; the fly
    metrics (module docstring). Raises ValueError (bad world, a policy that cannot fly a flight controller) before
    anything starts, :class:`~skydodge.tools.sitl.SitlError` when a layout cannot be flown (with both logs' tails)."""
    from tqdm import tqdm

    cfg = cfg or EvalConfig()
    world = px4_world(config_path, overrides)
    action = check_policy(policy, runtime, zoo)
    seconds = min(cfg.seconds, world.episode_s)
    timeout_s = layout_timeout_s or 120.0 + 15.0 + 2.0 * seconds + LAND_TIMEOUT_S
    tmp = tempfile.TemporaryDirectory(prefix="skydodge-fly-px4-") if workdir is None else None
    wd = Path(tmp.name if tmp is not None else workdir)
    runs, wire = [], []
    t_start = time.monotonic()
    try:
        with tqdm(total=cfg.layouts, desc="fly px4", unit="layout", dynamic_ncols=True, disable=not progress) as bar:
            for i, seed in enumerate(cfg.seeds()):
                lay_dir = wd / f"layout-{seed}"
                lay_dir.mkdir(parents=True, exist_ok=True)
                t_lay = time.monotonic()
                res, stats, code = _fly_layout(policy, runtime, zoo, world, cfg, seed, seconds, lay_dir, config_path,
                                               overrides, verbose, timeout_s)
                ep, before = layout_episode(res, stats, code, world.course.n_gates, world.ctrl_hz)
                runs.append(LayoutRun(i, seed, (np.zeros((0, 3)), np.zeros(0)), [ep]))
                st, ap = res["stats"], res["autopilot"]
                wire.append({"seed": seed, "companion_exit": code, "endpoint_exit": res["exit_code"],
                             "companion": stats,
                             "crashes_before_handover": before,
                             "endpoint": {"realtime_factor": st["realtime_factor"], "overruns": st["overruns"],
                                          "camera_frames": st["camera_frames"], "sim_s": st["sim_s"],
                                          "took_off": ap["took_off"], "setpoints": ap["setpoints"],
                                          "setpoints_rejected": ap["setpoints_rejected"], "armed": res["armed"],
                                          "mode_changes": ap["mode_changes"]},
                             "wall_s": round(time.monotonic() - t_lay, 2)})
                bar.update(1)
                bar.set_postfix(gates=f"{np.mean([r.episodes[0].gates_passed for r in runs]):.2f}")
    finally:
        if tmp is not None:
            tmp.cleanup()
    out = protocol_result(runs, cfg, world.course.n_gates) | profile_fields(world) | {"action": action}
    out.update({"policy": policy, "runtime": runtime, "fc": "px4", "scoring": SCORING, "episode_s": world.episode_s,
                "wire": {"layouts": wire, "wall_s": round(time.monotonic() - t_start, 2)}})
    return out


def _fly_layout(policy: str, runtime: str, zoo: str | Path | None, world: WorldConfig, cfg: EvalConfig, seed: int,
                seconds: float, wd: Path, config_path: str | None, overrides: tuple[str, ...], verbose: int,
                timeout_s: float) -> tuple[dict[str, Any], dict[str, Any], int]:
    """One layout: endpoint, then the companion; both stopped on every way out. (endpoint results with its
    ``exit_code``, companion statistics, companion exit code)."""
    import os

    ready, results, stats_path = wd / "ready.json", wd / "endpoint.json", wd / "companion.json"
    sitl_log, comp_log = wd / "sitl.log", wd / "companion.log"
    for f in (ready, results, stats_path):
        f.unlink(missing_ok=True)
    vflags = ["-" + "v" * verbose] if verbose else []
    port = _free_udp_port()
    sitl_cmd = cli_argv(*vflags) + [
        "sitl", "--fc", "px4", "--seed", str(seed), "--port", "0", "--offboard-port", str(port), "--gcs-port", "0",
        "--camera", "--camera-port", "0", "--projectiles" if cfg.projectiles else "--no-projectiles",
        "--duration", f"{timeout_s:g}", "--ready-file", str(ready), "--results-json", str(results)]
    if config_path:
        sitl_cmd += ["--config", str(config_path)]
    for o in overrides:
        sitl_cmd += ["--set", o]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    sitl = comp = None
    old_term = _raise_on_sigterm()
    t0 = time.monotonic()

    def logs() -> str:
        return f"\n--- sitl --fc px4:\n{_tail(sitl_log)}\n--- companion --fc px4:\n{_tail(comp_log)}"

    try:
        with open(sitl_log, "wb") as so:
            sitl = subprocess.Popen(sitl_cmd, stdout=so, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                                    start_new_session=True)
        while not ready.is_file():
            if sitl.poll() is not None:
                raise SitlError(f"layout {seed}: sitl --fc px4 exited ({sitl.returncode}) before listening:{logs()}")
            if time.monotonic() - t0 > 120:
                raise SitlError(f"layout {seed}: sitl --fc px4 did not start within 120 s:{logs()}")
            time.sleep(0.05)
        ports = json.loads(ready.read_text())
        comp_cmd = cli_argv(*vflags) + [
            "companion", "--fc", "px4", "--connect", f"udpin:{ports['host']}:{port}", "--policy", policy,
            "--runtime", runtime, "--camera", f"sim:tcp:{ports['host']}:{ports['camera_port']}",
            "--stats-json", str(stats_path)]
        if zoo:
            comp_cmd += ["--zoo", str(zoo)]
        for o in companion_sets(world, seconds):
            comp_cmd += ["--set", o]
        with open(comp_log, "wb") as co:
            comp = subprocess.Popen(comp_cmd, stdout=co, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                                    start_new_session=True)
        while comp.poll() is None:
            if sitl.poll() is not None:
                raise SitlError(f"layout {seed}: sitl --fc px4 exited ({sitl.returncode}) during the flight:{logs()}")
            if time.monotonic() - t0 > timeout_s:
                raise SitlError(f"layout {seed}: the flight did not end within {timeout_s:.0f} s:{logs()}")
            time.sleep(0.1)
        _stop(sitl, grace_s=20.0)  # SIGTERM: the endpoint stops and writes its results
        if not results.is_file() or not stats_path.is_file():
            raise SitlError(f"layout {seed}: no results (endpoint exit {sitl.returncode}, companion exit "
                            f"{comp.returncode}):{logs()}")
        res, stats = json.loads(results.read_text()), json.loads(stats_path.read_text())
        res["exit_code"], code = sitl.returncode, comp.returncode
        if code not in (EXIT_OK, EXIT_STOPPED_STREAMING, EXIT_NOT_LANDED) or not stats.get("policy_ticks"):
            raise SitlError(f"layout {seed}: the companion did not fly the policy (exit {code}, phase "
                            f"{stats.get('phase')}): {stats.get('exit_reason')}{logs()}")
        return res, stats, code
    finally:
        _stop(comp)
        _stop(sitl)
        if old_term is not None:
            import signal

            signal.signal(signal.SIGTERM, old_term)
