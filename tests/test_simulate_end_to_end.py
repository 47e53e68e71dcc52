"""End to end: `ttl-drake simulate` on a short scenario writes a complete, sensible run folder."""

import json

import cv2
import numpy as np
import pytest

from ttl_drake.cli import main
from ttl_drake.scenario import LoadScenario
from ttl_drake.simulate import run_simulation

# A ramp the vehicle can fly (within 2.5 m/s^2 and 5 m/s^3: the autopilot model flies it; a
# 0.5 s ramp asked for 3.4 m/s^2, which no real vehicle follows to 5 cm).
SHORT = """
duration: 2.0
camera: {width: 320, height: 180, processing_width: 160, processing_height: 90, fps: 15}
flight: {radius: 4.0, altitude: 2.5, ramp_time: 1.5}
"""


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    summary = run_simulation(LoadScenario(data=SHORT), out, progress=False)
    return out, summary


def test_run_folder_has_every_artefact(run):
    out, summary = run
    for name in ("camera.mp4", "signals.npz", "flight.png", "summary.json", "diagram.dot"):
        assert (out / name).stat().st_size > 0, name
    assert json.loads((out / "summary.json").read_text()) == summary
    video = cv2.VideoCapture(str(out / "camera.mp4"))
    frames = 0
    while video.read()[0]:
        frames += 1
    assert frames in (30, 31)  # 2 s at 15 fps
    assert int(video.get(cv2.CAP_PROP_FRAME_WIDTH)) == 320


def test_flight_matches_the_scripted_orbit(run):
    out, summary = run
    s = np.load(out / "signals.npz")
    state, subject = s["vehicle_state"], s["subject_position_W"]
    horizontal = np.linalg.norm(state[:, :2] - subject[0, :2], axis=1)
    # Radius and altitude from the scenario, by hand: the drone stays on the 4 m circle at 2.5 m.
    np.testing.assert_allclose(horizontal, 4.0, atol=0.05)
    np.testing.assert_allclose(state[:, 2], 2.5, atol=0.05)
    assert summary["tracking_error_m"]["rms"] < 0.05
    assert summary["drone_altitude_min_m"] >= 1.0  # the safety floor
    assert summary["drone_speed_max_mps"] <= 1.5
    assert summary["subject_fully_in_frame_fraction"] == 1.0  # the gimbal keeps the subject framed
    assert set(summary["ground_truth_shortcuts"]) >= {"flight", "gimbal_aim"}


def test_cli_rejects_a_broken_scenario_before_running(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("subject: {height: 3.1}\n")
    out = tmp_path / "out"
    assert main(["simulate", str(bad), "--out", str(out)]) == 2
    assert "subject.height" in capsys.readouterr().err
    assert not out.exists()


def test_the_video_camera_sees_the_camera_s_view_at_its_own_size_and_rate(tmp_path):
    from ttl_drake.diagrams import MakeSimDiagram

    data = SHORT.replace("duration: 2.0", "duration: 1.0").replace(
        "camera: {width: 320, height: 180, processing_width: 160, processing_height: 90, fps: 15}",
        "camera: {width: 640, height: 360, fps: 15}\n"
        "output: {video_width: 320, video_height: 180, video_fps: 7.5}",
    )
    scenario = LoadScenario(data=data)
    sim = MakeSimDiagram(scenario)
    context = sim.diagram.CreateDefaultContext()
    sim.SetInitialConditions(context)
    vehicle = sim.diagram.GetSubsystemByName("vehicle")
    vehicle_context = vehicle.GetMyContextFromRoot(context)
    full = vehicle.GetOutputPort("color_image").Eval(vehicle_context).data[:, :, :3].copy()
    small = vehicle.GetOutputPort("video_image").Eval(vehicle_context).data[:, :, :3].astype(int)
    assert full.shape == (360, 640, 3) and small.shape == (180, 320, 3)
    # The same view: the full frame averaged down to the video's size, to a few grey levels.
    reduced = cv2.resize(full, (320, 180), interpolation=cv2.INTER_AREA).astype(int)
    assert np.mean(np.abs(reduced - small)) < 4.0
    summary = run_simulation(scenario, tmp_path, progress=False)
    assert summary["video"] == {"size": [320, 180], "fps": 7.5}
    video = cv2.VideoCapture(str(tmp_path / "camera.mp4"))
    assert (int(video.get(cv2.CAP_PROP_FRAME_WIDTH)), int(video.get(cv2.CAP_PROP_FRAME_HEIGHT))) == (320, 180)
    frames = 0
    while video.read()[0]:
        frames += 1
    assert frames in (7, 8)  # 1 s at 7.5 fps
