"""Airframes drawn per episode (issue 32): the software keeps the nominal airframe, the physics flies the drawn one.
Closed forms on both engines, the draws' ranges, engine parity for a drawn airframe, ideal untouched."""

import numpy as np
import pytest
from skydodge.simbridge.config import WorldConfig
from skydodge.simbridge.realism import AirframeDraw, AirframeRandomConfig
from skydodge.simbridge.sim import GateDodgeSim
from skydodge.simbridge.world import PyBulletWorld
from skydodge.skywire.config import ConfigError, load_config
from skydodge.skywire.frames import GRAVITY_M_S2

from tests.helpers import scripted_path

STILL = {"start_pos_noise_m": 0.0, "start_att_noise_deg": 0.0, "start_vel_noise_m_s": 0.0}


def _world(**frame):
    return WorldConfig(**STILL, realism={"airframe": frame}).with_projectiles(False)


def _hover_accel(sim, n_steps=1):
    """World acceleration (n, 3) over the first physics step of the nominal hover command from rest, level."""
    sim.reset(np.random.default_rng(0), noise=False)
    sim.step_physics(np.full((sim.n, 4), sim.world.airframe.hover_rpm), n_steps)
    return sim.physics.accel_m_s2.copy()


@pytest.mark.parametrize("engine", ["numpy", "pybullet"])
@pytest.mark.parametrize("offset", [-0.2, 0.4])
def test_a_mass_offset_leaves_the_hover_command_nominal(engine, offset):
    """At the nominal hover command a drone of m_act = m_nom (1 + offset) accelerates by g (1 − m_nom / m_act)
    down (from rest: no drag yet); the action map and the hover rpm stay the nominal airframe's."""
    world = _world(mass_offset=offset)
    sim = GateDodgeSim(world, 1) if engine == "numpy" else PyBulletWorld(world)
    try:
        assert sim.world.airframe == WorldConfig().airframe  # what the software believes: unchanged
        a_z = _hover_accel(sim)[0, 2]
    finally:
        if engine == "pybullet":
            sim.close()
    expected = -GRAVITY_M_S2 * (1.0 - 1.0 / (1.0 + offset))
    assert a_z == pytest.approx(expected, rel=1e-6, abs=1e-9)


def test_drawn_airframes_are_within_their_ranges_and_fly_their_closed_form():
    cfg = AirframeRandomConfig(mass_pct=10, inertia_pct=15, arm_pct=3, drag_pct=30, thrust_pct=10, mass_offset=0.1)
    world = _world(**cfg.model_dump())
    sim = GateDodgeSim(world, 4000)
    a = _hover_accel(sim)
    fr, nom = sim.physics.frame, world.airframe
    m_rel = fr.mass_kg / (nom.mass_kg * 1.1)
    for x, p in ((m_rel, 0.10), (fr.inertia_kg_m2[:, 0] / nom.ixx_kg_m2, 0.15), (fr.arm_scale, 0.03),
                 (fr.drag_kg_s / nom.drag_kg_s, 0.30), (fr.thrust_scale, 0.10)):
        assert 1 - p <= x.min() < 1 - 0.9 * p and 1 + 0.9 * p < x.max() <= 1 + p
        assert x.std() == pytest.approx(p / np.sqrt(3), rel=0.05)  # uniform on ±p
    ratio = fr.inertia_kg_m2 / nom.inertia_diag_kg_m2  # one factor for the three axes
    np.testing.assert_allclose(ratio, np.repeat(ratio[:, :1], 3, axis=1))
    # hover command: thrust k_t·m_nom·g against m_act·g
    np.testing.assert_allclose(a[:, 2], GRAVITY_M_S2 * (fr.thrust_scale * nom.mass_kg / fr.mass_kg - 1.0), atol=1e-9)
    np.testing.assert_allclose(a[:, :2], 0.0, atol=1e-12)


def test_a_roll_torque_turns_the_drawn_airframe_by_its_lever_and_inertia():
    """Rotors 1 and 2 (left) faster: roll acceleration = k_t · k_arm / k_I times the nominal one."""
    world = _world(inertia_pct=20, arm_pct=10, thrust_pct=10)
    sim = GateDodgeSim(world, 500)
    sim.reset(np.random.default_rng(2), noise=False)
    rpm = np.full((500, 4), world.airframe.hover_rpm) * np.array([1.0, 1.05, 1.05, 1.0])
    sim.step_physics(rpm, 1)
    fr, af = sim.physics.frame, world.airframe
    torque_nom = af.wrench_body(rpm[0])[1][0]
    expected = torque_nom * fr.thrust_scale * fr.arm_scale / fr.inertia_kg_m2[:, 0] * world.physics_dt_s
    np.testing.assert_allclose(sim.physics.omega_b_rad_s[:, 0], expected, rtol=1e-9)


def test_engines_agree_on_a_drawn_airframe():
    """Same seed -> same draw -> the same flight in both engines (within 2 mm over 3 s)."""
    world = WorldConfig(realism={"airframe": {"mass_pct": 20, "inertia_pct": 20, "arm_pct": 10, "drag_pct": 50,
                                              "thrust_pct": 15, "mass_offset": 0.1}}).with_projectiles(False)
    numpy_sim = GateDodgeSim(world, 1)
    numpy_path = scripted_path(numpy_sim, 11)
    pyb = PyBulletWorld(world)
    try:
        bullet_path = scripted_path(pyb, 11)
        assert pyb.physics.frame.mass_kg[0] == numpy_sim.physics.frame.mass_kg[0]
    finally:
        pyb.close()
    assert len(numpy_path) == len(bullet_path) > 24
    np.testing.assert_allclose(numpy_path, bullet_path, atol=2e-3)
    nominal = scripted_path(GateDodgeSim(WorldConfig().with_projectiles(False), 1), 11)
    assert np.abs(nominal[:24] - numpy_path[:24]).max() > 0.005  # the draw does change the flight


def test_ideal_has_no_drawn_airframe_and_bad_ranges_are_refused():
    assert GateDodgeSim(WorldConfig(), 1).physics.frame is None
    assert GateDodgeSim(WorldConfig(profile="real"), 1).physics.frame is not None
    assert isinstance(GateDodgeSim(_world(mass_offset=0.2), 1).physics.frame, AirframeDraw)
    for bad in ("realism.airframe.mass_offset=-0.9", "realism.airframe.mass_pct=-1", "realism.airframe.arm_pct=80"):
        with pytest.raises(ConfigError, match=bad.split("=")[0].replace(".", r"\.")):
            load_config(WorldConfig, None, ["profile=real", bad])
