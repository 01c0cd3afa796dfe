"""Frame and unit conversions on known vectors."""

import numpy as np
import pytest
from skydodge.skywire import frames as F


def test_enu_ned_swap_known_vectors():
    np.testing.assert_allclose(F.enu_to_ned([1.0, 0.0, 0.0]), [0.0, 1.0, 0.0])  # east
    np.testing.assert_allclose(F.enu_to_ned([0.0, 1.0, 0.0]), [1.0, 0.0, 0.0])  # north
    np.testing.assert_allclose(F.enu_to_ned([0.0, 0.0, 1.0]), [0.0, 0.0, -1.0])  # up is -down
    v = np.random.default_rng(0).normal(size=(5, 3))
    np.testing.assert_allclose(F.ned_to_enu(F.enu_to_ned(v)), v)


def test_flu_frd_known_vectors():
    np.testing.assert_allclose(F.flu_to_frd([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    np.testing.assert_allclose(F.frd_to_flu(F.flu_to_frd([1.0, 2.0, 3.0])), [1.0, 2.0, 3.0])


def test_level_attitude_facing_east_is_yaw_90_in_ned():
    # Sim yaw 0 = facing +x = east; in NED a heading of east is yaw +90 degrees.
    q = F.quat_enu_flu_to_ned_frd(np.array([0.0, 0.0, 0.0, 1.0]))
    np.testing.assert_allclose(F.quat_to_rpy(q), [0.0, 0.0, np.pi / 2], atol=1e-12)
    # Facing north in ENU (yaw +90) is NED yaw 0.
    q = F.quat_enu_flu_to_ned_frd(F.rpy_to_quat(np.array([0.0, 0.0, np.pi / 2])))
    np.testing.assert_allclose(F.quat_to_rpy(q), [0.0, 0.0, 0.0], atol=1e-12)


def test_quaternion_roundtrips():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    m = F.quat_to_matrix(q)
    np.testing.assert_allclose(F.quat_to_matrix(F.matrix_to_quat(m)), m, atol=1e-12)
    back = F.quat_ned_frd_to_enu_flu(F.quat_enu_flu_to_ned_frd(q))
    np.testing.assert_allclose(F.quat_to_matrix(back), m, atol=1e-12)
    np.testing.assert_allclose(F.matrix_enu_flu_of_ned_frd(F.quat_enu_flu_to_ned_frd(q)), m, atol=1e-12)
    rpy = rng.uniform([-3, -1.5, -3], [3, 1.5, 3], (50, 3))
    np.testing.assert_allclose(F.quat_to_rpy(F.rpy_to_quat(rpy)), rpy, atol=1e-9)


def test_attitude_conversion_matches_vector_conversion():
    rng = np.random.default_rng(2)
    q = F.rpy_to_quat(rng.uniform(-1, 1, (10, 3)))
    v_flu = rng.normal(size=(10, 3))
    world_enu = np.einsum("nij,nj->ni", F.quat_to_matrix(q), v_flu)
    r_ned = F.quat_to_matrix(F.quat_enu_flu_to_ned_frd(q))
    world_ned = np.einsum("nij,nj->ni", r_ned, F.flu_to_frd(v_flu))
    np.testing.assert_allclose(world_ned, F.enu_to_ned(world_enu), atol=1e-12)


def test_accelerometer_at_rest_and_in_free_fall():
    level = np.array([0.0, 0.0, 0.0, 1.0])
    at_rest = F.flu_to_frd(F.specific_force_flu(np.zeros(3), level))
    np.testing.assert_allclose(at_rest, [0.0, 0.0, -9.81])
    free_fall = F.specific_force_flu(np.array([0.0, 0.0, -9.81]), F.rpy_to_quat(np.array([0.3, -0.2, 1.0])))
    np.testing.assert_allclose(free_fall, np.zeros(3), atol=1e-12)


def test_rotvec_small_and_large_angles():
    q = F.quat_from_rotvec(np.array([[0.0, 0.0, np.pi / 2], [1e-12, 0.0, 0.0]]))
    np.testing.assert_allclose(q[0], [0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0)


@pytest.mark.parametrize("alt", [0.0, 100.0, 1500.0])
def test_barometer_isa(alt):
    p = F.pressure_hpa_from_altitude_m(alt)
    np.testing.assert_allclose(F.altitude_m_from_pressure_hpa(p), alt, atol=1e-6)
    assert F.pressure_hpa_from_altitude_m(0.0) == pytest.approx(1013.25)
    assert F.pressure_hpa_from_altitude_m(1000.0) == pytest.approx(898.75, abs=0.1)  # ISA table


def test_mag_level_facing_north_points_north_and_down():
    q_north = F.rpy_to_quat(np.array([0.0, 0.0, np.pi / 2]))  # ENU yaw 90 = facing north
    np.testing.assert_allclose(F.mag_body_frd_gauss(q_north), F.MAG_FIELD_NED_GAUSS, atol=1e-12)


def test_closed_form_rpy_of_a_mavlink_attitude_matches_the_matrix_path():
    # Nose north, level (NED<-FRD identity) is ENU yaw +90 deg.
    np.testing.assert_allclose(F.rpy_enu_flu_of_ned_frd((1.0, 0.0, 0.0, 0.0)), [0.0, 0.0, np.pi / 2], atol=1e-12)
    rng = np.random.default_rng(3)
    q_wxyz = rng.normal(size=(200, 4)) * rng.uniform(0.5, 2.0, (200, 1))  # any norm: it normalises
    q_wxyz[:4] = [[np.cos(a / 2), 0.0, np.sin(a / 2), 0.0] for a in (np.pi / 2, -np.pi / 2, 1.5, -1.5)]  # pitch ±90°
    q_xyzw = np.roll(q_wxyz, -1, axis=1) / np.linalg.norm(q_wxyz, axis=1, keepdims=True)
    want = F.matrix_to_rpy(F.matrix_enu_flu_of_ned_frd(q_xyzw))
    got = np.array([F.rpy_enu_flu_of_ned_frd(tuple(q)) for q in q_wxyz])
    np.testing.assert_allclose(got[:, 1], want[:, 1], atol=1e-7)  # pitch: asin is flat at ±90°
    ok = np.abs(np.abs(want[:, 1]) - np.pi / 2) > 1e-3  # roll and yaw: defined away from ±90° pitch
    np.testing.assert_allclose(got[ok][:, [0, 2]], want[ok][:, [0, 2]], atol=1e-9)
