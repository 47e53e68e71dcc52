"""`ttl-drake localize`: a recording written by the simulation, localized offline with BlazePose."""

import json
from pathlib import Path

import numpy as np
import pytest

from ttl_drake.cli import main
from ttl_drake.errors import EXIT_NO_FIX
from ttl_drake.localization.offline import LoadRecording, LocalizeRecording, RecordingError
from ttl_drake.scenario import LoadScenario
from ttl_drake.simulate import run_simulation

# The README's example flight (a standing 1.8 m subject, the sideways manoeuvre), at 10 fps.
EXAMPLE = Path(__file__).resolve().parents[1] / "diagrams" / "localize_example.yaml"


def _scenario():
    scenario = LoadScenario(EXAMPLE)
    scenario.camera.fps = 10
    return scenario


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    run_simulation(_scenario(), out, progress=False)
    return out / "recording"


def test_recording_format(recording):
    rec = LoadRecording(recording)
    assert len(rec.times) == 91 or len(rec.times) == 90  # 9 s at 10 fps
    assert rec.size == (640, 360) and rec.ground_truth is not None
    # Intrinsics of a 50 deg vertical field of view at 360 px, by hand.
    assert rec.K[1, 1] == pytest.approx(180 / np.tan(np.radians(25)))
    assert rec.image(0).shape == (360, 640, 3)


def test_localize_recording_with_blazepose(recording, tmp_path):
    summary = LocalizeRecording(recording, tmp_path, mode="crop", progress=False)
    assert summary["person_found_fraction"] > 0.9
    assert summary["localized_fraction"] > 0.2
    assert summary["position_error_m"]["median"] < 0.8  # real detector on rendered frames
    assert abs(summary["height_estimate_m"] - 1.8) < 0.35
    assert (tmp_path / "localization.csv").read_text().splitlines()[0] == "t,x,y,z,height,status"
    assert json.loads((tmp_path / "summary.json").read_text()) == summary


def test_broken_recording_is_named(tmp_path, capsys):
    (tmp_path / "camera.json").write_text('{"width": 640}')
    with pytest.raises(RecordingError, match="camera.json"):
        LoadRecording(tmp_path)
    assert main(["localize", str(tmp_path), "--quiet"]) == 2
    assert "camera.json" in capsys.readouterr().err


def _write(folder, camera=None, poses=None, ground_truth=None):
    """A two-frame recording written by hand; each argument replaces one part with a broken one."""
    folder.mkdir(parents=True, exist_ok=True)
    good_camera = {"width": 64, "height": 48, "fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5}
    (folder / "camera.json").write_text(json.dumps({**good_camera, **(camera or {})}))
    header = "frame,t,x,y,z,qw,qx,qy,qz\n"
    rows = poses or ["0,0.0,0,0,2,1,0,0,0", "1,0.1,0.1,0,2,1,0,0,0"]
    (folder / "poses.csv").write_text(header + "\n".join(rows) + "\n")
    if ground_truth is not None:
        (folder / "ground_truth.csv").write_text("t,x,y,z,height\n" + "\n".join(ground_truth) + "\n")
    return folder


@pytest.mark.parametrize(
    "broken, message",
    [
        (dict(camera={"fx": float("nan")}), "fx, fy must be positive"),
        (dict(camera={"fy": -50.0}), "fx, fy must be positive"),
        (dict(camera={"width": 0}), "width and height must be positive integers"),
        (dict(camera={"height": -48}), "width and height must be positive integers"),
        (dict(camera={"width": 64.5}), "width and height must be positive integers"),
        (dict(poses=["0,0.0,0,0,2,1,0,0,0", "1,nan,0,0,2,1,0,0,0"]), r"row 2: time nan is not finite"),
        (dict(poses=["0,0.0,0,0,2,1,0,0,0", "1,inf,0,0,2,1,0,0,0"]), "is not finite"),
        (dict(poses=["0,0.2,0,0,2,1,0,0,0", "1,0.1,0,0,2,1,0,0,0"]), "row 2: times must increase"),
        (
            dict(poses=["-1,0.0,0,0,2,1,0,0,0", "0,0.1,0,0,2,1,0,0,0"]),
            r"row 1: frame -1.0 must be a whole number",
        ),
        (dict(poses=["0,0.0,0,0,2,1,0,0,0", "1.5,0.1,0,0,2,1,0,0,0"]), "frame 1.5 must be a whole number"),
        (dict(poses=["3,0.0,0,0,2,1,0,0,0", "3,0.1,0,0,2,1,0,0,0"]), "frame numbers must increase"),
        (dict(poses=["0,0.0,0,0,2,1,0,0", "1,0.1,0,0,2,1,0,0,0"]), "row 1: 8 values, expected 9"),
        (dict(poses=["0,0.0,0,0,2,1,0,0,0", "1,,0,0,2,1,0,0,0"]), r"row 2: t = '' is not a number"),
        (
            dict(ground_truth=["0.5,0,0,1,1.8", "0.2,0,0,1,1.8"]),
            "ground_truth.csv row 2: times must increase",
        ),
        (dict(ground_truth=["0.0,0,nan,1,1.8"]), "ground_truth.csv row 1: values must be finite"),
    ],
)
def test_a_broken_recording_names_the_file_the_row_and_the_problem(tmp_path, broken, message):
    with pytest.raises(RecordingError, match=message):
        LoadRecording(_write(tmp_path / "rec", **broken))


def test_the_hand_written_recording_itself_loads(tmp_path):
    rec = LoadRecording(_write(tmp_path / "rec", ground_truth=["0.0,0,0,1,1.8", "0.1,0,0,1,1.8"]))
    assert rec.size == (64, 48) and list(rec.frames) == [0, 1] and rec.K[0, 2] == 31.5


def test_the_ground_truth_is_the_pelvis_and_a_v1_file_is_read_as_the_centroid(tmp_path, recording):
    rec = LoadRecording(recording)
    # The simulation's recording: pelvis, stature, centroid; the pelvis is the hips' midpoint,
    # below the centroid of the 14 joints for a standing person.
    assert rec.ground_truth.shape[1] == 8 and np.all(np.isfinite(rec.ground_truth))
    assert np.all(rec.ground_truth[:, 3] < rec.ground_truth[:, 7])
    # A v1 file (t, centroid, height) loads: no pelvis, the centroid in its own columns.
    v1 = LoadRecording(_write(tmp_path / "v1", ground_truth=["0.0,1,2,1.1,1.8", "0.1,1,2,1.1,1.8"]))
    assert np.all(np.isnan(v1.ground_truth[:, 1:4]))
    np.testing.assert_array_equal(v1.ground_truth[0, [0, 4, 5, 6, 7]], [0.0, 1.8, 1, 2, 1.1])


def test_frames_are_decoded_lazily_in_any_order_and_their_size_is_checked(tmp_path):
    import cv2

    from ttl_drake.localization.offline import FrameSource

    folder = tmp_path / "rec"
    folder.mkdir()
    writer = cv2.VideoWriter(str(folder / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 30, (64, 48))
    for n in range(40):
        frame = np.zeros((48, 64, 3), np.uint8)
        frame[:, : n + 1] = 255  # frame n: the first n + 1 columns white
        writer.write(frame)
    writer.release()
    source = FrameSource(folder, np.arange(40), (64, 48))
    for n in (0, 1, 25, 3, 39, 39):  # forward, back (a seek), the same frame again
        white = int(np.sum(source.image(n)[24, :, 0] > 128))
        assert white == n + 1, (n, white)
    with pytest.raises(RecordingError, match=r"frame 0 is 64 x 48 px but camera.json says 80 x 48"):
        FrameSource(folder, np.arange(40), (80, 48)).image(0)
    with pytest.raises(RecordingError, match="ends after 40 frames; poses.csv asks for frame 45"):
        FrameSource(folder, np.array([45])).image(0)


def test_a_recording_without_a_fix_says_why(tmp_path, capsys):
    import cv2

    # The case: 15 frames at 60 fps (0.23 s) with metres of camera travel, here with no
    # person in them either.
    rows = [f"{i},{i / 60:.6f},{0.4 * i:.3f},0,2,0.5,-0.5,0.5,-0.5" for i in range(15)]
    folder = _write(tmp_path / "rec", poses=rows)
    (folder / "frames").mkdir()
    for i in range(15):
        cv2.imwrite(str(folder / "frames" / f"{i:06d}.png"), np.full((48, 64, 3), 90, np.uint8))
    assert main(["localize", str(folder), "--quiet", "--out", str(tmp_path / "out")]) == EXIT_NO_FIX
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["localized_fraction"] == 0.0
    reasons = summary["no_fix"]["reasons"]
    assert reasons[0] == "a person was found in only 0 % of the frames"
    # At 60 fps every 2nd frame is used (the lifter's 1/30 s spacing): 8 frames, where the lifter's
    # window and a scale window need 10 + 15.
    assert reasons[1] == (
        "the recording has 8 frames to use (every 2nd of 15); a first fix needs at least 25: 10 for the "
        "lifter's window, then 15 poses for a scale window"
    )
    assert summary["no_fix"]["camera_travel_m"] == pytest.approx(5.6)
    assert "no fix. Why:" in capsys.readouterr().err
