"""GimbalAim: keep the centre of the subject's 2D skeleton at the image centre (paper Sec. IV-C).

A detection describes where the subject was in an image captured a latency ago, from where the
camera was then. So the skeleton centre's pixel is turned into a world ray with the camera pose at
capture time, a point is taken on that ray (at the localized subject's distance once known, else
a default distance), and the gimbal is pointed at that point from where the camera is now. This
needs no image-space feedback gain and does not oscillate with the detector's latency.
"""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from ttl_drake.localization.camera_pose_history import PoseHistory
from ttl_drake.localization.localizer import LOC_POSITION, LOC_SIZE, LOC_STATUS, LocalizationStatus
from ttl_drake.perception.messages import Skeleton2d
from ttl_drake.world.gimbal import look_angles


def skeleton_centre_pixel(skeleton: Skeleton2d) -> np.ndarray | None:
    """Mean of the observed joints (all joints with a value if none is observed now)."""
    uv = skeleton.uv[skeleton.observed] if np.any(skeleton.observed) else skeleton.uv
    uv = uv[np.all(np.isfinite(uv), axis=1)]
    return uv.mean(axis=0) if len(uv) else None


def pixel_ray_W(K: np.ndarray, R_WC: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Unit world direction of the ray through pixel uv."""
    d_C = np.linalg.solve(K, np.array([uv[0], uv[1], 1.0]))
    d_W = R_WC @ d_C
    return d_W / np.linalg.norm(d_W)


class GimbalAim(LeafSystem):
    """Points the gimbal so the detected skeleton's centre sits at the image centre.

    .. pydrake_system::

        name: GimbalAim
        input_ports:
        - joints_2d
        - camera_pose_history
        - localization
        output_ports:
        - attitude_command

    ``attitude_command`` is [yaw, pitch] in world. Until the first detection it holds
    ``initial_command``; with no person in view it holds the last command.
    """

    def __init__(self, K, period: float, initial_command, default_distance: float = 5.0, offset: float = 0.0):
        super().__init__()
        self._K = np.asarray(K, float)
        self._default_distance = default_distance
        self._joints = self.DeclareAbstractInputPort("joints_2d", AbstractValue.Make(Skeleton2d()))
        self._history = self.DeclareAbstractInputPort(
            "camera_pose_history", AbstractValue.Make(PoseHistory())
        )
        self._localization = self.DeclareVectorInputPort("localization", LOC_SIZE)
        self._command = self.DeclareDiscreteState(np.asarray(initial_command, float))
        self.DeclarePeriodicDiscreteUpdateEvent(period, offset, self._update)
        self.DeclareStateOutputPort("attitude_command", self._command)

    def _update(self, context, discrete_state):
        skeleton = self._joints.Eval(context)
        if not skeleton.person_found:
            return
        centre = skeleton_centre_pixel(skeleton)
        history = self._history.Eval(context)
        then = history.at(skeleton.time)
        now = history.at(history.rows[-1, 0]) if len(history.rows) else None
        if centre is None or then is None or now is None:
            return  # nothing usable: hold the last command
        ray = pixel_ray_W(self._K, then.rotation().matrix(), centre)
        loc = self._localization.Eval(context)
        distance = self._default_distance
        if loc[LOC_STATUS] == LocalizationStatus.LOCALIZED and np.all(np.isfinite(loc[LOC_POSITION])):
            distance = float(np.linalg.norm(loc[LOC_POSITION] - then.translation()))
        target = then.translation() + distance * ray
        discrete_state.set_value(self._command, look_angles(now.translation(), target))
