"""The kinematic model against the thesis's worked examples (section 3.2.2, eqs 4.1, 5.8)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from worker.geometry import (
    camera_rotation,
    is_symmetric,
    local_to_vessel,
    marker_size_px,
    marker_to_local,
    relative_position,
    relative_rotation,
    rotation_matrix,
    yaw_matrix,
)


def test_first_worked_example_no_rotation():
    R_CW = rotation_matrix([0, 0, 0])
    R_CS = rotation_matrix([0, 0, 0])
    w_t_s = relative_position(R_CW, [2, 4, 10], [-4, -4, 20])
    np.testing.assert_allclose(w_t_s, [-6, -8, 10], atol=1e-9, rtol=0)
    np.testing.assert_allclose(relative_rotation(R_CW, R_CS), np.eye(3), atol=1e-9, rtol=0)


def test_second_worked_example_45_degrees_about_y():
    r = [0, math.pi / 4, 0]
    R_CW = rotation_matrix(r)
    s = 1 / math.sqrt(2)
    np.testing.assert_allclose(R_CW, [[s, 0, s], [0, 1, 0], [-s, 0, s]], atol=1e-9, rtol=0)
    w_t_c = R_CW.T @ -np.array([1.0, 0.0, 10.0])
    np.testing.assert_allclose(w_t_c, [9 * s, 0, -11 * s], atol=1e-9, rtol=0)
    w_t_s = relative_position(R_CW, [1, 0, 10], [-1, 0, 10])
    np.testing.assert_allclose(w_t_s, [-2 * s, 0, -2 * s], atol=1e-9, rtol=0)
    np.testing.assert_allclose(relative_rotation(R_CW, rotation_matrix(r)), np.eye(3), atol=1e-9)


@pytest.mark.parametrize("xp,yp", [(1.0, 0.0), (0.0, 1.0), (0.3, -2.5), (-1.7, 4.2)])
def test_eq_5_8_is_yaw_minus_45(xp, yp):
    expected = ((xp + yp) / math.sqrt(2), (yp - xp) / math.sqrt(2))
    got = local_to_vessel([xp, yp, 0.7], -45.0)
    np.testing.assert_allclose(got[:2], expected, atol=1e-9, rtol=0)
    assert got[2] == pytest.approx(0.7, abs=1e-12)


def test_eq_4_1_marker_size_example_208_px():
    assert round(marker_size_px(1.0, 50.0, 20.0, 13.0, 1080.0)) == 208
    assert marker_size_px(1.0, 50.0, 40.0, 13.0, 1080.0) == pytest.approx(
        marker_size_px(1.0, 50.0, 20.0, 13.0, 1080.0) / 2
    )


def test_marker_to_local_subtracts_h_on_the_vertical():
    # At set-down the topside marker is h straight above the jacket marker (W y is up).
    np.testing.assert_allclose(marker_to_local([0, 2.5, 0], 2.5), [0, 0, 0], atol=1e-12)
    # W x is camera-right, W z points at the camera, so away from it is -W z.
    np.testing.assert_allclose(marker_to_local([0.3, 3.0, -0.2], 2.5), [0.3, 0.2, 0.5], atol=1e-12)


def test_camera_rotation_axes():
    R = camera_rotation(0.0)
    np.testing.assert_allclose(R[:, 0], [1, 0, 0], atol=1e-12)  # right is port
    np.testing.assert_allclose(R[:, 1], [0, 0, -1], atol=1e-12)  # down
    np.testing.assert_allclose(R[:, 2], [0, 1, 0], atol=1e-12)  # looking astern
    R = camera_rotation(90.0, pitch_deg=10.0)
    assert np.linalg.det(R) == pytest.approx(1.0)
    forward = R[:, 2]
    assert forward[2] == pytest.approx(-math.sin(math.radians(10)))  # pitched down
    np.testing.assert_allclose(forward[:2] / np.linalg.norm(forward[:2]), [-1, 0], atol=1e-12)
    np.testing.assert_allclose(yaw_matrix(90.0) @ [1, 0, 0], [0, 1, 0], atol=1e-12)


@settings(max_examples=300, deadline=None)
@given(
    st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=9, max_size=9),
    st.floats(0.0, 1e-3),
    st.sampled_from([1e-12, 1e-6, 1.0]),
)
def test_is_symmetric_is_allclose_of_the_transpose(values, skew, scale):
    """The hub's fast symmetry check answers as np.allclose(C, C.T) does, near its tolerance
    too (a symmetric matrix pushed off by a little, at tiny and at unit scales)."""
    A = np.array(values).reshape(3, 3) * scale
    C = (A + A.T) / 2
    C[0, 1] += skew * scale
    assert is_symmetric(C) == bool(np.allclose(C, C.T))
    assert is_symmetric(C + C.T)
