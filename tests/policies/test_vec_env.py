"""The SB3 VecEnv over the batched engine: auto-reset, episode reports, seeding."""

import numpy as np
from skydodge.policies.vec_env import GateDodgeVecEnv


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
