"""Motion-capture files (BVH, ASF/AMC) to joint positions on the 14-joint skeleton, plain numpy.

Two readers, each with its own forward kinematics, and one mapping to ``skeleton.JOINT_NAMES``:

* **BVH** (Biovision Hierarchy): ``parse_bvh`` reads the HIERARCHY (joints, OFFSETs, CHANNELS,
  End Sites) and the MOTION block; ``bvh_world`` poses it. A joint's local transform is its
  OFFSET (or, if it has position channels, those values: Blender-style files write them for
  every joint, equal to the offset at rest) followed by its rotation channels composed in the
  order listed (``Zrotation Xrotation Yrotation`` is R = Rz Rx Ry, rotations about the joint's
  own, moving axes).
* **ASF/AMC** (Acclaim, the CMU database's native format): ``parse_asf`` / ``parse_amc``;
  ``asf_world`` poses it as the ASF specification does: for a bone with axis rotation C (the
  ``axis`` angles, in its ``XYZ`` order) and the frame's dof rotation M, its world rotation is
  R = R_parent C M C^-1 and its end is its start plus R * direction * length.
  CMU lengths are in units of 0.45 in (``:units length 0.45``), so a value is
  value * 0.0254 / 0.45 metres.

Our joints, from the source's (``JointMap``): shoulder / elbow / wrist / hip / knee / ankle are
points of the source skeleton; the **crown** is the head's end site (the top of the head) where
the skeleton has one, else a point of the head bone scaled from the head's size (``crown_from``);
the **nose** has no marker in any of these files: it is the rest pose's point a fixed share of
the stature in front of the head's middle, carried by the head bone's rotation (``NOSE_FORWARD``,
``NOSE_BELOW_CROWN``, the DeepMimic clips' head sphere scaled to the stature).

The output frame is ours (``ttl_drake.motion.clips``): metres, Z up, ground at z = 0 (the lowest
sole over the clip, ``SOLE_BELOW_ANKLE`` share of the stature below the lowest ankle), facing +x
with the pelvis at x = y = 0 in the first frame, resampled to ``TARGET_FPS`` by linear
interpolation of the joint positions (the sources are 120 fps, so chords are negligible).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ttl_drake import skeleton
from ttl_drake.geometry import rotation_z
from ttl_drake.motion.bodies import tree_lengths, upright_stature

TARGET_FPS = 30.0
# The DeepMimic clips' head (importer: sphere radius 0.1025 m, centre 0.175 m above the neck
# joint, crown on top, nose at the front at centre height), as shares of their 1.62 m stature.
NOSE_BELOW_CROWN = 0.1025 / 1.62
NOSE_FORWARD = 0.1025 / 1.62
# Ankle joint to sole, as a share of stature (anthropometric, one definition for all).
SOLE_BELOW_ANKLE = skeleton.ANKLE_HEIGHT_FRACTION
# CMU ASF: ":units length 0.45" means a length value is in units of 0.45 inch.
INCH = 0.0254


class MocapFormatError(ValueError):
    """A motion-capture file that cannot be read; the message names the file and the problem."""


@dataclass
class Hierarchy:
    """A posable tree of named joints. Index 0 is the root; parents come before children.

    Attributes:
        names: joint names (End Sites are named ``<parent>_end``).
        parents: parent index per joint (-1 for the root).
        offsets: (J, 3) rest translation from the parent (source units).
        channels: per joint, the channel names in file order (empty for End Sites).
    """

    names: list[str] = field(default_factory=list)
    parents: list[int] = field(default_factory=list)
    offsets: list[np.ndarray] = field(default_factory=list)
    channels: list[list[str]] = field(default_factory=list)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no joint {name!r}; joints: {', '.join(self.names)}") from None


def _axis_rotation(axis: str, angle: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations by ``angle`` (rad, any shape) about the x, y or z axis."""
    c, s = np.cos(angle), np.sin(angle)
    o, z = np.ones_like(angle), np.zeros_like(angle)
    rows = {
        "x": ((o, z, z), (z, c, -s), (z, s, c)),
        "y": ((c, z, s), (z, o, z), (-s, z, c)),
        "z": ((c, -s, z), (s, c, z), (z, z, o)),
    }[axis.lower()]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def euler_rotation(axes: str, angles_deg: np.ndarray) -> np.ndarray:
    """(..., 3, 3) R = R_a1(angle1) R_a2(angle2) ... for ``axes`` like "zxy" (moving axes, the
    BVH and ASF convention), angles in degrees with the axes along the last dimension."""
    angles = np.radians(np.asarray(angles_deg, float))
    R = np.broadcast_to(np.eye(3), angles.shape[:-1] + (3, 3)).copy()
    for k, axis in enumerate(axes):
        R = R @ _axis_rotation(axis, angles[..., k])
    return R


# ---------------------------------------------------------------------------------------------
# BVH


def parse_bvh(text: str, source: str = "<bvh>") -> tuple[Hierarchy, np.ndarray, float]:
    """Reads a BVH file's text. Returns (hierarchy, motion (F, C) channel values, frame time s).

    Raises:
        MocapFormatError: naming ``source`` and what is wrong (no HIERARCHY, a channel count that
        does not match, a short motion line, ...).
    """
    tokens = text.split()
    pos = 0
    h = Hierarchy()

    def take() -> str:
        nonlocal pos
        if pos >= len(tokens):
            raise MocapFormatError(f"{source}: file ends inside the HIERARCHY")
        pos += 1
        return tokens[pos - 1]

    def expect(word: str) -> None:
        got = take()
        if got != word:
            raise MocapFormatError(f"{source}: expected {word!r} at token {pos}, got {got!r}")

    def floats(n: int) -> np.ndarray:
        try:
            return np.array([float(take()) for _ in range(n)])
        except ValueError:
            raise MocapFormatError(f"{source}: a number was expected near token {pos}") from None

    expect("HIERARCHY")
    stack: list[int] = []
    while True:
        word = take()
        if word in ("ROOT", "JOINT"):
            if word == "ROOT" and h.names:
                raise MocapFormatError(f"{source}: more than one ROOT")
            name = take()
            expect("{")
            expect("OFFSET")
            h.names.append(name)
            h.parents.append(stack[-1] if stack else -1)
            h.offsets.append(floats(3))
            expect("CHANNELS")
            n = int(take())
            h.channels.append([take() for _ in range(n)])
            stack.append(len(h.names) - 1)
        elif word == "End":
            expect("Site")
            expect("{")
            expect("OFFSET")
            parent = stack[-1]
            h.names.append(f"{h.names[parent]}_end")
            h.parents.append(parent)
            h.offsets.append(floats(3))
            h.channels.append([])
            expect("}")
        elif word == "}":
            stack.pop()
            if not stack:
                break
        else:
            raise MocapFormatError(f"{source}: unexpected {word!r} in the HIERARCHY")
    expect("MOTION")
    expect("Frames:")
    num_frames = int(take())
    expect("Frame")
    expect("Time:")
    frame_time = float(take())
    num_channels = sum(len(c) for c in h.channels)
    values = tokens[pos : pos + num_frames * num_channels]
    if len(values) < num_frames * num_channels:
        have = len(values) // max(num_channels, 1)
        raise MocapFormatError(
            f"{source}: MOTION says {num_frames} frames of {num_channels} channels but holds {have}"
        )
    motion = np.array(values, dtype=float).reshape(num_frames, num_channels)
    if not (frame_time > 0 and np.all(np.isfinite(motion))):
        raise MocapFormatError(f"{source}: bad frame time {frame_time} or non-finite channel values")
    return h, motion, frame_time


def bvh_world(h: Hierarchy, motion: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World positions (F, J, 3) and rotations (F, J, 3, 3) of every joint (source units and
    axes) for the motion's frames; with ``motion`` of shape (F, C)."""
    F = motion.shape[0]
    J = len(h.names)
    p = np.zeros((F, J, 3))
    R = np.zeros((F, J, 3, 3))
    col = 0
    for j in range(J):
        chans = h.channels[j]
        values = motion[:, col : col + len(chans)]
        col += len(chans)
        t = np.broadcast_to(h.offsets[j], (F, 3)).copy()
        rot_axes, rot_idx = "", []
        for k, c in enumerate(chans):
            if c.endswith("position"):
                # The root's position is relative to its OFFSET (zero in most files); another
                # joint's position channels replace its offset (they equal it at rest).
                base = h.offsets[j]["XYZ".index(c[0])] if j == 0 else 0.0
                t[:, "XYZ".index(c[0])] = base + values[:, k]
            elif c.endswith("rotation"):
                rot_axes += c[0].lower()
                rot_idx.append(k)
            else:
                raise MocapFormatError(f"joint {h.names[j]!r}: unknown channel {c!r}")
        local = euler_rotation(rot_axes, values[:, rot_idx]) if rot_axes else np.eye(3)
        parent = h.parents[j]
        if parent < 0:
            p[:, j], R[:, j] = t, local
        else:
            p[:, j] = p[:, parent] + np.einsum("fij,fj->fi", R[:, parent], t)
            R[:, j] = R[:, parent] @ local
    return p, R


def bvh_rest(h: Hierarchy) -> np.ndarray:
    """(J, 3) joint positions of the rest pose (every offset, no rotation), root at the origin."""
    p = np.zeros((len(h.names), 3))
    for j, parent in enumerate(h.parents):
        if parent >= 0:
            p[j] = p[parent] + h.offsets[j]
    return p


# ---------------------------------------------------------------------------------------------
# ASF / AMC


@dataclass
class AsfBone:
    name: str
    direction: np.ndarray  # unit vector, world axes of the rest pose
    length: float  # source units
    axis_deg: np.ndarray  # (3,) axis angles
    axis_order: str  # e.g. "xyz"
    dof: list[str]  # e.g. ["rx", "ry", "rz"]
    parent: str = ""


@dataclass
class AsfSkeleton:
    bones: dict[str, AsfBone]  # in hierarchy order, parents first; "root" first
    length_unit_m: float  # metres per length unit
    root_order: list[str]  # AMC root channel order, e.g. ["TX", "TY", "TZ", "RX", "RY", "RZ"]
    root_axis: str  # root rotation axis order


def parse_asf(text: str, source: str = "<asf>") -> AsfSkeleton:
    """Reads an ASF skeleton. Raises MocapFormatError naming ``source`` and the problem."""
    sections = re.split(r"^:", text, flags=re.M)
    found = {s.split(None, 1)[0]: s for s in sections if s.strip()}
    for need in ("units", "root", "bonedata", "hierarchy"):
        if need not in found:
            raise MocapFormatError(f"{source}: no :{need} section")
    length_unit = 1.0
    for line in found["units"].splitlines()[1:]:
        parts = line.split()
        if len(parts) == 2 and parts[0] == "length":
            length_unit = float(parts[1])
    angle_line = re.search(r"^\s*angle\s+(\w+)", found["units"], flags=re.M)
    if angle_line and angle_line.group(1) != "deg":
        raise MocapFormatError(f"{source}: angles in {angle_line.group(1)!r}; only 'deg' is supported")
    root_order, root_axis = ["TX", "TY", "TZ", "RX", "RY", "RZ"], "xyz"
    for line in found["root"].splitlines()[1:]:
        parts = line.split()
        if parts and parts[0] == "order":
            root_order = [p.upper() for p in parts[1:]]
        elif parts and parts[0] == "axis":
            root_axis = parts[1].lower()
    bones = {"root": AsfBone("root", np.zeros(3), 0.0, np.zeros(3), "xyz", [])}
    for block in re.findall(r"begin(.*?)end", found["bonedata"], flags=re.S):
        fields: dict[str, list[str]] = {}
        for line in block.strip().splitlines():
            parts = line.split()
            if parts and parts[0] in ("name", "direction", "length", "axis", "dof"):
                fields[parts[0]] = parts[1:]
        try:
            name = fields["name"][0]
            direction = np.array([float(v) for v in fields["direction"][:3]])
            bones[name] = AsfBone(
                name=name,
                direction=direction / max(np.linalg.norm(direction), 1e-12),
                length=float(fields["length"][0]),
                axis_deg=np.array([float(v) for v in fields["axis"][:3]]),
                axis_order=fields["axis"][3].lower(),
                dof=[d.lower() for d in fields.get("dof", [])],
            )
        except (KeyError, IndexError, ValueError) as e:
            raise MocapFormatError(f"{source}: bone block {block.split()[:4]} is incomplete: {e}") from None
    order = ["root"]
    for line in found["hierarchy"].splitlines()[1:]:
        parts = line.split()
        if not parts or parts[0] in ("begin", "end"):
            continue
        parent = parts[0]
        for child in parts[1:]:
            if child not in bones or parent not in bones:
                raise MocapFormatError(f"{source}: hierarchy names an unknown bone ({parent} {child})")
            bones[child].parent = parent
            order.append(child)
    missing = set(bones) - set(order)
    if missing:
        raise MocapFormatError(f"{source}: bones not in the hierarchy: {sorted(missing)}")
    return AsfSkeleton({n: bones[n] for n in order}, INCH / length_unit, root_order, root_axis)


def parse_amc(text: str, asf: AsfSkeleton, source: str = "<amc>") -> dict[str, np.ndarray]:
    """Reads an AMC motion for ``asf``: {bone: (F, number of its dofs)}, "root": (F, 6)."""
    frames: list[dict[str, list[float]]] = []
    for line in text.splitlines():
        line = line.strip()
        if not line or line[0] in "#:":
            continue
        parts = line.split()
        if len(parts) == 1 and parts[0].isdigit():
            frames.append({})
            continue
        if not frames:
            raise MocapFormatError(f"{source}: data before the first frame number: {line[:40]!r}")
        try:
            frames[-1][parts[0]] = [float(v) for v in parts[1:]]
        except ValueError:
            raise MocapFormatError(f"{source}: frame {len(frames)}: bad numbers in {line[:60]!r}") from None
    if not frames:
        raise MocapFormatError(f"{source}: no frames")
    out = {}
    for name, bone in asf.bones.items():
        n = 6 if name == "root" else len(bone.dof)
        if n == 0:
            continue
        rows = [f.get(name) for f in frames]
        if any(r is None or len(r) != n for r in rows):
            bad = next(i for i, r in enumerate(rows) if r is None or len(r) != n)
            raise MocapFormatError(f"{source}: frame {bad + 1}: bone {name!r} needs {n} values")
        out[name] = np.array(rows)
    return out


def asf_world(asf: AsfSkeleton, motion: dict[str, np.ndarray] | None, num_frames: int = 1):
    """Start and end positions (F, B, 3) and world rotations (F, B, 3, 3) of every bone, in
    source units and axes (``motion`` None: the rest pose)."""
    names = list(asf.bones)
    F = num_frames if motion is None else len(motion["root"])
    start = np.zeros((F, len(names), 3))
    end = np.zeros((F, len(names), 3))
    R = np.zeros((F, len(names), 3, 3))
    for b, name in enumerate(names):
        bone = asf.bones[name]
        if name == "root":
            if motion is None:
                R[:, b] = np.eye(3)
            else:
                root = motion["root"]
                if asf.root_order != ["TX", "TY", "TZ", "RX", "RY", "RZ"] or asf.root_axis != "xyz":
                    raise MocapFormatError(f"root order {asf.root_order} axis {asf.root_axis}: only CMU's")
                end[:, b] = root[:, :3]
                # "axis XYZ" with values (rx, ry, rz): R = Rz Ry Rx, as the dof rotations below.
                R[:, b] = euler_rotation("zyx", root[:, 5:2:-1])
            start[:, b] = end[:, b]
            continue
        C = euler_rotation(bone.axis_order[::-1], bone.axis_deg[::-1])
        angles = np.zeros((F, 3))
        if motion is not None and bone.dof:
            for k, d in enumerate(bone.dof):
                angles[:, "xyz".index(d[1])] = motion[name][:, k]
        # "axis ... XYZ" and dof rx ry rz mean R = Rz Ry Rx (x applied first, fixed axes).
        M = euler_rotation("zyx", angles[:, ::-1])
        p = names.index(bone.parent)
        R[:, b] = R[:, p] @ C @ M @ C.T
        start[:, b] = end[:, p]
        end[:, b] = start[:, b] + bone.length * np.einsum("fij,j->fi", R[:, b], bone.direction)
    return start, end, R


# ---------------------------------------------------------------------------------------------
# Mapping to the 14 joints


@dataclass(frozen=True)
class JointMap:
    """Where our joints are in a source skeleton.

    ``points`` maps our joint names (all but "nose", and "head" unless ``crown`` is given) to a
    source point name. ``head_bone`` is the source joint whose rotation carries the head (its
    rest-pose axes define "up" and "forward"). ``crown`` is the source point at the top of the
    head; if None, the crown is ``head_bone``'s point plus ``crown_above_head_bone`` times the
    stature along the head's up axis.
    """

    points: dict[str, str]
    head_bone: str
    crown: str | None
    up_axis: int  # source axis pointing up in the rest pose (1 = y)
    crown_above_head_bone: float = 0.0

    @property
    def source_points(self) -> set[str]:
        """Every source point or joint this map reads."""
        return set(self.points.values()) | {self.head_bone} | ({self.crown} if self.crown else set())


# The CMU ASF skeleton: a bone's point is its end.
CMU_ASF_MAP = JointMap(
    points={
        "right_shoulder": "rclavicle",
        "right_elbow": "rhumerus",
        "right_hand": "rradius",
        "left_shoulder": "lclavicle",
        "left_elbow": "lhumerus",
        "left_hand": "lradius",
        "right_hip": "rhipjoint",
        "right_knee": "rfemur",
        "right_foot": "rtibia",
        "left_hip": "lhipjoint",
        "left_knee": "lfemur",
        "left_foot": "ltibia",
    },
    head_bone="head",
    crown="head",
    up_axis=1,
)
# CMU converted to BVH (the cgspeed / una-dinosauria layout); a joint's point is its origin.
CMU_BVH_MAP = JointMap(
    points={
        "right_shoulder": "RightArm",
        "right_elbow": "RightForeArm",
        "right_hand": "RightHand",
        "left_shoulder": "LeftArm",
        "left_elbow": "LeftForeArm",
        "left_hand": "LeftHand",
        "right_hip": "RightUpLeg",
        "right_knee": "RightLeg",
        "right_foot": "RightFoot",
        "left_hip": "LeftUpLeg",
        "left_knee": "LeftLeg",
        "left_foot": "LeftFoot",
    },
    head_bone="Head",
    crown="Head_end",
    up_axis=1,
)
# The Auto-Conditioned RNN BVH (CMU data on a Poser-style skeleton, cm): no crown end site; the
# head joint sits at the base of the skull, the crown ~ 0.12 of the stature above it.
ACRNN_BVH_MAP = JointMap(
    points={
        "right_shoulder": "rShldr",
        "right_elbow": "rForeArm",
        "right_hand": "rHand",
        "left_shoulder": "lShldr",
        "left_elbow": "lForeArm",
        "left_hand": "lHand",
        "right_hip": "rThigh",
        "right_knee": "rShin",
        "right_foot": "rFoot",
        "left_hip": "lThigh",
        "left_knee": "lShin",
        "left_foot": "lFoot",
    },
    head_bone="head",
    crown=None,
    up_axis=1,
    crown_above_head_bone=0.12,
)


def _to_z_up(p: np.ndarray, up_axis: int) -> np.ndarray:
    """Source axes (Y up, right-handed) to ours (Z up): (x, y, z) -> (x, -z, y), a rotation."""
    if up_axis != 1:
        raise MocapFormatError(f"only Y-up sources are supported (up axis {up_axis})")
    return np.stack([p[..., 0], -p[..., 2], p[..., 1]], axis=-1)


def _turned_to_face_x(points: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``points`` turned about z so that the pose ``reference`` (14, 3) faces +x: its facing is
    (left_hip - right_hip) x z, perpendicular to the hip line."""
    lr = skeleton.joint(reference, "left_hip") - skeleton.joint(reference, "right_hip")
    return points @ rotation_z(-np.arctan2(-lr[0], lr[1])).T


def joints14(
    points: dict[str, np.ndarray],
    head_rotation: np.ndarray,
    rest_points: dict[str, np.ndarray],
    rest_head_rotation: np.ndarray,
    jmap: JointMap,
) -> tuple[np.ndarray, np.ndarray]:
    """(F, 14, 3) and (14, 3) rest joints in Z-up source units, from source points.

    ``points`` / ``rest_points``: source point name -> (F, 3) / (3,) positions (source axes);
    ``head_rotation`` (F, 3, 3) / ``rest_head_rotation`` (3, 3): world rotation of the head bone.
    The nose and (if needed) the crown are fixed points of the head bone, placed in the rest pose.
    """
    J = skeleton.JOINT_INDEX
    F = head_rotation.shape[0]
    out = np.zeros((F, 14, 3))
    rest = np.zeros((14, 3))
    for ours, theirs in jmap.points.items():
        out[:, J[ours]] = points[theirs]
        rest[J[ours]] = rest_points[theirs]
    # Rest-pose geometry (source axes, Y up): up = +y, forward = left x up.
    up = np.zeros(3)
    up[jmap.up_axis] = 1.0
    left = rest[J["left_hip"]] - rest[J["right_hip"]]
    forward = np.cross(left, up)
    forward /= np.linalg.norm(forward)
    feet = min(rest[J["left_foot"], jmap.up_axis], rest[J["right_foot"], jmap.up_axis])
    if jmap.crown is not None:
        crown_rest = rest_points[jmap.crown]
        stature = (crown_rest[jmap.up_axis] - feet) / (1 - SOLE_BELOW_ANKLE)
    else:
        base = rest_points[jmap.head_bone]
        # Solve crown height h: h - feet + sole = stature, h = base + c * stature.
        stature = (base[jmap.up_axis] - feet) / (1 - SOLE_BELOW_ANKLE - jmap.crown_above_head_bone)
        crown_rest = base + jmap.crown_above_head_bone * stature * up
    nose_rest = crown_rest + stature * (NOSE_FORWARD * forward - NOSE_BELOW_CROWN * up)
    head_origin_rest = rest_points[jmap.head_bone]
    head_origin = points[jmap.head_bone]
    # A fixed point q of the head bone: p(t) = o(t) + R(t) R_rest^T (q - o_rest).
    for name, q in (("head", crown_rest), ("nose", nose_rest)):
        local = rest_head_rotation.T @ (q - head_origin_rest)
        out[:, J[name]] = head_origin + np.einsum("fij,j->fi", head_rotation, local)
        rest[J[name]] = q
    if jmap.crown is not None:
        out[:, J["head"]] = points[jmap.crown]
    return _to_z_up(out, jmap.up_axis), _to_z_up(rest, jmap.up_axis)


def to_clip_frame(
    positions: np.ndarray, rest: np.ndarray, fps: float, unit_m: float
) -> tuple[np.ndarray, np.ndarray, float]:
    """Source-unit Z-up joints -> ours: metres, soles on z = 0, facing +x with the pelvis at the
    origin in frame 0, resampled to TARGET_FPS. Returns (positions (F', 14, 3), rest (14, 3),
    stature m)."""
    positions = positions * unit_m
    rest = rest * unit_m
    J = skeleton.JOINT_INDEX
    feet = [J["left_foot"], J["right_foot"]]
    # Stature standing straight (the source's rest pose may spread the legs, as CMU's does).
    stature = upright_stature(tree_lengths(rest))
    sole = SOLE_BELOW_ANKLE * stature
    # Ground: the lowest ankle over the clip, one sole below it.
    positions = positions - np.array([0.0, 0.0, positions[:, feet, 2].min() - sole])
    rest = rest - np.array([0.0, 0.0, rest[feet, 2].min() - sole])
    positions = _turned_to_face_x(positions, positions[0])
    rest = _turned_to_face_x(rest, rest)
    pelvis0 = skeleton.mid_hip(positions[0])
    positions[..., :2] -= pelvis0[:2]
    rest[..., :2] -= skeleton.mid_hip(rest)[:2]
    return resample(positions, fps, TARGET_FPS), rest, stature


def resample(positions: np.ndarray, fps: float, target_fps: float) -> np.ndarray:
    """Linear resampling of (F, ...) frames from ``fps`` to ``target_fps``, first frame kept."""
    duration = (len(positions) - 1) / fps
    n = int(math.floor(duration * target_fps + 1e-9)) + 1
    s = np.arange(n) * fps / target_fps
    i = np.minimum(np.floor(s).astype(int), len(positions) - 2)
    a = (s - i).reshape((-1,) + (1,) * (positions.ndim - 1))
    return (1 - a) * positions[i] + a * positions[i + 1]


@dataclass(frozen=True)
class ImportedClip:
    positions: np.ndarray  # (F, 14, 3) m, our frame, TARGET_FPS
    rest: np.ndarray  # (14, 3)
    stature: float  # m
    fps: float
    source_fps: float


def import_bvh(path: Path, jmap: JointMap, unit_m: float, fps: float | None = None) -> ImportedClip:
    """A BVH file as a clip on our skeleton (``unit_m``: metres per file unit; ``fps``: the true
    frame rate where the file's Frame Time is known to be wrong)."""
    path = Path(path)
    h, motion, frame_time = parse_bvh(path.read_text(), str(path))
    if fps is not None:
        frame_time = 1.0 / fps
    p, R = bvh_world(h, motion)
    rest_p = bvh_rest(h)
    names = jmap.source_points
    pts = {n: p[:, h.index(n)] for n in names}
    rest_pts = {n: rest_p[h.index(n)] for n in names}
    pos, rest = joints14(pts, R[:, h.index(jmap.head_bone)], rest_pts, np.eye(3), jmap)
    pos, rest, stature = to_clip_frame(pos, rest, 1.0 / frame_time, unit_m)
    return ImportedClip(pos, rest, stature, TARGET_FPS, 1.0 / frame_time)


def import_asf_amc(asf_path: Path, amc_path: Path, source_fps: float = 120.0) -> ImportedClip:
    """An ASF skeleton + AMC motion (CMU: 120 fps) as a clip on our skeleton."""
    asf = parse_asf(Path(asf_path).read_text(), str(asf_path))
    motion = parse_amc(Path(amc_path).read_text(), asf, str(amc_path))
    names = list(asf.bones)
    _, end, R = asf_world(asf, motion)
    _, rest_end, rest_R = asf_world(asf, None)
    jmap = CMU_ASF_MAP
    used = jmap.source_points
    pts = {n: end[:, names.index(n)] for n in used}
    rest_pts = {n: rest_end[0, names.index(n)] for n in used}
    head = names.index(jmap.head_bone)
    pos, rest = joints14(pts, R[:, head], rest_pts, rest_R[0, head], jmap)
    pos, rest, stature = to_clip_frame(pos, rest, source_fps, asf.length_unit_m)
    return ImportedClip(pos, rest, stature, TARGET_FPS, source_fps)


def rest_joints_of_bvh_header(text: str, jmap: JointMap, unit_m: float, source: str) -> np.ndarray:
    """(14, 3) rest-pose joints [m, our frame] of a BVH skeleton, from its HIERARCHY alone (a
    header without MOTION data is fine): a body size for ``ttl_drake.motion.bodies``."""
    text = text.split("MOTION")[0] + "\nMOTION\nFrames: 0\nFrame Time: 0.0333\n"
    h, _, _ = parse_bvh(text, source)
    rest_p = bvh_rest(h)
    rest_pts = {n: rest_p[h.index(n)] for n in jmap.source_points}
    pts = {n: p[None] for n, p in rest_pts.items()}
    _, rest = joints14(pts, np.eye(3)[None], rest_pts, np.eye(3), jmap)
    _, rest, _ = to_clip_frame(rest[None].repeat(2, 0), rest, 30.0, unit_m)
    return rest
