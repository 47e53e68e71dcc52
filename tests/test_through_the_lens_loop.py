"""End to end: the paper's loop (init manoeuvre, localization, view commands, tracking) in simulation.

Uses the projected detector (ground-truth joints, pixel noise) and a small render so it is quick;
the BlazePose path runs in the default scenario and the perception tests.
"""

import numpy as np
import pytest

from ttl_drake import skeleton as sk
from ttl_drake.scenario import LoadScenario
from ttl_drake.simulate import run_simulation

SCENARIO = """
duration: {duration}
camera: {{width: 320, height: 180, processing_width: 304, processing_height: 176, fps: 10}}
subject: {{clip: walk, height: 1.8, path: {path}}}
perception: {{detector: !ProjectedDetector {{noise_px: 0.4}}}}
localization: {{nav_noise_std: 0.02}}
budget: {{preset: paper}}
flight: !ThroughTheLens
  start_distance: 5.0
  commands: {commands}
output: {{video: false}}
"""


def _run(tmp_path, duration, path, commands):
    s = LoadScenario(data=SCENARIO.format(duration=duration, path=path, commands=commands))
    summary = run_simulation(s, tmp_path, progress=False)
    return summary, dict(np.load(tmp_path / "signals.npz"))


def _azimuth(p, centre):
    return np.degrees(np.arctan2(p[1] - centre[1], p[0] - centre[0]))


@pytest.fixture(scope="module")
def view_run(tmp_path_factory):
    return _run(tmp_path_factory.mktemp("view"), 16.0, "!Standing {}", "[!View {at: 9.0, azimuth_deg: 60}]")


def test_initialization_localizes_and_measures_height(view_run):
    summary, _ = view_run
    loc = summary["localization"]
    assert loc["first_localized_s"] is not None and loc["first_localized_s"] < 8.0
    assert abs(loc["height_error_m"]) < 0.15  # true height 1.8 m
    assert loc["position_error_m"]["median"] < 0.4
    assert summary["ground_truth_shortcuts"].keys() <= {"detector"}  # flight and aim come from the pipeline


def test_view_command_flies_to_the_orbited_viewpoint_safely(view_run):
    summary, s = view_run
    state, pelvis = s["vehicle_state"], s["subject_position_W"]
    t = s["vehicle_state_t"]
    start = np.nonzero(t >= 8.9)[0][0]
    before = _azimuth(state[start], pelvis[start])
    after = _azimuth(state[-1], pelvis[-1])
    # Orbit by 60 deg about the subject, at the same distance (the localization error shifts the
    # sphere's centre by a few decimetres: a few degrees).
    assert abs(((after - before) + 180) % 360 - 180 - 60) < 10
    d0 = np.linalg.norm(state[start, :2] - pelvis[start, :2])
    d1 = np.linalg.norm(state[-1, :2] - pelvis[-1, :2])
    assert abs(d1 / d0 - 1) < 0.15
    # The autopilot model overshoots the 1.5 m/s targets as ArduCopter does (SITL: 8-15 %); what we
    # promise on a real vehicle is the limit + 10 %.
    assert state[:, 2].min() >= 1.0 and summary["drone_speed_max_mps"] <= 1.5 * 1.1
    # The response includes the viewpoint and planning latencies of Table I (12.09 + 33.87 ms) and
    # waits at most one 218.47 ms detector period for the mapper's next update.
    response = summary["planning"]["responses"][0]["response_s"]
    assert 0.04596 - 1e-3 <= response <= 0.04596 + 0.21847 + 1e-3


def test_tracking_holds_the_view_as_the_subject_turns(tmp_path):
    summary, s = _run(tmp_path, 18.0, "!Turning {yaw_rate_deg: 15}", "[!Track {at: 9.0}]")
    assert summary["planning"]["modes"][-1]["mode"] == "tracking"
    state, joints = s["vehicle_state"], s["joints_W"].reshape(-1, 14, 3)
    t = s["vehicle_state_t"]

    def relative_azimuth(k):
        return _azimuth(state[k], sk.mid_hip(joints[k])) - np.degrees(sk.facing_heading(joints[k]))

    k0, k1 = np.nonzero(t >= 9.5)[0][0], len(t) - 1
    turned = np.degrees(sk.facing_heading(joints[k1]) - sk.facing_heading(joints[k0])) % 360
    assert turned > 90  # the subject turned a quarter turn and more meanwhile
    drift = (relative_azimuth(k1) - relative_azimuth(k0) + 180) % 360 - 180
    assert abs(drift) < 25  # the drone went round with it
