"""Course generation and gate-pass / frame-contact geometry."""

import numpy as np
import pytest
from skydodge.simbridge.config import CourseConfig
from skydodge.simbridge.course import crossing, frame_distance, generate_courses, to_gate_frame

CFG = CourseConfig()
H_IN = CFG.gate_opening_m / 2


def test_courses_respect_limits_and_seed():
    c1, y1 = generate_courses(CFG, np.random.default_rng(7), 200)
    c2, y2 = generate_courses(CFG, np.random.default_rng(7), 200)
    np.testing.assert_array_equal(c1, c2)
    np.testing.assert_array_equal(y1, y2)
    assert c1.shape == (200, 5, 3)
    assert np.all(np.abs(np.diff(y1, axis=1)) <= np.radians(CFG.max_yaw_change_deg) + 1e-12)
    assert np.all(np.abs(y1) <= np.radians(CFG.max_abs_yaw_deg) + 1e-12)
    assert np.all((c1[..., 2] >= CFG.height_min_m) & (c1[..., 2] <= CFG.height_max_m))
    gaps = np.linalg.norm(np.diff(c1[..., :2], axis=1), axis=2)
    assert np.all((gaps >= CFG.spacing_min_m - 1e-9) & (gaps <= CFG.spacing_max_m + 1e-9))
    assert np.all(np.diff(c1[..., 0], axis=1) > 0)  # along +x


def _segment(p0, p1, yaw=0.3, centre=(2.0, 1.0, 1.5)):
    centre = np.array([centre])
    pts = np.array([[p0, p1]], dtype=float)
    return to_gate_frame(pts, centre, np.array([yaw]))


def _world(local, yaw=0.3, centre=(2.0, 1.0, 1.5)):
    a, lat, up = local
    return [centre[0] + np.cos(yaw) * a - np.sin(yaw) * lat, centre[1] + np.sin(yaw) * a + np.cos(yaw) * lat,
            centre[2] + up]


@pytest.mark.parametrize(
    "lateral, up, crossed, inside",
    [(0.0, 0.0, True, True), (H_IN - 0.01, 0.1, True, True), (H_IN + 0.02, 0.0, True, False),
     (0.0, -H_IN - 0.05, True, False), (2.0, 0.0, True, False)],
    ids=["centre", "near-edge", "through-frame", "below-opening", "beside-gate"],
)
def test_crossing_inside_vs_frame_vs_beside(lateral, up, crossed, inside):
    local = _segment(_world((-0.2, lateral, up)), _world((0.2, lateral, up)))
    c, i = crossing(local[:, :1], local[:, 1:], CFG)
    assert bool(c[0, 0]) is crossed and bool(i[0, 0]) is inside


def test_backwards_crossing_does_not_count():
    local = _segment(_world((0.2, 0.0, 0.0)), _world((-0.2, 0.0, 0.0)))
    c, i = crossing(local[:, :1], local[:, 1:], CFG)
    assert not c[0, 0] and not i[0, 0]


@pytest.mark.parametrize(
    "point, expected",
    [((0.0, 0.0, 0.0), H_IN),  # centre of the opening: distance to the inner edge
     ((0.0, H_IN + 0.01, 0.0), 0.0),  # inside the bar
     ((0.5, 0.0, H_IN + 0.02), 0.5 - CFG.gate_depth_m / 2),  # in front of the top bar
     ((0.0, 0.0, H_IN + CFG.gate_frame_width_m + 0.1), 0.1),  # above the frame
     ((0.0, H_IN - 0.05, 0.0), 0.05)],
)
def test_frame_distance_closed_form(point, expected):
    assert frame_distance(np.array(point), CFG) == pytest.approx(expected, abs=1e-12)


def test_invalid_course_config_names_the_field():
    with pytest.raises(ValueError, match="gate_opening_m"):
        CourseConfig(gate_opening_m=-0.5)
    with pytest.raises(ValueError, match="spacing_min_m"):
        CourseConfig(spacing_min_m=5.0, spacing_max_m=4.0)
