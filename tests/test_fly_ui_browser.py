"""`ttl-drake fly --ui` in a real headless Chromium: the operator's page drives the hardware diagram.

tests/fly_ui_run.py runs the flight (``ttl-drake fly diagrams/sitl.yaml --ui`` in a subprocess,
Drake's renderer seen from the vehicle's telemetry, BlazePose) and the browser, and writes what it
measured; this file judges it. The vehicle is the MAVLink emulator (CI) and, when
``TTL_ARDUCOPTER`` / ``TTL_PX4`` point to SITL builds, the real autopilots (README: software in
the loop), judged from their own messages. As root, everything runs in a network namespace of its
own (``unshare -n``) where the UI listens on 10.77.0.1, not loopback, so the access token is
required: the page must pass it on, and requests without it must be refused.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from ttl_drake.ui.browser import CHROMIUM

RUNNER = Path(__file__).with_name("fly_ui_run.py")
ARTIFACTS = Path(__file__).resolve().parents[1] / "runs" / "artifacts"
VEHICLES = {"emulator": None, "ardupilot": "TTL_ARDUCOPTER", "px4": "TTL_PX4"}

pytestmark = pytest.mark.skipif(
    not CHROMIUM.exists(),
    reason="needs Debian's chromium at /usr/bin/chromium: sudo apt-get install -y chromium",
)


def _wrap(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def _run(kind: str) -> tuple[dict, Path]:
    variable = VEHICLES[kind]
    if variable and (not os.environ.get(variable) or not Path(os.environ[variable]).exists()):
        pytest.skip(f"{variable} is not set to a {kind} SITL build (README: software in the loop)")
    out = ARTIFACTS / f"fly_ui_{kind}"
    shutil.rmtree(out, ignore_errors=True)
    env = dict(os.environ)
    command = [sys.executable, str(RUNNER), kind, str(out)]
    if shutil.which("unshare") and shutil.which("ip") and os.geteuid() == 0:
        command = ["unshare", "-n", *command]
        env["TTL_UI_NETNS"] = "1"
        env["TTL_SITL_NETNS"] = "1"
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=900)
    report_file = out / "report.json"
    assert report_file.exists(), result.stdout[-3000:] + result.stderr[-3000:]
    report = json.loads(report_file.read_text())
    assert "error" not in report, report["error"] + "\n" + report.get("fly_log_tail", "")
    return report, out


@pytest.fixture(params=list(VEHICLES))
def vehicle(request) -> str:
    return request.param


def test_fly_with_the_ui(vehicle):
    r, out = _run(vehicle)
    print(
        json.dumps({k: r.get(k) for k in ("stop_latency_s", "flew_to", "view_command", "segment")}, indent=1)
    )

    # Off loopback the URL carries a token; without it nothing is served or commanded.
    if r["host"] != "127.0.0.1":
        assert r["url_has_token"]
        assert r["no_token"] == {"page": 403, "status": 403, "stop": 403}, r["no_token"]

    # The page shows the vehicle's own status (mode and arming from HEARTBEAT, battery, GPS).
    text = r["vehicle_text"]
    assert text.startswith(f"Vehicle: {r['vehicle_status']['mode']}, armed, link ok"), text
    if vehicle == "emulator":
        # The emulator's SYS_STATUS / GPS_RAW_INT: 3D fix, 14 satellites, 14.0 V + 25 mV per %.
        assert "GPS 3D fix, 14 satellites" in text, text
        v = r["vehicle_status"]
        assert v["battery_voltage"] == pytest.approx(14.0 + 0.025 * v["battery_remaining"], abs=1e-3)
    assert r["vehicle_status"]["mode"] == r["vehicle_side"]["mode"]
    assert r["control_text"] == "You are in control"

    # Fly to the dragged view: where the vehicle went (its telemetry), about the subject as the
    # flight estimated it. About the true subject it is off by the localization error (printed;
    # issue 11's targets, not this test's).
    view, flew = r["view_command"], r["flew_to"]
    assert view["azimuth_deg"] == pytest.approx(r["dragged_view"][0], abs=0.5)
    # Arrived: cruising is ~1 m/s; PX4 SIH was still settling at 0.29 m/s, the emulator at rest.
    assert flew["speed_m_s"] <= 0.5, f"still on its way to the view: {flew}"
    assert abs(_wrap(flew["azimuth_deg"] - view["azimuth_deg"])) <= 5.0, flew
    assert flew["distance_m"] == pytest.approx(flew["expected_distance_m"], rel=0.10), flew

    # The saved shot is the view at the moment it was saved; recalling it asks for that view.
    shot, recalled = r["shot"], r["shot_command"]
    assert recalled["mode"] == "view" and recalled["shot"] == shot["name"]
    assert recalled["azimuth_deg"] == pytest.approx(shot["azimuth_deg"], abs=1e-6)
    assert recalled["distance"] == pytest.approx(shot["distance"], abs=1e-6)

    # Drone's view: the preview camera is where the vehicle is, about the estimated subject (the
    # camera is 10 cm from the vehicle's centre, and the estimate of a dancing subject moves by a
    # few decimetres between the click and its status read; a wrong frame would be metres off).
    view = r["drone_view"]
    assert np.linalg.norm(np.subtract(view["preview_camera_o"], view["vehicle_o"])) <= 0.5, view

    # The recorded segment: a video of about the two seconds between Record and Stop recording.
    segment = r["segment"]
    video = cv2.VideoCapture(str(out / "run" / segment["file"]))
    frames = int(video.get(cv2.CAP_PROP_FRAME_COUNT))
    duration = segment["end_time"] - segment["start_time"]
    assert 1.0 <= duration <= 4.0, segment
    # diagrams/sitl.yaml's camera runs at 10 fps; a loop that falls behind real time drops the
    # frames of the time its clock skips (summary.json: clock_skips): on 2 cores fly --ui kept
    # 53-56 % of them (10 in 1.9 s, 9 in 1.6 s), so at least a quarter, at most all.
    assert frames == segment["frames"] and 0.25 * 10 * duration <= frames <= 10 * duration + 1, segment

    # A second browser is view only: its page says so, its commands are refused (409).
    second = r["second_browser"]
    assert second["control_text"].startswith("View only") and not second["fly_enabled"]
    assert second["view_post"][0] == 409, second

    # Stop: the autopilot reports its hold mode within 0.2 s of the click, every time.
    stops = r["stops"]
    assert all(x["click_to_hold_s"] is not None and x["click_to_hold_s"] <= 0.2 for x in stops), stops
    assert r["after_stop"]["vehicle"]["phase"] == "hold"
    assert r["after_stop"]["banner"].startswith("Stopped"), r["after_stop"]
    assert r["summary_outcome"]["ok"], r["summary_outcome"]
