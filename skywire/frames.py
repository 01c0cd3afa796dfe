"""Rotations, frames and units: the one module every conversion goes through.

Conventions
-----------
- Simulation world frame: ENU (x east = course direction, y north, z up), metres.
- Simulation body frame: FLU (x forward, y left, z up).
- MAVLink HIL_* messages: world NED (x north, y east, z down), body FRD (x forward, y right, z down).
- Quaternions are stored ``[x, y, z, w]`` (PyBullet's order) unless a name says ``wxyz``
  (MAVLink's order). A quaternion ``q_a_b`` rotates vectors from frame ``b`` into frame ``a``.
- Euler angles are roll, pitch, yaw (ZYX intrinsic, i.e. ``R = Rz(yaw) Ry(pitch) Rx(roll)``).

Every function is vectorised over leading dimensions and uses numpy only, so both the simulator
and the onboard companion can import it.
"""

from __future__ import annotations

import math

import numpy as np

GRAVITY_M_S2 = 9.81
SEA_LEVEL_PRESSURE_HPA = 1013.25
SEA_LEVEL_TEMPERATURE_C = 15.0
# Earth magnetic field in NED, gauss (mid-European latitude; only its direction matters here).
MAG_FIELD_NED_GAUSS = np.array([0.21, 0.0, 0.43])

# Fixed axis permutations between the simulator's frames and MAVLink's.
R_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
R_FLU_FRD = np.diag([1.0, -1.0, -1.0])  # its own inverse: also R_FRD_FLU


def _quat_product_map() -> np.ndarray:
    """Constant (16, 9) map from the products q_i q_j to the rotation matrix entries."""
    x, y, z, w = range(4)
    m = np.zeros((4, 4, 9))
    entries = {  # row-major entries of R as sums of (coefficient, i, j) over q = [x, y, z, w]
        0: [(1, w, w), (1, x, x), (-1, y, y), (-1, z, z)], 1: [(2, x, y), (-2, w, z)], 2: [(2, x, z), (2, w, y)],
        3: [(2, x, y), (2, w, z)], 4: [(1, w, w), (-1, x, x), (1, y, y), (-1, z, z)], 5: [(2, y, z), (-2, w, x)],
        6: [(2, x, z), (-2, w, y)], 7: [(2, y, z), (2, w, x)], 8: [(1, w, w), (-1, x, x), (-1, y, y), (1, z, z)],
    }
    for k, terms in entries.items():
        for coef, i, j in terms:
            m[i, j, k] += coef
    return m.reshape(16, 9)


_QUAT_PRODUCTS_TO_MATRIX = _quat_product_map()


def quat_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrix (..., 3, 3) of unit quaternions (..., 4) in ``[x, y, z, w]`` order.

    Every entry is a quadratic form of ``q``, so the matrix is one product of the 16 pairwise
    products with a constant map (fast for one quaternion and for millions alike).
    """
    q = np.asarray(q_xyzw, dtype=np.float64)
    qq = (q[..., :, None] * q[..., None, :]).reshape(q.shape[:-1] + (16,))
    return (qq @ _QUAT_PRODUCTS_TO_MATRIX).reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """Unit quaternion ``[x, y, z, w]`` (w >= 0) of rotation matrices (..., 3, 3)."""
    m = np.asarray(m, dtype=np.float64)
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    # Shepperd's method: pick the largest of w, x, y, z to divide by, for stability.
    cand = np.stack(
        [tr, m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2], m[..., 1, 1] - m[..., 0, 0] - m[..., 2, 2],
         m[..., 2, 2] - m[..., 0, 0] - m[..., 1, 1]],
        axis=-1,
    )
    k = np.argmax(cand, axis=-1)
    s = np.sqrt(np.maximum(1.0 + np.take_along_axis(cand, k[..., None], -1)[..., 0], 1e-12)) * 2.0
    q = np.empty(m.shape[:-2] + (4,))
    w_case = np.stack([0.25 * s, (m[..., 2, 1] - m[..., 1, 2]) / s, (m[..., 0, 2] - m[..., 2, 0]) / s,
                       (m[..., 1, 0] - m[..., 0, 1]) / s], -1)  # w, x, y, z
    x_case = np.stack([(m[..., 2, 1] - m[..., 1, 2]) / s, 0.25 * s, (m[..., 0, 1] + m[..., 1, 0]) / s,
                       (m[..., 0, 2] + m[..., 2, 0]) / s], -1)
    y_case = np.stack([(m[..., 0, 2] - m[..., 2, 0]) / s, (m[..., 0, 1] + m[..., 1, 0]) / s, 0.25 * s,
                       (m[..., 1, 2] + m[..., 2, 1]) / s], -1)
    z_case = np.stack([(m[..., 1, 0] - m[..., 0, 1]) / s, (m[..., 0, 2] + m[..., 2, 0]) / s,
                       (m[..., 1, 2] + m[..., 2, 1]) / s, 0.25 * s], -1)
    wxyz = np.choose(k[..., None], [w_case, x_case, y_case, z_case])
    q[..., 0:3] = wxyz[..., 1:4]
    q[..., 3] = wxyz[..., 0]
    q *= np.where(q[..., 3:4] < 0.0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_multiply(a_xyzw: np.ndarray, b_xyzw: np.ndarray) -> np.ndarray:
    """Hamilton product ``a ⊗ b`` (apply ``b`` first, then ``a``)."""
    ax, ay, az, aw = (a_xyzw[..., i] for i in range(4))
    bx, by, bz, bw = (b_xyzw[..., i] for i in range(4))
    return np.stack(
        [aw * bx + ax * bw + ay * bz - az * by,
         aw * by - ax * bz + ay * bw + az * bx,
         aw * bz + ax * by - ay * bx + az * bw,
         aw * bw - ax * bx - ay * by - az * bz],
        axis=-1,
    )


def quat_from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    """Quaternion ``[x, y, z, w]`` of a rotation vector (axis × angle, rad)."""
    rotvec = np.asarray(rotvec, dtype=np.float64)
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(half)/angle -> 0.5 as angle -> 0; the series keeps it exact for tiny rotations.
    scale = np.where(angle > 1e-8, np.sin(half) / np.maximum(angle, 1e-300), 0.5 - angle**2 / 48.0)
    return np.concatenate([rotvec * scale, np.cos(half)], axis=-1)


def quat_to_rpy(q_xyzw: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (rad) of quaternions, ZYX convention."""
    x, y, z, w = (q_xyzw[..., i] for i in range(4))
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def matrix_to_rpy(m: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (rad) of rotation matrices (..., 3, 3), ZYX convention."""
    roll = np.arctan2(m[..., 2, 1], m[..., 2, 2])
    pitch = np.arcsin(np.clip(-m[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(m[..., 1, 0], m[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def rpy_to_quat(rpy: np.ndarray) -> np.ndarray:
    """Quaternion ``[x, y, z, w]`` of roll, pitch, yaw (rad), ZYX convention."""
    rpy = np.asarray(rpy, dtype=np.float64)
    cr, sr = np.cos(rpy[..., 0] / 2), np.sin(rpy[..., 0] / 2)
    cp, sp = np.cos(rpy[..., 1] / 2), np.sin(rpy[..., 1] / 2)
    cy, sy = np.cos(rpy[..., 2] / 2), np.sin(rpy[..., 2] / 2)
    return np.stack(
        [sr * cp * cy - cr * sp * sy,
         cr * sp * cy + sr * cp * sy,
         cr * cp * sy - sr * sp * cy,
         cr * cp * cy + sr * sp * sy],
        axis=-1,
    )


def xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    return np.concatenate([q[..., 3:4], q[..., 0:3]], axis=-1)


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    return np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1)


# --- ENU/FLU (simulation) <-> NED/FRD (MAVLink) ---------------------------------------------------

def enu_to_ned(v_enu: np.ndarray) -> np.ndarray:
    """World vector ENU -> NED (an involution: the same swap converts back)."""
    v = np.asarray(v_enu, dtype=np.float64)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


ned_to_enu = enu_to_ned


def flu_to_frd(v_flu: np.ndarray) -> np.ndarray:
    """Body vector FLU -> FRD (an involution)."""
    v = np.asarray(v_flu, dtype=np.float64)
    return np.stack([v[..., 0], -v[..., 1], -v[..., 2]], axis=-1)


frd_to_flu = flu_to_frd


def quat_enu_flu_to_ned_frd(q_enu_flu_xyzw: np.ndarray) -> np.ndarray:
    """Attitude ENU<-FLU (sim) to NED<-FRD (MAVLink), both ``[x, y, z, w]``."""
    return matrix_to_quat(R_NED_ENU @ quat_to_matrix(q_enu_flu_xyzw) @ R_FLU_FRD)


def matrix_enu_flu_of_ned_frd(q_ned_frd_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrix ENU<-FLU (sim) of an attitude quaternion NED<-FRD (MAVLink, ``[x, y, z, w]``)."""
    return R_NED_ENU.T @ quat_to_matrix(q_ned_frd_xyzw) @ R_FLU_FRD


def rpy_enu_flu_of_ned_frd(q_ned_frd_wxyz: tuple[float, float, float, float]) -> tuple[float, float, float]:
    """Roll, pitch, yaw (rad, ZYX) of ENU<-FLU for one attitude quaternion NED<-FRD in MAVLink's
    ``[w, x, y, z]`` order (normalised here): ``matrix_to_rpy(matrix_enu_flu_of_ned_frd(q))`` in
    closed form on plain floats, for the companion's per-tick decode (2 µs against 22 µs).

    With R = R(q) (NED<-FRD), the ENU<-FLU matrix is ``R_NED_ENU.T @ R @ R_FLU_FRD``, whose entries
    the angles need are m00 = R10, m10 = R00, m20 = -R20, m21 = R21, m22 = R22.
    """
    w, x, y, z = q_ned_frd_wxyz
    n2 = w * w + x * x + y * y + z * z
    s = 2.0 / n2  # R(q) = I + s * (...) for a quaternion of any norm
    r00, r10 = 1.0 - s * (y * y + z * z), s * (x * y + w * z)
    r20, r21, r22 = s * (x * z - w * y), s * (y * z + w * x), 1.0 - s * (x * x + y * y)
    return math.atan2(r21, r22), math.asin(min(1.0, max(-1.0, r20))), math.atan2(r00, r10)


def quat_ned_frd_to_enu_flu(q_ned_frd_xyzw: np.ndarray) -> np.ndarray:
    """Attitude NED<-FRD (MAVLink) to ENU<-FLU (sim), both ``[x, y, z, w]``."""
    return matrix_to_quat(matrix_enu_flu_of_ned_frd(q_ned_frd_xyzw))


def specific_force_flu(accel_world_enu_m_s2: np.ndarray, q_enu_flu_xyzw: np.ndarray) -> np.ndarray:
    """What an accelerometer reads (body FLU, m/s²): ``R^T (a - g)``; +9.81 up at rest."""
    g_enu = np.array([0.0, 0.0, -GRAVITY_M_S2])
    r = quat_to_matrix(q_enu_flu_xyzw)
    return np.einsum("...ji,...j->...i", r, np.asarray(accel_world_enu_m_s2) - g_enu)


def mag_body_frd_gauss(q_enu_flu_xyzw: np.ndarray) -> np.ndarray:
    """Magnetometer reading (body FRD, gauss) for the fixed Earth field."""
    r_ned_frd = quat_to_matrix(quat_enu_flu_to_ned_frd(q_enu_flu_xyzw))
    return np.einsum("...ji,j->...i", r_ned_frd, MAG_FIELD_NED_GAUSS)


def pressure_hpa_from_altitude_m(alt_m: np.ndarray | float) -> np.ndarray:
    """International Standard Atmosphere (troposphere) pressure at an altitude above sea level."""
    return SEA_LEVEL_PRESSURE_HPA * (1.0 - 2.25577e-5 * np.asarray(alt_m)) ** 5.25588


def altitude_m_from_pressure_hpa(p_hpa: np.ndarray | float) -> np.ndarray:
    """Inverse of :func:`pressure_hpa_from_altitude_m`."""
    return (1.0 - (np.asarray(p_hpa) / SEA_LEVEL_PRESSURE_HPA) ** (1.0 / 5.25588)) / 2.25577e-5


def temperature_c_from_altitude_m(alt_m: np.ndarray | float) -> np.ndarray:
    """ISA temperature lapse: 6.5 K per km."""
    return SEA_LEVEL_TEMPERATURE_C - 6.5e-3 * np.asarray(alt_m)
