"""Gymnasium env checker, registration, and the SB3 VecEnv's auto-reset."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import simbridge  # noqa: F401 - registers the env id
from simbridge.envs import ENV_ID, GateDodgeEnv, GateDodgeVecEnv


@pytest.mark.parametrize("phase", [1, 2, 3])
@pytest.mark.parametrize("engine", ["pybullet", "numpy"])
def test_env_checker_passes_without_warnings(phase, engine):
    env = gym.make(ENV_ID, phase=phase, engine=engine).unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env)
    env.close()


def test_env_checker_with_camera_rendering():
    env = gym.make(ENV_ID, phase=3, render_mode="rgb_array").unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (env.world.camera.height_px, env.world.camera.width_px, 3) and frame.dtype == np.uint8
    env.close()


def test_info_reports_every_reward_term():
    env = GateDodgeEnv(phase=3, engine="numpy")
    env.reset(seed=0)
    _, reward, _, _, info = env.step(np.zeros(4, np.float32))
    terms = {k: v for k, v in info.items() if k.startswith("reward/")}
    assert len(terms) >= 5 and sum(terms.values()) == pytest.approx(reward)


def test_bad_env_arguments():
    with pytest.raises(ValueError, match="phase"):
        GateDodgeEnv(phase=4)
    with pytest.raises(ValueError, match="engine"):
        GateDodgeEnv(engine="mujoco")
    env = GateDodgeEnv(engine="numpy")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([0.0, np.nan, 0.0, 0.0], np.float32))


def test_vecenv_auto_resets_and_reports_episodes():
    venv = GateDodgeVecEnv(64, phase=2, seed=0)
    obs = venv.reset()
    assert obs.shape == (64, 33) and obs.dtype == np.float32
    finished = []
    for _ in range(60):
        obs, rew, done, infos = venv.step(np.full((64, 4), -1.0, np.float32))  # everyone falls
        for i in np.flatnonzero(done):
            finished.append(infos[i])
            assert "terminal_observation" in infos[i] and "episode" in infos[i]
            assert venv.sim.steps[i] == 0  # already reset
    assert len(finished) >= 64
    assert all(f["crash_cause"] == "ground" for f in finished)


def test_vecenv_seeding_is_deterministic():
    def run(seed):
        v = GateDodgeVecEnv(8, phase=3, seed=seed)
        v.reset()
        out = [v.step(np.zeros((8, 4), np.float32))[0] for _ in range(30)]
        return np.stack(out)
    np.testing.assert_array_equal(run(3), run(3))
    assert not np.array_equal(run(3), run(4))
