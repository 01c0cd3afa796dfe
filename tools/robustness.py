"""``skydodge bench robustness``: how far a policy bends before it breaks, one factor at a time.

Every point is the evaluation protocol (``policies.evaluate``) in the world of a base profile with one
factor moved. The factors are written in the ``real`` profile's units, so ×1 is that profile's value
whatever the base: ``latency_ms`` (the rotor command delay), ``noise_scale`` (:data:`NOISE_FIELDS`: every
IMU error, noise densities, biases and bias walks, and the state estimate's velocity and attitude noise and
bias; not its delay, nor the camera's pixel noise), ``motor_tau_scale`` (the rotor lag), ``spread_scale``
(the per-rotor coefficient spread), ``mass_offset_pct`` (the actual mass against the nominal one the
software believes) and ``camera_latency_ms`` (whole control ticks).
Points run on a pool (:mod:`skydodge.policies.pool`: ``workers`` local processes or Ray), each a (policy,
factor, value) task; results are gathered in task order, so they do not depend on where they ran.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from skydodge.policies.pool import PoolConfig, PoolReport, run_tasks
from skydodge.simbridge.realism import PROFILES
from skydodge.tools.workers import task_zoo, worker_policy, zoo_for_pool

REAL = PROFILES["real"]
FACTORS: dict[str, tuple[float, ...]] = {
    "latency_ms": (0.0, 10.0, 20.0, 40.0, 80.0),
    "noise_scale": (0.0, 1.0, 2.0, 4.0),
    "motor_tau_scale": (0.0, 0.5, 1.0, 2.0, 3.0),
    "spread_scale": (0.0, 1.0, 2.0, 4.0),
    "mass_offset_pct": (-20.0, 0.0, 20.0, 40.0),
    "camera_latency_ms": (0.0, 42.0, 83.0, 167.0),
}
# What noise_scale multiplies: the real profile's sensor noise and bias, of the IMU and of the state estimate.
NOISE_FIELDS: dict[str, tuple[str, ...]] = {
    "imu": tuple(REAL.imu.model_dump()),
    "estimator": ("vel_noise_m_s", "vel_bias_sigma_m_s", "att_noise_rad", "att_bias_sigma_rad"),
}


def factor_overrides(name: str, value: float) -> list[str]:
    """The ``--set`` overrides that put factor ``name`` at ``value``."""
    if name == "latency_ms":
        return [f"realism.rotors.delay_s={value / 1000.0}"]
    if name == "motor_tau_scale":
        return [f"realism.rotors.tau_s={REAL.rotors.tau_s * value}"]
    if name == "spread_scale":
        return [f"realism.rotors.coeff_spread={REAL.rotors.coeff_spread * value}"]
    if name == "noise_scale":
        return [f"realism.{part}.{k}={getattr(getattr(REAL, part), k) * value}"
                for part, keys in NOISE_FIELDS.items() for k in keys]
    if name == "mass_offset_pct":  # the actual airframe only: the software keeps the nominal mass
        return [f"realism.airframe.mass_offset={value / 100.0}"]
    if name == "camera_latency_ms":  # whole control ticks (24 Hz: 42 ms a tick)
        return [f"realism.camera.latency_s={value / 1000.0}"]
    raise ValueError(f"unknown factor {name!r}; choose from {', '.join(FACTORS)}")


def _point(task: tuple[str, str, str | None, str, list[str], dict[str, Any]], shared: Any = None) -> dict[str, Any]:
    """One point, in a worker: build the world and the policy, fly the protocol."""
    policy_name, runtime, zoo, profile, overrides, protocol = task
    from skydodge.policies.evaluate import EvalConfig, evaluate
    from skydodge.simbridge.config import WorldConfig
    from skydodge.skywire.config import build_config, load_config

    world = load_config(WorldConfig, None, [f"profile={profile}", *overrides])
    policy = worker_policy(policy_name, runtime, task_zoo(zoo, shared), world)
    res = evaluate(policy, world, build_config(EvalConfig, protocol))
    return {k: res[k] for k in ("gates_passed_mean", "success_rate", "episodes", "time_to_gate_mean_s",
                                "crash_causes", "action")}  # action: the policy's own (evaluate's policy_world)


def sweep(policies: list[str], runtime: str = "onnx", zoo: str | None = None, around: str = "real",
          factors: dict[str, tuple[float, ...]] | None = None, layouts: int = 4, seconds: float = 30.0,
          seed_base: int = 1000, projectiles: bool = True, workers: int = 1, progress: bool = False,
          pool: PoolConfig | None = None) -> dict[str, Any]:
    """Every (policy, factor, value) point (on ``pool``, default ``workers`` local processes); returns the
    JSON-able results, with ``pool``: the backend, retries and failures."""
    factors = factors or FACTORS
    for name in factors:
        factor_overrides(name, 1.0)  # an unknown name fails before any work
    protocol = {"layouts": layouts, "seconds": seconds, "seed_base": seed_base, "projectiles": projectiles}
    tasks = [(p, runtime, zoo, around, factor_overrides(f, v), protocol)
             for p in policies for f, values in factors.items() for v in values]
    keys = [(p, f, v) for p in policies for f, values in factors.items() for v in values]
    pool = pool or PoolConfig(workers=workers)
    report = PoolReport(pool.backend, pool.workers)
    results = run_tasks(_point, tasks, pool, shared=zoo_for_pool(zoo, pool), desc="points", progress=progress,
                        report=report)
    out: dict[str, Any] = {"around": around, "protocol": protocol, "runtime": runtime, "factors": {},
                           "pool": report.as_dict()}
    for (p, f, v), r in zip(keys, results):
        out["factors"].setdefault(f, {}).setdefault(p, []).append({"value": v} | r)
    return out


def plot(result: dict[str, Any], path: str | Path) -> Path:
    """One panel per factor: gates passed against the factor's value, a line per policy."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(result["factors"])
    fig, axes = plt.subplots(1, len(names), figsize=(3.6 * len(names), 3.2), squeeze=False, sharey=True)
    for ax, name in zip(axes[0], names):
        for policy, points in result["factors"][name].items():
            ax.plot([p["value"] for p in points], [p["gates_passed_mean"] for p in points], "o-", label=policy)
        ax.set_xlabel(name.replace("_", " ") + (" (×real)" if name.endswith("scale") else ""))
        ax.set_ylim(-0.1, 5.1)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("gates passed (of 5)")
    axes[0][-1].legend(loc="best", fontsize=8)
    fig.suptitle(f"around the {result['around']} profile, {result['protocol']['layouts']} layouts × "
                 f"{result['protocol']['seconds']:g} s from seed {result['protocol']['seed_base']}", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
