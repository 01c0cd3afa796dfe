"""The companion's main loop: link in, policy at the control rate, rotor commands out.

Per HIL_SENSOR sample the companion answers with one HIL_ACTUATOR_CONTROLS carrying the sample's
``time_usec`` (the bridge's lockstep waits for exactly that): at a control tick it decodes the
state (:mod:`skydodge.companion.state`), takes the SITL-only privileged vector only for a runtime that
declares ``privileged = True``, a camera frame only for one that declares ``needs_camera``, runs
the policy and converts the action to rotor commands ``u = hover + a · (1 - hover)``; between
ticks it holds the last command (zero-order hold). A SKYDODGE_EPISODE resets the policy's history.
Anything it cannot trust goes to :class:`~skydodge.companion.failsafe.Failsafe`.

Timing: ``tick_ms`` is a tick's compute (state decode, perception, policy, command); the time spent
waiting for the tick's camera frame to arrive is I/O and reported apart as ``frame_wait_ms`` (in
lockstep SITL it is the bridge rendering and sending the frame; on a drone, the camera driver's latency).
Python's garbage collector runs right after a command goes out, not inside a tick
(:mod:`skydodge.companion.gcpause`, ``gc_between_ticks``).

Warm-up (``warm_before_tick``): right after answering the sample before a tick, the companion
runs the policy once more on its last inputs and drops the result. A tick's inference is slower
the longer the CPU was away from it (in SITL, the pipeline graph takes 1.0 ms after a gap of under
5 ms and 1.5 ms after one of 10 ms; 0.72 ms back to back), and on a drone the camera's next frame
is due at a known time, so the warm-up lands just before it. Should the tick's sample be waiting
already when the warm-up ends, that tick's ``tick_ms`` counts the whole warm-up too (the sample may
have waited that long), and ``warm_before_tick.late`` counts it. What waits then is read at once to
tell: only a HIL_SENSOR makes it late. Other messages (in SITL the bridge's episode-end event,
sent the moment physics ends an episode, well before the next episode's first sample) did not
wait for anything that matters, and are handled as usual. Then the companion polls the link (busy,
``spin_before_tick_s``, on machines of two cores or more) for the tick's sample instead of blocking:
a core left idle for the few ms before the tick loses what the warm-up brought into its caches (in
SITL, tick p50 ≈ 0.1 ms lower).

:meth:`Companion.handle` is the whole decode -> decide -> encode path for one message, with no I/O
of its own, so ``skydodge replay`` feeds a recorded .tlog through exactly the code that flew.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
from skydodge.companion.config import CompanionConfig
from skydodge.companion.failsafe import Failsafe
from skydodge.companion.gcpause import GcBetweenTicks
from skydodge.companion.link import Link, LinkClosed, looks_like_tlog
from skydodge.companion.state import Episode, Sample, StateDecoder
from skydodge.companion.telemetry import TickTimer, rss_mb
from skydodge.skywire import mavlink as mv

log = logging.getLogger(__name__)

EXIT_OK, EXIT_LINK_LOST, EXIT_SETUP = 0, 3, 4


class Companion:
    """The onboard loop. ``open()`` loads the policy and connects, ``run()`` flies, ``close()``."""

    def __init__(self, cfg: CompanionConfig, policy: Any | None = None, link: Link | None = None) -> None:
        self.cfg = cfg
        self.policy = policy
        self.key = mv.parse_signing_key(cfg.signing_key)
        self.link = link
        self.camera = None
        self.cpus: tuple[int, ...] | None = None  # the cores open() pinned the process to
        self.decoder = StateDecoder(cfg.physics_hz, cfg.ctrl_hz, cfg.state_source)
        self.failsafe = Failsafe(cfg.failsafe, cfg.hover_command)
        self.tick_errors = 0  # ticks that raised (bad input deep in a stage): flown as the failsafe
        self.timer = TickTimer()  # compute of a tick: state decode + perception + policy
        self.frame_wait = TickTimer()  # waiting for the tick's camera frame to arrive (I/O, not compute)
        self.warm = TickTimer()  # the warm-ups before ticks (cfg.warm_before_tick)
        self.warm_late = 0  # warm-ups that ended with the tick's sample already waiting
        self._warm_due = False
        self._late_s = 0.0  # the last warm-up, when the tick's sample may have waited for it
        self._early: list[Any] = []  # messages read right after a warm-up, handled next
        # Busy-polling for the tick's sample pays only where the peer has a core of its own to work on.
        self._spin_tick = cfg.spin_before_tick_s if (os.cpu_count() or 1) >= 2 else 0.0
        self._spin_until = 0.0  # perf_counter time the poll for the tick's sample gives up
        self.encoder = mv.Encoder(cfg.system_id, cfg.component_id, self.key)
        self._pk_act = self.encoder.packer("HIL_ACTUATOR_CONTROLS")
        self._pk_hb = self.encoder.packer("HEARTBEAT")
        d = mv.dialect()
        self._mode_armed = d.MAV_MODE_FLAG_SAFETY_ARMED | d.MAV_MODE_FLAG_HIL_ENABLED
        self._mode_disarmed = d.MAV_MODE_FLAG_HIL_ENABLED
        self._flags = d.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP if cfg.lockstep else 0
        self._run_end = d.SKYDODGE_EVENT_RUN_END
        self._ev_names = {getattr(d, n): n[len("SKYDODGE_EVENT_"):].lower() for n in dir(d)
                          if n.startswith("SKYDODGE_EVENT_") and isinstance(getattr(d, n), int)}
        self._hb_static = (d.MAV_TYPE_ONBOARD_CONTROLLER, d.MAV_AUTOPILOT_INVALID)
        self._state_active, self._state_critical = d.MAV_STATE_ACTIVE, d.MAV_STATE_CRITICAL
        self.prev_action = np.zeros(4)
        self.held: tuple[float, float, float, float] | None = None
        self.run_ended = False
        self.samples = 0
        self.ticks = 0
        self.episodes = 0
        self.events: Counter[str] = Counter()
        self.commands_sent = 0
        self.last_sample: Sample | None = None
        self._last_answer = b""
        self.repeated_samples = 0
        self.exit_reason = ""
        self.gc: GcBetweenTicks | None = None  # while flying with cfg.gc_between_ticks

    # --- lifecycle ------------------------------------------------------------------------------------------
    def open(self) -> Companion:
        cfg = self.cfg
        if cfg.cpus is not None:  # first: the inference runtimes' threads inherit the pinning
            from skydodge.skywire.affinity import pin_cpus

            self.cpus = pin_cpus(cfg.cpus)
            log.info("companion pinned to CPU cores %s", list(self.cpus))
        if self.policy is None:  # load before connecting: the bridge's timeout starts at the first sample
            from skydodge.companion.runtime import make_policy

            self.policy = make_policy(cfg.policy, cfg.runtime, Path(cfg.zoo) if cfg.zoo else None, cfg.threads)
        from skydodge.companion.runtime import check_action

        # This link carries rotor commands: a CTBR policy's outputs are never sent as rotor speeds.
        check_action(self.policy, "rotors", "the companion's link (PX4's simulator protocol: rotor commands, "
                     "HIL_ACTUATOR_CONTROLS)", "a CTBR policy flies in process (skydodge eval) or through a flight "
                     "controller's rate loop (`companion --fc px4`)")
        if getattr(self.policy, "needs_camera", False) and not cfg.camera:
            raise ValueError(f"policy {cfg.policy!r} needs a camera: pass --camera")
        if self.link is None:
            self.link = Link(cfg.connect, cfg.system_id, cfg.component_id, self.key, cfg.tlog,
                             cfg.connect_timeout_s).open()
        if cfg.camera:
            from skydodge.companion.camera import open_camera

            self.camera = open_camera(cfg.camera, cfg.connect_timeout_s)
        log.info("companion: policy %s (%s), link %s%s", cfg.policy, cfg.runtime, cfg.connect,
                 f", camera {cfg.camera}" if cfg.camera else "")
        return self

    def close(self) -> None:
        if self.camera is not None:
            self.camera.close()
            self.camera = None
        if self.link is not None:
            self.link.close()

    def __enter__(self) -> Companion:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- one message -------------------------------------------------------------------------------------------
    def handle(self, m: Any) -> bytes:
        """Decode one message and return the frames to send in answer (b"" for most)."""
        r = self.decoder.on_message(m)
        if isinstance(r, Sample):
            if self.last_sample is not None and r.time_usec == self.last_sample.time_usec and self._last_answer:
                self.repeated_samples += 1  # the bridge resent it: answer again, do not tick twice
                return self._last_answer
            self.samples += 1
            self.last_sample = r
            if r.precedes_tick:  # the loop polls for the tick's sample until then (spin_before_tick_s)
                self._spin_until = time.perf_counter() + self._spin_tick
            self._warm_due = r.precedes_tick and self.cfg.warm_before_tick and hasattr(self.policy, "warm")
            if r.tick:
                self._tick(r)
            self._late_s = 0.0  # a late warm-up delays only the sample right after it
            self._last_answer = self._actuator(r.time_usec)
            return self._last_answer
        if isinstance(r, Episode):
            self.episodes += 1
            if self.policy is not None:
                self.policy.reset()
            self.prev_action = np.zeros(4)
            self.held = None
            log.info("episode: layout %d (seed %d) episode %d", r.layout, r.layout_seed, r.episode)
        elif m.get_type() == "SKYDODGE_EVENT":
            name = self._ev_names.get(m.type, str(m.type))
            self.events[name] += 1
            if m.type == self._run_end:
                self.run_ended = True
                log.info("bridge: end of run")
        return b""

    def _tick(self, sample: Sample) -> None:
        cfg, pol = self.cfg, self.policy
        t0 = time.perf_counter()
        waited = 0.0
        self.ticks += 1
        try:
            state, why = self.decoder.state(sample, self.prev_action, int(cfg.state_max_age_s * 1e6))
            if state is None:
                self._fail(f"stale state: {why}")
                return
            priv = None
            if pol.privileged:
                priv = self.decoder.privileged_for(sample)
                if priv is None:
                    self._fail(f"no privileged vector: none for sample {sample.time_usec} us (SITL-only)")
                    return
            frame = None
            if self.camera is not None:
                if pol.needs_camera:
                    tw = time.perf_counter()
                    frame = self.camera.frame_for(sample.time_usec, cfg.camera_timeout_s,
                                                  int(cfg.camera_max_age_s * 1e6))
                    waited = time.perf_counter() - tw
                    self.frame_wait.add(waited)
                    if frame is None:
                        self._fail(f"no camera frame: none for sample {sample.time_usec} us")
                        return
                else:
                    self.camera.poll()  # keep the stream drained
            action = np.asarray(pol.act(state, priv, frame), dtype=np.float64).reshape(-1)
            if action.shape != (4,) or not np.all(np.isfinite(action)):
                self._fail(f"bad policy output: {action!r}")
                return
            a = np.clip(action, -1.0, 1.0)
            h = cfg.hover_command
            self.held = tuple((h + a * (1.0 - h)).tolist())
            self.prev_action = a
            self.failsafe.clear()
        except Exception as exc:  # whatever the input did to a stage, the drone gets the failsafe, not a crash
            self.tick_errors += 1
            if self.tick_errors <= 3:
                log.exception("tick at %d us failed", sample.time_usec)
            self._fail(f"tick error: {type(exc).__name__}: {exc}")
        finally:
            self.timer.add(time.perf_counter() - t0 - waited + self._late_s)

    def _signing_hint(self) -> str:
        """Why the link may look silent: every frame failed the signing checks."""
        st = self.link.signing_stats() if self.link is not None else {}
        if st.get("rejected") and not st.get("good"):
            return (f" (signature mismatch: {st['rejected']} frames failed the signing checks; both sides need the "
                    "same --signing-key)")
        return ""

    def _fail(self, reason: str) -> None:
        self.failsafe.trigger(reason)
        self.held = None

    def _actuator(self, time_usec: int) -> bytes:
        if self.held is None or self.failsafe.active:
            u, armed = self.failsafe.command()
        else:
            u, armed = self.held, True
        self.commands_sent += 1
        return self._pk_act(time_usec, u, self._mode_armed if armed else self._mode_disarmed, self._flags)

    def heartbeat(self) -> bytes:
        armed = self.held is not None and not (self.failsafe.active and self.failsafe.mode == "cut")
        return self._pk_hb(*self._hb_static, self._mode_armed if armed else self._mode_disarmed, 0,
                           self._state_critical if self.failsafe.active else self._state_active, 3)

    def _warm_up(self) -> None:
        """Run the policy on its last inputs before a tick (module docstring, Warm-up)."""
        self._warm_due = False
        t0 = time.perf_counter()
        self.policy.warm()
        took = time.perf_counter() - t0
        self.warm.add(took)
        if self.link is not None and self.link.pending():
            self._early = self.link.recv(0.0)  # what waited: handled next, by the loop
            if any(m.get_type() == "HIL_SENSOR" for m in self._early):
                self.warm_late += 1
                self._late_s = took

    def _recv(self, timeout_s: float, spin_s: float | None = None) -> list[Any]:
        """The link's next messages; it polls (busy) ``spin_s`` (default: the config's) before it blocks."""
        return mv.poll_then_wait(self.link.recv, timeout_s, self.cfg.spin_s if spin_s is None else spin_s)

    # --- the loop -------------------------------------------------------------------------------------------------
    def run(self) -> int:
        if not self.cfg.gc_between_ticks:
            return self._run()
        with GcBetweenTicks() as self.gc:
            return self._run()

    def _run(self) -> int:
        cfg, link = self.cfg, self.link
        last_imu = time.monotonic()
        next_hb = 0.0
        next_fs = 0.0
        seen = 0
        try:
            link.send(self.heartbeat())
            while True:
                now = time.monotonic()
                starved = now - last_imu > cfg.imu_timeout_s
                wait = cfg.failsafe_period_s if starved else max(0.0, min(last_imu + cfg.imu_timeout_s, next_hb) - now)
                tick_next = self.last_sample is not None and self.last_sample.precedes_tick  # waits are for a tick's
                spin = max(cfg.spin_s, self._spin_until - time.perf_counter()) if tick_next else cfg.spin_s
                msgs, self._early = self._early or self._recv(min(wait, cfg.heartbeat_period_s), spin), []
                out = b"".join(self.handle(m) for m in msgs)
                now = time.monotonic()
                if self.samples != seen:
                    seen = self.samples
                    last_imu = now
                elif now - last_imu > cfg.imu_timeout_s:
                    self.failsafe.trigger(f"no IMU: no HIL_SENSOR for {now - last_imu:.2f} s{self._signing_hint()}")
                    self.held = None
                    if now >= next_fs:  # keep commanding the safe action while starved
                        next_fs = now + cfg.failsafe_period_s
                        t = self.last_sample.time_usec if self.last_sample is not None else 0
                        out += self._actuator(t)
                    if now - last_imu > cfg.link_timeout_s:
                        self.exit_reason = (f"no HIL_SENSOR for {cfg.link_timeout_s:g} s: link lost"
                                            f"{self._signing_hint()}")
                        log.error("%s", self.exit_reason)
                        return EXIT_LINK_LOST
                if now >= next_hb:
                    next_hb = now + cfg.heartbeat_period_s
                    out += self.heartbeat()
                if out:
                    link.send(out)
                    if self.gc is not None:  # the other side works on what was sent: collect now
                        self.gc.collect()
                    if self._warm_due:
                        self._warm_up()
                if self.run_ended and cfg.exit_on_run_end:
                    self.exit_reason = "run end"
                    return EXIT_OK
        except LinkClosed as exc:
            if self.run_ended:
                self.exit_reason = "run end"
                return EXIT_OK
            self.exit_reason = f"{exc}{self._signing_hint()}"
            log.error("link lost: %s", self.exit_reason)
            return EXIT_LINK_LOST

    def stats(self) -> dict[str, Any]:
        link = self.link
        return {
            "policy": self.cfg.policy, "runtime": self.cfg.runtime, "exit_reason": self.exit_reason,
            "samples": self.samples, "repeated_samples": self.repeated_samples, "ticks": self.ticks,
            "episodes": self.episodes, "commands": self.commands_sent,
            "events": dict(self.events), "tick_ms": self.timer.summary_ms(),
            "frame_wait_ms": self.frame_wait.summary_ms(),
            "stage_ms": self.policy.stage_ms() if hasattr(self.policy, "stage_ms") else {},
            "failsafe": {"entries": self.failsafe.entries, "by_reason": self.failsafe.by_reason},
            "bad_data": link.bad_data if link else 0, "framing": link.framing_stats() if link else {},
            "bad_values": dict(self.decoder.bad_data), "tick_errors": self.tick_errors,
            "camera_errors": dict(getattr(self.camera, "errors", {})),
            "messages_in": link.messages_in if link else 0,
            "signing": link.signing_stats() if link else {},
            "camera_frames": getattr(self.camera, "frames", 0),
            "messages_by_type": dict(self.decoder.counts), "cpus": list(self.cpus) if self.cpus else None,
            "state_from": self.decoder.reading, "state_messages_ignored": dict(self.decoder.ignored),
            "gc_between_ticks": self.gc.stats() if self.gc is not None else None,
            "warm_before_tick": {"runs": len(self.warm.durations), "late": self.warm_late,
                                 "ms": self.warm.summary_ms()} if self.cfg.warm_before_tick else None,
        } | rss_mb()


def check_writable(path: str | Path, what: str) -> None:
    """Refuse, before anything flies, an output file that could not be written (its folder must exist)."""
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{what} {p} is a folder, not a file")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise ValueError(f"{what} {p}: no folder {parent}")
    if not os.access(parent, os.W_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise ValueError(f"{what} {p} is not writable")


def run_companion(cfg: CompanionConfig) -> tuple[int, dict[str, Any]]:
    """Open, fly until the run ends or the link is lost, write the stats; returns (exit code, stats)."""
    for path, what in ((cfg.stats_json, "--stats-json"), (cfg.tlog, "--tlog")):
        if path:
            try:
                check_writable(path, what)
            except ValueError as exc:
                log.error("companion setup failed: %s", exc)
                return EXIT_SETUP, {"exit_reason": f"setup failed: {exc}"}
    comp = Companion(cfg)
    try:
        comp.open()
    except (OSError, ValueError) as exc:  # OSError: connection refused, file not found, no CPU pinning here
        log.error("companion setup failed: %s", exc)
        comp.close()
        return EXIT_SETUP, {"exit_reason": f"setup failed: {exc}"}
    try:
        code = comp.run()
    except KeyboardInterrupt:
        comp.exit_reason = "interrupted"
        code = EXIT_LINK_LOST
    finally:
        stats = comp.stats()
        comp.close()
    if cfg.stats_json:
        Path(cfg.stats_json).write_text(json.dumps(stats, indent=1))
    log.info("companion stats: %s", json.dumps(stats))
    return code, stats


def replay(path: str | Path, cfg: CompanionConfig | None = None, policy: Any | None = None) -> dict[str, Any]:
    """Feed a recorded .tlog through the companion's decode path; report what it decoded.

    With a ``policy``, every control tick is recomputed exactly as in flight and the commands are
    compared with the recorded HIL_ACTUATOR_CONTROLS (``max_abs_command_diff``).
    """
    cfg = cfg or CompanionConfig()
    if not Path(path).is_file():
        raise FileNotFoundError(f"log not found: {path}")
    if not looks_like_tlog(path):
        raise ValueError(f"{path} is not a MAVLink telemetry log (.tlog: time-stamped MAVLink frames, as the "
                         "companion's --tlog and MAVProxy write them)")
    if policy is not None and getattr(policy, "needs_camera", False):
        raise ValueError("a .tlog holds no camera frames: replay --policy can recompute only the teacher's ticks")
    link = Link(str(path), is_log=True).open()
    comp = Companion(cfg, policy=policy, link=link)
    recorded: dict[int, list[float]] = {}
    replayed: dict[int, list[float]] = {}
    states: list[np.ndarray] = []
    parser = mv.FrameParser()
    t_first = t_last = None
    try:
        while True:
            try:
                msgs = link.recv(0.0)
            except LinkClosed:
                break
            for m in msgs:
                t = m.get_type()
                if t == "HIL_ACTUATOR_CONTROLS":  # what the companion sent when it flew
                    recorded[m.time_usec] = list(m.controls[:4])
                    continue
                if t == "HIL_SENSOR":
                    t_first = m.time_usec if t_first is None else t_first
                    t_last = m.time_usec
                if policy is not None:
                    out = comp.handle(m)
                    for fr in parser.feed(out):
                        if fr.name == "HIL_ACTUATOR_CONTROLS":
                            f = mv.FrameParser.decode(fr)
                            replayed[f["time_usec"]] = list(f["controls"][:4])
                else:
                    r = comp.decoder.on_message(m)
                    if isinstance(r, Sample):
                        comp.samples += 1
                        if r.tick:
                            comp.ticks += 1
                            s, _ = comp.decoder.state(r, np.zeros(4), int(cfg.state_max_age_s * 1e6))
                            if s is not None:
                                states.append(s)
                    elif isinstance(r, Episode):
                        comp.episodes += 1
                    elif t == "SKYDODGE_EVENT":
                        comp.events[comp._ev_names.get(m.type, str(m.type))] += 1
    finally:
        link.close()
    report: dict[str, Any] = {
        "log": str(path), "messages": link.messages_in, "bad_data": link.bad_data,
        "messages_by_type": dict(comp.decoder.counts) | {"HIL_ACTUATOR_CONTROLS": len(recorded)},
        "samples": comp.samples, "ticks": comp.ticks, "episodes": comp.episodes, "events": dict(comp.events),
        "sim_time_s": None if t_first is None else round((t_last - t_first) * 1e-6, 4),
        "recorded_commands": len(recorded),
    }
    if states:
        arr = np.stack(states)
        report["state_min"] = np.round(arr.min(axis=0), 3).tolist()
        report["state_max"] = np.round(arr.max(axis=0), 3).tolist()
    if policy is not None:
        common = sorted(set(recorded) & set(replayed))
        diff = max((max(abs(a - b) for a, b in zip(recorded[t], replayed[t])) for t in common), default=None)
        report.update({"replayed_commands": len(replayed), "compared_commands": len(common),
                       "max_abs_command_diff": diff, "failsafe_entries": comp.failsafe.entries})
    return report
