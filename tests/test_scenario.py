"""Scenario files: the default loads; broken files fail before anything runs, naming the field."""

import pytest

from ttl_drake.scenario import (
    DEFAULT_SCENARIO,
    BlazePoseDetector,
    LoadScenario,
    ScenarioError,
    ThroughTheLens,
    Track,
    Turning,
    View,
    WalkPath,
    video_format,
)


def test_default_scenario_loads_with_paper_camera():
    s = LoadScenario()
    assert DEFAULT_SCENARIO.name == "default.yaml"
    assert (s.camera.width, s.camera.height) == (1280, 720)  # the paper's Zenmuse X3 video
    assert (s.camera.processing_width, s.camera.processing_height) == (304, 176)  # paper Sec. V
    assert s.duration == 20.0
    # The default is the paper's loop on rendered pixels, and shows both filming modes.
    assert isinstance(s.subject.path, Turning)
    assert isinstance(s.perception.detector, BlazePoseDetector)
    assert isinstance(s.flight, ThroughTheLens)
    assert any(isinstance(c, View) for c in s.flight.commands)
    assert any(isinstance(c, Track) for c in s.flight.commands)
    assert s.budget.preset == "paper"


def test_every_shipped_scenario_loads():
    from pathlib import Path

    for f in sorted((Path(DEFAULT_SCENARIO).parent).glob("*.yaml")):
        LoadScenario(f)


def test_tagged_union_selects_path_type():
    s = LoadScenario(data="subject: {path: !WalkPath {waypoints: [[0, 0], [3, 0], [3, 3]], speed: 1.2}}")
    assert isinstance(s.subject.path, WalkPath)
    assert s.subject.path.waypoints[2] == [3.0, 3.0]


@pytest.mark.parametrize(
    "data, field",
    [
        ("subject: {height: 2.5}", "subject.height"),  # outside the paper's 1.4-2.2 m
        ("subject: {heigth: 1.8}", "heigth"),  # unknown key (typo)
        ("camera: {fov_y_deg: wide}", "camera.fov_y_deg"),  # not a number
        ("subject: {path: !Flying {}}", "path"),  # unknown tag
        ("gimbal: {mount_offset: [0, 0]}", "gimbal.mount_offset"),  # wrong length
        ("flight: !ScriptedOrbit {altitude: 0.5}", "flight.altitude"),  # below the 1 m safety floor
        ("flight: !ScriptedOrbit {radius: 10, angular_rate_deg: 30}", "flight.max_speed"),  # 5.2 m/s > 1.5
        ("flight: !ThroughTheLens {min_altitude: 0.2}", "flight.min_altitude"),
        (
            "flight: !ThroughTheLens {tracking_intercept_horizons: [0.5, 0]}",
            "flight.tracking_intercept_horizons",
        ),
        ("flight: !ThroughTheLens {commands: [!View {at: 30}]}", r"flight.commands\[0\].at"),
        ("flight: !ThroughTheLens {commands: [!View {at: 3, zoom: 50}]}", r"flight.commands\[0\].zoom"),
        ("perception: {detector: !BlazePoseDetector {mode: tiny}}", "perception.detector.mode"),
        ("budget: {preset: fast}", "budget.preset"),
        ("camera: {processing_width: 2000}", "camera.processing_width"),
        ("subject: {path: !WalkPath {waypoints: [[0, 0]]}}", "subject.path.waypoints"),
        ("output: {video_codec: h264}", "output.video_codec"),
        ("output: {video_width: 640, video_height: 480}", "output.video_width"),  # 4:3 of a 16:9 camera
        ("output: {video_fps: 0}", "output.video_fps"),
        ("simulator: {integration_scheme: magic}", "simulator.integration_scheme"),
        ("duration: [1, 2]", "duration"),
    ],
)
def test_broken_scenario_names_the_field(data, field):
    with pytest.raises(ScenarioError, match=field if "\\" in field else field.replace(".", r"\.")):
        LoadScenario(data=data)


def test_missing_file_is_a_scenario_error(tmp_path):
    with pytest.raises(ScenarioError, match="not found"):
        LoadScenario(tmp_path / "nope.yaml")


def test_the_video_is_at_most_the_camera_s_size_and_rate():
    s = LoadScenario()
    assert video_format(s.output, s.camera) == ((640, 360), 15.0)  # the default: its own camera
    s = LoadScenario(data="camera: {width: 320, height: 180, fps: 10}")
    assert video_format(s.output, s.camera) == ((320, 180), 10.0)  # not sharper, not more often
    s = LoadScenario(data="output: {recording: true}")
    assert video_format(s.output, s.camera) == ((1280, 720), 30.0)  # a recording holds camera frames
