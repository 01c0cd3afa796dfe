"""Shipped vision models: the detector finds gates where ground truth says they are; score floors."""

import numpy as np
import pytest
from skydodge.companion.runtime import default_zoo, image_tensor, load_model
from skydodge.policies.detector import GEOMETRY_DIM
from skydodge.policies.detector_metrics import _iou
from skydodge.policies.evaluate import EvalConfig, evaluate, layout_course
from skydodge.simbridge.config import WorldConfig
from skydodge.simbridge.rewards import RewardConfig
from skydodge.simbridge.rollout import ObsPolicy
from skydodge.simbridge.scripted import ScriptedController

pytestmark = pytest.mark.slow
GEOMETRY_OFFSET = 128 - GEOMETRY_DIM


def _require(name: str):
    path = default_zoo() / name
    if not path.exists():
        pytest.fail(f"shipped model missing: {path}")
    return path


def _scripted_frames(world: WorldConfig, seeds=(1000, 1001), steps: int = 120, every: int = 6) -> list:
    """Labelled frames (simbridge.world.Frame) of the scripted controller flying the layouts ``seeds``:
    one every ``every`` control steps, up to ``steps`` steps or the episode's end per layout."""
    from skydodge.simbridge.world import PyBulletWorld

    sim = PyBulletWorld(world, RewardConfig.for_phase(2))
    ctl = ScriptedController(world.airframe)
    rng = np.random.default_rng(7)
    frames = []
    try:
        for seed in seeds:
            c, y = layout_course(world, seed)
            sim.reset(rng, courses=(c[None], y[None]))
            obs = sim.observe()
            for k in range(steps):
                if k % every == 0:
                    frames.append(sim.render_frame())
                obs, _, term, trunc, _ = sim.step(ctl(obs), rng)
                if term[0] or trunc[0]:
                    break
    finally:
        sim.close()
    return frames


def test_detector_finds_the_current_gate_where_ground_truth_says():
    _require("detector.onnx")
    det = load_model("detector", "onnx")
    world = WorldConfig().with_projectiles(False)
    hits, seen = 0, 0
    for f in _scripted_frames(world):
        gt = f.boxes[f.classes == 0]
        if len(gt) and (gt[0, 2] - gt[0, 0]) >= 8:
            emb = det(image=image_tensor(f.rgb))["embedding"][0]
            conf, cx, cy, w, h = emb[GEOMETRY_OFFSET:GEOMETRY_OFFSET + 5]  # the current gate
            W, H = world.camera.width_px, world.camera.height_px
            box = np.array([(cx - w / 2) * W, (cy - h / 2) * H, (cx + w / 2) * W, (cy + h / 2) * H])
            seen += 1
            hits += conf > 0.3 and _iou(box, gt[:1])[0] >= 0.5
    assert seen >= 10
    assert hits / seen >= 0.8, f"{hits}/{seen} frames with the current gate found (IoU >= 0.5)"


# Floors sit below what the shipped models measure on these 3 layouts (seed base 100, no
# projectiles, onnx): DDMP 3.87 gates (int8 4.29), student-transformer 4.62 (int8 4.62), student-tcn
# 3.11 (the paper's TCN passed 0.2 gates; distilled without its own DAgger round, the TCN flew 0.05 on
# the protocol).
FLOORS = {"ddmp": 3.0, "student-transformer": 3.5, "student-tcn": 2.0}


INT8_FLOORS = ("ddmp", "student-transformer")  # policies with an int8 graph: the same floors on onnx-int8


@pytest.mark.parametrize(("name", "runtime"), [(n, "onnx") for n in FLOORS] + [(n, "onnx-int8") for n in INT8_FLOORS])
def test_shipped_vision_policy_clears_floor(name, runtime):
    from skydodge.companion.runtime import make_policy

    _require("detector.onnx")
    policy = make_policy(name, runtime)
    res = evaluate(policy, WorldConfig(), EvalConfig(layouts=3, seconds=30.0, projectiles=False, seed_base=100))
    assert res["gates_passed_mean"] >= FLOORS[name], res


def test_scripted_policy_is_privileged_and_vision_policies_are_not():
    from skydodge.companion.runtime import make_policy

    _require("detector.onnx")
    assert ObsPolicy(ScriptedController()).privileged
    for name in FLOORS:
        p = make_policy(name, "onnx")
        assert not p.privileged and p.needs_camera


def test_vision_runtime_times_each_stage_of_its_tick():
    from skydodge.companion.runtime import make_policy

    _require("detector.onnx")
    policy = make_policy("ddmp", "onnx")
    state = np.zeros(13, np.float32)
    frame = np.random.default_rng(0).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    for _ in range(5):
        policy.act(state, None, frame)
    stages = policy.stage_ms()
    assert set(stages) == {"image", "pipeline"}
    assert all(s["n"] == 4 and 0.0 < s["p50"] <= s["max"] for s in stages.values())  # first act is warm-up


@pytest.fixture(scope="module")
def rendered_frames():
    """8 camera frames of a course (every 5th control step of the scripted controller) and their states.

    Rendered, not noise: on noise images the detector's projectile confidences saturate and tie
    across cells, where torch and onnxruntime may pick different boxes (policies.export.TIE_FRACTION).
    """
    from skydodge.simbridge.world import PyBulletWorld

    world = WorldConfig().with_projectiles(False)
    sim = PyBulletWorld(world, RewardConfig.for_phase(2))
    ctl = ScriptedController(world.airframe)
    rng = np.random.default_rng(3)
    frames, states = [], []
    try:
        c, y = layout_course(world, 1002)
        sim.reset(rng, courses=(c[None], y[None]))
        obs = sim.observe()
        for k in range(40):
            if k % 5 == 0:
                frames.append(sim.render_frame().rgb)
                states.append(np.asarray(obs[0, :13], np.float32))  # s_t: the first 13 values
            obs, *_ = sim.step(ctl(obs), rng)
    finally:
        sim.close()
    return frames, states


@pytest.mark.parametrize("name", list(FLOORS))
def test_onnx_and_torch_runtimes_fly_the_same_actions_through_an_episode_reset(name, rendered_frames):
    """The runtimes' histories: the pipeline graph's ``past`` on onnx, the same module on torch."""
    from skydodge.companion.runtime import make_policy

    _require("detector.onnx")
    frames, states = rendered_frames
    actions = {}
    for runtime in ("onnx", "torch"):
        policy = make_policy(name, runtime)
        out = []
        for i in range(8):
            if i == 5:
                policy.reset()
            if runtime == "onnx":
                policy.warm()  # the companion's warm-up before a tick: no effect on what it flies
            out.append(policy.act(states[i], None, frames[i]))
        actions[runtime] = np.array(out)
    np.testing.assert_allclose(actions["onnx"], actions["torch"], atol=1e-4)
    assert np.abs(np.diff(actions["onnx"], axis=0)).max() > 1e-3  # it reacts to its inputs
    # After reset() the history is this step repeated, as at a new runtime's first tick.
    np.testing.assert_array_equal(actions["onnx"][5], make_policy(name, "onnx").act(states[5], None, frames[5]))


def test_a_zoo_whose_detector_is_not_the_one_its_policy_was_trained_on_is_refused(tmp_path):
    import shutil

    import torch
    from skydodge.companion.runtime import make_policy
    from skydodge.policies.export import export_pipeline

    for f in ("detector.pt", "ddm.pt"):  # the head's weights ship inside ddm.pt
        shutil.copy(_require(f), tmp_path)
    blob = torch.load(tmp_path / "ddm.pt", weights_only=True)
    torch.save(blob | {"detector": "0123456789abcdef"}, tmp_path / "ddm.pt")
    with pytest.raises(ValueError, match="trained on the embedding of detector 0123456789abcdef"):
        make_policy("ddmp", "torch", tmp_path)
    with pytest.raises(ValueError, match="trained on the embedding of detector 0123456789abcdef"):
        export_pipeline("ddmp", tmp_path, tmp_path)


def test_ranked_detector_names_current_and_next_gate_where_ground_truth_says():
    # The onboard detector (the ranked design) on frames of two layouts it
    # never saw, its boxes refined as bench detector's map50_refined; labels in view order, as it learned.
    import torch
    from skydodge.policies.detector import MIN_CONF
    from skydodge.policies.detector_data import relabel_visible
    from skydodge.policies.detector_metrics import detections
    from skydodge.policies.networks import build_exportable
    from skydodge.simbridge.camera import CLASS_NAMES

    blob = torch.load(_require("detector.pt"), map_location="cpu", weights_only=True)
    model = build_exportable("detector", blob).eval()
    assert model.classes == "ranked"
    frames = _scripted_frames(WorldConfig().with_projectiles(False))
    labels = [(f.boxes, relabel_visible(f.classes[None])[0]) for f in frames]
    dets = detections(model, np.stack([f.rgb for f in frames]), refine=True)
    for name, floor in (("gate_current", 0.85), ("gate_next", 0.75)):  # measured: 39 / 40 and 39 / 40
        cls = CLASS_NAMES.index(name)
        hits, seen = 0, 0
        for d, (boxes, classes) in zip(dets, labels):
            gt = boxes[classes == cls]
            if not len(gt) or max(gt[0, 2] - gt[0, 0], gt[0, 3] - gt[0, 1]) < 8:
                continue
            seen += 1
            mine = [b for c, s, b in d if c == cls and s > MIN_CONF]
            hits += bool(mine) and float(_iou(gt[0], np.asarray(mine)).max()) >= 0.5
        assert seen >= 5, name
        assert hits / seen >= floor, f"{name}: {hits}/{seen} frames found and named (IoU >= 0.5)"
