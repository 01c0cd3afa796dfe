"""Layouts flown by a pool (``eval --workers N`` or ``--ray …``), gathered in seed order.

A task is one layout seed of the protocol, a (policy, layout seed, config) unit: the worker builds the
policy once per process (:func:`worker_policy`, reused for every later task it runs), flies the layout
with :func:`skydodge.policies.evaluate.fly_layouts` and returns its :class:`LayoutRun`. A layout's episodes
depend on its seed only, so the gathered result equals the serial run's bit for bit (a test checks it
for local workers and for Ray). The pool (:mod:`skydodge.policies.pool`) retries a task whose worker died
or hung and reports it under ``pool`` in the result.

Weights: local workers read ``zoo`` by path (one machine). On Ray a ``zoo`` folder is put into the
object store once (:func:`skydodge.policies.pool.pack_folder`) and written out once per worker
process, so workers on other machines need no copy of it; the shipped zoo (no ``zoo``) is the one each
node's skydodge install carries.
"""

from __future__ import annotations

from typing import Any

from skydodge.policies.pool import PoolConfig, PoolReport, one_thread, pack_folder, run_tasks, unpacked_folder

__all__ = ["PoolConfig", "evaluate_in_workers", "one_thread", "worker_policy", "zoo_for_pool"]

_POLICY: dict[tuple, Any] = {}  # per worker: policies built once, reused for every layout it flies


def worker_policy(policy_name: str, runtime: str, zoo: str | None, world: Any):  # noqa: ANN201 - a rollout Policy
    """The policy, built once per worker process (the scripted one depends on the world's airframe)."""
    from skydodge.tools.policies import build_policy

    key = (policy_name, runtime, zoo, world.airframe)
    if key not in _POLICY:
        _POLICY[key] = build_policy(policy_name, runtime, zoo, world)
    return _POLICY[key]


def zoo_for_pool(zoo: str | None, pool: PoolConfig) -> dict[str, Any] | None:
    """What a pool's tasks get as ``shared``: a ``zoo`` folder packed for Ray, else nothing (read by path)."""
    return pack_folder(zoo) if pool.ray and zoo is not None else None


def task_zoo(zoo: str | None, shared: dict[str, Any] | None) -> str | None:
    """In a worker: the zoo path to build from (the shipped folder written out on this machine, for Ray)."""
    return zoo if shared is None else unpacked_folder(shared)


def _fly_layout(task: tuple[str, str, str | None, dict[str, Any], dict[str, Any]], shared: Any = None):  # noqa: ANN202
    policy_name, runtime, zoo, world_data, protocol = task
    from skydodge.policies.evaluate import EvalConfig, fly_layouts
    from skydodge.simbridge.config import WorldConfig

    world = WorldConfig.model_validate(world_data)
    policy = worker_policy(policy_name, runtime, task_zoo(zoo, shared), world)
    return fly_layouts(policy, world, EvalConfig(**protocol))[0]


def evaluate_in_workers(policy_name: str, runtime: str, zoo: str | None, world: Any, cfg: Any, workers: int = 2,
                        progress: bool = False, pool: PoolConfig | None = None) -> dict[str, Any]:
    """:func:`skydodge.policies.evaluate.evaluate`'s result, the layouts flown by a pool (``workers`` local
    processes unless ``pool`` says otherwise), with ``pool``: the backend, retries and failures."""
    from skydodge.policies.evaluate import policy_world, profile_fields, protocol_result
    from skydodge.tools.policies import build_policy

    pool = pool or PoolConfig(workers=workers)
    # Built here once: a missing or corrupt model fails before any task, and the tasks get the world in the
    # policy's action space (a world read back in a worker sets every field: it must be the policy's already).
    world = policy_world(build_policy(policy_name, runtime, zoo, world), world)
    world_data = world.model_dump(mode="json")
    tasks = [(policy_name, runtime, zoo, world_data, cfg.model_copy(update={"layouts": 1, "seed_base": seed})
              .model_dump()) for seed in cfg.seeds()]
    report = PoolReport(pool.backend, pool.workers)
    runs = run_tasks(_fly_layout, tasks, pool, shared=zoo_for_pool(zoo, pool), desc="layouts", progress=progress,
                     report=report)
    for i, run in enumerate(runs):  # in seed order, whichever worker flew it
        run.index = i
    return protocol_result(runs, cfg, world.course.n_gates) | profile_fields(world) | {"pool": report.as_dict()}
