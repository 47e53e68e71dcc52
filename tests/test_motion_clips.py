"""Tests of ttl_drake.motion against independent facts (URDF numbers, human anthropometry,
geometry), not against earlier outputs of the code."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from ttl_drake import skeleton
from ttl_drake.motion import (
    MOTIONS_DIR,
    available_clips,
    in_place,
    load_clip,
    retarget_height,
    root_speed,
    sample,
)

EXPECTED_CLIPS = {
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
}
J = skeleton.JOINT_INDEX


def _sole_below_ankle_native() -> float:
    with np.load(MOTIONS_DIR / "walk.npz") as d:
        return float(d["sole_below_ankle"])


def test_all_clips_present():
    assert set(available_clips()) >= EXPECTED_CLIPS


@pytest.mark.parametrize("name", sorted(EXPECTED_CLIPS))
def test_bone_lengths_constant(name):
    clip = load_clip(name)
    assert clip.positions.dtype == np.float64
    assert clip.positions.shape[1:] == (14, 3)
    bones = skeleton.bone_lengths(clip.positions)
    rest = skeleton.bone_lengths(clip.rest_positions)
    assert np.all(rest > 0.05)
    assert np.max(np.abs(bones - rest[None])) < 1e-3  # 1 mm over every frame


@pytest.mark.parametrize("name", sorted(EXPECTED_CLIPS))
def test_frame0_faces_plus_x_at_origin(name):
    pos = load_clip(name).positions[0]
    pelvis = skeleton.mid_hip(pos)
    assert abs(pelvis[0]) < 1e-9 and abs(pelvis[1]) < 1e-9
    # Facing +x with z up: the subject's left is +y.
    assert pos[J["left_hip"], 1] > pos[J["right_hip"], 1]
    assert pos[J["left_shoulder"], 1] > pos[J["right_shoulder"], 1]


@pytest.mark.parametrize("height", [1.40, 1.80, 2.20])
def test_retarget_height(height):
    clip = load_clip("walk")
    out = retarget_height(clip, height)
    assert out.stature == height
    k = height / clip.stature
    # Independently: crown minus sole of the rest pose, where the sole is the documented
    # distance (sole_below_ankle, scaled) below the rest-pose ankles.
    sole = out.rest_positions[J["left_foot"], 2] - k * _sole_below_ankle_native()
    crown = out.rest_positions[J["head"], 2]
    assert abs((crown - sole) - height) <= 1e-9 * height
    assert abs(sole) < 1e-9 * height  # soles on the ground
    assert out.rest_positions[J["head"], 2] == out.rest_positions[:, 2].max()
    np.testing.assert_allclose(
        skeleton.bone_lengths(out.positions), k * skeleton.bone_lengths(clip.positions), rtol=1e-12
    )
    np.testing.assert_allclose(
        skeleton.bone_lengths(out.rest_positions), k * skeleton.bone_lengths(clip.rest_positions), rtol=1e-12
    )
    assert out.fps == clip.fps and out.num_frames == clip.num_frames


@pytest.mark.parametrize("height", [0.5, 0.2, 3.0, 5.0, float("nan")])
def test_retarget_height_rejects_insane(height):
    with pytest.raises(ValueError):
        retarget_height(load_clip("walk"), height)


def test_rest_pose_matches_urdf():
    """The rest pose against the URDF's own numbers (joint offsets x globalScaling 0.25)."""
    spec = importlib.util.find_spec("pybullet_data")
    if spec is None or spec.submodule_search_locations is None:
        pytest.skip("pybullet_data not installed")
    urdf = Path(list(spec.submodule_search_locations)[0]) / "humanoid" / "humanoid.urdf"
    text = urdf.read_text()
    root = ET.fromstring(text[: text.index("</robot>") + len("</robot>")])  # trailing junk in the file
    off = {
        j.get("name"): np.array([float(v) for v in j.find("origin").get("xyz").split()]) * 0.25
        for j in root.iter("joint")
    }
    rest = load_clip("walk").rest_positions

    def dist(a, b):
        return float(np.linalg.norm(rest[J[a]] - rest[J[b]]))

    assert dist("left_shoulder", "right_shoulder") == pytest.approx(-2 * off["left_shoulder"][2], abs=1e-6)
    assert dist("left_hip", "right_hip") == pytest.approx(2 * off["right_hip"][2], abs=1e-6)
    assert dist("left_hip", "left_knee") == pytest.approx(-off["left_knee"][1], abs=1e-6)
    assert dist("left_knee", "left_foot") == pytest.approx(-off["left_ankle"][1], abs=1e-6)
    assert dist("right_shoulder", "right_elbow") == pytest.approx(-off["right_elbow"][1], abs=1e-6)
    assert dist("right_elbow", "right_hand") == pytest.approx(-off["right_wrist"][1], abs=1e-6)
    # Stature: sole -> ankle -> knee -> hip -> chest -> neck joints, then head sphere top.
    links = {link.get("name"): link for link in root.iter("link")}
    box = links["left_ankle"].find("collision")
    box_centre_y = float(box.find("origin").get("xyz").split()[1])
    box_height = float(box.find("geometry/box").get("size").split()[1])
    sole_below_ankle = 0.25 * (box_height / 2 - box_centre_y)
    head = links["neck"].find("collision")
    head_top = 0.25 * (
        float(head.find("origin").get("xyz").split()[1]) + float(head.find("geometry/sphere").get("radius"))
    )
    stature = (
        sole_below_ankle
        - off["left_ankle"][1]
        - off["left_knee"][1]
        + off["chest"][1]
        + off["neck"][1]
        + head_top
    )
    clip = load_clip("walk")
    assert clip.stature == pytest.approx(stature, abs=1e-6)
    assert _sole_below_ankle_native() == pytest.approx(sole_below_ankle, abs=1e-12)


def test_walk_anthropometry():
    """The walk clip at 1.8 m against human body proportions (Winter, Biomechanics and Motor
    Control of Human Movement, segment lengths as fractions of stature H: thigh 0.245 H, shank
    0.246 H, upper arm 0.186 H, forearm 0.146 H, shoulder height 0.818 H, ankle height 0.039 H,
    biacromial width 0.259 H) with generous ranges."""
    H = 1.8
    clip = retarget_height(load_clip("walk"), H)
    rest = clip.rest_positions

    def dist(a, b):
        return float(np.linalg.norm(rest[J[a]] - rest[J[b]]))

    for side in ("left", "right"):
        leg = dist(f"{side}_hip", f"{side}_knee") + dist(f"{side}_knee", f"{side}_foot")
        assert 0.42 < leg / H < 0.55
        thigh, shank = dist(f"{side}_hip", f"{side}_knee"), dist(f"{side}_knee", f"{side}_foot")
        assert 0.85 < thigh / shank < 1.25
        arm = dist(f"{side}_shoulder", f"{side}_elbow") + dist(f"{side}_elbow", f"{side}_hand")
        assert 0.28 < arm / H < 0.40
        assert 0.75 < rest[J[f"{side}_shoulder"], 2] / H < 0.88
        assert 0.02 < rest[J[f"{side}_foot"], 2] / H < 0.06
    assert 0.18 < dist("left_shoulder", "right_shoulder") / H < 0.30
    assert 0.07 < dist("left_hip", "right_hip") / H < 0.20
    assert 0.05 < dist("head", "nose") / H < 0.12  # crown to nose tip, ~ 0.12-0.15 m

    pos = clip.positions
    # Feet near the ground: the lowest ankle over the clip is within 3 cm of the ankle height.
    ankle_height = rest[J["left_foot"], 2]
    min_foot = pos[:, [J["left_foot"], J["right_foot"]], 2].min()
    assert abs(min_foot - ankle_height) < 0.03
    # Each foot touches down (is within 3 cm of its lowest) at some point, i.e. both feet step.
    for foot in ("left_foot", "right_foot"):
        assert pos[:, J[foot], 2].min() < ankle_height + 0.03
    # Upright: the crown stays above 85 % of the stature.
    assert pos[:, J["head"], 2].min() > 0.85 * H
    # Faces +x in frame 0: left side at +y, nose ahead of the crown.
    assert pos[0, J["left_shoulder"], 1] > pos[0, J["right_shoulder"], 1]
    assert pos[0, J["nose"], 0] > pos[0, J["head"], 0]
    # Walks forward (+x) at a walking speed.
    pelvis = skeleton.mid_hip(pos)
    travel = pelvis[-1] - pelvis[0]
    assert travel[0] > 0.9 * np.linalg.norm(travel[:2])
    assert 0.5 < root_speed(clip) < 2.0
    assert 0.5 < travel[0] / clip.duration < 2.0


def test_run_is_faster_than_walk():
    walk, run = load_clip("walk"), load_clip("run")
    assert root_speed(run) > 1.5 * root_speed(walk)
    assert 2.0 < root_speed(retarget_height(run, 1.8)) < 6.0


def test_sample_interpolates_frames():
    clip = load_clip("walk")
    for i in (0, 5, clip.num_frames - 1):
        np.testing.assert_allclose(sample(clip, i / clip.fps, loop=False), clip.positions[i], atol=1e-12)
    mid = sample(clip, 5.5 / clip.fps, loop=False)
    np.testing.assert_allclose(mid, 0.5 * (clip.positions[5] + clip.positions[6]), atol=1e-12)
    # Clamped without looping.
    np.testing.assert_allclose(sample(clip, -1.0, loop=False), clip.positions[0])
    np.testing.assert_allclose(sample(clip, 100.0, loop=False), clip.positions[-1])


@pytest.mark.parametrize("name", ["walk", "run"])
def test_looping_is_continuous_and_travels(name):
    clip = retarget_height(load_clip(name), 1.8)
    steps = np.linalg.norm(np.diff(clip.positions, axis=0), axis=-1)  # per joint per frame
    max_frame_motion = steps.max()
    T = clip.duration
    eps = 1e-6
    for k in (1, 2, 5):
        jump = np.linalg.norm(sample(clip, k * T + eps) - sample(clip, k * T - eps), axis=-1).max()
        assert jump <= max_frame_motion
    # Dense sampling over several cycles: no step back, forward travel accumulates.
    dt = 0.25 / clip.fps
    ts = np.arange(0.0, 6 * T, dt)
    poses = np.array([sample(clip, t) for t in ts])
    pelvis_x = skeleton.mid_hip(poses)[:, 0]
    assert np.all(np.diff(pelvis_x) > -0.02)  # never jumps back (allows slight sway)
    per_step = np.linalg.norm(np.diff(poses, axis=0), axis=-1).max()
    assert per_step <= max_frame_motion
    speed = root_speed(clip)
    assert pelvis_x[-1] - pelvis_x[0] == pytest.approx(speed * (ts[-1] - ts[0]), rel=0.05)
    # Bone lengths: linear interpolation between frames shortens them slightly (chords), < 1 %.
    np.testing.assert_allclose(
        skeleton.bone_lengths(sample(clip, 3.3 * T)), skeleton.bone_lengths(clip.rest_positions), rtol=0.01
    )


def test_closed_loops_are_seamless():
    """Clips whose loop the importer closed wrap without a pose jump; walk and run are among them."""
    closed = []
    for name in sorted(EXPECTED_CLIPS):
        with np.load(MOTIONS_DIR / f"{name}.npz") as d:
            if not bool(d["loop_closed"]):
                continue
        closed.append(name)
        clip = load_clip(name)
        assert clip.loop
        T = clip.duration
        jump = np.linalg.norm(sample(clip, 3 * T + 1e-9) - sample(clip, 3 * T - 1e-9), axis=-1).max()
        assert jump < 0.005, name
    assert {"walk", "run"} <= set(closed)


def test_in_place():
    clip = retarget_height(load_clip("walk"), 1.8)
    still = in_place(clip)
    pelvis = skeleton.mid_hip(still.positions)
    np.testing.assert_allclose(pelvis[:, :2], 0.0, atol=1e-12)
    # Vertical bobbing and the body shape kept.
    np.testing.assert_allclose(pelvis[:, 2], skeleton.mid_hip(clip.positions)[:, 2])
    assert np.ptp(pelvis[:, 2]) > 0.005
    np.testing.assert_allclose(skeleton.bone_lengths(still.positions), skeleton.bone_lengths(clip.positions))
    assert root_speed(still) < 1e-12
    # Looping in place stays in place.
    for t in (0.3, 7.1, 33.3):
        assert np.linalg.norm(skeleton.mid_hip(sample(still, t))[:2]) < 1e-9


def test_unknown_clip():
    with pytest.raises(FileNotFoundError, match="no_such_dance") as err:
        load_clip("no_such_dance")
    assert "walk" in str(err.value)  # lists the available clips


def test_clip_arrays_read_only():
    clip = load_clip("walk")
    with pytest.raises(ValueError):
        clip.positions[0, 0, 0] = 1.0


def test_runtime_does_not_import_pybullet():
    code = "import sys, ttl_drake.motion as m; m.load_clip('walk'); print('pybullet' in sys.modules)"
    repo = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", code], cwd=repo, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_a_walk_can_start_after_standing_still():
    # Stands at the first waypoint until start_s, then covers speed x (t - start_s) of the path.
    from ttl_drake.motion.clips import load_clip
    from ttl_drake.motion.human_motion import RootPath
    from ttl_drake.scenario import WalkPath

    path = RootPath(WalkPath(waypoints=[[0.0, 0.0], [10.0, 0.0]], speed=0.5, start_s=4.0), load_clip("walk"))
    for t in (0.0, 2.0, 4.0):
        np.testing.assert_allclose(path.position_and_heading(t)[0], [0.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(path.position_and_heading(6.0)[0], [1.0, 0.0, 0.0], atol=1e-12)
    assert path.position_and_heading(1.0)[1] == pytest.approx(0.0)  # facing along the path
