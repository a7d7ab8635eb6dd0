"""Frame conversions ENU<->NED, FLU<->FRD and the quaternion map, against rotation matrices."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadcommon import frames
from quadcommon.rotation import quat_from_axis_angle, quat_from_yaw, quat_to_rotmat

finite = st.floats(-1e3, 1e3, allow_nan=False)
vec3 = st.tuples(finite, finite, finite)


def test_enu_to_ned_known_vectors():
    np.testing.assert_array_equal(frames.enu_to_ned([1.0, 0.0, 0.0]), [0.0, 1.0, 0.0])  # east
    np.testing.assert_array_equal(frames.enu_to_ned([0.0, 1.0, 0.0]), [1.0, 0.0, 0.0])  # north
    np.testing.assert_array_equal(frames.enu_to_ned([0.0, 0.0, 1.0]), [0.0, 0.0, -1.0])  # up
    np.testing.assert_array_equal(frames.flu_to_frd([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])


@given(vec3)
def test_vector_maps_are_involutions_and_match_matrices(v):
    v = np.array(v)
    np.testing.assert_array_equal(frames.ned_to_enu(frames.enu_to_ned(v)), v)
    np.testing.assert_array_equal(frames.frd_to_flu(frames.flu_to_frd(v)), v)
    np.testing.assert_allclose(frames.enu_to_ned(v), frames.ENU_TO_NED @ v)
    np.testing.assert_allclose(frames.flu_to_frd(v), frames.FLU_TO_FRD @ v)


def test_maps_work_on_batches():
    v = np.arange(12.0).reshape(4, 3)
    np.testing.assert_array_equal(frames.enu_to_ned(v)[2], frames.enu_to_ned(v[2]))


unit_axes = st.tuples(finite, finite, finite).filter(lambda a: np.linalg.norm(a) > 1e-3)


@settings(max_examples=100)
@given(unit_axes, st.floats(-math.pi, math.pi))
def test_quaternion_map_equals_matrix_conjugation(axis, angle):
    q = quat_from_axis_angle(axis, angle)
    q_ned = frames.quat_enu_flu_to_ned_frd(q)
    # R_NED<-FRD = M R_ENU<-FLU F, with M: ENU->NED and F: FRD->FLU (= FLU->FRD).
    expected = frames.ENU_TO_NED @ quat_to_rotmat(q) @ frames.FLU_TO_FRD
    np.testing.assert_allclose(quat_to_rotmat(q_ned), expected, atol=1e-12)
    assert q_ned[0] >= 0
    back = frames.quat_ned_frd_to_enu_flu(q_ned)
    np.testing.assert_allclose(quat_to_rotmat(back), quat_to_rotmat(q), atol=1e-12)


def test_level_vehicle_facing_east_is_yaw_90_in_ned():
    q_ned = frames.quat_enu_flu_to_ned_frd(quat_from_yaw(0.0))  # nose east, level
    np.testing.assert_allclose(
        quat_to_rotmat(q_ned), quat_to_rotmat(quat_from_yaw(math.pi / 2)), atol=1e-12
    )


@pytest.mark.parametrize("yaw", [0.0, 0.3, math.pi / 2, 3.0, -2.0])
def test_yaw_conversion_matches_quaternion_map(yaw):
    q_ned = frames.quat_enu_flu_to_ned_frd(quat_from_yaw(yaw))
    yaw_from_q = math.atan2(2 * q_ned[0] * q_ned[3], 1 - 2 * q_ned[3] ** 2)
    assert math.isclose(math.cos(yaw_from_q - frames.yaw_enu_to_ned(yaw)), 1.0, abs_tol=1e-12)
    assert frames.yaw_ned_to_enu(frames.yaw_enu_to_ned(yaw)) == pytest.approx(yaw)


def test_ros_quaternion_order_round_trip():
    q = np.array([0.1, 0.2, 0.3, 0.4])
    np.testing.assert_array_equal(frames.wxyz_to_xyzw(q), [0.2, 0.3, 0.4, 0.1])
    np.testing.assert_array_equal(frames.xyzw_to_wxyz(frames.wxyz_to_xyzw(q)), q)


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="3-vector"):
        frames.enu_to_ned([1.0, 2.0])
    with pytest.raises(ValueError, match="zero norm"):
        frames.quat_enu_flu_to_ned_frd([0.0, 0.0, 0.0, 0.0])
