"""Tests of the 2D-to-3D pose lifter (ttl_drake.perception.lifter) and its training script.

References are independent of the lifter's code: synthetic ground truth made here with the
project's camera model (``camera.project_points``, ``gimbal.camera_rotation``/``look_angles``,
``clips.sample``/``retarget_height``), hand-made windows, and a trivial depth-less baseline.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator
from pydrake.systems.sensors import CameraInfo

from ttl_drake.camera import intrinsic_matrix, project_points
from ttl_drake.localization.camera_pose_history import PoseHistory
from ttl_drake.motion import load_clip, retarget_height, sample
from ttl_drake.perception.lifter import (
    LIFTER_WEIGHTS,
    PoseLifter,
    Seq2SeqLifter,
    WindowMlpLifter,
    known_up,
    lift_window,
    load_lifter,
    save_lifter,
)
from ttl_drake.perception.messages import Skeleton2d, Skeleton3d
from ttl_drake.skeleton import mid_hip, mid_shoulder
from ttl_drake.world.gimbal import camera_rotation, look_angles

REPO = Path(__file__).resolve().parents[1]
TRAIN_SCRIPT = REPO / "scripts" / "train_lifter.py"
K = intrinsic_matrix(CameraInfo(1280, 720, np.radians(50.0)))

# Held-out motions (never trained on): the DeepMimic clips and CMU subject 02's walk on its own
# skeleton. Bounds from references worked out apart from the weights: the lifted pose must remove
# at least 40 % of the error of a lift that knows nothing about depth (``flat_baseline``), and
# stay within 0.12 m per joint (a sanity bound, 2.7x the paper-level 45 mm target; the accuracy
# itself is measured by scripts/eval_lifter.py, a benchmark, not a test).
HELD_OUT_CLIPS = ("dance_b", "spin", "kick", "cmu02_01")
MAX_HELD_OUT_MPJPE_M = 0.12
MAX_SHARE_OF_FLAT_BASELINE = 0.6


def _train_lifter_module():
    spec = importlib.util.spec_from_file_location("train_lifter", TRAIN_SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("train_lifter", module)  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def drone_view(clip_name, height, distance, cam_height, bearing, rate, n_frames, t0=0.0, poses=None):
    """Ground truth made here: the clip at ``rate`` Hz seen from a hovering drone whose gimbal
    aims at the subject's mean joint each frame. Returns uv (F, 14, 2), p_C (F, 14, 3) and the
    world's up in camera coordinates (F, 3): R_CW's z column, written out from the camera pose.
    A list given as ``poses`` receives each frame's X_WC."""
    clip = retarget_height(load_clip(clip_name), height)
    times = t0 + np.arange(n_frames) / rate
    p_W = np.array([sample(clip, t) for t in times])
    centre0 = p_W[0].mean(axis=0)
    p_cam = centre0 + np.array(
        [distance * np.cos(bearing), distance * np.sin(bearing), cam_height - centre0[2]]
    )
    uvs, pcs, ups = [], [], []
    for p in p_W:
        X_WC = RigidTransform(camera_rotation(*look_angles(p_cam, p.mean(axis=0))), p_cam)
        uv, _ = project_points(K, X_WC, p)
        uvs.append(uv)
        pcs.append(X_WC.inverse().multiply(p.T).T)
        ups.append(X_WC.rotation().inverse().multiply([0.0, 0.0, 1.0]))
        if poses is not None:
            poses.append(X_WC)
    return np.array(uvs), np.array(pcs), np.array(ups)


def scaled_mpjpe(pred_normalized, truth):
    """MPJPE [m] after scaling the normalized prediction to the mean-centred truth (least squares)."""
    g = truth - truth.mean(axis=0)
    s = np.sum(pred_normalized * g) / np.sum(pred_normalized * pred_normalized)
    return float(np.mean(np.linalg.norm(s * pred_normalized - g, axis=1)))


def flat_baseline(uv):
    """The trivial lift: the 2D pose with zero depth, normalized (no 3D knowledge at all)."""
    p = np.column_stack([uv, np.zeros(len(uv))])
    p -= p.mean(axis=0)
    return p / p.std()


@pytest.fixture(scope="module")
def shipped():
    torch.set_num_threads(1)
    if not LIFTER_WEIGHTS.is_file():
        pytest.fail(f"shipped weights {LIFTER_WEIGHTS} missing: run scripts/train_lifter.py")
    return load_lifter()


def test_training_script_runs_end_to_end(tmp_path):
    """A few steps of a tiny model, twice with the same seed: it runs and it is deterministic."""
    states = []
    for run in ("a", "b"):
        out = tmp_path / run
        cmd = [sys.executable, str(TRAIN_SCRIPT), "--steps", "3", "--batch", "8", "--width", "16"]
        cmd += ["--eval-every", "2", "--eval-windows", "8", "--seed", "5", "--quiet", "--out", str(out)]
        subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=REPO, timeout=120)
        for name in ("lifter.pt", "learning_curve.png", "README.md"):
            assert (out / name).is_file(), name
        model = load_lifter(out / "lifter.pt")
        assert isinstance(model, WindowMlpLifter) and model.width == 16 and model.window == 10
        assert "dance_b" in (out / "README.md").read_text()
        states.append(model.state_dict())
    for key, value in states[0].items():
        assert torch.equal(value, states[1][key]), key


def test_a_last_frame_lifter_is_trained_against_the_last_frame():
    # The window MLP outputs the last frame only: its loss must compare it with the last frame,
    # not broadcast it against every frame of the window (it then learns the window's mean pose).
    tl = _train_lifter_module()
    target = torch.randn(4, 10, 14, 3)
    assert float(tl.lifter_loss(target[:, -1:], target)) < 1e-3
    assert float(tl.lifter_loss(target.mean(dim=1, keepdim=True), target)) > 0.5
    assert float(tl.lifter_loss(target, target)) < 1e-3  # the seq2seq lifter's whole window


def test_output_is_normalized():
    torch.manual_seed(0)
    model = Seq2SeqLifter(hidden_size=16).eval()
    uv, _, _ = drone_view("walk", 1.8, 6.0, 3.0, 0.5, 15.0, model.window)
    y = lift_window(model, uv)
    assert y.shape == (14, 3)
    np.testing.assert_allclose(y.mean(axis=0), 0.0, atol=1e-9)
    assert np.sqrt(np.mean(y**2)) == pytest.approx(1.0, abs=1e-9)  # std over all 42 coordinates
    # The 2D input is normalized first: the same pose shifted and magnified lifts the same.
    np.testing.assert_allclose(lift_window(model, 3.0 * uv + 100.0), y, atol=1e-5)


def test_missing_weights_name_the_file(tmp_path):
    path = tmp_path / "nowhere" / "lifter.pt"
    with pytest.raises(FileNotFoundError, match=str(path)):
        load_lifter(path)


def test_mismatched_weights_name_the_file(tmp_path):
    path = tmp_path / "lifter.pt"
    save_lifter(Seq2SeqLifter(hidden_size=32), path)
    data = torch.load(path, weights_only=True)
    data["config"]["hidden_size"] = 16  # config no longer matches the tensors
    torch.save(data, path)
    with pytest.raises(ValueError, match=str(path)):
        load_lifter(path)
    save_lifter(Seq2SeqLifter(hidden_size=16), path)
    data = torch.load(path, weights_only=True)
    data["config"]["joint_names"] = data["config"]["joint_names"][::-1]
    torch.save(data, path)
    with pytest.raises(ValueError, match="joint_names"):
        load_lifter(path)


def test_training_geometry_matches_project_camera():
    """The training script's vectorized camera and clip sampling equal the project's own."""
    tl = _train_lifter_module()
    R = tl.camera_rotations(np.array([0.3, -2.0]), np.array([-0.4, 0.2]))
    np.testing.assert_allclose(R[0], camera_rotation(0.3, -0.4).matrix(), atol=1e-12)
    np.testing.assert_allclose(R[1], camera_rotation(-2.0, 0.2).matrix(), atol=1e-12)
    np.testing.assert_allclose(tl.FOCAL, K[0, 0])
    np.testing.assert_allclose(tl.CENTER, K[:2, 2])
    bank = tl.ClipBank(["walk"])  # a closed loop: wraps like clips.sample(loop=True)
    t = np.array([0.0, 0.37, 1.9, 3.3])
    expected = np.array([sample(bank.clips[0], ti) for ti in t])
    np.testing.assert_allclose(bank.positions(0, t), expected, atol=1e-12)
    assert not set(tl.HELD_OUT_CLIPS) & {n for n in tl.available_clips() if n not in tl.HELD_OUT_CLIPS}


def _held_out_views(shipped, clip_name):
    """Windows of a held-out clip from six drone viewpoints: (uv, up, p_C of the last frame)."""
    rng = np.random.default_rng(3)
    for _ in range(6):
        uv, p_C, up = drone_view(
            clip_name,
            height=rng.uniform(1.5, 2.0),
            distance=rng.uniform(4.0, 9.0),
            cam_height=rng.uniform(1.5, 5.0),
            bearing=rng.uniform(0, 2 * np.pi),
            rate=rng.uniform(8.0, 25.0),
            n_frames=3 * shipped.window,
        )
        for end in range(shipped.window, len(uv) + 1, 4):
            yield uv[end - shipped.window : end], up[end - shipped.window : end], p_C[end - 1]


@pytest.mark.parametrize("clip_name", HELD_OUT_CLIPS)
def test_shipped_weights_accuracy_on_held_out_clip(shipped, clip_name):
    """Held-out motion, exact 2D, a few drone viewpoints: MPJPE of the lifted last frame."""
    errors, baseline = [], []
    for uv, up, truth in _held_out_views(shipped, clip_name):
        errors.append(scaled_mpjpe(lift_window(shipped, uv, up=up), truth))
        baseline.append(scaled_mpjpe(flat_baseline(uv[-1]), truth))
    mpjpe = float(np.mean(errors))
    assert mpjpe < MAX_HELD_OUT_MPJPE_M
    assert mpjpe < MAX_SHARE_OF_FLAT_BASELINE * float(np.mean(baseline))


def test_knowing_which_way_is_up_makes_the_shipped_lift_better(shipped):
    """The same held-out windows lifted with and without the camera's up: against the truth,
    the up input must help (it tells leaning from a view from above), and without it the lift
    must still be usable (footage without attitude: the bounds above, on the pooled clips)."""
    if not shipped.use_gravity:
        pytest.skip("the shipped weights have no up input")
    with_up, without, baseline = [], [], []
    for clip_name in HELD_OUT_CLIPS:
        for uv, up, truth in _held_out_views(shipped, clip_name):
            with_up.append(scaled_mpjpe(lift_window(shipped, uv, up=up), truth))
            without.append(scaled_mpjpe(lift_window(shipped, uv), truth))
            baseline.append(scaled_mpjpe(flat_baseline(uv[-1]), truth))
    assert np.mean(with_up) < 0.95 * np.mean(without)
    assert np.mean(without) < MAX_HELD_OUT_MPJPE_M
    assert np.mean(without) < MAX_SHARE_OF_FLAT_BASELINE * np.mean(baseline)


def test_the_training_windows_up_is_the_way_a_walker_stands():
    # Independent of the camera code: a walking body's torso (hips to shoulders) points up, so in
    # camera coordinates it must lie along the windows' up vector, mirrored windows included.
    tl = _train_lifter_module()
    noise = tl.NoiseModel(mirror_probability=0.5)
    data = tl.synth_windows(tl.ClipBank(["walk"]), np.random.default_rng(4), 256, 10, noise)
    torso = mid_shoulder(data["p_C"]) - mid_hip(data["p_C"])
    cos = np.sum(torso * data["up_C"], axis=-1) / np.linalg.norm(torso, axis=-1)
    np.testing.assert_allclose(np.linalg.norm(data["up_C"], axis=-1), 1.0, atol=1e-9)
    assert np.mean(cos > 0.9) > 0.95, np.percentile(cos, [1, 50])
    # Sideways, the gimbal's roll tilts both the same way: a mirrored window must mirror its up
    # too (measured 0.80 with it, -0.08 without).
    sideways = (torso / np.linalg.norm(torso, axis=-1, keepdims=True))[..., 0]
    assert np.corrcoef(sideways.ravel(), data["up_C"][..., 0].ravel())[0, 1] > 0.5


def test_a_window_with_an_unknown_up_is_lifted_without_any():
    up = np.tile([0.0, -0.6, 0.8], (2, 3, 1))  # two windows of three frames
    up[1, 1] = np.nan  # one frame of the second window has no attitude
    up[0] *= 2.0  # not unit length: normalized
    out = known_up(up, (2, 3))
    np.testing.assert_allclose(out[0], np.tile([0.0, -0.6, 0.8], (3, 1)))
    np.testing.assert_array_equal(out[1], 0.0)  # the whole window: training had all or none
    with pytest.raises(ValueError, match="shape"):
        known_up(up, (2, 4))
    # A network without the up input gives the same lift whatever up says.
    torch.manual_seed(0)
    old = Seq2SeqLifter(hidden_size=8, window=3).eval()
    uv = np.random.default_rng(0).normal(size=(3, 14, 2))
    np.testing.assert_array_equal(lift_window(old, uv, up=up[0]), lift_window(old, uv))


def _detections(uv, rate, t0=0.0):
    return [
        Skeleton2d(
            uv=uv[k],
            confidence=np.ones(14),
            observed=np.ones(14, bool),
            person_found=True,
            time=t0 + k / rate,
        )
        for k in range(len(uv))
    ]


def test_pose_lifter_system(shipped):
    """Detections at 7.5 Hz sampled by a 30 Hz PoseLifter through a Simulator."""
    W, rate, period = shipped.window, 7.5, 1.0 / 30.0
    poses = []
    uv, p_C, up = drone_view("dance_b", 1.75, 6.0, 3.0, 2.0, rate, W + 2, t0=0.4, poses=poses)
    dets = _detections(uv, rate)
    dut = PoseLifter(shipped, period=period, max_misses=3)
    context = dut.CreateDefaultContext()
    port = dut.GetInputPort("joints_2d")
    out = dut.GetOutputPort("pose_3d_normalized")
    # The navigation's camera pose at each capture time, as CameraPoseHistory stores it.
    history = PoseHistory()
    for det, X_WC in zip(dets, poses, strict=True):
        history = history.appended(det.time, X_WC.rotation().matrix(), X_WC.translation(), horizon=10.0)
    dut.GetInputPort("camera_pose_history").FixValue(context, history)
    assert isinstance(out.Eval(context), Skeleton3d) and not out.Eval(context).valid
    sim = Simulator(dut, context)

    def feed(det):
        # Four updates (t, t + 1/30, ...) see each detection before the next one arrives: it
        # must count once, so the window fills at the W-th detection, not the (W/4)-th.
        port.FixValue(context, det)
        sim.AdvanceTo(det.time + 1.0 / rate - 1e-4)
        return out.Eval(context)

    for k, det in enumerate(dets[: W - 1]):
        assert not feed(det).valid, f"valid after only {k + 1} detections"
    pose = feed(dets[W - 1])
    assert pose.valid and pose.time == pytest.approx(dets[W - 1].time)
    # The window's attitudes reached the network: the lift is the one made with them.
    np.testing.assert_allclose(pose.joints, lift_window(shipped, uv[:W], up=up[:W]), atol=1e-9)
    if shipped.use_gravity:
        assert np.abs(pose.joints - lift_window(shipped, uv[:W])).max() > 1e-3
    assert pose.depth_bias == shipped.depth_bias  # localization divides by the weights' own
    np.testing.assert_allclose(pose.joints.mean(axis=0), 0.0, atol=1e-9)
    # One frame of a held-out clip: a looser bound than the averages above.
    assert scaled_mpjpe(pose.joints, p_C[W - 1]) < 0.110

    # Misses: the last pose is kept (still valid) for max_misses - 1 frames without a person,
    # and invalidated at the max_misses-th; then it takes W fresh detections again.
    t = dets[W - 1].time
    last = pose.joints.copy()
    for miss in range(1, 4):
        nobody = Skeleton2d(uv=uv[W - 1], person_found=False, time=t + miss / rate)
        pose = feed(nobody)
        np.testing.assert_array_equal(pose.joints, last)
        assert pose.valid == (miss < 3), miss
    restart = _detections(uv, rate, t0=t + 4 / rate)
    for det in restart[: W - 1]:
        assert not feed(det).valid
    assert feed(restart[W - 1]).valid


def test_pose_lifter_gap_restarts_window(shipped):
    """A gap longer than max_frame_interval between detections starts a new window."""
    W, rate = shipped.window, 15.0
    uv, _, _ = drone_view("walk", 1.75, 6.0, 3.0, 0.0, rate, 2 * W)
    dut = PoseLifter(shipped, period=1.0 / 30.0, max_frame_interval=0.3)
    context = dut.CreateDefaultContext()
    sim = Simulator(dut, context)
    port, out = dut.GetInputPort("joints_2d"), dut.GetOutputPort("pose_3d_normalized")
    dets = _detections(uv, rate)
    late = [Skeleton2d(d.uv, d.confidence, d.observed, True, d.time + 1.0) for d in dets[W - 2 :]]
    for det in dets[: W - 2] + late[: W - 1]:  # W - 2 frames, 1 s pause, then W - 1 more
        port.FixValue(context, det)
        sim.AdvanceTo(det.time + 1.0 / rate - 1e-4)
    assert not out.Eval(context).valid  # the 1 s gap dropped the first W - 2 frames
    port.FixValue(context, late[W - 1])
    sim.AdvanceTo(late[W - 1].time + 1.0 / rate - 1e-4)
    assert out.Eval(context).valid


def test_both_architectures_round_trip_and_an_unknown_one_is_named(tmp_path):
    path = tmp_path / "lifter.pt"
    torch.manual_seed(0)
    mlp = WindowMlpLifter(window=4, width=16, blocks=1).eval()
    save_lifter(mlp, path)
    back = load_lifter(path)
    assert isinstance(back, WindowMlpLifter) and back.config() == mlp.config()
    uv, up = torch.randn(2, 4, 14, 2), torch.randn(2, 4, 3)
    with torch.inference_mode():
        torch.testing.assert_close(back(uv, None, up), mlp(uv, None, up))
    data = torch.load(path, weights_only=True)
    data["config"]["architecture"] = "transformer"
    torch.save(data, path)
    with pytest.raises(ValueError, match="transformer"):
        load_lifter(path)
    # Files from before the MLP have no architecture key: they are seq2seq weights.
    save_lifter(Seq2SeqLifter(hidden_size=8), path)
    data = torch.load(path, weights_only=True)
    del data["config"]["architecture"]
    torch.save(data, path)
    assert isinstance(load_lifter(path), Seq2SeqLifter)


def test_depth_bias_travels_with_the_weights(tmp_path):
    # Older files have none (1.0); a stored one is read back; an implausible one is refused.
    path = tmp_path / "lifter.pt"
    model = Seq2SeqLifter(hidden_size=16)
    save_lifter(model, path)
    assert load_lifter(path).depth_bias == 1.0
    data = torch.load(path, weights_only=True)
    del data["config"]["depth_bias"]
    torch.save(data, path)
    assert load_lifter(path).depth_bias == 1.0
    model.depth_bias = 1.039
    save_lifter(model, path)
    assert load_lifter(path).depth_bias == pytest.approx(1.039)
    data["config"]["depth_bias"] = 3.0
    torch.save(data, path)
    with pytest.raises(ValueError, match="depth_bias"):
        load_lifter(path)


def test_the_traced_single_window_path_is_the_forward_pass():
    # An invariance check: the trace must compute what the module computes, and must not join
    # the module's state (save_lifter writes the state dict).
    model = Seq2SeqLifter(window=4, hidden_size=8)
    uv = torch.randn(1, 4, 14, 2)
    observed = torch.rand(1, 4, 14) > 0.2
    keys = set(model.state_dict())
    with torch.inference_mode():
        traced = model.infer(uv, observed)
        eager = model(uv, observed)
    torch.testing.assert_close(traced, eager)
    assert set(model.state_dict()) == keys
    with torch.no_grad():
        model.head.bias.add_(0.3)  # weights changed in place: the trace follows
    with torch.inference_mode():
        torch.testing.assert_close(model.infer(uv, observed), model(uv, observed))
