"""Motion-capture importers (BVH, ASF/AMC) and bodies, against real CMU fixtures and hand-worked
poses. The expected numbers are read from the fixture files with plain regular expressions here
(not with the parsers under test) or worked out by hand in the comments."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from ttl_drake import skeleton as sk
from ttl_drake.motion import bodies, mocap
from ttl_drake.motion.clips import load_clip
from ttl_drake.motion.human_motion import make_subject_clip
from ttl_drake.scenario import Scenario, SubjectSpec, ValidateScenario

FIXTURES = Path(__file__).parent / "fixtures" / "mocap"
ASF = FIXTURES / "cmu02.asf"
AMC = FIXTURES / "cmu02_01_frames1-3.amc"
BVH = FIXTURES / "acrnn_salsa_01_frames1-2.bvh"
CMU_UNIT = 0.0254 / 0.45  # m per ASF length unit (":units length 0.45", inches)


def asf_length(name: str) -> float:
    """A bone's ``length`` straight from the ASF text."""
    block = re.search(rf"name {name}\s.*?length\s+([-\d.e]+)", ASF.read_text(), flags=re.S)
    return float(block.group(1)) * CMU_UNIT


def bvh_offset(name: str) -> np.ndarray:
    """A joint's OFFSET straight from the BVH text (cm)."""
    m = re.search(rf"JOINT {name}\s*\{{\s*OFFSET\s+(\S+)\s+(\S+)\s+(\S+)", BVH.read_text())
    return np.array([float(v) for v in m.groups()])


def dist(p, a, b):
    return np.linalg.norm(sk.joint(p, a) - sk.joint(p, b), axis=-1)


def test_asf_amc_limbs_have_the_asf_bone_lengths_in_every_frame():
    clip = mocap.import_asf_amc(ASF, AMC)
    p = mocap.resample(clip.positions, 30.0, 30.0)
    assert clip.positions.shape[1:] == (14, 3)
    for side in "lr":
        ours = "left" if side == "l" else "right"
        np.testing.assert_allclose(
            dist(p, f"{ours}_hip", f"{ours}_knee"), asf_length(f"{side}femur"), atol=1e-9
        )
        np.testing.assert_allclose(
            dist(p, f"{ours}_knee", f"{ours}_foot"), asf_length(f"{side}tibia"), atol=1e-9
        )
        np.testing.assert_allclose(
            dist(p, f"{ours}_shoulder", f"{ours}_elbow"), asf_length(f"{side}humerus"), atol=1e-9
        )
        np.testing.assert_allclose(
            dist(p, f"{ours}_elbow", f"{ours}_hand"), asf_length(f"{side}radius"), atol=1e-9
        )


def test_asf_rest_pose_left_right_up_and_forward():
    """In our frame the subject faces +x with z up, so its own left is +y (right-handed) and the
    crown is above everything; the nose is in front of the crown."""
    clip = mocap.import_asf_amc(ASF, AMC)
    for pose in (clip.rest, clip.positions[0]):
        for part in ("shoulder", "elbow", "hand", "hip", "knee", "foot"):
            assert sk.joint(pose, f"left_{part}")[1] > sk.joint(pose, f"right_{part}")[1]
        assert pose[sk.JOINT_INDEX["head"], 2] == pose[:, 2].max()
    nose = clip.rest[sk.JOINT_INDEX["nose"]] - clip.rest[sk.JOINT_INDEX["head"]]
    assert nose[0] > 0.05


def _amc_frame(asf_text_bones: dict[str, list[float]]) -> str:
    lines = [":FULLY-SPECIFIED", ":DEGREES", "1"]
    lines += [f"{k} " + " ".join(str(v) for v in vals) for k, vals in asf_text_bones.items()]
    return "\n".join(lines) + "\n"


def test_amc_knee_bend_of_90_degrees_is_a_right_angle(tmp_path):
    """All dofs zero but the left tibia's rx = 90 deg: the thigh and the shin meet at 90 deg
    (the knee's axis is x in its own frame, perpendicular to both bones in the CMU rest pose)."""
    asf = mocap.parse_asf(ASF.read_text())
    frame = {"root": [0, 20, 0, 0, 0, 0]}
    for name, bone in asf.bones.items():
        if name != "root" and bone.dof:
            frame[name] = [0.0] * len(bone.dof)
    frame["ltibia"] = [90.0]
    amc = tmp_path / "bend.amc"
    amc.write_text(_amc_frame(frame) + _amc_frame(frame).replace("\n1\n", "\n2\n"))
    p = mocap.import_asf_amc(ASF, amc).positions[0]
    thigh = sk.joint(p, "left_knee") - sk.joint(p, "left_hip")
    shin = sk.joint(p, "left_foot") - sk.joint(p, "left_knee")
    cos = thigh @ shin / np.linalg.norm(thigh) / np.linalg.norm(shin)
    assert abs(cos) < 1e-9
    # and the right leg, untouched, stays straight: thigh and shin parallel (the ASF's direction).
    thigh = sk.joint(p, "right_knee") - sk.joint(p, "right_hip")
    shin = sk.joint(p, "right_foot") - sk.joint(p, "right_knee")
    assert thigh @ shin / np.linalg.norm(thigh) / np.linalg.norm(shin) == pytest.approx(1.0, abs=1e-9)


HAND_BVH = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT A
  {
    OFFSET 0 -1 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 -1 0
    }
  }
}
MOTION
Frames: 1
Frame Time: 0.5
1 2 3 90 0 0 0 90 0
"""


def test_bvh_forward_kinematics_by_hand():
    """Root at (1, 2, 3) turned 90 deg about z; joint A 90 deg about x.
    A = root + Rz(90) (0, -1, 0) = (1, 2, 3) + (1, 0, 0) = (2, 2, 3).
    End = A + Rz(90) Rx(90) (0, -1, 0); Rx(90) (0, -1, 0) = (0, 0, -1), Rz leaves it: (2, 2, 2)."""
    h, motion, frame_time = mocap.parse_bvh(HAND_BVH)
    assert frame_time == 0.5 and h.names == ["Hips", "A", "A_end"] and h.parents == [-1, 0, 1]
    p, _ = mocap.bvh_world(h, motion)
    np.testing.assert_allclose(p[0], [[1, 2, 3], [2, 2, 3], [2, 2, 2]], atol=1e-12)


def test_bvh_channel_order_is_applied_as_listed():
    """Zrotation Xrotation Yrotation = Rz Rx Ry: with z = 90 and x = 90 on the root, the joint
    (0, -1, 0) goes to Rz(90) Rx(90) (0, -1, 0) = (0, 0, -1); the order Xrotation Zrotation would
    give Rx(90) Rz(90) (0, -1, 0) = Rx(90) (1, 0, 0) = (1, 0, 0)."""
    zx = HAND_BVH.replace("1 2 3 90 0 0 0 90 0", "0 0 0 90 90 0 0 0 0")
    p, _ = mocap.bvh_world(*mocap.parse_bvh(zx)[:2])
    np.testing.assert_allclose(p[0, 1], [0, 0, -1], atol=1e-12)
    xz = zx.replace(
        "Xposition Yposition Zposition Zrotation Xrotation",
        "Xposition Yposition Zposition Xrotation Zrotation",
    )
    p, _ = mocap.bvh_world(*mocap.parse_bvh(xz)[:2])
    np.testing.assert_allclose(p[0, 1], [1, 0, 0], atol=1e-12)


def test_real_bvh_limbs_have_the_file_offsets_as_lengths():
    clip = mocap.import_bvh(BVH, mocap.ACRNN_BVH_MAP, 0.01, fps=60.0)
    p = np.concatenate([clip.positions, clip.rest[None]])
    for side, ours in (("l", "left"), ("r", "right")):
        np.testing.assert_allclose(
            dist(p, f"{ours}_hip", f"{ours}_knee"),
            np.linalg.norm(bvh_offset(f"{side}Shin")) * 0.01,
            atol=1e-9,
        )
        np.testing.assert_allclose(
            dist(p, f"{ours}_knee", f"{ours}_foot"),
            np.linalg.norm(bvh_offset(f"{side}Foot")) * 0.01,
            atol=1e-9,
        )
        np.testing.assert_allclose(
            dist(p, f"{ours}_elbow", f"{ours}_hand"),
            np.linalg.norm(bvh_offset(f"{side}Hand")) * 0.01,
            atol=1e-9,
        )
        assert sk.joint(clip.rest, f"{ours}_shoulder")[1] * (1 if ours == "left" else -1) > 0.05
    # The soles are on the ground: the lowest ankle over the source frames one sole (a share of
    # the stature) above z = 0, so no kept frame goes below it; in the rest pose exactly.
    sole = mocap.SOLE_BELOW_ANKLE * clip.stature
    assert p[:-1, [10, 13], 2].min() >= sole - 1e-12
    assert clip.rest[[10, 13], 2].min() == pytest.approx(sole)


def test_bad_files_are_named_with_the_problem(tmp_path):
    short = tmp_path / "short.bvh"
    short.write_text(HAND_BVH.replace("Frames: 1", "Frames: 3"))
    with pytest.raises(mocap.MocapFormatError, match=r"short\.bvh.*3 frames of 9 channels but holds 1"):
        mocap.import_bvh(short, mocap.ACRNN_BVH_MAP, 0.01)
    amc = tmp_path / "missing.amc"
    amc.write_text("\n".join(line for line in AMC.read_text().splitlines() if not line.startswith("ltibia")))
    with pytest.raises(mocap.MocapFormatError, match=r"missing\.amc: frame 1: bone 'ltibia' needs 1 values"):
        mocap.import_asf_amc(ASF, amc)
    with pytest.raises(KeyError, match="no joint '.*'; joints: Hips, A, A_end"):
        mocap.import_bvh(_write(tmp_path, HAND_BVH), mocap.ACRNN_BVH_MAP, 0.01)


def _write(tmp_path, text):
    path = tmp_path / "hand.bvh"
    path.write_text(text)
    return path


def test_upright_stature_is_the_vertical_chain_by_hand():
    """Legs (0.45 + 0.40 and 0.47 + 0.40, mean 0.86) + spine 0.5 + neck-to-crown 0.25 = 1.61 m
    above the ankle, plus the ankle's height 0.039 of the stature: 1.61 / (1 - 0.039)."""
    lengths = np.ones(15)
    lengths[[2, 3, 4, 5, 6, 13]] = [0.45, 0.40, 0.47, 0.40, 0.5, 0.25]
    assert bodies.upright_stature(lengths) == pytest.approx(1.61 / 0.961)


def test_repose_keeps_directions_and_takes_the_body_lengths():
    walk = load_clip("walk")
    target = bodies.load_body("cmu02")
    out = bodies.repose(walk, target)
    rigid = [0, 1, 2, 3, 4, 5, 9, 10, 11, 12]  # hips, legs, arms: rigid in the source
    np.testing.assert_allclose(
        bodies.tree_lengths(out.positions)[:, rigid],
        np.tile(target.lengths[rigid], (walk.num_frames, 1)),
        rtol=1e-5,
    )
    a, b = bodies.tree_bones(walk.positions), bodies.tree_bones(out.positions)
    cos = np.sum(a * b, -1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)
    assert cos.min() > 1 - 1e-12
    # Same ground contact: the lowest joint as high as the source's, times the size ratio.
    ratio = target.lengths.sum() / bodies.tree_lengths(walk.rest_positions).sum()
    assert out.positions[..., 2].min() == pytest.approx(walk.positions[..., 2].min() * ratio)
    assert out.stature == pytest.approx(target.stature)


@pytest.mark.parametrize("height", [1.60, 1.95])
def test_scenario_body_and_height_make_that_person(height):
    subject = SubjectSpec(clip="walk", body="cmu02", height=height)
    clip = make_subject_clip(subject)
    target = bodies.load_body("cmu02").scaled(height)
    limbs = [2, 3, 9, 10]
    np.testing.assert_allclose(
        bodies.tree_lengths(clip.positions[0])[limbs], target.lengths[limbs], rtol=1e-5
    )
    assert clip.stature == pytest.approx(height)
    bad = Scenario(subject=SubjectSpec(clip="walk", body="nobody"))
    with pytest.raises(ValueError, match=r"subject.body = 'nobody' is not in models/bodies/bodies.json"):
        ValidateScenario(bad)


def test_shipped_bodies_are_real_people():
    people = bodies.load_bodies()
    assert len(people) >= 60
    statures = np.array([b.stature for b in people.values()])
    assert statures.min() > 1.4 and statures.max() < 2.0
    # Leg (thigh + shin) about 0.5 of the stature in every adult body (anthropometry: ~0.47-0.53).
    legs = np.array([(b.lengths[2] + b.lengths[3]) / b.stature for b in people.values()])
    assert np.all((legs > 0.42) & (legs < 0.58))


def _train_lifter():
    import importlib.util
    import sys

    path = Path(__file__).resolve().parents[1] / "scripts" / "train_lifter.py"
    spec = importlib.util.spec_from_file_location("train_lifter", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("train_lifter", module)
    spec.loader.exec_module(module)
    return module


def test_held_out_subjects_never_reach_training(tmp_path):
    """A corpus with clips of subjects 02 (held out) and 05: only 05's is trained on; the shipped
    cmu02_01 (subject 02) and the DeepMimic held-out clips are not either; 02's bodies are not
    among the training people."""
    tl = _train_lifter()
    walk = np.load(Path(__file__).resolve().parents[1] / "models" / "motions" / "cmu02_01.npz")
    rows = []
    for name, subject in (("cmu02_99", "02"), ("cmu05_01", "05")):
        np.savez(tmp_path / f"{name}.npz", **{**dict(walk), "subject": np.array(subject)})
        rows.append({"clip": name, "subject": subject})
    (tmp_path / "index.json").write_text(__import__("json").dumps({"clips": rows}))
    clips = tl.training_clips(tmp_path)
    stems = {Path(c).stem for c in clips}
    assert "cmu05_01" in stems and "cmu02_99" not in stems and "cmu02_01" not in stems
    assert not stems & set(tl.HELD_OUT_CLIPS)
    train, held, held_names = tl.split_people(bodies.BODIES_FILE)
    assert {"cmu02", "cmubvh002", "cmubvh013", "cmubvh090"} <= set(held_names)
    assert len(train) + len(held) == len(bodies.load_bodies())
    groups = tl.eval_groups(tmp_path, held)
    assert [Path(c).stem for c in groups["cmu02"][0]] == ["cmu02_99"] and groups["cmu02"][1] is None


def test_clips_command_names_source_and_licence(capsys):
    from ttl_drake.cli import main

    assert main(["clips"]) == 0
    out = capsys.readouterr().out
    entry = out[out.index("cmu02_01") :].split("\n")[:3]
    assert "cyun9601/CMU-MOCAP-Data" in entry[1] and "not resold" in entry[2] and "subject 02" in entry[2]
    assert main(["clips", "--bodies"]) == 0
    assert "cmubvh013" in capsys.readouterr().out


def test_a_scenario_clip_may_be_a_converted_file_anywhere(tmp_path):
    # The corpus's clips are not shipped: a scenario names their file (here a copy of a shipped
    # clip, which must give exactly that clip), and a missing file is named.
    from ttl_drake.motion.clips import MOTIONS_DIR

    copy = tmp_path / "corpus" / "my_walk.npz"
    copy.parent.mkdir()
    copy.write_bytes((MOTIONS_DIR / "walk.npz").read_bytes())
    by_name = make_subject_clip(SubjectSpec(clip="walk", height=1.7))
    by_file = make_subject_clip(SubjectSpec(clip=str(copy), height=1.7))
    np.testing.assert_array_equal(by_file.positions, by_name.positions)
    missing = tmp_path / "corpus" / "nothing.npz"
    with pytest.raises(FileNotFoundError, match="nothing.npz"):
        make_subject_clip(SubjectSpec(clip=str(missing)))
