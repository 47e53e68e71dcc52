"""What the navigation system says the camera's pose was, at any recent time.

Detections arrive a few hundred milliseconds after their image was captured (compute latency), and
the camera keeps moving meanwhile; localization must pair each detection with the camera pose at
its capture time, not the current one. This system samples the navigation estimate of the camera
pose (vehicle nav state + gimbal angles, with the scenario's navigation noise) at the navigation
rate and keeps a short history that consumers query by time.
"""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import LeafSystem

from ttl_drake.world.gimbal import STATE_SIZE, camera_pose


def interpolate_poses(track_t, positions, rotations, query_t) -> list[RigidTransform | None]:
    """Poses of a track (times, positions (N, 3), RotationMatrix list) at ``query_t``: position
    linear, rotation by slerp; None outside the track."""
    from pydrake.trajectories import PiecewisePolynomial, PiecewiseQuaternionSlerp

    track_t = np.asarray(track_t, float)
    if len(track_t) == 1:
        return [
            RigidTransform(rotations[0], positions[0]) if abs(t - track_t[0]) < 1e-9 else None
            for t in query_t
        ]
    position = PiecewisePolynomial.FirstOrderHold(track_t, np.asarray(positions, float).T)
    rotation = PiecewiseQuaternionSlerp(list(track_t), [R.ToQuaternion() for R in rotations])
    return [
        RigidTransform(rotation.orientation(t), position.value(t).ravel())
        if track_t[0] - 1e-9 <= t <= track_t[-1] + 1e-9
        else None
        for t in query_t
    ]


class PoseHistory:
    """Timestamped camera poses (rows: t, R_WC row-major (9), p_WC (3)); newest last."""

    def __init__(self, rows: np.ndarray | None = None):
        self.rows = np.zeros((0, 13)) if rows is None else rows

    def appended(self, t: float, R_WC: np.ndarray, p_WC: np.ndarray, horizon: float) -> PoseHistory:
        row = np.concatenate([[t], np.ravel(R_WC), p_WC])
        rows = np.vstack([self.rows, row])
        return PoseHistory(rows[rows[:, 0] >= t - horizon])

    def at(self, t: float) -> RigidTransform | None:
        """The pose at time t: linear in position, nearest sample in rotation (samples are ~20 ms
        apart); None if t is outside the history or any sample is not finite."""
        rows = self.rows
        if len(rows) == 0 or not rows[0, 0] - 1e-9 <= t <= rows[-1, 0] + 1e-9:
            return None
        i = int(np.clip(np.searchsorted(rows[:, 0], t), 1, len(rows) - 1)) if len(rows) > 1 else 0
        a, b = rows[max(i - 1, 0)], rows[i]
        w = 0.0 if b[0] <= a[0] else (t - a[0]) / (b[0] - a[0])
        # At a sample's own time only that sample counts (a NaN neighbour must not spoil it).
        p = a[10:13] if w <= 0.0 else b[10:13] if w >= 1.0 else (1 - w) * a[10:13] + w * b[10:13]
        R = (a if w < 0.5 else b)[1:10].reshape(3, 3)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(R))):
            return None
        return RigidTransform(RotationMatrix(R), p)


class CameraPoseHistory(LeafSystem):
    """Samples the navigation estimate of the camera pose and keeps ``horizon`` seconds of it.

    .. pydrake_system::

        name: CameraPoseHistory
        input_ports:
        - vehicle_state
        - gimbal_angles
        output_ports:
        - camera_pose_history

    ``noise_std`` [m] is white noise on the navigation position (the paper's Fig. 3 varies it from
    0 to 0.12 m). A non-finite vehicle state is stored as such, and queries over it return None:
    consumers reject it rather than propagate NaN.
    """

    def __init__(
        self, mount_offset, period: float = 0.02, horizon: float = 3.0, noise_std: float = 0.0, seed: int = 0
    ):
        super().__init__()
        self._mount = np.asarray(mount_offset, float)
        self._horizon = horizon
        self._noise_std = noise_std
        self._rng = np.random.default_rng(seed)
        self._vehicle_state = self.DeclareVectorInputPort("vehicle_state", STATE_SIZE)
        self._gimbal = self.DeclareVectorInputPort("gimbal_angles", 2)
        self._history = self.DeclareAbstractState(AbstractValue.Make(PoseHistory()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._update)
        self.DeclareStateOutputPort("camera_pose_history", self._history)

    def _update(self, context, state):
        x = np.array(self._vehicle_state.Eval(context))
        if self._noise_std > 0:
            x[0:3] += self._rng.normal(0.0, self._noise_std, 3)
        gimbal = self._gimbal.Eval(context)
        if np.all(np.isfinite(x)) and np.all(np.isfinite(gimbal)):
            X_WC = camera_pose(x, gimbal, self._mount)
            R, p = X_WC.rotation().matrix(), X_WC.translation()
        else:
            R, p = np.full((3, 3), np.nan), np.full(3, np.nan)
        history = context.get_abstract_state(self._history).get_value()
        state.get_mutable_abstract_state(self._history).set_value(
            history.appended(context.get_time(), R, p, self._horizon)
        )
