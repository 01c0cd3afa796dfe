"""Small helpers shared by several test modules."""

import json

import numpy as np


def alive(pid: int) -> bool:
    """Whether process ``pid`` exists and is not a zombie (Linux /proc)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def json_tail(output: str) -> dict:
    """The JSON object a command printed after any progress lines."""
    return json.loads(output[output.index("{"):])


def scripted_path(sim, seed: int, steps: int = 72) -> np.ndarray:
    """Positions of env 0 flown by the scripted controller from ``reset(seed)`` until it ends or ``steps``."""
    from skydodge.simbridge.scripted import ScriptedController

    rng = np.random.default_rng(seed)
    sim.reset(rng)
    ctl, obs, out = ScriptedController(sim.world.airframe), sim.observe(), []
    for _ in range(steps):
        obs, _, term, _, _ = sim.step(ctl(obs), rng)
        out.append(sim.physics.pos_m[0].copy())
        if term[0]:
            break
    return np.array(out)


def assert_engines_agree(world, seed: int) -> np.ndarray:
    """The batched engine and PyBullet fly ``world``'s scripted path alike (2 mm), the batched one repeatably;
    returns the batched engine's path."""
    from skydodge.simbridge.sim import GateDodgeSim
    from skydodge.simbridge.world import PyBulletWorld

    numpy_path = scripted_path(GateDodgeSim(world, 1), seed)
    pyb = PyBulletWorld(world)
    try:
        bullet_path = scripted_path(pyb, seed)
    finally:
        pyb.close()
    assert len(numpy_path) == len(bullet_path) > 24
    np.testing.assert_allclose(numpy_path, bullet_path, atol=2e-3)
    np.testing.assert_array_equal(numpy_path, scripted_path(GateDodgeSim(world, 1), seed))  # deterministic
    return numpy_path
