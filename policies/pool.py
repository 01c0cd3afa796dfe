"""Many independent tasks on local worker processes or on a Ray cluster, results in task order.

One interface, :func:`run_tasks`, behind ``--workers N`` (spawned local processes, one core each) and
``--ray auto|local|ADDRESS`` (Ray tasks): each task is a picklable unit (for ``eval`` a (policy, layout
seed, config) tuple) handed to a module-level function. Results come back in task order, whichever
worker ran which task, so a caller's output does not depend on the backend or the number of workers.

Failures: a task whose worker dies, or that runs past ``task_timeout_s`` (its worker is killed), is
run again up to ``retries`` times and reported (:class:`PoolReport`: ``retries`` and one entry in
``failures`` per failed attempt). A result is taken once per task (a killed attempt's result can not
arrive), so no task is lost or counted twice; a task that fails every attempt stops the run
(:class:`TaskFailed`). An exception raised by the task function itself is not retried (it is the same
on every attempt): it is re-raised in the caller. Ctrl-C (or any error) stops every worker: local
workers are killed, and each one also asks Linux to send it SIGTERM when its parent dies
(PR_SET_PDEATHSIG, :func:`die_with_parent`); Ray tasks are cancelled (``force``: their worker processes
are killed) and a Ray started here is shut down.

``shared``: one object every task needs (e.g. a policy's weights), shipped once per worker process
(local) or put once into Ray's object store and fetched once per worker process (Ray), not once per
task; the task function is then called as ``fn(task, shared)``.

Fault injection for tests: ``SKYDODGE_POOL_FAULT=die:I`` (or ``hang:I``) makes the first attempt of
task ``I`` exit its worker process (or sleep until it is killed); read by the caller and applied only
by the worker-side wrapper, so it reaches Ray workers on other machines too.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

log = logging.getLogger(__name__)

FAULT_ENV = "SKYDODGE_POOL_FAULT"
_SHARED_CACHE: dict[str, Any] = {}  # per Ray worker process: the shared object, fetched once


class PoolConfig(BaseModel):
    """Where the tasks run: in this process (workers 1, no ray), local processes, or Ray."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    workers: int = Field(1, ge=1, le=256, description="local worker processes (ignored with ray)")
    ray: str | None = Field(None, description="auto: a running Ray cluster, else a new local one; local: a new "
                                              "local Ray; or a cluster's address (host:port, ray://host:port)")
    task_timeout_s: float | None = Field(None, gt=0.0, description="a task running longer is killed and retried")
    retries: int = Field(1, ge=0, le=10, description="further attempts of a task whose worker died or hung")

    @property
    def backend(self) -> str:
        return "ray" if self.ray else "local" if self.workers > 1 else "serial"


@dataclass
class PoolReport:
    """What the run cost: the backend, its parallelism, retried attempts and why each failed."""

    backend: str
    workers: int
    tasks: int = 0
    retries: int = 0
    failures: list[dict[str, Any]] = field(default_factory=list)  # {"task", "attempt", "error"}

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class TaskFailed(RuntimeError):
    """A task failed on every attempt (its worker died or hung each time)."""

    def __init__(self, message: str, report: PoolReport) -> None:
        super().__init__(message)
        self.report = report


def die_with_parent(parent_pid: int | None = None) -> None:
    """Worker start-up: on Linux the worker is sent SIGTERM when the process that started it dies,
    so a killed run leaves no orphaned workers behind (elsewhere a no-op). A parent that died while
    the worker was still starting (before this ran) is caught by comparing ``parent_pid``."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        pr_set_pdeathsig = 1
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGTERM))
        if parent_pid is not None and os.getppid() != parent_pid:
            os._exit(1)


def one_thread() -> None:
    """A worker computes on one core (the pool's size is the parallelism). torch is not imported for it
    (seconds per worker): before torch loads, OMP_NUM_THREADS=1 gives it one intra-op thread."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = "1"
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def _fault() -> tuple[str, int] | None:
    raw = os.environ.get(FAULT_ENV)
    if not raw:
        return None
    kind, _, index = raw.partition(":")
    if kind not in ("die", "hang") or not index.isdigit():
        raise ValueError(f"{FAULT_ENV}={raw!r}: expected die:INDEX or hang:INDEX")
    return kind, int(index)


def _inject(fault: tuple[str, int] | None, index: int, attempt: int) -> None:
    if fault is None or fault[1] != index or attempt != 0:
        return
    if fault[0] == "die":
        os._exit(3)
    time.sleep(3600)


def run_tasks(fn: Callable, tasks: Sequence[Any], cfg: PoolConfig | None = None, shared: Any = None,
              desc: str = "tasks", progress: bool = False, report: PoolReport | None = None) -> list[Any]:
    """``[fn(t) for t in tasks]`` (or ``fn(t, shared)``) on ``cfg``'s backend, in task order.

    ``fn`` must be a module-level function (it is pickled by name) and each task picklable. ``report``,
    when given, is filled in (backend, retries, failures)."""
    cfg = cfg or PoolConfig()
    rep = report if report is not None else PoolReport(cfg.backend, cfg.workers)
    rep.backend, rep.tasks = cfg.backend, len(tasks)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(tasks), desc=desc, unit=desc.rstrip("s") or "task", dynamic_ncols=True)
    try:
        if cfg.ray:
            return _run_ray(fn, list(tasks), cfg, shared, rep, bar)
        if cfg.workers <= 1 or len(tasks) <= 1:
            rep.workers = 1
            out = []
            for t in tasks:
                out.append(fn(t) if shared is None else fn(t, shared))
                if bar is not None:
                    bar.update(1)
            return out
        rep.workers = min(cfg.workers, len(tasks))
        return _run_local(fn, list(tasks), cfg, shared, rep, bar)
    finally:
        if bar is not None:
            bar.close()


def _failed(rep: PoolReport, cfg: PoolConfig, index: int, attempts: list[int], error: str) -> None:
    """Count a failed attempt of task ``index``; raise once it has no attempts left."""
    rep.failures.append({"task": index, "attempt": attempts[index], "error": error})
    attempts[index] += 1
    if attempts[index] > cfg.retries:
        raise TaskFailed(f"task {index} failed {attempts[index]} times, last: {error}", rep)
    log.warning("task %d failed (%s); running it again (attempt %d of %d)", index, error, attempts[index] + 1,
                cfg.retries + 1)
    rep.retries += 1


# ---- local processes -----------------------------------------------------------------------------------------

def _local_worker(conn, parent_pid: int, fn: Callable, shared: Any) -> None:  # noqa: ANN001 - a Connection
    """A local worker: run the tasks it is sent until it is sent None."""
    import signal

    die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it stops the workers
    one_thread()
    conn.send(None)  # ready: a task's clock starts when a ready worker is handed it
    while True:
        msg = conn.recv()
        if msg is None:
            return
        index, attempt, task, fault = msg
        _inject(fault, index, attempt)
        try:
            result = fn(task) if shared is None else fn(task, shared)
        except Exception as exc:  # the task's own error: the caller re-raises it
            try:
                import pickle

                pickle.dumps(exc)
            except Exception:  # noqa: BLE001 - an exception that does not pickle travels as text
                import traceback

                exc = RuntimeError("".join(traceback.format_exception(exc)))
            conn.send((index, False, exc))
            continue
        conn.send((index, True, result))


class _Worker:
    def __init__(self, ctx, fn: Callable, shared: Any) -> None:  # noqa: ANN001 - a multiprocessing context
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_local_worker, args=(child, os.getpid(), fn, shared), daemon=True)
        self.proc.start()
        child.close()
        self.task: int | None = None
        self.started = 0.0
        self.ready = False

    def stop(self, kill: bool = False) -> None:
        if kill:
            self.proc.kill()
        elif self.proc.is_alive():
            try:
                self.conn.send(None)
            except OSError:
                self.proc.kill()
        self.proc.join(5.0)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(5.0)
        self.conn.close()


def _run_local(fn: Callable, tasks: list, cfg: PoolConfig, shared: Any, rep: PoolReport, bar) -> list:  # noqa: ANN001
    from multiprocessing import connection, get_context

    ctx = get_context("spawn")  # fresh interpreters: no forked PyBullet or onnxruntime state
    fault = _fault()
    results: list[Any] = [None] * len(tasks)
    done = [False] * len(tasks)
    attempts = [0] * len(tasks)
    pending = deque(range(len(tasks)))
    workers = [_Worker(ctx, fn, shared) for _ in range(rep.workers)]
    n_done = start_failures = 0
    try:
        while n_done < len(tasks):
            for i, w in enumerate(workers):
                if w.ready and w.task is None and pending:
                    index = pending.popleft()
                    try:
                        w.conn.send((index, attempts[index], tasks[index], fault))
                    except OSError:  # the idle worker died: a fresh one, the task not started (no attempt)
                        pending.appendleft(index)
                        w.stop(kill=True)
                        workers[i] = _Worker(ctx, fn, shared)
                        continue
                    w.task, w.started = index, time.monotonic()
            busy = [w for w in workers if w.task is not None]
            starting = [w for w in workers if not w.ready]
            timeout = None
            if cfg.task_timeout_s is not None and busy:
                timeout = max(0.0, min(w.started + cfg.task_timeout_s for w in busy) - time.monotonic())
            watched = busy + starting
            ready = set(connection.wait([w.conn for w in watched] + [w.proc.sentinel for w in watched], timeout))
            for i, w in enumerate(workers):
                if not w.ready and (w.conn in ready or w.proc.sentinel in ready):
                    try:
                        w.conn.recv()
                        w.ready = True
                    except (EOFError, OSError):  # died while starting: no task was lost, start another
                        code = _exit_code(w.proc)
                        w.stop(kill=True)
                        start_failures += 1
                        if start_failures > 2 * len(workers):
                            raise RuntimeError(f"local workers keep dying while starting (exit code {code})") \
                                from None
                        log.warning("a worker died while starting (exit code %s); starting another", code)
                        workers[i] = _Worker(ctx, fn, shared)
                    continue
                if w.task is None:
                    continue
                error = None
                if w.conn in ready:
                    try:
                        index, ok, value = w.conn.recv()
                    except (EOFError, OSError):
                        error = f"worker died (exit code {_exit_code(w.proc)})"
                    else:
                        w.task = None
                        if not ok:
                            raise value
                        if not done[index]:
                            results[index], done[index] = value, True
                            n_done += 1
                            if bar is not None:
                                bar.update(1)
                        continue
                elif w.proc.sentinel in ready:
                    error = f"worker died (exit code {_exit_code(w.proc)})"
                elif cfg.task_timeout_s is not None and time.monotonic() - w.started > cfg.task_timeout_s:
                    error = f"timed out after {cfg.task_timeout_s:g} s (worker killed)"
                if error is None:
                    continue
                index = w.task
                w.task = None
                w.stop(kill=True)
                workers[i] = _Worker(ctx, fn, shared)
                _failed(rep, cfg, index, attempts, error)
                pending.appendleft(index)
    finally:  # also on Ctrl-C: no worker outlives the run
        for w in workers:
            w.stop(kill=w.task is not None)
    return results


def _exit_code(proc) -> int | None:  # noqa: ANN001 - a multiprocessing Process
    proc.join(1.0)
    return proc.exitcode


# ---- Ray -----------------------------------------------------------------------------------------------------

def _ray_task(fn: Callable, index: int, attempt: int, task: Any, fault: tuple[str, int] | None,
              shared: list | None) -> Any:
    """A Ray task: the shared object fetched from the object store once per worker process."""
    one_thread()
    _inject(fault, index, attempt)
    if shared is None:
        return fn(task)
    ref = shared[0]  # nested in a list, so Ray hands over the reference, not the object
    key = ref.hex()
    if key not in _SHARED_CACHE:
        import ray

        _SHARED_CACHE.clear()
        _SHARED_CACHE[key] = ray.get(ref)
    return fn(task, _SHARED_CACHE[key])


_REMOTE = None  # _ray_task as a Ray remote function


def ray_init(address: str, num_cpus: int | None = None) -> bool:
    """Connect to (or start) Ray; True when this call started or joined it (and so should shut it down)."""
    import ray

    if ray.is_initialized():
        return False
    kwargs: dict[str, Any] = {"include_dashboard": False, "configure_logging": False, "log_to_driver": False}
    if address == "local":
        ray.init(address="local", num_cpus=num_cpus, **kwargs)
    elif address == "auto":
        ray.init(**kwargs)  # RAY_ADDRESS or a `ray start` on this machine, else a new local instance
    else:
        ray.init(address=address, **kwargs)
    return True


def _run_ray(fn: Callable, tasks: list, cfg: PoolConfig, shared: Any, rep: PoolReport, bar) -> list:  # noqa: ANN001
    import ray
    from ray.exceptions import GetTimeoutError, RayError, RayTaskError, TaskCancelledError

    started_here = ray_init(cfg.ray, num_cpus=cfg.workers if cfg.workers > 1 else None)
    global _REMOTE
    if _REMOTE is None:  # defined once per driver: Ray exports the function once
        _REMOTE = ray.remote(num_cpus=1, max_retries=0)(_ray_task)  # retries are ours, so they are counted
    remote = _REMOTE
    fault = _fault()
    shared_ref = None if shared is None else [ray.put(shared)]
    # In flight: one task per CPU, so a task starts when it is submitted and its clock (task_timeout_s, counted
    # from submission) does not run while it queues; a fresh worker process's start-up does count.
    window = max(1, int(ray.cluster_resources().get("CPU", 1)))
    rep.workers = window
    results: list[Any] = [None] * len(tasks)
    attempts = [0] * len(tasks)
    pending = deque(range(len(tasks)))
    flight: dict[Any, tuple[int, float]] = {}  # ref -> (task index, submitted at)
    n_done = 0
    try:
        while n_done < len(tasks):
            while pending and len(flight) < window:
                i = pending.popleft()
                flight[remote.remote(fn, i, attempts[i], tasks[i], fault, shared_ref)] = (i, time.monotonic())
            timeout = None
            if cfg.task_timeout_s is not None:
                timeout = max(0.0, min(t for _, t in flight.values()) + cfg.task_timeout_s - time.monotonic())
            ready, _ = ray.wait(list(flight), num_returns=1, timeout=timeout)
            for ref in ready:
                i, _ = flight.pop(ref)
                try:
                    results[i] = ray.get(ref)
                except RayTaskError as exc:  # the task's own error: not retried
                    raise exc.as_instanceof_cause() from None
                except (RayError, GetTimeoutError) as exc:  # the worker or its node died
                    _failed(rep, cfg, i, attempts, f"worker died ({type(exc).__name__})")
                    pending.appendleft(i)
                    continue
                n_done += 1
                if bar is not None:
                    bar.update(1)
            if cfg.task_timeout_s is not None:
                now = time.monotonic()
                for ref, (i, t) in list(flight.items()):
                    if now - t > cfg.task_timeout_s:
                        del flight[ref]
                        ray.cancel(ref, force=True)
                        _failed(rep, cfg, i, attempts, f"timed out after {cfg.task_timeout_s:g} s (worker killed)")
                        pending.appendleft(i)
    except BaseException:  # Ctrl-C or a failed task: no task keeps running
        for ref in flight:
            try:
                ray.cancel(ref, force=True)
            except (RayError, TaskCancelledError, ValueError):  # already finished
                pass
        raise
    finally:
        if started_here:
            ray.shutdown()
    return results


# ---- a folder shipped as one object (weights to workers that may not share this machine's disk) -------------

_UNPACKED: dict[str, str] = {}  # per process: content hash -> the folder it was written to

WEIGHT_SUFFIXES = (".onnx", ".pt", ".json")


def pack_files(named: dict[str, str | os.PathLike]) -> dict[str, Any]:
    """Files by the names they get on the other side (``{"teacher.pt": path}``), as one picklable object with
    a hash of their contents (:func:`unpacked_folder` writes them out)."""
    import hashlib
    from pathlib import Path

    files = {name: Path(path).read_bytes() for name, path in sorted(named.items())}
    digest = hashlib.sha256()
    for name, data in files.items():
        digest.update(name.encode() + b"\0" + hashlib.sha256(data).digest())
    return {"sha256": digest.hexdigest(), "files": files}


def pack_folder(path: str | os.PathLike, suffixes: tuple[str, ...] = WEIGHT_SUFFIXES) -> dict[str, Any]:
    """The files of ``path`` (not its subfolders) with these suffixes, packed (:func:`pack_files`)."""
    from pathlib import Path

    return pack_files({p.name: p for p in Path(path).iterdir() if p.is_file() and p.suffix in suffixes})


def unpacked_folder(packed: dict[str, Any]) -> str:
    """Where :func:`pack_folder`'s files are on this machine: written once per process into a temporary
    folder (removed when the process exits) and reused by every later task."""
    key = packed["sha256"]
    if key not in _UNPACKED:
        import atexit
        import shutil
        import tempfile
        from pathlib import Path

        out = Path(tempfile.mkdtemp(prefix=f"skydodge-{key[:12]}-"))
        atexit.register(shutil.rmtree, out, True)
        for name, data in packed["files"].items():
            (out / name).write_bytes(data)
        _UNPACKED[key] = str(out)
    return _UNPACKED[key]
