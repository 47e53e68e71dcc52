"""`ttl-drake fly --ui` driven by a real headless Chromium, for tests/test_fly_ui_browser.py.

The vehicle is the MAVLink emulator (``emulator``, CI) or a real autopilot's SITL (``ardupilot``:
TTL_ARDUCOPTER; ``px4``: TTL_PX4; booted by tests/sitl_run.py's Autopilot, judged from its own
telemetry on a second port). ``ttl-drake fly diagrams/sitl.yaml --ui`` runs as a subprocess, on
Drake's rendered camera seen from the vehicle's telemetry (software in the loop), with BlazePose.

Inside a network namespace of the test's own (``TTL_UI_NETNS=1``: ``unshare -n``) the UI listens
on 10.77.0.1, an address that exists only there (not loopback), so an access token is required:
the browser opens the printed URL with the token; requests without it must get 403.

The browser, as an operator would: wait for the vehicle's status and the localized subject, orbit
the preview, Fly to this view, save the view as a shot, orbit away, recall the shot, record a
segment, open a second browser (it must be view only), Stop. Usage::

    python tests/fly_ui_run.py VEHICLE OUT_DIR       # report in OUT_DIR/report.json
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import traceback
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).parent))
SCENARIO = REPO / "diagrams" / "sitl.yaml"
NETNS_ADDRESS = "10.77.0.1"
ORBIT_DEG = 40.0  # the dragged view: counter-clockwise from the drone's own view
AWAY_DEG = -30.0  # the orbit away before the shot is recalled
# Seconds of the flight's own clock for the flight to the dragged view. ttl-drake fly keeps its
# clock on the wall clock, and a loop that falls behind brakes its targets for it, so on a loaded
# 2-core machine the flight takes longer (at 9 s: still at 0.72 m/s in one run of four).
VIEW_SETTLE_S = 13.0
STOP_CYCLES = 5  # Stop, Engage, ... : the Stop latency's spread


def _free_udp_port(host: str) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind((host, 0))
        return sock.getsockname()[1]


def _wrap_deg(a):
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


class Vehicle:
    """The emulator or a SITL autopilot, with the URL for our link and its own record of modes
    (time.monotonic, mode): the emulator's state, or the autopilot's HEARTBEATs on a second port."""

    def __init__(self, kind: str, workdir: Path, host: str):
        self.kind = kind
        if kind == "emulator":
            from mavlink_emulator import VehicleEmulator

            port = _free_udp_port("127.0.0.1")
            # On the ground, disarmed, facing east (the subject stands 6 m east).
            self.emu = VehicleEmulator(port, yaw_ned=np.pi / 2).start()
            self.url, self.autopilot = f"udpin:127.0.0.1:{port}", "ardupilot"
        else:
            from sitl_run import Autopilot

            self.sitl = Autopilot(kind, workdir)
            self.sitl.start()
            self.url, self.autopilot = self.sitl.url, kind

    def modes(self) -> list[tuple[float, str]]:
        if self.kind == "emulator":
            with self.emu._lock:
                return list(self.emu.mode_times)
        with self.sitl.observer._lock:
            return [(t, m) for t, m, _ in self.sitl.observer.modes]

    def position_W(self) -> np.ndarray:
        """The vehicle's position (W = ENU of the local NED origin) from its own state / telemetry."""
        if self.kind == "emulator":
            with self.emu._lock:
                n, e, d = self.emu.p
        else:
            n, e, d = self.sitl.observer.table()[-1, 1:4]
        return np.array([e, n, -d])

    def status(self) -> dict:
        """What the page should show, from the vehicle's side."""
        if self.kind == "emulator":
            return {"mode": self.emu.mode, "armed": self.emu.armed}
        return {"mode": self.sitl.observer.mode()}

    def stop(self):
        if self.kind == "emulator":
            self.emu.stop()
        else:
            self.sitl.stop()


class Fly:
    """``ttl-drake fly --ui`` in a subprocess."""

    def __init__(self, vehicle: Vehicle, out: Path, host: str, duration: float):
        self.out = out
        env = dict(os.environ, OMP_NUM_THREADS="1")
        cmd = [sys.executable, "-m", "ttl_drake.cli", "fly", str(SCENARIO), "--mavlink", vehicle.url]
        cmd += ["--autopilot", vehicle.autopilot, "--ui", "--host", host, "--port", "0", "--allow-arming"]
        cmd += ["--duration", str(duration), "--out", str(out / "run"), "--quiet", "--wait", "60"]
        self.log = open(out / "fly.log", "w+")  # noqa: SIM115 (closed in stop())
        self.proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=self.log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            found = re.search(r"Through-the-lens UI: (http://\S+)", self.output())
            if found:
                self.url = found.group(1)
                return
            if self.proc.poll() is not None:
                break
            time.sleep(0.2)
        raise RuntimeError(f"the UI did not start:\n{self.output()}")

    def output(self) -> str:
        self.log.seek(0)
        return self.log.read()

    def base(self) -> str:
        return self.url.split("?", 1)[0]

    def token(self) -> str:
        return self.url.split("token=", 1)[1] if "token=" in self.url else ""

    def get(self, path: str, token: bool = True) -> tuple[int, bytes]:
        query = f"?token={self.token()}" if token and self.token() else ""
        try:
            with urllib.request.urlopen(self.base() + path + query, timeout=5) as reply:
                return reply.status, reply.read()
        except urllib.error.HTTPError as e:
            return e.code, e.read()

    def post(self, body: dict, token: bool = True) -> tuple[int, dict]:
        headers = {"Content-Type": "application/json", "X-TTL-Request": "1"}
        if token and self.token():
            headers["X-TTL-Token"] = self.token()
        request = urllib.request.Request(self.base() + "command", json.dumps(body).encode(), headers)
        try:
            with urllib.request.urlopen(request, timeout=5) as reply:
                return reply.status, json.loads(reply.read())
        except urllib.error.HTTPError as e:
            return e.code, json.loads(e.read())

    def status(self) -> dict:
        code, body = self.get("status.json")
        assert code == 200, (code, body)
        return json.loads(body)

    def wait_status(self, predicate, timeout: float, what: str) -> dict:
        deadline = time.monotonic() + timeout
        s = {}
        while time.monotonic() < deadline:
            s = self.status()
            if predicate(s):
                return s
            if self.proc.poll() is not None:
                raise RuntimeError(f"ttl-drake fly ended while waiting for {what}:\n{self.output()[-3000:]}")
            time.sleep(0.05)
        raise RuntimeError(f"timed out waiting for {what}; last status: {json.dumps(s)[:1500]}")

    def stop(self, timeout: float = 60.0) -> int | None:
        """Ctrl-C, as an operator ends a flight: the run folder is written."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode


def click_until_flown(page, fly: Fly, selector: str, report: dict, key: str, tries: int = 3) -> dict:
    """Clicks ``selector`` until the mapper answers with a new viewpoint request, as an operator
    would: a command given while the subject is lost is ignored (the page says so), so wait for it
    to be localized again and click again. Returns the command that was flown."""
    report[key] = 0
    for _ in range(tries):
        fly.wait_status(
            lambda s: s["localization"] == "localized" and s["mode"] != "initializing", 60, "localized"
        )
        before = fly.status()
        page.click(selector)
        report[key] += 1
        n = len(before["commands"])
        s = fly.wait_status(lambda s, n=n: len(s["commands"]) > n, 5, "the command")
        command = s["commands"][-1]
        try:
            last = before["plan_request"]
            fly.wait_status(lambda s, last=last: s["plan_request"] > last, 3, "a new plan")
            return command
        except RuntimeError:
            report.setdefault("ignored", []).append(fly.status()["mode_text"])
    raise RuntimeError(f"{selector}: no plan after {tries} clicks: {report.get('ignored')}")


def drive(vehicle: Vehicle, fly: Fly, report: dict) -> None:
    from playwright.sync_api import sync_playwright

    from ttl_drake.ui.browser import (
        CHROMIUM,
        CHROMIUM_ARGS,
        orbit_preview,
        preview_camera_position,
        view_of,
    )

    report["url_has_token"] = bool(fly.token())
    # Without the token (or with a wrong one) nothing is served and nothing is commanded.
    report["no_token"] = {
        "page": fly.get("", token=False)[0],
        "status": fly.get("status.json", token=False)[0],
        "stop": fly.post({"action": "stop"}, token=False)[0],
    }
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 412, "height": 900})  # a phone
        page.goto(fly.url)
        # The vehicle's status on the page (from MAVLink): mode, armed, battery, GPS.
        page.wait_for_function(
            "document.getElementById('vehicle').textContent.includes('armed')", timeout=60_000
        )
        s = fly.wait_status(lambda s: s["vehicle"] and s["vehicle"]["phase"] == "engaged", 90, "engaged")
        # The page polls the status: wait for its next poll to show the engaged vehicle (reading
        # it at once raced that poll; "disarmed" also contains "armed").
        page.wait_for_function(
            "document.getElementById('vehicle').textContent.includes(', armed')", timeout=10_000
        )
        report["vehicle_text"] = page.inner_text("#vehicle")
        report["vehicle_status"] = s["vehicle"]
        report["vehicle_side"] = vehicle.status()
        report["control_text"] = page.inner_text("#control-text")
        page.wait_for_function(
            "document.body.dataset.localization === 'localized' && document.body.dataset.mode === 'view'",
            timeout=120_000,
        )
        report["localized_at_s"] = fly.status()["sim_time"]
        frame = None
        deadline = time.monotonic() + 30
        while frame is None and time.monotonic() < deadline:
            frame = next((f for f in page.frames if "tracked_camera=on" in f.url), None)
            time.sleep(0.2)
        frame.wait_for_function("window.viewer && window.viewer.camera", timeout=30_000)
        deadline = time.monotonic() + 10
        while abs(view_of(preview_camera_position(frame))[0]) > 1.0 and time.monotonic() < deadline:
            time.sleep(0.1)

        # Fly to a dragged view.
        orbit_preview(page, frame, ORBIT_DEG)
        time.sleep(0.4)
        az1, el1, d1 = view_of(preview_camera_position(frame))
        fly.wait_status(
            lambda s: s["virtual_camera"] and abs(_wrap_deg(s["virtual_camera"]["azimuth_deg"] - az1)) < 0.3,
            5,
            "the tracked camera",
        )
        view = click_until_flown(page, fly, "#fly", report, "view_attempts")
        report["view_command"] = view
        report["dragged_view"] = [az1, el1, d1]
        s = fly.wait_status(lambda s: s["sim_time"] >= view["sim_time"] + VIEW_SETTLE_S, 60, "the flight")
        report["view_settled_sim_time"] = s["sim_time"]

        # Save the view as a shot, orbit away, recall it: a new command with the shot's view.
        page.click("#save-shot")
        s = fly.wait_status(lambda s: len(s["shots"]) == 1, 5, "the saved shot")
        report["shot"] = s["shots"][0]
        page.wait_for_selector("#shots button.shot", timeout=5_000)
        orbit_preview(page, frame, AWAY_DEG)
        time.sleep(0.4)
        report["shot_command"] = click_until_flown(page, fly, "#shots button.shot", report, "shot_attempts")

        # Drone's view: the preview camera goes where the real one is, about the estimated subject
        # in frame o (the vehicle's own position; the camera is ~10 cm from it).
        page.click("#drone-view")
        s, p_vehicle = fly.status(), vehicle.position_W()  # at the click (the estimate moves on)
        time.sleep(1.0)
        heading = s["frame_heading"]
        rel = p_vehicle - np.array(s["subject_position_W"])
        c, n = np.cos(-heading), np.sin(-heading)
        expected = np.array([c * rel[0] - n * rel[1], n * rel[0] + c * rel[1], rel[2]])
        report["drone_view"] = {
            "preview_camera_o": preview_camera_position(frame).tolist(),
            "vehicle_o": expected.tolist(),
        }

        # Record a segment of about two seconds (of the flight's clock, as VIEW_SETTLE_S).
        page.click("#record")
        started = fly.wait_status(lambda s: s["recording"], 5, "recording")["sim_time"]
        fly.wait_status(lambda s: s["sim_time"] >= started + 2.0, 20, "two seconds of recording")
        page.click("#record")
        s = fly.wait_status(lambda s: len(s["segments"]) == 1, 5, "the segment")
        report["segment"] = s["segments"][0]

        # A second browser: view only, its commands refused, the page says so.
        other = browser.new_context(viewport={"width": 412, "height": 900}).new_page()
        other.goto(fly.url)
        other.wait_for_function("document.body.dataset.control === 'taken'", timeout=20_000)
        report["second_browser"] = {
            "control_text": other.inner_text("#control-text"),
            "fly_enabled": other.is_enabled("#fly"),
            "view_post": fly.post({"action": "view", "client": "second-browser"}),
        }

        # Stop, STOP_CYCLES times (Engage again in between): from the click (the browser's clock in
        # the click handler; the same machine's wall clock) to the autopilot's own report of its
        # hold mode (the emulator's state, or SITL's HEARTBEAT on the observer's port).
        hold = "BRAKE" if vehicle.autopilot == "ardupilot" else "AUTO.LOITER"
        report["stops"] = []
        for cycle in range(STOP_CYCLES):
            if cycle:
                page.wait_for_function("!document.getElementById('engage').disabled", timeout=10_000)
                page.click("#engage")
                fly.wait_status(lambda s: s["vehicle"]["phase"] == "engaged", 20, "engaged again")
                time.sleep(1.0)
            before = len(vehicle.modes())
            n_commands = len(fly.status()["commands"])
            page.click("#stop")
            deadline = time.monotonic() + 5
            reached = None
            while reached is None and time.monotonic() < deadline:
                reached = next((t for t, m in vehicle.modes()[before:] if m == hold), None)
                time.sleep(0.005)
            s = fly.wait_status(
                lambda s, n=n_commands: s["vehicle"]["phase"] == "hold" and len(s["commands"]) > n, 5, "hold"
            )
            stop = s["commands"][-1]
            reached_wall = None if reached is None else reached + time.time() - time.monotonic()
            report["stops"].append(
                {
                    "click_to_hold_s": None if reached is None else reached_wall - stop["clicked_wall"],
                    "click_to_server_s": stop["received_wall"] - stop["clicked_wall"],
                    "server_to_hold_s": None if reached is None else reached_wall - stop["received_wall"],
                }
            )
            if not cycle:
                page.wait_for_function("document.getElementById('banner').textContent !== ''", timeout=5_000)
                report["after_stop"] = {"vehicle": s["vehicle"], "banner": page.inner_text("#banner")}
        page.screenshot(path=str(fly.out / "fly_ui.png"), full_page=True)
        browser.close()


def measure_flight(fly: Fly, report: dict) -> None:
    """Where the vehicle flew for the view command, from its logged telemetry (the vehicle's own
    position) and the rendered subject's true pelvis."""
    from ttl_drake.scenario import LoadScenario

    run = fly.out / "run"
    signals = np.load(run / "signals.npz")
    scenario = LoadScenario(SCENARIO)
    t = signals["vehicle_state_t"]
    x = signals["vehicle_state"]
    yaw = x[:, 5]
    m = np.asarray(scenario.gimbal.mount_offset)
    c, s = np.cos(yaw), np.sin(yaw)
    p_WC = x[:, 0:3] + np.column_stack([c * m[0] - s * m[1], s * m[0] + c * m[1], np.full_like(c, m[2])])
    view = report["view_command"]
    j = int(np.searchsorted(t, report["view_settled_sim_time"])) - 1

    def seen_from(subject_t, subject):
        k = min(int(np.searchsorted(subject_t, view["sim_time"])), len(subject) - 1)
        rel = p_WC[j] - subject[k, 0:3]
        return float(_wrap_deg(np.degrees(np.arctan2(rel[1], rel[0]) - view["frame_heading"]))), float(
            np.linalg.norm(rel)
        )

    # The view is flown about the subject as the flight estimated it (the filter's position, what
    # the mapper used); about the true subject it is off by the localization error (issue 11).
    azimuth, distance = seen_from(signals["subject_state_t"], signals["subject_state"])
    true_azimuth, true_distance = seen_from(signals["subject_position_W_t"], signals["subject_position_W"])
    report["flew_to"] = {
        "azimuth_deg": azimuth,
        "distance_m": distance,
        "expected_distance_m": float(scenario.flight.beta * view["distance"]),
        "speed_m_s": float(np.linalg.norm(x[j, 6:9])),
        "about_the_true_subject": {"azimuth_deg": true_azimuth, "distance_m": true_distance},
    }
    summary = json.loads((run / "summary.json").read_text())
    report["summary_ui"] = summary.get("ui")
    # Click -> trajectory: the browser's click to the latched command (wall clock), then the
    # command to the start of the trajectory it caused (the diagram's clock, real time here).
    responses = {r["command_time"]: r["response_s"] for r in summary["ui"]["responses"]}
    report["click_to_trajectory_s"] = [
        c["latched_wall"] - c["clicked_wall"] + responses[round(c["sim_time"], 4)]
        for c in summary["ui"]["commands"]
        if c["mode"] == "view" and round(c["sim_time"], 4) in responses
    ]
    report["summary_outcome"] = summary.get("outcome")


def main(kind: str, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    report: dict = {"vehicle": kind}
    host = "127.0.0.1"
    if os.environ.get("TTL_UI_NETNS"):
        subprocess.run(["ip", "link", "set", "lo", "up"], check=True)
        subprocess.run(["ip", "addr", "add", f"{NETNS_ADDRESS}/32", "dev", "lo"], check=True)
        host = NETNS_ADDRESS
    report["host"] = host
    vehicle = fly = None
    try:
        vehicle = Vehicle(kind, out, host)
        fly = Fly(vehicle, out, host, duration=240.0)
        drive(vehicle, fly, report)
    except Exception:
        report["error"] = traceback.format_exc()
    finally:
        if fly is not None:
            report["exit_code"] = fly.stop()
            report["fly_log_tail"] = fly.output()[-2000:]
            fly.log.close()
        if vehicle is not None:
            report["modes"] = vehicle.modes()
            vehicle.stop()
    if fly is not None and "error" not in report:
        try:
            measure_flight(fly, report)
        except Exception:
            report["error"] = traceback.format_exc()
    (out / "report.json").write_text(json.dumps(report, indent=1, default=str))


if __name__ == "__main__":
    main(sys.argv[1], Path(sys.argv[2]))
