"""The shared task logic on both engines: seeding, parity, crashes, bad input."""

import numpy as np
import pytest
from skydodge.simbridge.config import WorldConfig
from skydodge.simbridge.course import generate_courses
from skydodge.simbridge.rewards import RewardConfig
from skydodge.simbridge.scripted import ScriptedController
from skydodge.simbridge.sim import CAUSE, OBS_DIM, GateDodgeSim
from skydodge.simbridge.world import PyBulletWorld
from skydodge.skywire.config import ConfigError, load_config


def _fly(sim, steps, seed, actions=None):
    rng = np.random.default_rng(seed)
    sim.reset(np.random.default_rng(seed))
    ctl = ScriptedController(sim.world.airframe)
    obs, out, acts = sim.observe(), [], []
    for k in range(steps):
        a = ctl(obs) if actions is None else actions[k]
        obs, r, term, trunc, ev = sim.step(a, rng)
        out.append((sim.physics.pos_m.copy(), r.copy(), ev.crash_cause.copy(), sim.proj.active.copy()))
        acts.append(np.array(a, copy=True))
    return out, acts


@pytest.mark.parametrize("projectiles", [False, True])
def test_engine_parity_one_second(projectiles):
    world = WorldConfig(projectiles={"fire_prob_per_step": 0.2}).with_projectiles(projectiles)
    rc = RewardConfig.for_phase(3)
    steps = world.ctrl_hz  # 1 s
    ref, actions = _fly(GateDodgeSim(world, 1, rc), steps, seed=11)
    pyb = PyBulletWorld(world, rc)
    try:
        got, _ = _fly(pyb, steps, seed=11, actions=actions)
    finally:
        pyb.close()
    err = np.linalg.norm(ref[-1][0] - got[-1][0])
    assert err < 0.01, f"engines differ by {err:.4f} m after 1 s"
    for (_, _, cause_a, slots_a), (_, _, cause_b, slots_b) in zip(ref, got):
        np.testing.assert_array_equal(cause_a, cause_b)
        np.testing.assert_array_equal(slots_a, slots_b)  # the same projectiles airborne
    if projectiles:
        assert any(a.any() for *_, a in ref), "the test should see projectiles"


def test_same_seed_same_everything():
    world = WorldConfig()
    a, _ = _fly(GateDodgeSim(world, 3, RewardConfig.for_phase(3)), 60, seed=5)
    b, _ = _fly(GateDodgeSim(world, 3, RewardConfig.for_phase(3)), 60, seed=5)
    c, _ = _fly(GateDodgeSim(world, 3, RewardConfig.for_phase(3)), 60, seed=6)
    for x, y in zip(a, b):
        for u, v in zip(x, y):
            np.testing.assert_array_equal(u, v)
    assert not np.array_equal(a[-1][0], c[-1][0])


def test_scripted_controller_passes_all_gates_without_projectiles():
    world = WorldConfig().with_projectiles(False)
    n = 32
    sim = GateDodgeSim(world, n, RewardConfig.for_phase(2))
    rng = np.random.default_rng(0)
    sim.reset(rng)
    ctl, obs = ScriptedController(world.airframe), sim.observe()
    done = np.zeros(n, bool)
    for _ in range(world.max_episode_steps):
        obs, _, term, trunc, ev = sim.step(ctl(obs), rng)
        assert not ev.crash_cause[~done].any()
        done |= term | trunc
        if done.all():
            break
    assert (sim.gates_passed == 5).all()


def test_crash_causes_ground_and_tilt():
    world = WorldConfig().with_projectiles(False)
    sim = GateDodgeSim(world, 2, RewardConfig.for_phase(2))
    rng = np.random.default_rng(0)
    sim.reset(rng, noise=False)
    # Env 0: rotors near minimum -> falls to the ground. Env 1: full roll torque -> flips.
    actions = np.array([[-1.0] * 4, [-1.0, 1.0, 1.0, -1.0]])
    causes = np.zeros(2, int)
    for _ in range(world.ctrl_hz * 3):
        _, _, term, _, ev = sim.step(actions, rng)
        causes = np.where((causes == 0) & term, ev.crash_cause, causes)
        if (causes != 0).all():
            break
    assert causes[0] == CAUSE["ground"]
    assert causes[1] == CAUSE["tilt"]


def test_gate_frame_hit_is_a_crash():
    world = WorldConfig().with_projectiles(False)
    sim = GateDodgeSim(world, 1, RewardConfig.for_phase(2))
    rng = np.random.default_rng(0)
    c, y = generate_courses(world.course, rng, 1)
    c[0, 0] = [2.0, 0.0, 1.0]
    y[0, 0] = 0.0
    sim.reset(rng, courses=(c, y), noise=False)
    # Start level, aimed straight at the top bar (z = 1 + opening/2 + half a bar width), coasting at 2 m/s.
    z_bar = 1.0 + world.course.gate_opening_m / 2 + world.course.gate_frame_width_m / 2
    sim.physics.set_state(np.array([0]), np.array([[1.0, 0.0, z_bar]]), np.array([[0, 0, 0, 1.0]]),
                          np.array([[2.0, 0, 0]]), np.zeros((1, 3)))
    for _ in range(world.ctrl_hz):
        _, _, term, _, ev = sim.step(np.zeros((1, 4)), rng)
        if term[0]:
            break
    assert ev.crash_cause[0] == CAUSE["gate"]


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_actions_are_rejected(bad):
    sim = GateDodgeSim(WorldConfig(), 2)
    sim.reset(np.random.default_rng(0))
    before = sim.physics.pos_m.copy()
    a = np.zeros((2, 4))
    a[1, 2] = bad
    with pytest.raises(ValueError, match="NaN or inf"):
        sim.step(a, np.random.default_rng(0))
    np.testing.assert_array_equal(sim.physics.pos_m, before)


def test_wrong_action_shape_is_rejected():
    sim = GateDodgeSim(WorldConfig(), 2)
    sim.reset(np.random.default_rng(0))
    with pytest.raises(ValueError, match="shape"):
        sim.step(np.zeros((2, 3)), np.random.default_rng(0))


@pytest.mark.parametrize("override, field", [
    ("ctrl_hz=25", "ctrl_hz"), ("course.gate_opening_m=-1", "course.gate_opening_m"),
    ("projectiles.fire_prob_per_step=1.5", "projectiles.fire_prob_per_step"), ("physics_hz=abc", "physics_hz"),
])
def test_invalid_config_names_the_field(override, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        load_config(WorldConfig, overrides=[override])


def test_config_file_roundtrip(tmp_path):
    p = tmp_path / "world.yaml"
    p.write_text("ctrl_hz: 48\ncourse:\n  n_gates: 3\n")
    cfg = load_config(WorldConfig, p, ["camera.width_px=96"])
    assert (cfg.ctrl_hz, cfg.course.n_gates, cfg.camera.width_px, cfg.substeps) == (48, 3, 96, 5)
    assert GateDodgeSim(cfg, 2).observe().shape == (2, OBS_DIM)
