"""Benchmarks behind `skydodge bench`: plain functions that return JSON-able dicts."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from skydodge.simbridge.camera import CLASS_NAMES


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
    from skydodge.policies.vec_env import GateDodgeVecEnv
    from skydodge.simbridge.envs import GateDodgeEnv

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


def _rounded(ap: dict) -> dict:
    return {k: None if v is None else round(v, 4) for k, v in ap.items()}


def bench_detector(data_dir: str | Path, zoo: str | Path | None = None, all_frames: bool = False,
                   n: int = 300) -> dict:
    """The shipped (or ``zoo``'s) detector on auto-labelled frames: AP@0.5 per class and CPU latency.

    Frames: the held-out split of ``data_dir`` that its training used (the checkpoint's
    ``val_fraction`` and ``seed``), or with ``all_frames`` every frame (for frames rendered with
    another seed, which the detector never saw), labelled as the detector was trained (``labels``:
    by course progress, or in view order, :func:`skydodge.policies.detector_data.relabel_visible`).
    ``map50``: the gates as the detector names them; for the "visual" design every confident gate
    ranked by height (current, next, other), and ``map50_embedding_rule`` ranks only the three most
    confident, as the embedding's geometry does (:func:`skydodge.policies.detector.geometry`); a "ranked"
    detector names its gates itself, so the two agree. A detector with an embedding branch: there
    ``map50_embedding_rule`` scores the branch's boxes, the ones its embedding is made of.
    ``diagnostics``: the share of each gate class's boxes that some confident gate box finds whatever
    its name (found but misnamed vs missed), the same by box size (``found_by_side_px``:
    :func:`skydodge.policies.detector_metrics.found_by_side`), the gates' AP at IoU 0.3 (``map30``: how much of
    the AP@0.5 is lost to loose boxes), the AP@0.5 with the boxes refined (``map50_refined``:
    suppression by centres, then weighted fusion, :func:`skydodge.policies.detector_metrics.detections`), and the
    frames whose labels the view can not tell (a next gate, no current one:
    :func:`skydodge.policies.detector_metrics.next_without_current`). ``map50_tta``: the AP@0.5 of the boxes of
    four views of each frame refined together (mirrored and shifted by half a stride-8 cell:
    :func:`skydodge.policies.detector_metrics.view_cells`). Latency: one 160×120 frame, batch 1, 1 thread, ``n``
    calls after a warm-up: the torch module (decode and geometry included), ``torch_tta``: the four
    views' boxes, suppressed and fused (``detections(tta=True)``), and, when the zoo has it,
    ``detector.onnx`` (:func:`skydodge.tools.sitl.graph_latency_ms`).
    """
    import torch
    from skydodge.companion.runtime import default_zoo
    from skydodge.companion.telemetry import call_latency_ms
    from skydodge.policies.detector import GATE_CANDIDATES, EmbeddingHeads
    from skydodge.policies.detector_data import GATE_LABELS, load_frames, relabel_visible, split_frames, to_tensor
    from skydodge.policies.detector_metrics import (
        average_precision,
        detections,
        evaluate_map,
        found_at_edge,
        found_by_any_gate,
        found_by_side,
        next_without_current,
    )
    from skydodge.policies.detector_train import DetectorTrainConfig
    from skydodge.policies.networks import build_exportable

    z = Path(zoo) if zoo else default_zoo()
    path = z / "detector.pt"
    if not path.is_file():
        raise FileNotFoundError(f"no detector.pt in {z} (train one: `skydodge train detector`)")
    blob = torch.load(path, map_location="cpu", weights_only=True)
    model = build_exportable("detector", blob).eval()
    data = load_frames(data_dir)
    cfg = DetectorTrainConfig(**blob.get("train_config", {}))
    if cfg.labels == "visible":
        data["classes"] = relabel_visible(data["classes"])
    if all_frames:
        idx = np.arange(len(data["images"]))
    else:
        idx, _ = split_frames(len(data["images"]), cfg.val_fraction, np.random.default_rng(cfg.seed))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        frames = data["images"][idx], data["boxes"][idx], data["classes"][idx]
        dets = detections(model, frames[0])
        map50 = evaluate_map(model, *frames, dets=dets)
        diagnostics = {"found_by_any_gate_box": _rounded(found_by_any_gate(dets, *frames[1:])),
                       "found_by_side_px": found_by_side(dets, *frames[1:]),
                       "found_at_edge": found_at_edge(dets, *frames[1:], frames[0].shape[1:3]),
                       "map30": _rounded({CLASS_NAMES[c]: average_precision(dets, *frames[1:], c, iou_thr=0.3)
                                          for c in GATE_LABELS}),
                       "map50_refined": _rounded(evaluate_map(model, *frames,
                                                              dets=detections(model, frames[0], refine=True))),
                       "frames_next_without_current": next_without_current(frames[2])}
        as_embedded = evaluate_map(EmbeddingHeads(model), *frames, candidates=GATE_CANDIDATES)
        with_tta = evaluate_map(model, *frames, dets=detections(model, frames[0], tta=True))
        image = to_tensor(data["images"][idx[:1]])
        with torch.inference_mode():
            latency = {"torch": call_latency_ms(lambda: model(image), n, warmup=20),
                       "torch_tta": call_latency_ms(lambda: detections(model, frames[0][:1], tta=True), n, warmup=20)}
    finally:
        torch.set_num_threads(threads)
    if (z / "detector.onnx").is_file():
        from skydodge.tools.sitl import graph_latency_ms

        latency["onnx"] = graph_latency_ms(z, ("detector",), n=n)["detector"]
    return {"map50": _rounded(map50), "map50_embedding_rule": _rounded(as_embedded), "map50_tta": _rounded(with_tta),
            "diagnostics": diagnostics,
            "frames": int(len(idx)), "split": "all" if all_frames else "held-out", "labels": cfg.labels,
            "objects": {name: int((data["classes"][idx] == c).sum()) for c, name in enumerate(CLASS_NAMES)},
            "latency_ms": latency, "image_px": f"{data['images'].shape[2]}x{data['images'].shape[1]}",
            "weights": "shipped" if zoo is None else str(path)}


def bench_train(steps: int = 262_144, phase: int = 3, overrides: dict | None = None) -> dict:
    """Env + learner steps/s of training: SB3's PPO (`--learner sb3`) and the batched learner, one run.

    Both learn the same phase (default 3: projectiles, the heaviest env) for the same ``steps`` (each rounds
    up to whole rollouts; ``*_steps`` says how many ran), timed from the first rollout to the last update,
    networks built before the clock starts. Each runs the hyper-parameters of its own `train teacher`
    (TrainConfig's for SB3, PPOConfig's for the batched learner): ``ratio``. The batched learner also runs
    SB3's hyper-parameters and critic (``batched_sb3_hparams_steps_per_s``, ``ratio_same_hparams``): what the
    implementation alone gains. ``overrides`` (TrainConfig fields) apply to every run; every run uses the
    same torch threads (PPOConfig's ``torch_threads`` unless overridden).
    """
    import os

    import torch
    from skydodge.policies.ppo import PPOConfig, model_for, torch_threads, train_phase
    from skydodge.policies.teacher import TrainConfig, make_ppo, phase_env

    overrides = dict(overrides or {})
    sb3_cfg = TrainConfig(**overrides)
    threads = torch_threads(PPOConfig(**overrides))  # one thread count for every run (the batched default: 1)
    torch.set_num_threads(threads)

    def batched(cfg: TrainConfig) -> tuple[float, int]:
        model = model_for(cfg)
        opt = torch.optim.Adam(model.parameters(), lr=1e-3, eps=1e-5)  # train_phase sets the phase's
        t0 = time.perf_counter()
        done = train_phase(model, opt, cfg, phase, steps)
        return done / (time.perf_counter() - t0), done

    model = make_ppo(sb3_cfg, phase_env(sb3_cfg, phase, seed=sb3_cfg.seed + 1000 * phase), phase)
    t0 = time.perf_counter()
    model.learn(steps, progress_bar=False)
    sb3 = model.num_timesteps / (time.perf_counter() - t0)
    fast, fast_steps = batched(PPOConfig(**overrides))
    same, same_steps = batched(PPOConfig(**({k: getattr(sb3_cfg, k) for k in
                                             ("n_envs", "n_steps", "batch_size", "n_epochs", "learning_rate")}
                                            | {"critic_hidden": (256, 256), "critic_activation": "gelu",
                                               "scale_rewards": False, "lr_schedule": "constant"} | overrides)))
    hp = ("n_envs", "n_steps", "batch_size", "n_epochs", "critic_hidden", "critic_activation")
    return {
        "sb3_steps_per_s": round(sb3, 1),
        "batched_steps_per_s": round(fast, 1),
        "ratio": round(fast / sb3, 2),
        "batched_sb3_hparams_steps_per_s": round(same, 1),
        "ratio_same_hparams": round(same / sb3, 2),
        "phase": phase,
        "sb3_steps": int(model.num_timesteps), "batched_steps": fast_steps, "batched_sb3_hparams_steps": same_steps,
        "sb3_hparams": {k: getattr(sb3_cfg, k) for k in hp[:4]} | {"critic_hidden": (256, 256),
                                                                      "critic_activation": "gelu"},
        "batched_hparams": {k: getattr(PPOConfig(**overrides), k) for k in hp},
        "torch_threads": torch.get_num_threads(), "cpu_cores": os.cpu_count(),
        "usable_cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "load_avg_1min": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
    }


def bench_render(n: int = 200, seed: int = 0, repeats: int = 5, threads: int = 1) -> dict:
    """Camera frames/s at 160×120: TinyRenderer (one frame at a time, with segmentation, as the detector
    data renders) and the batched numpy renderer (:mod:`skydodge.simbridge.render`) on the same ``n``
    seeded scenes (:func:`skydodge.simbridge.render.random_scenes`: random courses, racing poses, both balls
    in view), in one run; their agreement (:func:`skydodge.simbridge.render.agreement`). Wall-clock rates
    (``*_fps``, ``ratio``) and CPU-time rates (``*_cpu_fps``, ``ratio_cpu``: less sensitive to a busy machine;
    the batched renderer's CPU time is that of all its ``batched_threads`` threads).

    The batched renderer's rate is its steady state, as data collection renders shard after shard: one
    call on ``n`` other scenes first (``batched_first_call_fps``: that call also pays for its fresh buffers'
    page faults), then the median of ``repeats`` calls on the scenes TinyRenderer drew."""
    import os
    import platform

    from skydodge.simbridge.config import WorldConfig
    from skydodge.simbridge.render import agreement, random_scenes, render_batch, render_pybullet
    from skydodge.simbridge.world import PyBulletPhysics

    world = WorldConfig()
    scenes, poses = random_scenes(world, n, seed=seed)
    bullet = PyBulletPhysics(world)
    try:
        render_pybullet(bullet, poses, scenes.subset(slice(0, 2)), world)  # warm-up
        t0, c0 = time.perf_counter(), time.process_time()
        ref = render_pybullet(bullet, poses, scenes, world)
        tr_wall, tr_cpu = time.perf_counter() - t0, time.process_time() - c0
    finally:
        bullet.close()
    other, _ = random_scenes(world, n, seed=seed + 1)
    t0 = time.perf_counter()
    render_batch(other, world, threads=threads)  # the first call
    first_wall = time.perf_counter() - t0
    walls, cpus = [], []
    for _ in range(max(1, repeats)):
        t0, c0 = time.perf_counter(), time.process_time()
        out = render_batch(scenes, world, threads=threads)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    b_wall, b_cpu = float(np.median(walls)), float(np.median(cpus))
    return {"tinyrenderer_fps": round(n / tr_wall, 1), "batched_fps": round(n / b_wall, 1),
            "ratio": round(tr_wall / b_wall, 2),
            "tinyrenderer_cpu_fps": round(n / tr_cpu, 1), "batched_cpu_fps": round(n / b_cpu, 1),
            "ratio_cpu": round(tr_cpu / b_cpu, 2), "batched_first_call_fps": round(n / first_wall, 1),
            "batched_threads": threads, "batched_repeats": max(1, repeats),
            **agreement(ref, out, scenes, poses, world),
            "n": n, "image_px": f"{world.camera.width_px}x{world.camera.height_px}",
            "machine": platform.processor() or platform.machine(), "cpu_cores": os.cpu_count(),
            "load_avg_1min": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None}


def _noop_task(task: object) -> None:
    """A task that does nothing with its arguments: what the pool alone costs per task (bench eval)."""
    return None


# Cluster shapes bench eval projects its throughput onto: (nodes, cores per node).
CLUSTERS = ((1, 2), (1, 16), (4, 16), (16, 64))


def bench_eval(policy: str = "teacher", layouts: int = 4, seconds: float = 30.0, seed_base: int = 1000,
               runtime: str = "onnx", zoo: str | None = None, ray: bool = True, noop_tasks: int = 200) -> dict:
    """Episodes/s of ``eval`` serially, with 2 local workers and (``ray``) on a local Ray with 2 CPUs, on the
    same layouts in one run; Ray's cost per task and a projection onto clusters.

    Serial and ``--workers 2`` are timed end to end as a user waits for them (the workers' start-up
    included); ``workers_2_start_s`` is that start-up alone (2 workers spawned, a no-op task each, timed
    apart) and ``workers_2_warm_speedup`` the speedup without it. Ray: the local instance is started first
    (``ray_start_s``, what ``--ray local`` adds; a cluster started with ``ray start`` has paid it), then the
    layouts are timed as on a running cluster (its worker processes' start-up included). Ray's cost per task
    (``ray_task_overhead_s``): ``noop_tasks`` no-op tasks with the layouts' own arguments on the warm workers,
    wall time × 2 CPUs / tasks, as a fraction of one serial episode's time and of one task's (a layout).
    ``projection``: episodes/s on K nodes × C cores, each core flying a layout in this machine's time per
    layout plus the per-task cost, capped by the driver's measured dispatch rate (``ray_driver_tasks_per_s``,
    a floor: 2 workers may not have saturated it). Every side's results must equal the serial run's.
    """
    import os

    from skydodge.policies.evaluate import EvalConfig, evaluate
    from skydodge.policies.pool import PoolConfig, ray_init, run_tasks
    from skydodge.simbridge.config import WorldConfig
    from skydodge.tools.policies import build_policy
    from skydodge.tools.workers import evaluate_in_workers

    def without_pool(res: dict) -> dict:
        return {k: v for k, v in res.items() if k != "pool"}

    world, cfg = WorldConfig(), EvalConfig(layouts=layouts, seconds=seconds, seed_base=seed_base)
    t0 = time.perf_counter()
    serial = evaluate(build_policy(policy, runtime, zoo, world), world, cfg)
    serial_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    parallel = evaluate_in_workers(policy, runtime, zoo, world, cfg, 2)
    parallel_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    run_tasks(_noop_task, [None, None], PoolConfig(workers=2))
    start_s = time.perf_counter() - t0
    eps = serial["episodes"]
    episode_s, layout_s = serial_s / eps, serial_s / layouts
    out = {"policy": policy, "runtime": runtime, "layouts": layouts, "seconds_per_layout": seconds,
           "episodes": eps, "serial_episodes_per_s": round(eps / serial_s, 3),
           "workers_2_episodes_per_s": round(eps / parallel_s, 3),
           "speedup_workers_2": round(serial_s / parallel_s, 3),
           "workers_2_start_s": round(start_s, 2),
           "workers_2_warm_speedup": round(serial_s / max(1e-9, parallel_s - start_s), 3),
           "serial_s": round(serial_s, 2), "workers_2_s": round(parallel_s, 2),
           "same_results": serial == without_pool(parallel)}
    if ray:
        try:
            import ray as ray_module
        except ModuleNotFoundError:
            ray_module = None
            out["ray"] = "not installed (pip install 'skydodge[cluster]')"
        if ray_module is not None:
            t0 = time.perf_counter()
            started = ray_init("local", num_cpus=2)
            ray_start_s = time.perf_counter() - t0
            try:
                on_ray_pool = PoolConfig(ray="auto")
                t0 = time.perf_counter()
                on_ray = evaluate_in_workers(policy, runtime, zoo, world, cfg, pool=on_ray_pool)
                ray_s = time.perf_counter() - t0
                cpus = int(ray_module.cluster_resources().get("CPU", 2))
                args = [("noop", runtime, zoo, world.model_dump(mode="json"),
                         cfg.model_copy(update={"layouts": 1, "seed_base": s}).model_dump()) for s in cfg.seeds()]
                noop = [args[i % len(args)] for i in range(noop_tasks)]
                t0 = time.perf_counter()
                run_tasks(_noop_task, noop, on_ray_pool)
                noop_s = time.perf_counter() - t0
            finally:
                if started:
                    ray_module.shutdown()
            overhead_s = noop_s * cpus / noop_tasks
            driver_rate = noop_tasks / noop_s
            per_layout = eps / layouts
            out |= {"ray_episodes_per_s": round(eps / ray_s, 3), "speedup_ray": round(serial_s / ray_s, 3),
                    "ray_s": round(ray_s, 2), "ray_start_s": round(ray_start_s, 2), "ray_cpus": cpus,
                    "same_results_ray": serial == without_pool(on_ray),
                    "ray_task_overhead_s": round(overhead_s, 5),
                    "ray_overhead_fraction_of_episode": round(overhead_s / episode_s, 4),
                    "ray_overhead_fraction_of_task": round(overhead_s / layout_s, 4),
                    "ray_driver_tasks_per_s": round(driver_rate, 1),
                    "projection": [{"nodes": k, "cores_per_node": c, "episodes_per_s": round(
                        min(k * c / (layout_s + overhead_s), driver_rate) * per_layout, 1)} for k, c in CLUSTERS]}
    return out | {"episode_s": round(episode_s, 4), "cpu_cores": os.cpu_count(),
                  "load_avg_1min": round(os.getloadavg()[0], 2)}
