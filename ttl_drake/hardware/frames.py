"""MAVLink's NED/FRD frames <-> the project's world and body frames, in one place.

Frames:

* NED: the autopilot's local frame (LOCAL_POSITION_NED, SET_POSITION_TARGET_LOCAL_NED with
  MAV_FRAME_LOCAL_NED): x north, y east, z down, origin at the autopilot's local origin (the EKF
  origin, in practice home on the ground).
* W: our world frame is ENU with the SAME origin: x east, y north, z up. So ground level at home
  is z = 0 and the altitude limits (min 1 m, max altitude) are heights above the local origin.
* FRD: MAVLink's body frame (ATTITUDE_QUATERNION is R_NED_FRD): x forward, y right, z down.
* B: QuadrotorPlant's body frame: x forward, y left, z up (FLU).

Both changes of axes are proper rotations that are their own inverses:
``R_NED_W = [[0, 1, 0], [1, 0, 0], [0, 0, -1]]`` and ``R_FRD_B = diag(1, -1, -1)``; hence
``R_WB = R_NED_W @ R_NED_FRD @ R_FRD_B`` (R_W_NED = R_NED_W).

Yaw: NED yaw is clockwise from north; our yaw is counter-clockwise from +x (east), so
``yaw_W = pi/2 - yaw_NED`` and rates flip sign. Pitch: FRD pitch is positive nose up, QuadrotorPlant
pitch (about body +y, which points left) is positive nose down, so ``pitch_W = -pitch_NED``; roll is
the same in both. Gimbal angles use the gimbal module's convention: [yaw, pitch] in W, pitch
positive looking up, which is also the sign MAVLink's gimbal messages use for pitch.

Quaternions are MAVLink's order (w, x, y, z).
"""

from __future__ import annotations

import numpy as np

from ttl_drake.control.tracking_controller import body_rates_from_rpy_rates, rotation_from_rpy

# v_NED = R_NED_W v_W; symmetric, so v_W = R_NED_W v_NED as well.
R_NED_W = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# v_FRD = R_FRD_B v_B (and back).
R_FRD_B = np.diag([1.0, -1.0, -1.0])

# GIMBAL_DEVICE_FLAGS bits (common.xml) that say which frame a gimbal attitude's yaw is in.
_GIMBAL_YAW_LOCK = 16
_GIMBAL_YAW_IN_VEHICLE_FRAME = 32
_GIMBAL_YAW_IN_EARTH_FRAME = 64


def wrap_angle(a):
    """Wraps to [-pi, pi) (arrays element-wise)."""
    return (np.asarray(a, float) + np.pi) % (2 * np.pi) - np.pi


def ned_to_world(v_ned) -> np.ndarray:
    """A position, velocity or acceleration (..., 3) from NED to W (ENU)."""
    return np.asarray(v_ned, float) @ R_NED_W.T


def world_to_ned(v_w) -> np.ndarray:
    """A position, velocity or acceleration (..., 3) from W (ENU) to NED."""
    return np.asarray(v_w, float) @ R_NED_W.T


def yaw_ned_to_world(yaw_ned: float) -> float:
    """Heading clockwise from north -> counter-clockwise from east."""
    return float(wrap_angle(np.pi / 2 - yaw_ned))


def yaw_world_to_ned(yaw_w: float) -> float:
    """Heading counter-clockwise from east -> clockwise from north."""
    return float(wrap_angle(np.pi / 2 - yaw_w))


def yaw_rate_ned_to_world(rate):
    """Yaw rates change sign (clockwise vs counter-clockwise seen from above)."""
    return -np.asarray(rate, float)


yaw_rate_world_to_ned = yaw_rate_ned_to_world


def rotation_from_quaternion(q_wxyz) -> np.ndarray:
    """The rotation matrix of a (not necessarily unit) quaternion (w, x, y, z); NaN if degenerate."""
    q = np.asarray(q_wxyz, float)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-9:
        return np.full((3, 3), np.nan)
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quaternion_from_rotation(R) -> np.ndarray:
    """(w, x, y, z) with w >= 0 of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, float)
    trace = np.trace(R)
    if trace > 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    return q if q[0] >= 0 else -q


def rpy_from_rotation(R) -> np.ndarray:
    """[roll, pitch, yaw] with ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (Drake's RollPitchYaw)."""
    R = np.asarray(R, float)
    pitch = np.arctan2(-R[2, 0], np.hypot(R[0, 0], R[1, 0]))
    return np.array([np.arctan2(R[2, 1], R[2, 2]), pitch, np.arctan2(R[1, 0], R[0, 0])])


def ned_quaternion_from_euler(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R_NED_FRD as (w, x, y, z) from aerospace Euler angles (ZYX, yaw clockwise from north)."""
    return quaternion_from_rotation(rotation_from_rpy([roll, pitch, yaw]))


def R_WB_from_ned_quaternion(q_wxyz) -> np.ndarray:
    """Our R_WB (body FLU in ENU) from ATTITUDE_QUATERNION's R_NED_FRD."""
    return R_NED_W @ rotation_from_quaternion(q_wxyz) @ R_FRD_B


def ned_quaternion_from_R_WB(R_WB) -> np.ndarray:
    """ATTITUDE_QUATERNION's R_NED_FRD (w, x, y, z) from our R_WB."""
    return quaternion_from_rotation(R_NED_W @ np.asarray(R_WB, float) @ R_FRD_B)


def rpy_world_from_ned_quaternion(q_wxyz) -> np.ndarray:
    """QuadrotorPlant's [roll, pitch, yaw] from ATTITUDE_QUATERNION's q."""
    R = R_WB_from_ned_quaternion(q_wxyz)
    return np.full(3, np.nan) if not np.all(np.isfinite(R)) else rpy_from_rotation(R)


def body_rates_frd_to_flu(w_frd) -> np.ndarray:
    """Body angular velocity (rollspeed, pitchspeed, yawspeed) FRD -> FLU."""
    return R_FRD_B @ np.asarray(w_frd, float)


def rpy_rates_from_body_rates(rpy, w_B) -> np.ndarray:
    """Roll-pitch-yaw rates from the body angular velocity (inverse of body_rates_from_rpy_rates).

    Singular at pitch = +-90 deg, where a least-squares solution is returned.
    """
    # The map is linear in the rates: assemble it column by column from the forward function.
    E = np.column_stack([body_rates_from_rpy_rates(rpy, e) for e in np.eye(3)])
    return np.linalg.lstsq(E, np.asarray(w_B, float), rcond=1e-9)[0]


def vehicle_state_from_ned(p_ned, v_ned, q_wxyz, w_frd) -> np.ndarray:
    """QuadrotorPlant's 12-vector from LOCAL_POSITION_NED (x..vz) and ATTITUDE_QUATERNION (q, rates)."""
    rpy = rpy_world_from_ned_quaternion(q_wxyz)
    x = np.empty(12)
    x[0:3] = ned_to_world(p_ned)
    x[3:6] = rpy
    x[6:9] = ned_to_world(v_ned)
    x[9:12] = (
        rpy_rates_from_body_rates(rpy, body_rates_frd_to_flu(w_frd)) if np.all(np.isfinite(rpy)) else np.nan
    )
    return x


def gimbal_yaw_is_earth_frame(flags: int) -> bool:
    """Whether a GIMBAL_DEVICE_ATTITUDE_STATUS yaw is relative to north (else to the vehicle heading).

    The explicit YAW_IN_VEHICLE_FRAME / YAW_IN_EARTH_FRAME flags win; older gimbals only set
    YAW_LOCK (locked = earth frame, follow = vehicle frame).
    """
    if flags & _GIMBAL_YAW_IN_VEHICLE_FRAME:
        return False
    if flags & _GIMBAL_YAW_IN_EARTH_FRAME:
        return True
    return bool(flags & _GIMBAL_YAW_LOCK)


def gimbal_angles_from_device_quaternion(q_wxyz, flags: int, vehicle_yaw_ned: float) -> np.ndarray:
    """Our gimbal [yaw, pitch] (W) from GIMBAL_DEVICE_ATTITUDE_STATUS (q of the gimbal's FRD frame).

    The optical axis is the gimbal's forward (x) axis; its pitch is positive up, its yaw is measured
    in NED and converted to W. A vehicle-frame yaw is made absolute with ``vehicle_yaw_ned``.
    """
    R = rotation_from_quaternion(q_wxyz)
    forward = R[:, 0]  # in NED (or in the vehicle's yaw-aligned NED frame)
    if not np.all(np.isfinite(forward)):
        return np.full(2, np.nan)
    pitch = float(np.arctan2(-forward[2], np.hypot(forward[0], forward[1])))
    yaw_ned = float(np.arctan2(forward[1], forward[0]))
    if not gimbal_yaw_is_earth_frame(flags):
        yaw_ned += vehicle_yaw_ned
    return np.array([yaw_ned_to_world(yaw_ned), pitch])


def gimbal_device_quaternion(yaw_w: float, pitch: float) -> np.ndarray:
    """The earth-frame GIMBAL_DEVICE_ATTITUDE_STATUS q (gimbal FRD in NED, roll 0) of our [yaw, pitch]."""
    return ned_quaternion_from_euler(0.0, pitch, yaw_world_to_ned(yaw_w))
