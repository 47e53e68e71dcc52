"""The simulated subject: a motion clip played along a root path, as ground-truth joints."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from ttl_drake import skeleton as sk
from ttl_drake.geometry import rotation_z
from ttl_drake.motion.bodies import load_body, repose
from ttl_drake.motion.clips import (
    MotionClip,
    in_place,
    load_clip,
    load_clip_file,
    retarget_height,
    root_speed,
    sample,
)
from ttl_drake.scenario import Native, Standing, SubjectSpec, Turning, WalkPath


class RootPath:
    """Where the clip's origin is and which way it faces at time t (a pure function of t)."""

    def __init__(self, path, clip: MotionClip):
        self._path = path
        if isinstance(path, WalkPath):
            points = np.array(path.waypoints, float)
            if path.closed:
                points = np.vstack([points, points[:1]])
            seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
            self._points, self._arc = points, np.concatenate([[0.0], np.cumsum(seg)])
            self._speed = path.speed if path.speed > 0 else max(root_speed(clip), 0.3)

    def position_and_heading(self, t: float) -> tuple[np.ndarray, float]:
        p = self._path
        if isinstance(p, Native | Standing):
            return np.array([*p.position, 0.0]), np.radians(p.heading_deg)
        if isinstance(p, Turning):
            return np.array([*p.position, 0.0]), np.radians(p.heading_deg + p.yaw_rate_deg * t)
        total = self._arc[-1]
        s = self._speed * max(t - p.start_s, 0.0)
        s = s % total if p.closed else min(s, total)
        # Facing the chord over +-0.4 m of path smooths the turn at each corner.
        ahead, behind = self._point_at(min(s + 0.4, total)), self._point_at(max(s - 0.4, 0.0))
        d = ahead - behind
        return np.array([*self._point_at(s), 0.0]), float(np.arctan2(d[1], d[0]))

    def _point_at(self, s: float) -> np.ndarray:
        return np.array([np.interp(s, self._arc, self._points[:, k]) for k in range(2)])


def make_subject_clip(subject: SubjectSpec) -> MotionClip:
    """The scenario's clip on the subject's body at its height, in place unless the path keeps its
    root motion."""
    # A name is a shipped clip; a path ending in .npz is any converted clip (the mocap corpus).
    clip = load_clip_file(Path(subject.clip)) if subject.clip.endswith(".npz") else load_clip(subject.clip)
    if subject.body:
        clip = repose(clip, load_body(subject.body))
    clip = retarget_height(clip, subject.height)
    return clip if isinstance(subject.path, Native) else in_place(clip)


class HumanMotion(LeafSystem):
    """Plays a motion clip along a root path; outputs the ground-truth joints in world.

    .. pydrake_system::

        name: HumanMotion
        output_ports:
        - joints_W
        - subject_position_W
        - skeleton_centre_W

    ``joints_W``: (14, 3) joints (skeleton.JOINT_NAMES) flattened; ``subject_position_W``: the
    pelvis centre (mid-hip), the point the localization estimates; ``skeleton_centre_W``: the mean
    of the joints (what the gimbal centres in the image).
    """

    def __init__(self, subject: SubjectSpec):
        super().__init__()
        self.clip = make_subject_clip(subject)
        self._speed = subject.speed
        self._loop = True
        self._root = RootPath(subject.path, self.clip)
        self._joints_port = self.DeclareVectorOutputPort(
            "joints_W",
            BasicVector(3 * sk.NUM_JOINTS),
            self._calc_joints,
            prerequisites_of_calc={self.time_ticket()},
        )
        self.DeclareVectorOutputPort(
            "subject_position_W",
            BasicVector(3),
            self._calc_position,
            prerequisites_of_calc={self.time_ticket()},
        )

        self.DeclareVectorOutputPort(
            "skeleton_centre_W", BasicVector(3), self._calc_centre, prerequisites_of_calc={self.time_ticket()}
        )

    def joints_at(self, t: float) -> np.ndarray:
        """(14, 3) joints in world at time t."""
        local = sample(self.clip, self._speed * t, loop=self._loop)
        origin, heading = self._root.position_and_heading(t)
        return local @ rotation_z(heading).T + origin

    def _calc_joints(self, context, output):
        output.SetFromVector(self.joints_at(context.get_time()).ravel())

    def _joints(self, context) -> np.ndarray:
        # The joints port caches its value for this time: derive the other outputs from it.
        return np.reshape(self._joints_port.Eval(context), (sk.NUM_JOINTS, 3))

    def _calc_position(self, context, output):
        output.SetFromVector(sk.mid_hip(self._joints(context)))

    def _calc_centre(self, context, output):
        output.SetFromVector(self._joints(context).mean(axis=0))
