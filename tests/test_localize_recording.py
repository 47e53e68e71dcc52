"""`ttl-drake localize`: a recording written by the simulation, localized offline with BlazePose."""

import json

import numpy as np
import pytest

from ttl_drake.cli import main
from ttl_drake.localization.offline import LoadRecording, LocalizeRecording, RecordingError
from ttl_drake.scenario import LoadScenario
from ttl_drake.simulate import run_simulation

SCENARIO = """
duration: 9.0
camera: {width: 640, height: 360, processing_width: 304, processing_height: 176, fps: 10}
subject: {clip: walk, height: 1.8, path: !Standing {}}
perception: {detector: !ProjectedDetector {noise_px: 0.5}}
flight: !ThroughTheLens {start_distance: 4.5}
output: {video: false, recording: true}
"""


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    run_simulation(LoadScenario(data=SCENARIO), out, progress=False)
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
