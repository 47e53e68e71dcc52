"""The 3-axis stabilized gimbal that carries the camera, and aiming it.

Frames (one place for them):

* W: world, z up. B: the quadrotor body (QuadrotorPlant: x forward, z up).
* G: the gimbal pivot, at ``mount_offset`` in B. Its roll and pitch motors cancel the airframe's
  roll and pitch, so the camera's attitude depends only on the gimbal's own yaw and pitch,
  expressed in W (yaw about +z from +x, pitch positive looking up, -90 deg straight down).
* C: the camera, Drake's convention: +z out of the lens, +x right, +y down in the image.
"""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.systems.framework import BasicVector, LeafSystem

from ttl_drake.scenario import GimbalSpec

# QuadrotorPlant's state: position, roll-pitch-yaw, their rates.
STATE_SIZE = 12


def camera_rotation(yaw: float, pitch: float) -> RotationMatrix:
    """R_WC of a camera looking along heading ``yaw`` tilted by ``pitch`` (roll stabilized to 0)."""
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    forward = np.array([cp * cy, cp * sy, sp])
    right = np.array([sy, -cy, 0.0])
    down = np.cross(forward, right)
    return RotationMatrix(np.column_stack([right, down, forward]))


def look_angles(p_WG: np.ndarray, p_WT: np.ndarray) -> tuple[float, float]:
    """Yaw and pitch (rad) that point the optical axis from the pivot p_WG at the target p_WT."""
    d = np.asarray(p_WT, float) - np.asarray(p_WG, float)
    return float(np.arctan2(d[1], d[0])), float(np.arctan2(d[2], np.hypot(d[0], d[1])))


def body_pose(vehicle_state: np.ndarray) -> RigidTransform:
    """X_WB from QuadrotorPlant's state."""
    return RigidTransform(RollPitchYaw(vehicle_state[3:6]), vehicle_state[0:3])


def pivot_position(vehicle_state: np.ndarray, mount_offset: np.ndarray) -> np.ndarray:
    """p_WG: the pivot moves with the airframe (roll and pitch swing it), only its attitude is stabilized."""
    return body_pose(vehicle_state) @ np.asarray(mount_offset, float)


def camera_pose(
    vehicle_state: np.ndarray, gimbal_angles: np.ndarray, mount_offset: np.ndarray
) -> RigidTransform:
    """X_WC: the camera at the gimbal pivot with the gimbal's world-referenced yaw and pitch."""
    return RigidTransform(
        camera_rotation(gimbal_angles[0], gimbal_angles[1]), pivot_position(vehicle_state, mount_offset)
    )


def wrap_angle(a: float) -> float:
    """Wraps to [-pi, pi)."""
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def gimbal_step(angles: np.ndarray, command: np.ndarray, spec: GimbalSpec, dt: float) -> np.ndarray:
    """One update of the gimbal: first-order toward the command, slew-rate and angle limited.

    Yaw takes the short way round. A non-finite command leaves the gimbal where it is.
    """
    if not np.all(np.isfinite(command)):
        return np.array(angles, float)
    pitch_lo, pitch_hi = np.radians([spec.pitch_min_deg, spec.pitch_max_deg])
    target = np.array([command[0], np.clip(command[1], pitch_lo, pitch_hi)])
    error = target - angles
    error[0] = wrap_angle(error[0])
    # Exact discretization of the first-order lag, then the motors' rate limit.
    gain = 1.0 if spec.time_constant <= 0 else 1.0 - np.exp(-dt / spec.time_constant)
    max_step = np.radians(spec.max_rate_deg) * dt
    new = angles + np.clip(gain * error, -max_step, max_step)
    new[0] = wrap_angle(new[0])
    new[1] = np.clip(new[1], pitch_lo, pitch_hi)
    return new


class Gimbal(LeafSystem):
    """Stabilized yaw/pitch gimbal with a first-order, rate- and angle-limited response.

    .. pydrake_system::

        name: Gimbal
        input_ports:
        - attitude_command
        - vehicle_state
        output_ports:
        - gimbal_angles
        - X_WC

    ``attitude_command`` and ``gimbal_angles`` are [yaw, pitch] in W (rad). ``X_WC`` is the camera
    pose (RigidTransform) for the current vehicle state.
    """

    def __init__(self, spec: GimbalSpec, initial_angles=(0.0, 0.0)):
        super().__init__()
        self._spec = spec
        self._mount = np.array(spec.mount_offset, float)
        self._command = self.DeclareVectorInputPort("attitude_command", 2)
        self._vehicle_state = self.DeclareVectorInputPort("vehicle_state", STATE_SIZE)
        self._angles = self.DeclareDiscreteState(np.asarray(initial_angles, float))
        self.DeclarePeriodicDiscreteUpdateEvent(spec.period, 0.0, self._update)
        self.DeclareStateOutputPort("gimbal_angles", self._angles)
        self.DeclareAbstractOutputPort(
            "X_WC",
            lambda: AbstractValue.Make(RigidTransform()),
            self._calc_camera_pose,
            prerequisites_of_calc={self.xd_ticket(), self._vehicle_state.ticket()},
        )

    def _update(self, context, discrete_state):
        angles = context.get_discrete_state(self._angles).get_value()
        command = self._command.Eval(context)
        discrete_state.set_value(self._angles, gimbal_step(angles, command, self._spec, self._spec.period))

    def _calc_camera_pose(self, context, output):
        angles = context.get_discrete_state(self._angles).get_value()
        output.set_value(camera_pose(self._vehicle_state.Eval(context), angles, self._mount))


class GimbalAimAtPoint(LeafSystem):
    """Points the gimbal at a world point (ground-truth shortcut until GimbalAim uses the image).

    .. pydrake_system::

        name: GimbalAimAtPoint
        input_ports:
        - target_W
        - vehicle_state
        output_ports:
        - attitude_command
    """

    def __init__(self, mount_offset):
        super().__init__()
        self._mount = np.array(mount_offset, float)
        self._target = self.DeclareVectorInputPort("target_W", 3)
        self._vehicle_state = self.DeclareVectorInputPort("vehicle_state", STATE_SIZE)
        self.DeclareVectorOutputPort("attitude_command", BasicVector(2), self._calc)

    def _calc(self, context, output):
        state = self._vehicle_state.Eval(context)
        target = self._target.Eval(context)
        if not (np.all(np.isfinite(state)) and np.all(np.isfinite(target))):
            output.SetFromVector([np.nan, np.nan])  # the gimbal holds on a non-finite command
            return
        output.SetFromVector(look_angles(pivot_position(state, self._mount), target))
