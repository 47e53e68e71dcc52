"""An articulated mannequin posed from the 14 joints, so the camera sees the subject move.

Capsules and ellipsoids in skin, shirt and trouser colours, and a simple face (eyes, brows,
mouth, nose, hair at the back): BlazePose needs the face to tell left from right. Each segment has
its own render label (``SEGMENT_LABELS``) so tests can find it in the label image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import (
    FramePoseVector,
    GeometryFrame,
    GeometryInstance,
    MakePhongIllustrationProperties,
    SceneGraph,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import LeafSystem

from ttl_drake import skeleton as sk
from ttl_drake.scenario import SubjectSpec
from ttl_drake.world.lowpoly import capsule_mesh, ellipsoid_mesh
from ttl_drake.world.scene import perception_properties

MANNEQUIN_LABEL_BASE = 10
# Limb segments drawn as capsules between two joints: (segment, from joint, to joint).
LIMBS: tuple[tuple[str, str, str], ...] = (
    ("right_upper_arm", "right_shoulder", "right_elbow"),
    ("right_forearm", "right_elbow", "right_hand"),
    ("left_upper_arm", "left_shoulder", "left_elbow"),
    ("left_forearm", "left_elbow", "left_hand"),
    ("right_thigh", "right_hip", "right_knee"),
    ("right_shin", "right_knee", "right_foot"),
    ("left_thigh", "left_hip", "left_knee"),
    ("left_shin", "left_knee", "left_foot"),
)
SEGMENTS: tuple[str, ...] = (
    ("head", "neck", "torso", "pelvis")
    + tuple(name for name, _, _ in LIMBS)
    + ("right_hand", "left_hand", "right_foot", "left_foot")
)
SEGMENT_LABELS: dict[str, int] = {name: MANNEQUIN_LABEL_BASE + i for i, name in enumerate(SEGMENTS)}

# Body proportions for a 1.75 m person; everything scales with stature.
_REFERENCE_STATURE = 1.75
_HEAD_RADII = np.array([0.095, 0.08, 0.115])  # forward, left, up
_LIMB_RADII = {"upper_arm": 0.05, "forearm": 0.04, "thigh": 0.075, "shin": 0.055}


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    return v / n if n > 1e-9 else np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class BodyFrames:
    """Orthonormal frames of the torso and head, from the joints alone."""

    R_torso: RotationMatrix  # x forward, y to the subject's left, z up the spine
    R_head: RotationMatrix  # x where the face points, z up through the crown
    head_centre: np.ndarray


def body_frames(joints: np.ndarray, head_up_radius: float) -> BodyFrames:
    up = _unit(sk.mid_shoulder(joints) - sk.mid_hip(joints))
    left = sk.joint(joints, "left_shoulder") - sk.joint(joints, "right_shoulder")
    left = _unit(left - left.dot(up) * up)
    R_torso = RotationMatrix(np.column_stack([np.cross(left, up), left, up]))
    crown, nose = sk.joint(joints, "head"), sk.joint(joints, "nose")
    head_up = _unit(crown - sk.mid_shoulder(joints))
    face = nose - crown
    face = _unit(face - face.dot(head_up) * head_up)
    R_head = RotationMatrix(np.column_stack([face, np.cross(head_up, face), head_up]))
    return BodyFrames(R_torso, R_head, crown - head_up_radius * head_up)


class MannequinGeometry(LeafSystem):
    """Poses the mannequin's segments in SceneGraph from the subject's joints.

    .. pydrake_system::

        name: MannequinGeometry
        input_ports:
        - joints_W
        output_ports:
        - geometry_pose

    ``joints_W`` is the (14, 3) joint array (skeleton.JOINT_NAMES order) flattened row-major.
    Segment sizes come from ``reference_joints`` (any frame of the clip: bones are rigid).
    """

    def __init__(
        self, scene_graph: SceneGraph, subject: SubjectSpec, reference_joints: np.ndarray, stature: float
    ):
        super().__init__()
        self._s = stature / _REFERENCE_STATURE
        self._joints = self.DeclareVectorInputPort("joints_W", 3 * sk.NUM_JOINTS)
        self.source_id = scene_graph.RegisterSource("mannequin")
        self._frames = {
            name: scene_graph.RegisterFrame(self.source_id, GeometryFrame(f"mannequin_{name}"))
            for name in SEGMENTS
        }
        self._register(scene_graph, subject, np.asarray(reference_joints, float))
        self.DeclareAbstractOutputPort(
            "geometry_pose",
            lambda: AbstractValue.Make(FramePoseVector()),
            self._calc_geometry_pose,
            prerequisites_of_calc={self._joints.ticket()},
        )

    def _register(self, scene_graph: SceneGraph, subject: SubjectSpec, ref: np.ndarray) -> None:
        s = self._s
        skin, shirt, trousers = subject.skin_rgb, subject.shirt_rgb, subject.trousers_rgb
        dark, white, lips = [0.08, 0.06, 0.05], [0.95, 0.95, 0.95], [0.6, 0.25, 0.25]
        hair, shoes = [0.18, 0.12, 0.08], [0.12, 0.12, 0.12]

        def Ellipsoid(rx, ry, rz):
            # Small features (eyes, ears) need fewer facets than the skull.
            small = max(rx, ry, rz) < 0.03
            return ellipsoid_mesh(
                rx, ry, rz, "ellipsoid.obj", segments=8 if small else 16, rings=5 if small else 10
            )

        def Sphere(r):
            return Ellipsoid(r, r, r)

        def Capsule(r, length):
            return capsule_mesh(r, length, "capsule.obj")

        def add(segment, name, X, shape, rgb):
            frame = self._frames[segment]
            gid = scene_graph.RegisterGeometry(
                self.source_id, frame, GeometryInstance(X, shape, f"{segment}_{name}")
            )
            scene_graph.AssignRole(self.source_id, gid, perception_properties(rgb, SEGMENT_LABELS[segment]))
            scene_graph.AssignRole(self.source_id, gid, MakePhongIllustrationProperties([*rgb, 1.0]))

        hx, hy, hz = _HEAD_RADII * s
        # Head frame: origin at the head centre, x toward the face, z up.
        add("head", "skull", RigidTransform(), Ellipsoid(hx, hy, hz), skin)
        add(
            "head",
            "hair",
            RigidTransform([-0.02 * s, 0, 0.025 * s]),
            Ellipsoid(hx * 0.97, hy * 1.06, hz * 0.93),
            hair,
        )
        for side in (+1, -1):
            y = side * 0.033 * s
            add(
                "head",
                f"eye_white{side}",
                RigidTransform([hx * 0.86, y, 0.012 * s]),
                Sphere(0.013 * s),
                white,
            )
            add("head", f"eye{side}", RigidTransform([hx * 0.97, y, 0.012 * s]), Sphere(0.0075 * s), dark)
            add(
                "head",
                f"brow{side}",
                RigidTransform([hx * 0.9, y, 0.037 * s]),
                Ellipsoid(0.008 * s, 0.018 * s, 0.005 * s),
                hair,
            )
            add(
                "head",
                f"ear{side}",
                RigidTransform([0, side * hy, 0]),
                Ellipsoid(0.012 * s, 0.015 * s, 0.028 * s),
                skin,
            )
        add(
            "head",
            "nose",
            RigidTransform([hx * 1.0, 0, -0.012 * s]),
            Ellipsoid(0.018 * s, 0.012 * s, 0.02 * s),
            skin,
        )
        add(
            "head",
            "mouth",
            RigidTransform([hx * 0.88, 0, -0.05 * s]),
            Ellipsoid(0.01 * s, 0.025 * s, 0.008 * s),
            lips,
        )
        # Neck: a capsule along its frame's z, centred between shoulders and head.
        neck_len = np.linalg.norm(sk.joint(ref, "head") - sk.mid_shoulder(ref)) - 2 * hz
        add("neck", "neck", RigidTransform(), Capsule(0.045 * s, max(neck_len, 0.02 * s)), skin)
        shoulder_w = np.linalg.norm(sk.joint(ref, "left_shoulder") - sk.joint(ref, "right_shoulder"))
        hip_w = np.linalg.norm(sk.joint(ref, "left_hip") - sk.joint(ref, "right_hip"))
        spine = np.linalg.norm(sk.mid_shoulder(ref) - sk.mid_hip(ref))
        add(
            "torso",
            "chest",
            RigidTransform(),
            Ellipsoid(0.11 * s, 0.5 * shoulder_w + 0.02 * s, 0.52 * spine),
            shirt,
        )
        add(
            "pelvis", "hips", RigidTransform(), Ellipsoid(0.1 * s, 0.5 * hip_w + 0.07 * s, 0.13 * s), trousers
        )
        for name, a, b in LIMBS:
            kind = name.split("_", 1)[1]
            r = _LIMB_RADII[kind] * s
            length = np.linalg.norm(sk.joint(ref, a) - sk.joint(ref, b))
            rgb = skin if kind == "forearm" else shirt if kind == "upper_arm" else trousers
            add(name, "capsule", RigidTransform(), Capsule(r, max(length - r, 0.01)), rgb)
        for side in ("right", "left"):
            add(f"{side}_hand", "hand", RigidTransform(), Ellipsoid(0.045 * s, 0.025 * s, 0.06 * s), skin)
            add(f"{side}_foot", "shoe", RigidTransform(), Ellipsoid(0.13 * s, 0.05 * s, 0.045 * s), shoes)

    def segment_poses(self, joints: np.ndarray) -> dict[str, RigidTransform]:
        """X_W(segment) for every segment, from (14, 3) joints."""
        s = self._s
        frames = body_frames(joints, _HEAD_RADII[2] * s)
        mid_sh, mid_hp = sk.mid_shoulder(joints), sk.mid_hip(joints)
        up = frames.R_torso.matrix()[:, 2]
        forward = frames.R_torso.matrix()[:, 0]
        head_base = frames.head_centre - _HEAD_RADII[2] * s * frames.R_head.matrix()[:, 2]
        poses = {
            "head": RigidTransform(frames.R_head, frames.head_centre),
            "neck": RigidTransform(
                RotationMatrix.MakeFromOneVector(head_base - mid_sh, 2), 0.5 * (head_base + mid_sh)
            ),
            "torso": RigidTransform(frames.R_torso, 0.55 * mid_sh + 0.45 * mid_hp),
            "pelvis": RigidTransform(frames.R_torso, mid_hp + 0.04 * s * up),
        }
        for name, a, b in LIMBS:
            pa, pb = sk.joint(joints, a), sk.joint(joints, b)
            poses[name] = RigidTransform(RotationMatrix.MakeFromOneVector(pb - pa, 2), 0.5 * (pa + pb))
        for side in ("right", "left"):
            elbow, wrist = sk.joint(joints, f"{side}_elbow"), sk.joint(joints, f"{side}_hand")
            along = _unit(wrist - elbow)
            poses[f"{side}_hand"] = RigidTransform(
                RotationMatrix.MakeFromOneVector(along, 2), wrist + 0.06 * s * along
            )
            # Shoes point the way the body faces, flat on the ground plane of the body.
            ankle = sk.joint(joints, f"{side}_foot")
            fwd = _unit(forward - forward.dot([0, 0, 1]) * np.array([0, 0, 1.0]))
            R_foot = RotationMatrix(np.column_stack([fwd, np.cross([0, 0, 1.0], fwd), [0, 0, 1.0]]))
            poses[f"{side}_foot"] = RigidTransform(
                R_foot, ankle + 0.06 * s * fwd - np.array([0, 0, 0.035 * s])
            )
        return poses

    def _calc_geometry_pose(self, context, output):
        joints = np.reshape(self._joints.Eval(context), (sk.NUM_JOINTS, 3))
        poses = FramePoseVector()
        for name, X in self.segment_poses(joints).items():
            poses.set_value(self._frames[name], X)
        output.set_value(poses)
