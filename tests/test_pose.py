"""Pose math: the KUKA convention, round trips, gimbal lock, small displacements."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from common import pose

angle = st.floats(-179.0, 179.0)
pos = st.floats(-2000.0, 2000.0)


def test_convention_is_rz_ry_rx_against_hand_computed_matrix():
    # A = 90 about Z, then B = 90 about new Y: x_tool = R @ [1,0,0]
    R = pose.rotation_from_abc_deg(90.0, 0.0, 0.0)
    np.testing.assert_allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    R = pose.rotation_from_abc_deg(0.0, 90.0, 0.0)
    np.testing.assert_allclose(R, [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], atol=1e-12)
    R = pose.rotation_from_abc_deg(0.0, 0.0, 90.0)
    np.testing.assert_allclose(R, [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)
    # the order matters: Rz(90) Ry(90) maps tool x to base -z, tool z to base -y... by hand:
    R = pose.rotation_from_abc_deg(90.0, 90.0, 0.0)
    expected = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]]) @ np.array(
        [[0, 0, 1], [0, 1, 0], [-1, 0, 0]])
    np.testing.assert_allclose(R, expected, atol=1e-12)
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(R @ [0, 0, 1], [0, 1, 0], atol=1e-12)


@given(pos, pos, pos, angle, st.floats(-89.0, 89.0), angle)
def test_pose_matrix_round_trip(x, y, z, a, b, c):
    p = np.array([x, y, z, a, b, c])
    back = pose.pose_from_matrix(pose.matrix_from_pose(p))
    np.testing.assert_allclose(back, p, atol=1e-7)


@pytest.mark.parametrize("b", [90.0, -90.0, 89.9999999, -89.9999999])
def test_gimbal_lock_neighbourhood_gives_the_same_rotation(b):
    p = np.array([1.0, 2.0, 3.0, 30.0, b, 20.0])
    T = pose.matrix_from_pose(p)
    back = pose.pose_from_matrix(T)
    assert abs(back[4] - b) < 1e-5
    np.testing.assert_allclose(pose.matrix_from_pose(back), T, atol=1e-9)


def test_compose_and_invert():
    T1 = pose.matrix_from_pose([10, 20, 30, 10, 20, 30])
    T2 = pose.matrix_from_pose([-5, 1, 7, -40, 5, 60])
    np.testing.assert_allclose(pose.compose(T1, pose.invert(T1)), np.eye(4), atol=1e-12)
    T12 = pose.compose(T1, T2)
    pts = np.array([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(pose.transform_points(T12, pts),
                               pose.transform_points(T1, pose.transform_points(T2, pts)))


def test_correction_and_difference_are_inverse_and_wrap_angles():
    ref = np.array([1000.0, 0.0, 500.0, 179.5, 0.0, -179.9])
    d_mm_rad = np.array([1.0, -2.0, 0.5, np.radians(1.0), np.radians(-0.3), np.radians(-0.2)])
    moved = pose.add_correction(ref, pose.mm_rad_to_mm_deg(d_mm_rad))
    assert -180.0 < moved[3] <= 180.0 and moved[3] < 0  # 179.5 + 1 wrapped
    np.testing.assert_allclose(pose.pose_difference_mm_rad(moved, ref), d_mm_rad, atol=1e-12)


def test_bad_shapes_raise_clear_errors():
    with pytest.raises(ValueError, match="6 values"):
        pose.matrix_from_pose([1, 2, 3])
    with pytest.raises(ValueError, match="4x4"):
        pose.pose_from_matrix(np.eye(3))
