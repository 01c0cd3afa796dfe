"""Benchmarks behind `skydodge bench`: plain functions that return JSON-able dicts."""

from __future__ import annotations

import time

import numpy as np


def _rate(step, seconds: float, per_call: int = 1) -> float:
    step()  # warm-up
    n, t0 = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - t0) < seconds:
        step()
        n += 1
    return n * per_call / elapsed


def bench_env(seconds: float = 3.0, batch_sizes: tuple[int, ...] = (1024, 4096, 16384)) -> dict:
    """Control steps per second: single PyBullet env (without/with camera) and the batched VecEnv.

    All runs use phase 3 with projectiles and the hover action, resetting finished episodes.
    """
    from simbridge.envs import GateDodgeEnv, GateDodgeVecEnv

    env = GateDodgeEnv(phase=3, projectiles=True, engine="pybullet", render_mode="rgb_array")
    env.reset(seed=0)
    hover = np.zeros(4, np.float32)

    def single(render: bool):
        def f():
            _, _, term, trunc, _ = env.step(hover)
            if render:
                env.render()
            if term or trunc:
                env.reset()
        return f

    pyb = _rate(single(False), seconds)
    pyb_cam = _rate(single(True), seconds)
    env.close()
    batched = {}
    for n in batch_sizes:
        venv = GateDodgeVecEnv(n, phase=3, projectiles=True, seed=0)
        venv.reset()
        actions = np.zeros((n, 4), np.float32)
        batched[n] = _rate(lambda v=venv, a=actions: v.step(a), seconds, per_call=n)
    best_n = max(batched, key=batched.get)
    return {
        "pybullet_steps_per_s": round(pyb, 1),
        "pybullet_camera_steps_per_s": round(pyb_cam, 1),
        "batched_steps_per_s": round(batched[best_n], 1),
        "batched_n": best_n,
        "batched_by_n": {str(k): round(v, 1) for k, v in batched.items()},
        "batched_vs_pybullet": round(batched[best_n] / pyb, 1),
    }
