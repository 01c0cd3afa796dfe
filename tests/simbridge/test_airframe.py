"""Motor model and command maps against closed-form answers."""

import numpy as np
import pytest
from skydodge.simbridge.airframe import Airframe


def test_hover_command_balances_weight():
    af = Airframe()
    rpm = af.action_to_rpm(np.zeros(4))
    thrust, torque = af.wrench_body(rpm)
    assert 4 * af.kf_n_per_rpm2 * rpm[0] ** 2 == pytest.approx(af.mass_kg * 9.81)
    assert thrust == pytest.approx(af.weight_n)
    np.testing.assert_allclose(torque, 0.0, atol=1e-15)
    assert af.command_to_rpm(af.hover_command) == pytest.approx(rpm[0])


def test_full_command_is_thrust_to_weight():
    af = Airframe()
    thrust, _ = af.wrench_body(af.action_to_rpm(np.ones(4)))
    assert thrust / af.weight_n == pytest.approx(af.thrust_to_weight)
    assert af.max_rpm == pytest.approx(1.5 * af.hover_rpm)  # sqrt(2.25)


def test_torque_signs_follow_px4_quad_x():
    af = Airframe()
    h = af.hover_rpm
    def torque(i):
        rpm = np.full(4, h)
        rpm[i] *= 1.1
        return af.wrench_body(rpm)[1]
    assert torque(0)[0] < 0 and torque(0)[1] < 0  # front right up: roll left-down, nose up
    assert torque(1)[0] > 0 and torque(1)[1] > 0  # rear left
    assert torque(2)[0] > 0 and torque(2)[1] < 0  # front left
    assert torque(0)[2] < 0 and torque(2)[2] > 0  # CCW rotor yaws the body clockwise


def test_action_command_roundtrip():
    af = Airframe()
    a = np.linspace(-1, 1, 9)
    np.testing.assert_allclose(af.command_to_action(af.action_to_command(a)), a, atol=1e-12)
