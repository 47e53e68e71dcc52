"""The real-autopilot suite: the hardware diagram flown against ArduCopter and PX4 SITL.

Runs when ``TTL_ARDUCOPTER`` (the ``arducopter`` SITL binary) or ``TTL_PX4`` (a PX4 SITL build
folder, SIH) is set, and skips otherwise (CI has neither; the emulator tests in test_mavlink.py
cover the same behaviour against our own stand-in). How to build both: README, "Software in the
loop". Each flight (tests/sitl_run.py) boots the autopilot as a separate process in a network
namespace of its own (``unshare -n``, loopback only) and judges the flight from the autopilot's
own LOCAL_POSITION_NED and HEARTBEAT, read on a second MAVLink port.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

RUNNER = Path(__file__).with_name("sitl_run.py")
AUTOPILOTS = {"ardupilot": "TTL_ARDUCOPTER", "px4": "TTL_PX4"}


def _fly(kind: str, case: str, tmp_path: Path) -> dict:
    variable = AUTOPILOTS[kind]
    if not os.environ.get(variable) or not Path(os.environ[variable]).exists():
        pytest.skip(f"{variable} is not set to a {kind} SITL build (README: software in the loop)")
    env = dict(os.environ)
    command = [sys.executable, str(RUNNER), case, kind, str(tmp_path)]
    # Our own network namespace where we can make one (root, util-linux): nothing leaves loopback.
    if shutil.which("unshare") and os.geteuid() == 0:
        command = ["unshare", "-n", *command]
        env["TTL_SITL_NETNS"] = "1"
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=400)
    report = tmp_path / "report.json"
    assert report.exists(), result.stdout[-3000:] + result.stderr[-3000:]
    return json.loads(report.read_text())


@pytest.fixture(params=list(AUTOPILOTS))
def autopilot(request) -> str:
    return request.param


def test_takeoff_initialization_view_change_tracking_then_hold(autopilot, tmp_path):
    r = _fly(autopilot, "mission", tmp_path)
    assert r["summary_outcome"]["ok"] and r["exit_code"] == 0, r
    # From the autopilot's own telemetry: never near the ground after the takeoff, never faster
    # than the 1.5 m/s limit + 10 %, no ground contact; the run ends in the autopilot's hold mode.
    assert r["min_altitude_after_takeoff_m"] >= 1.0, r
    assert r["max_speed_m_s"] <= 1.5 * 1.1, r
    assert not r["ground_contact"]
    assert r["modes"][-1][1] in ("BRAKE", "AUTO.LOITER"), r["modes"]
    assert r["setpoint_interval_ms"]["p99"] <= 75, r["setpoint_interval_ms"]
    assert r["overshoot_m"] is not None and r["overshoot_m"] <= 0.5, r
    if autopilot == "ardupilot":
        # `ttl-drake localize --log`: our telemetry log and the autopilot's own DataFlash log give
        # the same camera poses (EKF3 and the mount as streamed vs as logged on board).
        logs = r["logs"]
        assert "error" not in logs, logs
        assert logs["samples"] > 200 and max(logs["camera_travel_m"]) > 1.0, logs
        assert logs["position_m"]["median"] < 0.05 and logs["attitude_deg"]["median"] < 1.0, logs


def test_a_pilot_mode_change_is_never_reverted(autopilot, tmp_path):
    r = _fly(autopilot, "pilot", tmp_path)
    # The last target left within 0.2 s of the HEARTBEAT that showed the pilot's mode; no mode
    # change after it (nothing re-asked GUIDED/OFFBOARD, nor a hold over the pilot's LOITER).
    assert r["pilot_mode_to_last_target_s"] <= 0.2, r
    assert r["modes_after_pilot"] == [], r["modes"]
    assert "pilot took over" in str(r["summary_outcome"]["pilot_took_over"]) or r["takeover"], r
    assert r["exit_code"] != 0


def test_link_loss_is_detected_within_a_second(autopilot, tmp_path):
    r = _fly(autopilot, "kill", tmp_path)
    assert r["link_lost_detected_after_s"] is not None and r["link_lost_detected_after_s"] <= 1.0, r
    assert r["summary_outcome"]["link_lost"] and r["exit_code"] != 0
    if autopilot == "px4":
        # PX4 decided for itself while the link was cut (its RTL); back, we asked for nothing, and
        # it was never in our modes again while armed in the air (once its RTL has landed, PX4
        # shows the user's last intended mode, OFFBOARD, by itself, armed until it disarms).
        assert r["mode_while_cut"] not in ("OFFBOARD", "AUTO.LOITER"), r["modes"]
        assert r["our_requests_after_restore"] == [], r
        on_ground = 1  # MAV_LANDED_STATE_ON_GROUND
        assert not [
            m
            for m, armed, landed in r["modes_after_restore"]
            if armed and landed != on_ground and m in ("OFFBOARD", "AUTO.LOITER")
        ], r


def test_arducopter_link_loss_over_udp_is_detected_within_a_second(tmp_path):
    r = _fly("ardupilot", "kill_udp", tmp_path)
    assert r["link_lost_detected_after_s"] is not None and r["link_lost_detected_after_s"] <= 1.0, r


def test_arducopter_a_second_link_loss_after_the_link_came_back_is_reported(tmp_path):
    # SITL killed, booted again (the link hears it again: "link back"), killed again, over UDP: the
    # second loss is detected within a second and is what the operator is told (not "link back").
    r = _fly("ardupilot", "kill_twice", tmp_path)
    assert r["link_back"], r
    assert r["link_lost_count"] == 2, r
    assert r["link_lost_detected_after_s"] is not None and r["link_lost_detected_after_s"] <= 1.0, r
    assert r["final_reason"].startswith("link lost"), r["final_reason"]
    assert r["summary_outcome"]["link_lost"] and r["exit_code"] != 0


def test_refused_arming_is_reported_with_the_autopilots_reason(autopilot, tmp_path):
    r = _fly(autopilot, "arming_refused", tmp_path)
    assert r["exit_code"] != 0 and r["summary_outcome"]["arming_failed"], r
    assert "arm" in r["arming"].lower() and ":" in r["arming"], r["arming"]


def _within_the_promise(r: dict) -> None:
    """What we promise on a real autopilot, from its own telemetry: never faster than the 1.5 m/s
    limit + 10 %, never more than 0.5 m above the ceiling, no target jumping back along the path."""
    assert r["max_speed_m_s"] <= 1.5 * 1.1, r
    assert r["max_altitude_m"] <= r["ceiling_m"] + 0.5, r
    assert r["jump_back_m"] <= 0.05, r
    assert r["min_altitude_after_takeoff_m"] >= 1.0, r
    assert all(v == "restored" for v in (r["autopilot_limits"] or {}).get("restored", {}).values()), r


def test_a_looped_video_cannot_push_the_vehicle_out_of_its_promise(autopilot, tmp_path):
    # The perception fault that flew ArduCopter at 3.2 m/s and PX4 up to 20 m: a recorded clip,
    # looped, as the camera.
    r = _fly(autopilot, "looped_video", tmp_path)
    _within_the_promise(r)
    assert r["autopilot_limits"]["set"] and all(
        v == "confirmed" for v in r["autopilot_limits"]["set"].values()
    ), r


def test_a_stalled_loop_holds_and_restarts_without_a_jump_back(autopilot, tmp_path):
    # The process stopped for 2 s mid-flight: the autopilot flies on its last target for at most
    # its (our) target timeout, then the loop restarts the targets at the vehicle.
    r = _fly(autopilot, "stall", tmp_path)
    assert r["loop"]["stalls"] >= 1 or r["loop"]["behind_updates"] >= 1, r["loop"]
    if autopilot == "px4" and r["summary_outcome"]["pilot_took_over"]:
        # The whole process stopped, its link thread too: 2 s without a target is beyond PX4's
        # offboard-loss timeout (COM_OF_LOSS_T, 1 s), and its own failsafe (RTL) took the vehicle.
        # That is the autopilot's decision: left alone, never fought; the flight up to it, and all
        # the targets we sent, kept the promise (the RTL's landing is below 1 m by design).
        assert r["modes"][-1][1] in ("AUTO.RTL", "AUTO.LAND", "AUTO.LOITER"), r["modes"]
        assert r["max_speed_m_s"] <= 1.5 * 1.1 and r["max_altitude_m"] <= r["ceiling_m"] + 0.5, r
        assert r["jump_back_m"] <= 0.05, r
    else:
        _within_the_promise(r)
