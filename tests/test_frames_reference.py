"""frames.py against references that do not use it: Drake's quaternions and roll-pitch-yaw,
hand-worked angles and the GIMBAL_DEVICE_FLAGS table of MAVLink's common.xml."""

import math

import numpy as np
import pytest
from pydrake.common.eigen_geometry import AngleAxis, Quaternion
from pydrake.math import RollPitchYaw, RotationMatrix

from ttl_drake.hardware import frames


def test_wrap_angle_by_hand():
    assert frames.wrap_angle(4.0) == pytest.approx(4.0 - 2 * math.pi)
    assert frames.wrap_angle(-4.0) == pytest.approx(2 * math.pi - 4.0)
    assert frames.wrap_angle(7.0) == pytest.approx(7.0 - 2 * math.pi)
    assert frames.wrap_angle(math.pi) == pytest.approx(-math.pi)  # [-pi, pi): pi wraps to -pi
    np.testing.assert_allclose(frames.wrap_angle([0.5, 10.0]), [0.5, 10.0 - 4 * math.pi])


def _rotations():
    """Random rotations, and the hard cases of Shepperd's method: half turns and near half turns
    about axes at and near each coordinate axis (one component of the quaternion dominates, the
    others are ~1e-5 or exactly zero), which a wrong branch turns into a loss of precision or a
    division by zero."""
    rng = np.random.default_rng(7)
    out = [RotationMatrix(Quaternion(q / np.linalg.norm(q))) for q in rng.normal(size=(300, 4))]
    for i in range(3):
        for tilt in ([0.0, 0.0], [1e-5, 1e-6], [1e-6, 1e-5], [-1e-5, 2e-6]):
            axis = np.zeros(3)
            axis[i] = 1.0
            axis[[(i + 1) % 3, (i + 2) % 3]] = tilt
            for angle in (math.pi, math.pi - 1e-4, 0.5 * math.pi, 2.0):
                out.append(RotationMatrix(AngleAxis(angle, axis / np.linalg.norm(axis))))
    for axis in ([1, 1, 0], [1, 0, 1], [0, 1, 1], [1, 1, 1], [1, -1, 0], [0, 1, -1], [-1, 0, 1]):
        axis = np.asarray(axis, float) / np.linalg.norm(axis)
        for angle in (math.pi, math.pi - 1e-4, 2 * math.pi / 3):
            out.append(RotationMatrix(AngleAxis(angle, axis)))
    return out


def test_quaternion_from_rotation_is_drakes_with_w_non_negative():
    for R in _rotations():
        q = frames.quaternion_from_rotation(R.matrix())
        drake = R.ToQuaternion().wxyz()
        drake = drake if drake[0] >= 0 else -drake
        assert q[0] >= 0
        if abs(drake[0]) > 1e-9:  # a half turn's q and -q both have w = 0: either is right
            np.testing.assert_allclose(q, drake, atol=1e-9)
        else:
            assert min(np.abs(q - drake).max(), np.abs(q + drake).max()) < 1e-9
        np.testing.assert_allclose(frames.rotation_from_quaternion(q), R.matrix(), atol=1e-9)


def test_rotation_from_quaternion_is_drakes_and_degenerate_quaternions_give_nan():
    rng = np.random.default_rng(1)
    for q in rng.normal(size=(50, 4)):
        drake = RotationMatrix(Quaternion(q / np.linalg.norm(q))).matrix()
        np.testing.assert_allclose(frames.rotation_from_quaternion(3.0 * q), drake, atol=1e-12)
    for bad in ([0, 0, 0, 0], [np.nan, 1, 0, 0], [np.inf, 0, 0, 0], [1e-12, 0, 0, 0]):
        with np.errstate(all="ignore"):
            assert np.all(np.isnan(frames.rotation_from_quaternion(bad)))


def test_a_heading_of_90_degrees_east_by_hand():
    """Heading east: NED yaw +90 deg (clockwise from north) is W yaw 0 (counter-clockwise from
    east); the airframe's nose (body +x) points along W +x and its left (body +y) along W +y."""
    q = frames.ned_quaternion_from_euler(0.0, 0.0, math.radians(90))
    # Worked by hand: a rotation of +90 deg about NED z (down) is (cos 45, 0, 0, sin 45).
    np.testing.assert_allclose(q, [math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)], atol=1e-12)
    R_WB = frames.R_WB_from_ned_quaternion(q)
    np.testing.assert_allclose(R_WB, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(frames.rpy_world_from_ned_quaternion(q), [0, 0, 0], atol=1e-12)


def test_drake_roll_pitch_yaw_of_the_plant_matches_the_quaternion_it_came_from():
    rng = np.random.default_rng(2)
    for rpy in rng.uniform([-0.6, -0.6, -3.1], [0.6, 0.6, 3.1], size=(30, 3)):
        R_WB = RollPitchYaw(rpy).ToRotationMatrix().matrix()
        q = frames.ned_quaternion_from_R_WB(R_WB)
        # R_NED_FRD by its definition, built from Drake's matrix and the two axis changes.
        R_NED_FRD = RotationMatrix(Quaternion(q)).matrix()
        np.testing.assert_allclose(frames.R_NED_W @ R_WB @ frames.R_FRD_B, R_NED_FRD, atol=1e-12)
        np.testing.assert_allclose(frames.rpy_world_from_ned_quaternion(q), rpy, atol=1e-9)


def test_a_degenerate_attitude_gives_a_nan_state_not_a_wrong_one():
    with np.errstate(all="ignore"):
        x = frames.vehicle_state_from_ned([1, 2, -3], [0.5, 0, 0], [0, 0, 0, 0], [0.1, 0.2, 0.3])
    assert x.shape == (12,)
    np.testing.assert_allclose(x[0:3], [2, 1, 3])
    np.testing.assert_allclose(x[6:9], [0, 0.5, 0])
    assert np.all(np.isnan(x[3:6])) and np.all(np.isnan(x[9:12]))
    assert frames.rpy_world_from_ned_quaternion([np.nan, 0, 0, 0]).shape == (3,)


def test_gimbal_yaw_frame_flags_as_common_xml_defines_them():
    # GIMBAL_DEVICE_FLAGS: YAW_LOCK = 16, YAW_IN_VEHICLE_FRAME = 32, YAW_IN_EARTH_FRAME = 64.
    assert frames.gimbal_yaw_is_earth_frame(0) is False  # follow mode: relative to the vehicle
    assert frames.gimbal_yaw_is_earth_frame(16) is True  # locked: relative to north
    assert frames.gimbal_yaw_is_earth_frame(64) is True
    assert frames.gimbal_yaw_is_earth_frame(32) is False
    assert frames.gimbal_yaw_is_earth_frame(32 | 16) is False  # the explicit flag wins
    assert frames.gimbal_yaw_is_earth_frame(64 | 4) is True
    assert frames.gimbal_yaw_is_earth_frame(4 | 8) is False  # other bits say nothing about yaw


def test_gimbal_quaternion_is_level_and_its_angles_come_back():
    for yaw_w, pitch in ((0.3, -0.5), (-2.0, 0.2), (math.pi / 2, -math.pi / 4)):
        q = frames.gimbal_device_quaternion(yaw_w, pitch)
        # Drake's roll-pitch-yaw of the gimbal's R_NED_FRD: roll 0, pitch as given, NED yaw.
        rpy = RollPitchYaw(RotationMatrix(Quaternion(q))).vector()
        np.testing.assert_allclose(rpy[0], 0.0, atol=1e-12)
        np.testing.assert_allclose(rpy[1], pitch, atol=1e-12)
        np.testing.assert_allclose(frames.wrap_angle(rpy[2] - (math.pi / 2 - yaw_w)), 0.0, atol=1e-12)
        np.testing.assert_allclose(frames.gimbal_angles_from_device_quaternion(q, 64, 0.0), [yaw_w, pitch])
    with np.errstate(all="ignore"):
        bad = frames.gimbal_angles_from_device_quaternion([0, 0, 0, 0], 64, 0.0)
    assert bad.shape == (2,) and np.all(np.isnan(bad))


def test_rpy_rates_from_body_rates_invert_drakes_angular_velocity():
    rng = np.random.default_rng(4)
    for rpy, rates in zip(rng.uniform(-1.2, 1.2, (30, 3)), rng.normal(size=(30, 3)), strict=True):
        w_B = RollPitchYaw(rpy).CalcAngularVelocityInChildFromRpyDt(rates)
        np.testing.assert_allclose(frames.rpy_rates_from_body_rates(rpy, w_B), rates, atol=1e-9)
    # Level flight: body rates are the rpy rates (E = I), the case a too-large rcond zeroes.
    np.testing.assert_allclose(
        frames.rpy_rates_from_body_rates([0, 0, 0.4], [0.1, -0.2, 0.3]), [0.1, -0.2, 0.3]
    )
