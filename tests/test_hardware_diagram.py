"""The hardware diagram (the sim pipeline around the MAVLink vehicle block) against the emulator:
a closed loop from a video file source, and a clean failsafe when the vehicle goes away."""

import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from mavlink_emulator import VehicleEmulator

from ttl_drake.fly import EXIT_FLIGHT_ENDED_BADLY, exit_code, fly, hardware_scenario
from ttl_drake.scenario import LoadScenario, ScenarioError

PHOTO = Path("/usr/share/doc/opencv-doc/examples/data/messi5.jpg")


@pytest.fixture
def video(tmp_path):
    """A 6 s video of a real person (Debian's opencv-doc photo), at the camera's size."""
    if not PHOTO.exists():
        pytest.skip("apt-get install opencv-doc (CI installs it)")
    frame = cv2.resize(cv2.imread(str(PHOTO)), (640, 360))
    path = tmp_path / "person.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10, (640, 360))
    for _ in range(60):
        writer.write(frame)
    writer.release()
    return path


def _scenario(video, duration):
    s = LoadScenario(
        data=f"""
duration: {duration}
camera: {{width: 640, height: 360, processing_width: 304, processing_height: 176, fps: 10}}
budget: {{preset: measured}}
flight: !ThroughTheLens {{init_start: 0.5}}
"""
    )
    return hardware_scenario(s, url="udpin:127.0.0.1:0", video=str(video), video_pace="sim", video_loop=True)


def _emulate_vehicle(monkeypatch, stop_after=None) -> list:
    """Starts an emulated vehicle (hovering at 2 m in GUIDED) on the port the hardware block opens
    when fly() builds it; optionally stops it ``stop_after`` seconds later."""
    from ttl_drake.hardware import diagram as hw_diagram

    emulators = []
    original = hw_diagram.MakeHardwareVehicle

    def make_and_start(*args, **kwargs):
        block = original(*args, **kwargs)
        port = block.GetSubsystemByName("mavlink_vehicle").link.local_port
        emu = VehicleEmulator(port, position_ned=(0, 0, -2.0), armed=True, mode="GUIDED").start()
        emulators.append(emu)
        if stop_after is not None:
            threading.Timer(stop_after, emu.stop).start()
        return block

    monkeypatch.setattr(hw_diagram, "MakeHardwareVehicle", make_and_start)
    return emulators


def test_hardware_diagram_flies_the_pipeline_against_the_emulator(video, tmp_path, monkeypatch):
    emulators = _emulate_vehicle(monkeypatch)
    try:
        summary = fly(_scenario(video, 6.0), tmp_path, wait=5.0, progress=False)
    finally:
        for emu in emulators:
            emu.stop()
    emu = emulators[0]
    assert not emu.errors, emu.errors
    assert summary["connected"] and summary["released_to_hold"]
    assert summary["link"]["gimbal_protocol"] in ("v2", "mount")
    # The pipeline streamed position targets (the initialization manoeuvre), all above the floor.
    assert len(emu.targets) > 40 and emu.rejected_targets == 0
    assert all(t["z"] <= -1.0 + 1e-6 for t in emu.targets)
    # The sideways manoeuvre is a 1.2 m arc about a guess 5 m ahead (ViewpointMapper): its chord
    # is 2 * 5 sin(1.2 / 10) = 1.197 m; the airframe is 10 cm behind the camera and turns 14 deg.
    moved = np.linalg.norm(np.array(emu.state()["p"][:2]) - [0.0, 0.0])
    chord = 2 * 5.0 * np.sin(1.2 / 10.0)
    loop = summary["loop"]
    if loop["behind_updates"] == 0 and loop["stalls"] == 0:
        assert abs(moved - chord) < 0.1, moved
    else:
        # On a loaded machine the loop fell behind real time and braked to hold for it (reported,
        # tests/test_autopilot_promises.py checks the rule): the manoeuvre is shorter, never longer.
        assert 0.05 < moved < chord + 0.1, (moved, loop)
    assert (tmp_path / "camera.mp4").stat().st_size > 0
    # The run folder matches the simulation's: signals, timeline, plot; the outcome is clean.
    signals = np.load(tmp_path / "signals.npz")
    for key in ("vehicle_state", "setpoint", "gimbal_angles", "localization", "link_phase", "targets_sent_t"):
        assert key in signals and len(signals[key]), key
    assert (tmp_path / "flight.png").stat().st_size > 0 and "phase engaged" in (
        tmp_path / "timeline.csv"
    ).read_text()
    assert summary["outcome"]["ok"] and exit_code(summary) == 0
    assert summary["setpoint_interval_ms"]["p99"] <= 75, summary["setpoint_interval_ms"]


def test_vehicle_lost_mid_flight_ends_in_a_clean_failsafe(video, tmp_path, monkeypatch):
    # The vehicle disappears about 2 s into the flight (after ~1 s of connecting).
    _emulate_vehicle(monkeypatch, stop_after=3.0)
    start = time.monotonic()
    summary = fly(_scenario(video, 5.0), tmp_path, wait=5.0, progress=False)
    assert time.monotonic() - start < 20
    assert summary["link_lost_count"] >= 1
    assert "hold" in summary["link"]["phase"] and not summary["link"]["connected"]
    assert summary["link"]["lost_detection_delay"] <= 1.0
    assert summary["outcome"]["link_lost"] and not summary["outcome"]["ok"]
    assert (
        exit_code(summary) == EXIT_FLIGHT_ENDED_BADLY
        and "link lost" in (tmp_path / "timeline.csv").read_text()
    )


def test_ground_truth_pieces_are_refused_for_a_real_vehicle():
    s = LoadScenario(data="perception: {detector: !ProjectedDetector {}}")
    with pytest.raises(ScenarioError, match="ProjectedDetector"):
        hardware_scenario(s, url="udpin:127.0.0.1:0")
