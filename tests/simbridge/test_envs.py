"""Gymnasium env checker and registration; the env works with torch and SB3 absent (the ``sim`` extra)."""

import subprocess
import sys
import textwrap
import warnings

import gymnasium as gym
import numpy as np
import pytest
import skydodge.simbridge  # noqa: F401 - registers the env id
from gymnasium.utils.env_checker import check_env
from skydodge.simbridge.envs import ENV_ID, GateDodgeEnv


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


def test_env_needs_neither_torch_nor_sb3():
    """``pip install skydodge[sim]`` gives a working env: run it in a process where torch and SB3 cannot load."""
    code = textwrap.dedent("""
        import sys
        class Block:
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in ("torch", "stable_baselines3", "onnx") or name.startswith("skydodge.policies"):
                    raise ImportError(f"blocked: {name}")
        sys.meta_path.insert(0, Block())
        import gymnasium as gym
        import numpy as np
        import skydodge.simbridge
        env = gym.make("skydodge/GateDodge-v0", phase=3)
        obs, _ = env.reset(seed=0)
        for _ in range(20):
            obs, r, term, trunc, info = env.step(np.zeros(4, np.float32))
        env.close()
        assert obs.shape == (33,)
        assert not any(m.split(".")[0] in ("torch", "stable_baselines3") or m.startswith("skydodge.policies")
                       for m in sys.modules)
        print("ok")
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("ok")
