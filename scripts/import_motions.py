"""Converts the DeepMimic humanoid motion clips shipped in the pybullet wheel to ttl_drake's
14-joint skeleton (``models/motions/<name>.npz``).

Usage::

    /work/venv/bin/python scripts/import_motions.py [--out models/motions]

pybullet is a tool of this script only; the runtime package (``ttl_drake.motion``) reads the
npz files with plain numpy.

Forward kinematics
------------------
Done by pybullet itself, exactly as ``pybullet_envs/deep_mimic/env/humanoid_stable_pd.py`` and
``humanoid_pose_interpolator.py`` do it: ``humanoid/humanoid.urdf`` is loaded with
``globalScaling=0.25`` and ``URDF_MAINTAIN_LINK_ORDER``; a frame of the clip is
``[duration, root pos (3), root quat (w, x, y, z), chest (4), neck (4), right hip (4),
right knee (1), right ankle (4), right shoulder (4), right elbow (1), left hip (4), left knee (1),
left ankle (4), left shoulder (4), left elbow (1)]``; quaternions are reordered to pybullet's
(x, y, z, w) and normalized (some are off unit length by up to 12 %, which pybullet would
turn into stretched bones); the root position/orientation is the pose of the URDF base link
(``resetBasePositionAndOrientation``), the others go to ``resetJointStateMultiDof``. Link world
frames are read with ``getLinkState(..., computeForwardKinematics=True)`` (URDF link frame =
joint frame, entries 4 and 5). The clip's data is Y up, ground at y = 0, character forward = the
URDF's +x (the feet boxes extend towards +x), character right = the URDF's +z.

Keypoints (the conventions of ``ttl_drake.skeleton``)
-----------------------------------------------------
* shoulders, elbows, hips, knees: origins of the link frames of those joints;
  ``*_hand`` = origin of the ``*_wrist`` link (the wrist); ``*_foot`` = origin of the
  ``*_ankle`` link (the ankle joint).
* ``head`` (crown): the top of the neck link's head sphere (centre (0, 0.7, 0), radius 0.41 in
  the unscaled URDF, i.e. centre 0.175 m above the neck joint, radius 0.1025 m), along the neck
  link's local up axis (+y): ``neck_origin + R_neck @ (0, 0.7 + 0.41, 0) * 0.25``.
* ``nose``: the front of the same sphere at the height of its centre (about eye/nose height),
  along the neck link's forward axis (+x): ``neck_origin + R_neck @ (0.41, 0.7, 0) * 0.25``.
* sole: the bottom face of the foot box (box centre (0.18, -0.09, 0), height 0.22 in the
  unscaled URDF), i.e. ``SOLE_BELOW_ANKLE`` = 0.05 m below the ankle joint in the rest pose.

Output frame
------------
Metres, Z up: a point (x, y, z) of the Y-up data becomes (x, -z, y) (a proper rotation, det +1,
so the character's right (+z) becomes -y and its left +y). Ground at z = 0 (the data's y = 0
plane). Each clip is then turned about z so that in its first frame the subject faces +x
(facing = the horizontal direction ``(left_hip - right_hip) x z_up``, i.e. perpendicular to the
hip line), and shifted so that its pelvis (mid-hip) starts at x = y = 0.

Timing: a frame's first number is the time to the next frame (the last one's is 0). Clips at a
uniform rate of at least 60 Hz keep their own rate (fps = 1 / duration). Slower clips (walk,
run, kick, punch: 30 Hz; spin: 24 Hz; backflip: 16 Hz) are upsampled by the smallest integer
factor reaching 60 Hz, keeping every source key frame and filling in between with DeepMimic's
own interpolation (slerp of the joint rotations, linear root position): the runtime interpolates
joint *positions* linearly, which shortens bones between distant frames (up to 39 % in the
16 Hz backflip), and the denser frames keep that small. The clip with varying durations (roll)
is resampled the same way to a uniform rate, keeping both end frames.

Looping: the "wrap" clips do not quite close (walk's last frame differs from its first by up to
8.5 cm per joint once the root travel is removed, run's by 22 cm, cartwheel's by 34 cm), which
would pop at every loop. ``close_loop`` spreads the mismatch over the clip in rotation space
(rigid), so the last frame equals the first one plus the root's horizontal travel. It is kept
only when it does not push the feet more than 1 cm deeper into the ground (the correction also
bends the stance legs); the npz's ``loop_closed`` says which (walk, run, spin, dance_b, roll,
backflip are closed; jump, dance_a, cartwheel, spinkick, crawl keep their source mismatch).
``--no-loop-closure`` keeps all clips as they are.

Each npz holds ``positions`` (F, 14, 3) float64, ``fps``, ``joint_names``, ``rest_positions``
(14, 3) (all joint rotations identity, upright, facing +x, pelvis at x = y = 0, soles at z = 0),
``stature`` (crown height above the sole in the rest pose, = ``rest_positions[head, 2]``),
``sole_below_ankle`` (the ankle height above the sole in the rest pose, m), ``loop`` (the file's
"Loop": "wrap" or "none"), ``loop_closed`` and ``source``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from ttl_drake import skeleton  # noqa: E402

CLOSE_LOOP_MAX_SINK = 0.01  # m, see convert_clip
MIN_FPS = 60.0  # clips slower than this are upsampled (see uniform_frames)
SCALE = 0.25  # globalScaling used by pybullet's DeepMimic code
# Head sphere of the URDF's neck link (unscaled): centre and radius.
HEAD_CENTRE = np.array([0.0, 0.7, 0.0])
HEAD_RADIUS = 0.41
# Foot box of the URDF's ankle links (unscaled): centre and size.
FOOT_BOX_CENTRE = np.array([0.18, -0.09, 0.0])
FOOT_BOX_SIZE = np.array([0.708, 0.22, 0.36])
SOLE_BELOW_ANKLE = SCALE * (FOOT_BOX_SIZE[1] / 2 - FOOT_BOX_CENTRE[1])  # 0.05 m

CLIPS = (
    "walk",
    "run",
    "jump",
    "dance_a",
    "dance_b",
    "cartwheel",
    "spin",
    "spinkick",
    "kick",
    "punch",
    "roll",
    "crawl",
    "backflip",
    "getup_facedown",
    "getup_faceup",
)

# Y-up data -> Z-up output: (x, y, z) -> (x, -z, y).
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
assert abs(np.linalg.det(Y_UP_TO_Z_UP) - 1.0) < 1e-12

# Joint order of the frame data after [duration, root pos, root quat] and their DOF counts.
FRAME_JOINTS = (
    ("chest", 4),
    ("neck", 4),
    ("right_hip", 4),
    ("right_knee", 1),
    ("right_ankle", 4),
    ("right_shoulder", 4),
    ("right_elbow", 1),
    ("left_hip", 4),
    ("left_knee", 1),
    ("left_ankle", 4),
    ("left_shoulder", 4),
    ("left_elbow", 1),
)
FRAME_SIZE = 8 + sum(n for _, n in FRAME_JOINTS)  # 44

# Our joint -> URDF link whose frame origin it is.
LINK_OF_JOINT = {
    "right_shoulder": "right_shoulder",
    "right_elbow": "right_elbow",
    "right_hand": "right_wrist",
    "left_shoulder": "left_shoulder",
    "left_elbow": "left_elbow",
    "left_hand": "left_wrist",
    "right_hip": "right_hip",
    "right_knee": "right_knee",
    "right_foot": "right_ankle",
    "left_hip": "left_hip",
    "left_knee": "left_knee",
    "left_foot": "left_ankle",
}


def wxyz_to_xyzw(q) -> list[float]:
    """DeepMimic (w, x, y, z) -> pybullet (x, y, z, w), normalized.

    The clips' quaternions are rounded to 6 decimals and some are far from unit length (up to
    |q| = 1.12 in backflip); pybullet rotates with q v q* without normalizing, which scales the
    link offsets by |q|^2 and visibly changes bone lengths. Normalizing fixes that.
    """
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q)
    return [float(q[1]), float(q[2]), float(q[3]), float(q[0])]


class HumanoidFK:
    """pybullet's DeepMimic humanoid in a DIRECT session, used for forward kinematics only."""

    def __init__(self):
        import pybullet as p
        import pybullet_data

        self.p = p
        self.data_path = Path(pybullet_data.getDataPath())
        self.client = p.connect(p.DIRECT)
        self.urdf = self.data_path / "humanoid" / "humanoid.urdf"
        self.body = p.loadURDF(
            str(self.urdf),
            [0, 0, 0],
            globalScaling=SCALE,
            useFixedBase=True,
            flags=p.URDF_MAINTAIN_LINK_ORDER,
            physicsClientId=self.client,
        )
        self.link_index = {}
        self.joint_index = {}
        for j in range(p.getNumJoints(self.body, physicsClientId=self.client)):
            info = p.getJointInfo(self.body, j, physicsClientId=self.client)
            self.joint_index[info[1].decode()] = j
            self.link_index[info[12].decode()] = j
        # In the URDF every joint has the name of its child link.
        assert self.joint_index == self.link_index, (self.joint_index, self.link_index)

    def close(self):
        self.p.disconnect(self.client)

    def set_frame(self, frame: np.ndarray) -> None:
        """Applies one frame of DeepMimic data (without its duration handling)."""
        p = self.p
        p.resetBasePositionAndOrientation(
            self.body, list(frame[1:4]), wxyz_to_xyzw(frame[4:8]), physicsClientId=self.client
        )
        k = 8
        for name, n in FRAME_JOINTS:
            value = frame[k : k + n]
            target = wxyz_to_xyzw(value) if n == 4 else [float(value[0])]
            vel = [0.0, 0.0, 0.0] if n == 4 else [0.0]
            p.resetJointStateMultiDof(
                self.body, self.joint_index[name], target, vel, physicsClientId=self.client
            )
            k += n

    def link_frame(self, link: str) -> tuple[np.ndarray, np.ndarray]:
        """World position and rotation matrix (Y-up data frame) of a URDF link frame."""
        p = self.p
        state = p.getLinkState(
            self.body, self.link_index[link], computeForwardKinematics=True, physicsClientId=self.client
        )
        pos = np.array(state[4])
        rot = np.array(p.getMatrixFromQuaternion(state[5])).reshape(3, 3)
        return pos, rot

    def keypoints(self) -> np.ndarray:
        """The 14 joints of the current pose, in the Y-up data frame, (14, 3)."""
        out = np.zeros((skeleton.NUM_JOINTS, 3))
        for name, link in LINK_OF_JOINT.items():
            out[skeleton.JOINT_INDEX[name]] = self.link_frame(link)[0]
        neck_pos, neck_rot = self.link_frame("neck")
        crown_local = SCALE * (HEAD_CENTRE + np.array([0.0, HEAD_RADIUS, 0.0]))
        nose_local = SCALE * (HEAD_CENTRE + np.array([HEAD_RADIUS, 0.0, 0.0]))
        out[skeleton.JOINT_INDEX["head"]] = neck_pos + neck_rot @ crown_local
        out[skeleton.JOINT_INDEX["nose"]] = neck_pos + neck_rot @ nose_local
        return out

    def lowest_point(self) -> float:
        """The lowest data-frame height (y) of the corners of both foot boxes."""
        half = SCALE * FOOT_BOX_SIZE / 2
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
        corners = corners + SCALE * FOOT_BOX_CENTRE
        low = np.inf
        for link in ("right_ankle", "left_ankle"):
            pos, rot = self.link_frame(link)
            low = min(low, float(np.min((pos + corners @ rot.T)[:, 1])))
        return low

    def slerp_frames(self, f0: np.ndarray, f1: np.ndarray, a: float) -> np.ndarray:
        """Interpolates two frames the way HumanoidPoseInterpolator.Slerp does (wxyz kept)."""
        p = self.p
        out = f0.copy()
        out[1:4] = f0[1:4] + a * (f1[1:4] - f0[1:4])
        k = 4
        for n in [4] + [n for _, n in FRAME_JOINTS]:
            if n == 4:
                q = p.getQuaternionSlerp(wxyz_to_xyzw(f0[k : k + 4]), wxyz_to_xyzw(f1[k : k + 4]), a)
                out[k : k + 4] = [q[3], q[0], q[1], q[2]]
            else:
                out[k] = f0[k] + a * (f1[k] - f0[k])
            k += n
        return out


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (w, x, y, z) quaternions."""
    aw, av, bw, bv = a[0], a[1:], b[0], b[1:]
    return np.concatenate([[aw * bw - av @ bv], aw * bv + bw * av + np.cross(av, bv)])


def quat_conj(q: np.ndarray) -> np.ndarray:
    return np.concatenate([[q[0]], -q[1:]])


def quat_pow(q: np.ndarray, s: float) -> np.ndarray:
    """q^s for a unit (w, x, y, z) quaternion with w >= 0: the rotation about q's axis by s times
    q's angle (= slerp(identity, q, s))."""
    half = np.arctan2(np.linalg.norm(q[1:]), q[0])
    if half < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    axis = q[1:] / np.linalg.norm(q[1:])
    return np.concatenate([[np.cos(s * half)], np.sin(s * half) * axis])


def normalize_frames(frames: np.ndarray) -> np.ndarray:
    """Copies of the frames with every quaternion normalized (see wxyz_to_xyzw)."""
    out = frames.copy()
    k = 4
    for n in [4] + [n for _, n in FRAME_JOINTS]:
        if n == 4:
            out[:, k : k + 4] /= np.linalg.norm(out[:, k : k + 4], axis=1, keepdims=True)
        k += n
    return out


def close_loop(frames: np.ndarray) -> tuple[np.ndarray, float]:
    """Makes a "wrap" clip loop seamlessly: the last frame's pose becomes the first frame's pose
    (only the root's horizontal travel is kept, which looping accumulates per cycle).

    The DeepMimic clips do not quite close: walk's last frame differs from its first by up to
    8 cm per joint (after removing the root travel), the root heading by about 7 degrees, and
    other clips by up to 0.3 m, a visible pop at every wrap. Closing is done in rotation space
    so the skeleton stays rigid: with s = t / T, the root orientation and every spherical joint
    rotation q(t) become (q_0 q_T^-1)^s q(t) (the mismatch spread evenly over the clip), the
    revolute knee/elbow angles and the root height get the linear correction s (x_0 - x_T).

    Returns the corrected frames and the root orientation correction at the end (degrees).
    """
    frames = frames.copy()
    times = np.concatenate([[0.0], np.cumsum(frames[:-1, 0])])
    s = times / times[-1]
    root_angle = 0.0
    k = 4
    for n in [4] + [n for _, n in FRAME_JOINTS]:
        if n == 4:
            err = quat_mul(frames[0, k : k + 4], quat_conj(frames[-1, k : k + 4]))
            if err[0] < 0:
                err = -err
            if k == 4:
                root_angle = float(np.degrees(2 * np.arctan2(np.linalg.norm(err[1:]), err[0])))
            for i in range(len(frames)):
                frames[i, k : k + 4] = quat_mul(quat_pow(err, s[i]), frames[i, k : k + 4])
        else:
            frames[:, k] += s * (frames[0, k] - frames[-1, k])
        k += n
    frames[:, 2] += s * (frames[0, 2] - frames[-1, 2])  # root height (data y)
    return frames, root_angle


def uniform_frames(fk: HumanoidFK, frames: np.ndarray) -> tuple[np.ndarray, float, str]:
    """Returns the frames at a uniform rate of at least ``MIN_FPS``, that rate, and a note on
    what was done ("" if the frames are used as they are).

    Clips with uniform durations and a rate below MIN_FPS are upsampled by the smallest integer
    factor m reaching it, so every source key frame is kept and m - 1 frames are slerped between
    consecutive ones. Clips with varying durations are resampled at their median duration
    (divided by m) over their whole length, keeping the first and last frames.
    """
    durations = frames[:-1, 0]
    base = float(np.median(durations))
    m = max(1, math.ceil(MIN_FPS * base - 1e-3))
    if np.ptp(durations) < 1e-6:
        if m == 1:
            return frames, 1.0 / float(np.mean(durations)), ""
        out = []
        for k in range((len(frames) - 1) * m + 1):
            i, r = divmod(k, m)
            out.append(frames[i].copy() if r == 0 else fk.slerp_frames(frames[i], frames[i + 1], r / m))
        return np.array(out), m / float(np.mean(durations)), f"upsampled x{m} (slerp)"
    times = np.concatenate([[0.0], np.cumsum(durations)])
    total = times[-1]
    n = int(round(total * m / base)) + 1
    out = []
    for t in np.linspace(0.0, total, n):
        i = min(int(np.searchsorted(times, t, side="right")) - 1, len(frames) - 2)
        a = float(np.clip((t - times[i]) / (times[i + 1] - times[i]), 0.0, 1.0))
        out.append(fk.slerp_frames(frames[i], frames[i + 1], a))
    return np.array(out), (n - 1) / total, "resampled to a uniform rate (slerp)"


def yaw_rotation(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def facing(joints: np.ndarray) -> np.ndarray:
    """Horizontal unit facing direction (Z up): perpendicular to the hip line, (left - right) x z."""
    lr = skeleton.joint(joints, "left_hip") - skeleton.joint(joints, "right_hip")
    f = np.array([lr[1], -lr[0], 0.0])
    return f / np.linalg.norm(f)


def identity_frame() -> np.ndarray:
    """A frame with the root at the origin and all rotations identity (the rest pose)."""
    frame = np.zeros(FRAME_SIZE)
    frame[4] = 1.0  # root quat w
    k = 8
    for _, n in FRAME_JOINTS:
        if n == 4:
            frame[k] = 1.0
        k += n
    return frame


def rest_pose(fk: HumanoidFK) -> np.ndarray:
    fk.set_frame(identity_frame())
    joints = fk.keypoints() @ Y_UP_TO_Z_UP.T
    sole = min(joints[skeleton.JOINT_INDEX[f], 2] for f in ("left_foot", "right_foot")) - SOLE_BELOW_ANKLE
    joints[:, 2] -= sole
    joints[:, :2] -= skeleton.mid_hip(joints)[:2]
    return joints


def forward_kinematics(fk: HumanoidFK, frames: np.ndarray) -> tuple[np.ndarray, float]:
    """(F, 14, 3) joints of the frames (Y-up data frame) and the lowest foot-box point (m)."""
    positions = np.zeros((len(frames), skeleton.NUM_JOINTS, 3))
    lowest = np.inf
    for i, frame in enumerate(frames):
        fk.set_frame(frame)
        positions[i] = fk.keypoints()
        lowest = min(lowest, fk.lowest_point())
    return positions, lowest


def convert_clip(fk: HumanoidFK, path: Path, close: bool = True) -> dict:
    """Converts one clip. A "wrap" clip gets its loop closed (close_loop) unless that pushes
    the feet more than CLOSE_LOOP_MAX_SINK deeper into the ground than the source does (the
    correction is spread over the whole clip, stance phases included)."""
    data = json.loads(path.read_text())
    frames = np.array(data["Frames"], dtype=float)
    if frames.ndim != 2 or frames.shape[1] != FRAME_SIZE:
        raise ValueError(f"{path}: expected frames of {FRAME_SIZE} numbers, got {frames.shape}")
    frames = normalize_frames(frames)
    loop = str(data.get("Loop", "none"))
    uniform, fps, note = uniform_frames(fk, frames)
    positions, lowest = forward_kinematics(fk, uniform)
    closed, root_fix, lowest_closed = False, 0.0, lowest
    if close and loop == "wrap":
        closed_frames, fix = close_loop(frames)
        closed_uniform, _, _ = uniform_frames(fk, closed_frames)
        closed_positions, lowest_closed = forward_kinematics(fk, closed_uniform)
        if lowest_closed >= lowest - CLOSE_LOOP_MAX_SINK:
            positions, lowest, closed, root_fix = closed_positions, lowest_closed, True, fix
    positions = positions @ Y_UP_TO_Z_UP.T
    # Face +x in frame 0, pelvis at the origin (horizontally). The ground (data y = 0) stays z = 0.
    f0 = facing(positions[0])
    rot = yaw_rotation(-np.arctan2(f0[1], f0[0]))
    positions = positions @ rot.T
    pelvis0 = skeleton.mid_hip(positions[0])
    positions[:, :, 0] -= pelvis0[0]
    positions[:, :, 1] -= pelvis0[1]
    return {
        "positions": positions,
        "fps": fps,
        "note": note,
        "loop": loop,
        "loop_closed": closed,
        "root_fix_deg": root_fix,
        "lowest_foot": lowest,
        "lowest_foot_if_closed": lowest_closed,
    }


def check_rest_pose(rest: np.ndarray) -> None:
    """Left/right and facing sanity checks of the rest pose, from geometry only."""
    j = skeleton.JOINT_INDEX
    # Up: the crown is the highest point; forward: the nose is in front of the crown.
    assert rest[j["head"], 2] == rest[:, 2].max()
    nose_fwd = rest[j["nose"]] - rest[j["head"]]
    assert nose_fwd[0] > 0.05 and abs(nose_fwd[1]) < 1e-9, nose_fwd
    # With forward +x and up +z, the subject's own left is +y (right-handed frame).
    for side, sign in (("left", 1.0), ("right", -1.0)):
        for part in ("shoulder", "elbow", "hand", "hip", "knee", "foot"):
            assert sign * rest[j[f"{side}_{part}"], 1] > 0.05, (side, part, rest[j[f"{side}_{part}"]])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description="Converts pybullet's DeepMimic humanoid clips to models/motions/<name>.npz."
    )
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "models" / "motions")
    parser.add_argument(
        "--no-loop-closure",
        action="store_true",
        help='keep the "wrap" clips as they are instead of making them loop seamlessly (close_loop)',
    )
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    from importlib.metadata import version

    pybullet_version = version("pybullet")
    fk = HumanoidFK()
    try:
        rest = rest_pose(fk)
        check_rest_pose(rest)
        # The toes (foot box centre) of the rest pose point to +x too: the URDF forward is +x.
        fk.set_frame(identity_frame())
        ankle, ankle_rot = fk.link_frame("left_ankle")
        toe_dir = (ankle_rot @ FOOT_BOX_CENTRE) @ Y_UP_TO_Z_UP.T
        assert toe_dir[0] > 0 and abs(toe_dir[1]) < 1e-9, toe_dir
        stature = float(rest[skeleton.JOINT_INDEX["head"], 2])
        rest_bones = skeleton.bone_lengths(rest)
        print(f"rest pose: stature {stature:.4f} m, sole {SOLE_BELOW_ANKLE:.3f} m below the ankles")
        print(
            f"{'clip':16s} {'frames':>6s} {'fps':>8s} {'dur s':>6s} {'stature':>7s} "
            f"{'bone var mm':>11s} {'low foot':>8s} {'loop':>5s} {'speed m/s':>9s} {'wrap jump':>9s} "
            f"{'frame step':>10s} {'root fix':>8s}"
        )
        for name in CLIPS:
            src = fk.data_path / "data" / "motions" / f"humanoid3d_{name}.txt"
            clip = convert_clip(fk, src, close=not args.no_loop_closure)
            pos = clip["positions"]
            bones = skeleton.bone_lengths(pos)
            variation = float(np.max(np.abs(bones - rest_bones[None])))
            pelvis = skeleton.mid_hip(pos)
            duration = (len(pos) - 1) / clip["fps"]
            travel = pelvis[-1] - pelvis[0]
            travel[2] = 0.0
            speed = float(np.linalg.norm(travel[:2]) / duration)
            # Pose jump when looping (last frame -> first frame + the pelvis travel) vs frame motion.
            wrap_jump = float(np.linalg.norm(pos[-1] - (pos[0] + travel), axis=-1).max())
            frame_motion = float(np.linalg.norm(np.diff(pos, axis=0), axis=-1).max())
            # Facing check of the converted frame 0: left shoulder on the +y side.
            left_y = skeleton.joint(pos[0], "left_shoulder")[1] - skeleton.joint(pos[0], "right_shoulder")[1]
            np.savez_compressed(
                args.out / f"{name}.npz",
                positions=pos.astype(np.float64),
                fps=np.float64(clip["fps"]),
                joint_names=np.array(skeleton.JOINT_NAMES),
                rest_positions=rest,
                stature=np.float64(stature),
                sole_below_ankle=np.float64(SOLE_BELOW_ANKLE),
                loop=np.array(clip["loop"]),
                loop_closed=np.bool_(clip["loop_closed"]),
                source=np.array(
                    f"pybullet {pybullet_version} "
                    f"wheel: pybullet_data/data/motions/humanoid3d_{name}.txt (DeepMimic, Peng et al.) on "
                    "pybullet_data/humanoid/humanoid.urdf (globalScaling 0.25), converted by "
                    "scripts/import_motions.py"
                    + (f"; {clip['note']}" if clip["note"] else "")
                    + ("; loop closed (close_loop)" if clip["loop_closed"] else "")
                ),
            )
            print(
                f"{name:16s} {len(pos):6d} {clip['fps']:8.4f} {duration:6.3f} {stature:7.4f} "
                f"{1000 * variation:11.2e} {clip['lowest_foot']:8.3f} {clip['loop']:>5s} {speed:9.3f} "
                f"{wrap_jump:9.3f} {frame_motion:10.3f} {clip['root_fix_deg']:7.2f}d"
                + (f"  {clip['note']}" if clip["note"] else "")
                + ("  loop closed" if clip["loop_closed"] else "")
                + (
                    f"  loop NOT closed (feet would sink to {clip['lowest_foot_if_closed']:.3f})"
                    if clip["loop"] == "wrap" and not clip["loop_closed"]
                    else ""
                )
                + ("" if left_y > 0 else "  WARNING: left shoulder not at +y in frame 0")
            )
    finally:
        fk.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
