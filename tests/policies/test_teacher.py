"""Teacher networks, the SB3 wrapper, checkpoints, and the shipped weights' score floor."""

import numpy as np
import pytest
import torch
from skydodge.policies.evaluate import EvalConfig, evaluate
from skydodge.policies.networks import ExtrinsicsEncoder, PolicyHead, TeacherPolicy
from skydodge.policies.teacher import TrainConfig, load_teacher, make_ppo, phase_env, save_teacher
from skydodge.simbridge.config import WorldConfig


def _linear_shapes(module):
    return [(m.in_features, m.out_features) for m in module.modules() if isinstance(m, torch.nn.Linear)]


def test_network_shapes_match_the_paper():
    assert _linear_shapes(ExtrinsicsEncoder()) == [(20, 256), (256, 128), (128, 8)]
    assert _linear_shapes(PolicyHead()) == [(21, 128), (128, 64), (64, 32), (32, 16), (16, 4)]
    acts = [m for m in TeacherPolicy().modules() if isinstance(m, torch.nn.GELU)]
    assert len(acts) == 2 + 4


def test_sb3_actor_is_the_teacher_module(tmp_path):
    cfg = TrainConfig(n_envs=4, n_steps=8, batch_size=32)
    model = make_ppo(cfg, phase_env(cfg, 2, seed=0))
    obs = phase_env(cfg, 2, seed=1).reset()
    sb3_action, _ = model.predict(obs, deterministic=True)
    with torch.no_grad():
        ours = model.policy.teacher(torch.as_tensor(obs[:, :13]), torch.as_tensor(obs[:, 13:])).numpy()
    np.testing.assert_allclose(np.clip(ours, -1, 1), sb3_action, atol=1e-6)
    save_teacher(model, tmp_path / "t.pt", cfg, {})
    net, blob = load_teacher(tmp_path / "t.pt")
    with torch.no_grad():
        again = net(torch.as_tensor(obs[:, :13]), torch.as_tensor(obs[:, 13:])).numpy()
    np.testing.assert_allclose(again, ours, atol=1e-7)
    assert blob["world"]["ctrl_hz"] == cfg.world.ctrl_hz


def test_load_rejects_other_files(tmp_path):
    torch.save({"kind": "detector", "state_dict": {}}, tmp_path / "d.pt")
    with pytest.raises(ValueError, match="not a teacher"):
        load_teacher(tmp_path / "d.pt")


@pytest.mark.slow
def test_shipped_teacher_clears_floor_without_projectiles():
    from skydodge.companion.runtime import TeacherRuntime, default_zoo

    if not (default_zoo() / "teacher.pt").exists():
        pytest.fail("policies/zoo/teacher.pt is missing")
    res = evaluate(TeacherRuntime("torch"), WorldConfig(), EvalConfig(layouts=3, seconds=30.0, projectiles=False,
                                                                      seed_base=100))
    assert res["gates_passed_mean"] >= 4.0, res


@pytest.mark.slow
def test_shipped_ctbr_teacher_clears_floor_without_projectiles_in_its_own_action_space():
    """policies/zoo/ctbr: flown in a world that names no action, it flies CTBR (its file's), on the seeds above."""
    from skydodge.companion.runtime import TeacherRuntime, default_zoo

    zoo = default_zoo() / "ctbr"
    if not (zoo / "teacher.pt").exists():
        pytest.fail("policies/zoo/ctbr/teacher.pt is missing")
    res = evaluate(TeacherRuntime("torch", zoo), WorldConfig(), EvalConfig(layouts=3, seconds=30.0, projectiles=False,
                                                                           seed_base=100))
    assert res["action"] == "ctbr"
    assert res["gates_passed_mean"] >= 4.0, res  # measured 5.00 (16 episodes, 2026-12-18; onnx: 5.00, 17)


@pytest.mark.parametrize("earlier_log", [False, True])
def test_the_progress_bar_shows_on_a_fresh_out_dir_too(tmp_path, earlier_log):
    from types import SimpleNamespace

    from skydodge.policies.teacher import LOG_FIELDS, CurriculumLogger

    if earlier_log:
        (tmp_path / "log.csv").write_text(",".join(LOG_FIELDS) + "\n")
    cb = CurriculumLogger(phase=1, out_dir=tmp_path, total=100, checkpoint_every=10**9, progress=True, t_start=0.0)
    cb.model = SimpleNamespace(num_timesteps=0)
    cb._on_training_start()
    assert cb._bar is not None and cb._bar.total == 100
    cb._on_training_end()
