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
