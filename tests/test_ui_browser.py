"""End to end in a real headless Chromium: the through-the-lens page flies the simulated drone.

`ttl-drake simulate diagrams/ui_demo.yaml --ui` runs in real time in a subprocess; Playwright opens
the page, waits until the subject is localized, orbits the 3D preview by dragging in Meshcat's
canvas (and zooms out with the wheel), clicks "Fly to this view", then "Track subject" while the
subject walks. The drone's flight (signals.npz) is then checked against the dragged virtual
camera and the recorded subject-frame viewpoint, from ground truth. A screenshot goes to
runs/artifacts/ui.png.

Needs Debian's chromium (``apt-get install -y chromium``; .ci/run installs it) and the
``playwright`` Python package (dev dependency); the test drives /usr/bin/chromium, never a
browser download of Playwright's own.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from ttl_drake.geometry import rotation_z
from ttl_drake.scenario import LoadScenario
from ttl_drake.ui.browser import (  # noqa: E402
    CHROMIUM,
    CHROMIUM_ARGS,
    orbit_preview,
    preview_camera_position,
    view_of,
)

REPO = Path(__file__).resolve().parents[1]
SCENARIO = REPO / "diagrams" / "ui_demo.yaml"
ARTIFACTS = REPO / "runs" / "artifacts"
DURATION = 35.0
ORBIT_DEG = 45.0  # drag left by this much of the canvas: the camera orbits counter-clockwise
WHEEL_NOTCHES = 2  # scroll down: three.js dollies out by 1/0.95 a notch
VIEW_SETTLE = 7.0  # simulated seconds given to the flight to the new view
# ... and to tracking before the viewpoint is checked: the simulated vehicle flies ArduCopter's
# position controller (a square-root controller, KP 1.25 /s: 0.8 s per e-fold of a position
# error, after the 1.5 s ramp into tracking), so the viewpoint settles over ~5 s, not at once.
TRACK_SETTLE = 5.0
TRACK_END = 10.0  # simulated seconds of tracking

pytestmark = pytest.mark.skipif(
    not CHROMIUM.exists(),
    reason="needs Debian's chromium at /usr/bin/chromium: sudo apt-get install -y chromium",
)


def _wrap_deg(a):
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


class _Sim:
    """The CLI in real time in a subprocess, with the UI on a free port."""

    def __init__(self, out: Path):
        self.out = out
        env = dict(os.environ, OMP_NUM_THREADS="1")
        cmd = [sys.executable, "-m", "ttl_drake.cli", "simulate", str(SCENARIO), "--ui", "--port", "0"]
        cmd += ["--duration", str(DURATION), "--out", str(out), "--quiet"]
        self.log = open(out / "sim.log", "w+")  # noqa: SIM115 (closed in stop())
        self.proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=self.log, stderr=subprocess.STDOUT)
        self.url = self._wait_for_url(60.0)

    def _wait_for_url(self, timeout):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.log.seek(0)
            found = re.search(r"Through-the-lens UI: (http://\S+)", self.log.read())
            if found:
                return found.group(1)
            if self.proc.poll() is not None:
                break
            time.sleep(0.2)
        self.log.seek(0)
        raise AssertionError(f"the UI did not start:\n{self.log.read()}")

    def wait(self, timeout):
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None

    def stop(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.log.close()

    def output(self):
        self.log.seek(0)
        return self.log.read()


def _status(sim) -> dict:
    # From Python, not through the page: the browser's main thread is busy rendering WebGL.
    with urllib.request.urlopen(sim.url + "status.json", timeout=5) as reply:
        return json.loads(reply.read())


def _wait_status(sim, predicate, timeout, what):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        s = _status(sim)
        if predicate(s):
            return s
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}; last status: {s}")


def _wait_sim_time(sim, target, what, stall=20.0, cap=300.0):
    """Waits until the simulation reaches ``target`` seconds. On a loaded machine the real-time
    loop falls behind wall time, so this fails only when the simulated time stops advancing for
    ``stall`` wall seconds (or after ``cap``), not after a fixed wall time."""
    start = last_change = time.monotonic()
    last = _status(sim)["sim_time"]
    while True:
        s = _status(sim)
        if s["sim_time"] >= target:
            return s
        now = time.monotonic()
        if s["sim_time"] > last:
            last, last_change = s["sim_time"], now
        if now - last_change > stall or now - start > cap:
            raise AssertionError(
                f"timed out waiting for {what} (sim time {s['sim_time']} < {target}); last status: {s}"
            )
        time.sleep(0.05)


def _camera_positions(signals, mount_offset):
    """The gimbal pivot (camera) position in world from the logged vehicle state (level flight)."""
    x = signals["vehicle_state"]
    yaw = x[:, 5]
    c, s = np.cos(yaw), np.sin(yaw)
    m = np.asarray(mount_offset)
    return x[:, 0:3] + np.column_stack([c * m[0] - s * m[1], s * m[0] + c * m[1], np.full_like(c, m[2])])


def test_fly_to_view_and_track_in_a_real_browser():
    from playwright.sync_api import sync_playwright

    start = time.monotonic()
    # The run folder (summary, signals, flight plot, ui_commands.json) is kept beside the screenshot.
    out = ARTIFACTS / "ui_run"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    sim = _Sim(out)
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
            # A phone-sized page: the layout must work there, and SwiftShader renders it faster.
            page = browser.new_page(viewport={"width": 412, "height": 860})
            page.goto(sim.url)
            page.wait_for_function(
                "document.body.dataset.localization === 'localized' && document.body.dataset.mode === 'view'",
                timeout=60_000,
            )
            wall = time.monotonic() - start
            print(f"localized at sim time {_status(sim)['sim_time']:.2f} s (wall {wall:.1f} s)")
            assert "Localization: localized" in page.inner_text("#status")
            assert page.is_enabled("#fly")
            preview = page.frame_locator("#preview")
            preview.locator("canvas").first.wait_for(timeout=20_000)
            frame = next(f for f in page.frames if f.url.rstrip("/").endswith("tracked_camera=on"))
            frame.wait_for_function("window.viewer && window.viewer.camera", timeout=20_000)

            # The preview starts at the real drone's view: frame o azimuth 0.
            deadline = time.monotonic() + 10
            while abs(view_of(preview_camera_position(frame))[0]) > 1.0 and time.monotonic() < deadline:
                time.sleep(0.1)
            az0, el0, d0 = view_of(preview_camera_position(frame))
            print(f"preview at the drone's view by sim time {_status(sim)['sim_time']:.2f} s: {az0, el0, d0}")
            assert abs(az0) <= 1.0, az0

            # Orbit (counter-clockwise seen from above: +azimuth), then zoom out.
            orbit_preview(page, frame, ORBIT_DEG)
            for _ in range(WHEEL_NOTCHES):
                page.mouse.wheel(0, 100)
                time.sleep(0.1)
            time.sleep(0.3)
            az1, el1, d1 = view_of(preview_camera_position(frame))
            assert _wrap_deg(az1 - az0) == pytest.approx(ORBIT_DEG, abs=1.5)
            assert d1 / d0 == pytest.approx(0.95**-WHEEL_NOTCHES, rel=0.01)
            assert el1 == pytest.approx(el0, abs=0.5)

            # Meshcat's tracked camera (what the UI reads) agrees with the browser's camera.
            s = _wait_status(
                sim,
                lambda s: (
                    s["virtual_camera"] and abs(_wrap_deg(s["virtual_camera"]["azimuth_deg"] - az1)) < 0.2
                ),
                5,
                "the tracked camera pose",
            )
            assert s["virtual_camera"]["distance"] == pytest.approx(d1, rel=1e-3)

            page.click("#fly")
            wall = time.monotonic() - start
            print(f"fly clicked at sim time {_status(sim)['sim_time']:.2f} s (wall {wall:.1f} s)")
            s = _wait_status(sim, lambda s: len(s["commands"]) >= 1, 5, "the view command")
            view = s["commands"][0]
            assert view["mode"] == "view"
            assert view["azimuth_deg"] == pytest.approx(az1, abs=0.2)
            assert view["elevation_deg"] == pytest.approx(el1, abs=0.2)
            assert view["distance"] == pytest.approx(d1, rel=1e-3)

            _wait_sim_time(sim, view["sim_time"] + VIEW_SETTLE, "the flight")
            page.click("#track")
            s = _wait_status(sim, lambda s: len(s["commands"]) >= 2, 5, "the track command")
            track = s["commands"][1]
            assert track["mode"] == "track"
            _wait_status(sim, lambda s: s["mode"] == "tracking", 5, "tracking mode")
            _wait_sim_time(sim, track["sim_time"] + 3.0, "tracking")
            ARTIFACTS.mkdir(parents=True, exist_ok=True)
            screenshot = ARTIFACTS / "ui.png"
            page.screenshot(path=str(screenshot))
            print(f"screenshot: {screenshot}")
            assert track["sim_time"] + TRACK_END <= DURATION, "the run ends before tracking was checked"
            browser.close()
        assert sim.wait(timeout=90) == 0, sim.output()
    finally:
        sim.stop()

    scenario = LoadScenario(SCENARIO)
    signals = np.load(sim.out / "signals.npz")
    t = signals["vehicle_state_t"]
    p_WC = _camera_positions(signals, scenario.gimbal.mount_offset)
    subject = signals["subject_position_W"]  # true pelvis
    heading_o = view["frame_heading"]

    # Frame o is what the mapper defined at localization: x from the subject to the camera. Check
    # it against the ground truth at the first localization.
    loc_t = signals["localization_t"][signals["localization"][:, 4] == 1][0]
    i = np.searchsorted(t, loc_t)
    true_heading_o = np.degrees(np.arctan2(*(p_WC[i] - subject[i])[[1, 0]]))
    assert _wrap_deg(np.degrees(heading_o) - true_heading_o) == pytest.approx(0.0, abs=5.0)

    # Fly to this view: where the drone settled, seen from where the subject was at the command.
    k = np.searchsorted(t, view["sim_time"])
    j = np.searchsorted(t, track["sim_time"]) - 1
    assert np.linalg.norm(signals["vehicle_state"][j, 6:9]) < 0.15, "the drone had not settled"
    rel = p_WC[j] - subject[k]
    azimuth = np.degrees(np.arctan2(rel[1], rel[0]) - heading_o)
    distance = np.linalg.norm(rel)
    expected_distance = scenario.flight.beta * view["distance"]
    print(
        f"view: asked azimuth {view['azimuth_deg']:.1f} deg, distance {expected_distance:.2f} m; "
        f"flew to {_wrap_deg(azimuth):.1f} deg, {distance:.2f} m"
    )
    assert abs(_wrap_deg(azimuth - view["azimuth_deg"])) <= 5.0
    assert distance == pytest.approx(expected_distance, rel=0.10)

    # Track subject: the viewpoint in the subject frame (x = the way the subject walks) holds.
    def heading(n):
        step = subject[min(n + 15, len(subject) - 1)] - subject[max(n - 15, 0)]
        return np.arctan2(step[1], step[0])

    def subject_view(n):
        rel = p_WC[n] - subject[n]
        return np.degrees(np.arctan2(rel[1], rel[0]) - heading(n)), np.linalg.norm(rel)

    m0 = np.searchsorted(t, track["sim_time"])
    az_s0, d_s0 = subject_view(m0)
    offset_s = rotation_z(-heading(m0)) @ (p_WC[m0] - subject[m0])
    window = np.nonzero((t >= track["sim_time"] + TRACK_SETTLE) & (t <= track["sim_time"] + TRACK_END))[0]
    views = np.array([subject_view(n) for n in window])
    # The paper's tracking error: the camera's distance from the ideal viewpoint (same offset in
    # the subject frame from the true subject).
    error = np.array(
        [np.linalg.norm(p_WC[n] - subject[n] - rotation_z(heading(n)) @ offset_s) for n in window]
    )
    walked = np.linalg.norm(subject[window[-1], :2] - subject[m0, :2])
    flew = np.linalg.norm(p_WC[window[-1], :2] - p_WC[m0, :2])
    d_az = _wrap_deg(views[:, 0] - az_s0)
    print(
        f"track: subject frame azimuth {az_s0:.1f} deg at {d_s0:.2f} m; then "
        f"{d_az.min():+.1f}..{d_az.max():+.1f} deg, {views[:, 1].min():.2f}..{views[:, 1].max():.2f} m "
        f"while the subject walked {walked:.2f} m; "
        f"tracking error mean {error.mean():.2f} m, max {error.max():.2f} m (paper, walk: 0.12 m)"
    )
    # Behind ArduCopter's position controller (the simulated vehicle's default) the drone trails
    # its own desired viewpoint by 0.7-1.1 m at this 0.35 m/s walk (four runs: tracking error
    # mean 0.65, 0.77, 1.07, 1.01 m; d_az up to 11 deg): issue 33's to close; these bounds
    # catch a tracking that breaks, not that lag.
    assert walked > 1.5 and flew > 1.0
    assert np.max(np.abs(d_az)) <= 12.0
    # The viewpoint is held about the *estimated* subject: localization noise, and the height
    # re-estimated from the windows the tracking flight gives, move it by a few decimetres.
    print(f"track: median distance {np.median(views[:, 1]):.2f} m")
    assert np.median(views[:, 1]) == pytest.approx(d_s0, rel=0.15)
    np.testing.assert_allclose(views[:, 1], d_s0, rtol=0.20)
    assert error.mean() <= 1.3

    summary = json.loads((sim.out / "summary.json").read_text())
    responses = summary["planning"]["responses"]
    assert [r["command_time"] for r in responses] == pytest.approx(
        [view["sim_time"], track["sim_time"]], abs=1e-3
    )
    print(f"test wall time {time.monotonic() - start:.1f} s, real-time factor {summary['real_time_factor']}")
