"""ThroughTheLensUI: the paper's through-the-lens interface (Sec. IV-A, IV-B; Fig. 5) in a browser.

A small page (stdlib ``http.server`` in a thread) shows the live camera view with the detected
skeleton above and the 3D model preview below; the preview is a pydrake ``Meshcat`` whose
three.js orbit controls are the paper's gestures: drag (one finger) orbits the virtual camera,
scroll (pinch) zooms it. Three buttons send a ``UserCommand``: "Fly to this view" (Eq. 7),
"Track subject" (Eq. 8-9) and "Stop" (hold).

The preview's world frame is frame o of ``planning/viewpoint.py``: origin at the subject's pelvis,
z up, x from the subject toward the real camera at the moment the subject was first localized
(``MapperState.frame_heading``). The model is the lifted normalized pose rotated into world with
the camera pose at its capture time, scaled to the estimated height and rotated by
-frame_heading about z. The browser reports its camera pose (``?tracked_camera=on``); Meshcat's
``GetTrackedCameraPose`` returns it as X_oC in Drake's z-up convention (camera x right, y down,
z forward, like ``world/gimbal.camera_rotation``). Its position relative to the model's origin is
the virtual camera: azimuth, elevation and distance in frame o, at the model's (estimated) scale.
Only the position is used: after ``SetCameraPose`` the reported rotation stays the previous one
until the browser's camera is moved (seen with Drake 1.51.1 and Chromium 156), the position is
right at once.
Zoom in three.js moves the camera in (dolly), so it shows up as a shorter distance; the virtual
field of view stays the real lens's (``UserCommand.zoom`` is left unset).

How a click travels: button -> POST /command (HTTP thread) -> a queue on this system -> the
periodic unrestricted update (every ``poll_period``) pops it, reads the tracked camera pose,
and latches a new ``UserCommand`` (command_id + 1) in abstract state -> ``user_command`` ->
ViewpointMapper. Meshcat and the queue live outside the Context: they are read only in events,
and whatever the diagram sees goes through state (STYLE.md).

Meshcat's methods must be called from the thread that created it: build and simulate the diagram
holding this system in one thread.
"""

from __future__ import annotations

import hmac
import json
import math
import secrets
import threading
import time
from collections import deque
from dataclasses import dataclass
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import cv2
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import Box, Cylinder, Meshcat, MeshcatParams, Rgba, Sphere
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import EventStatus, LeafSystem
from pydrake.systems.sensors import ImageRgba8U

from ttl_drake import skeleton as sk
from ttl_drake.geometry import rotation_z
from ttl_drake.hardware.mavlink_protocol import mavlink
from ttl_drake.localization.camera_pose_history import PoseHistory
from ttl_drake.localization.localizer import (
    LOC_POSITION,
    LOC_SIZE,
    LOC_STATUS,
    SCALE_HEIGHT,
    SCALE_SIZE,
    SCALE_VALID,
    SCALE_WINDOWS,
    LocalizationStatus,
)
from ttl_drake.localization.scale_math import ANKLE_HEIGHT_FRACTION, normalized_stature
from ttl_drake.perception.messages import Skeleton2d, Skeleton3d
from ttl_drake.planning.commands import HOLD, TRACK, VIEW, UserCommand
from ttl_drake.planning.messages import PlanStatus
from ttl_drake.planning.viewpoint import VirtualCamera
from ttl_drake.planning.viewpoint_mapper import INITIALIZING, MapperState
from ttl_drake.recording import VideoFile, draw_detection
from ttl_drake.ui.page import render_page

# The page's buttons and the UserCommand mode each one sends.
ACTIONS = {"view": VIEW, "track": TRACK, "stop": HOLD}
# The model's height before the scale estimator has one [m] (only its size in the preview).
NOMINAL_HEIGHT = 1.7
# Elevations the mapper accepts (the scenario's View commands are checked against the same range).
MAX_ELEVATION_DEG = 89.0

_CENTRE, _RIGHT, _LEFT = Rgba(0.92, 0.85, 0.55, 1.0), Rgba(0.88, 0.28, 0.22, 1.0), Rgba(0.25, 0.5, 0.95, 1.0)
_HEADING, _PATH = Rgba(1.0, 0.75, 0.1, 1.0), Rgba(1.0, 0.75, 0.1, 0.8)
HEADING_ARROW_M = 0.8  # length of the heading arrow in the preview
# Drawn segments: the skeleton's bones plus the torso and neck (index 14 = mid-shoulder, 15 = mid-hip).
_J = sk.JOINT_INDEX
_MID_SHOULDER, _MID_HIP = sk.NUM_JOINTS, sk.NUM_JOINTS + 1
SEGMENTS: tuple[tuple[int, int, Rgba], ...] = (
    (_J["head"], _J["nose"], _CENTRE),
    (_MID_SHOULDER, _J["head"], _CENTRE),
    (_MID_SHOULDER, _MID_HIP, _CENTRE),
    (_J["right_shoulder"], _J["left_shoulder"], _CENTRE),
    (_J["right_hip"], _J["left_hip"], _CENTRE),
    (_J["right_shoulder"], _J["right_elbow"], _RIGHT),
    (_J["right_elbow"], _J["right_hand"], _RIGHT),
    (_J["right_hip"], _J["right_knee"], _RIGHT),
    (_J["right_knee"], _J["right_foot"], _RIGHT),
    (_J["left_shoulder"], _J["left_elbow"], _LEFT),
    (_J["left_elbow"], _J["left_hand"], _LEFT),
    (_J["left_hip"], _J["left_knee"], _LEFT),
    (_J["left_knee"], _J["left_foot"], _LEFT),
)


# --- Pure functions -------------------------------------------------------------------------------


def model_joints_o(P_hat: np.ndarray, R_WC: np.ndarray, height: float, frame_heading: float) -> np.ndarray:
    """The 3D model in frame o: the normalized pose (camera frame) rotated into world with the
    capture-time camera rotation, scaled to ``height`` and re-expressed about its pelvis with
    frame o's axes (rotated by -frame_heading about z). Returns (14, 3) in metres."""
    P_hat = np.asarray(P_hat, float)
    joints_W = (P_hat * (height / normalized_stature(P_hat))) @ np.asarray(R_WC, float).T
    return (joints_W - sk.mid_hip(joints_W)) @ rotation_z(-frame_heading).T


def ground_height_o(joints_o: np.ndarray, height: float) -> float:
    """Where the ground is below the model: its lowest ankle minus the ankle's height."""
    feet = [sk.joint(joints_o, "left_foot")[2], sk.joint(joints_o, "right_foot")[2]]
    return float(min(feet) - ANKLE_HEIGHT_FRACTION * height)


def view_from_preview_camera(p_oC: np.ndarray) -> tuple[float, float, float]:
    """The virtual camera (azimuth deg, elevation deg, distance m) of a preview camera at p_oC.

    Frame o's azimuth is measured about +z from +x (the real camera's side), elevation up from
    the horizontal, both about the model's origin (the pelvis)."""
    v = VirtualCamera.from_position(np.asarray(p_oC, float), fov_y=float("nan"))
    elevation = float(np.clip(np.degrees(v.elevation), -MAX_ELEVATION_DEG, MAX_ELEVATION_DEG))
    return float(np.degrees(v.azimuth)), elevation, float(v.distance)


def provisional_heading(R_WC: np.ndarray) -> float:
    """Frame o's heading before the mapper defines it: from the subject back toward the camera,
    i.e. the optical axis reversed, horizontally."""
    axis = np.asarray(R_WC, float)[:, 2]
    return float(np.arctan2(-axis[1], -axis[0]))


def segment_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """4x4 pose of a unit-length z-axis cylinder stretched from a to b (a scale along its axis
    only, so its radial normals stay right)."""
    d = np.asarray(b, float) - np.asarray(a, float)
    length = float(np.linalg.norm(d))
    M = np.eye(4)
    M[:3, 3] = 0.5 * (np.asarray(a, float) + np.asarray(b, float))
    if length < 1e-6:
        M[:3, :3] = np.diag([1.0, 1.0, 1e-6])
        return M
    R = RotationMatrix.MakeFromOneVector(d / length, 2).matrix()
    M[:3, :3] = R @ np.diag([1.0, 1.0, length])
    return M


GPS_FIX_NAMES = {
    0: "no GPS",
    1: "no fix",
    2: "2D fix",
    3: "3D fix",
    4: "DGPS",
    5: "RTK float",
    6: "RTK fixed",
}


def vehicle_status(status, allow_arming: bool) -> dict:
    """What the page shows of a real vehicle (a ``LinkStatus``): one status line, the banner when
    the pilot or a failsafe ended our control (with its reason), and which buttons make sense."""
    if not status.connected:
        link = "link LOST" if status.link_lost_count else "connecting"
    else:
        link = f"link ok (telemetry {status.telemetry_age:.2f} s old)"
    parts = [
        f"Vehicle: {status.mode or '?'}",
        "armed" if status.armed else "disarmed",
        link,
    ]
    if math.isfinite(status.battery_voltage):
        battery = f"battery {status.battery_voltage:.1f} V"
        if math.isfinite(status.battery_remaining):
            battery += f" {status.battery_remaining:.0f} %"
        parts.append(battery)
    if status.gps_fix >= 0:
        gps = f"GPS {GPS_FIX_NAMES.get(status.gps_fix, f'fix type {status.gps_fix}')}"
        if status.gps_satellites >= 0:
            gps += f", {status.gps_satellites} satellites"
        parts.append(gps)
    phase_text = f"Control: {status.phase}" + (f" ({status.reason})" if status.reason else "")
    banner, banner_level = "", ""
    if status.takeover:
        banner, banner_level = f"The pilot has control: {status.takeover}. We send nothing.", "bad"
    elif status.phase == "hold" and status.failsafe_reason and not status.reason.startswith("operator"):
        banner, banner_level = f"Failsafe: {status.failsafe_reason}. Holding; Engage to fly again.", "bad"
    elif status.landing:
        banner, banner_level = "Landing (the operator's Land)", "warn"
    elif status.phase == "hold" and status.reason.startswith("operator"):
        banner, banner_level = "Stopped: holding. Engage to fly again.", "warn"
    on_ground = status.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND or not status.armed
    return {
        "phase": status.phase,
        "mode": status.mode,
        "armed": status.armed,
        "connected": status.connected,
        "battery_voltage": status.battery_voltage if math.isfinite(status.battery_voltage) else None,
        "battery_remaining": status.battery_remaining if math.isfinite(status.battery_remaining) else None,
        "gps_fix": status.gps_fix,
        "gps_satellites": status.gps_satellites,
        "takeover": status.takeover,
        "failsafe_reason": status.failsafe_reason,
        "text": ", ".join(parts),
        "phase_text": phase_text,
        "banner": banner,
        "banner_level": banner_level,
        "can_engage": status.connected and status.phase == "hold",
        "engage_label": "Take off" if on_ground and allow_arming else "Engage",
        "can_land": allow_arming and status.connected and status.phase != "connecting" and not on_ground,
        "allow_arming": allow_arming,
    }


# --- The page's server ----------------------------------------------------------------------------

# Every action the page can post, with what it needs:
#   view, track, stop: a UserCommand (paper Sec. IV); view/track only once the subject is localized.
#   engage, land: the vehicle's supervisor (a real flight only; land only with allow_arming).
#   record_start, record_stop: camera video segments in the run folder.
#   save_shot, shot: saved viewpoints ("shots"): save the preview's view; fly to shot ``index``.
#   preview_drone: put the preview camera where the real one is.
#   take_control: become the controlling browser (when none is, or it has gone quiet).
VEHICLE_ACTIONS = ("engage", "land")
# Handled by the page's server and the preview alone: no UserCommand.
LOCAL_ACTIONS = ("record_start", "record_stop", "save_shot", "preview_drone", "take_control")
ALL_ACTIONS = (*ACTIONS, "shot", *VEHICLE_ACTIONS, *LOCAL_ACTIONS)
# A controlling browser that has not polled the status for this long may be replaced [s] (only the
# seat: nothing in flight changes when a browser goes away).
CONTROL_TIMEOUT = 5.0
MAX_SHOTS = 24
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")


def needs_token(host: str) -> bool:
    """The page is open to this machine only on loopback; on any other address every request must
    carry the access token."""
    return host not in LOOPBACK_HOSTS


@dataclass(frozen=True)
class Click:
    """A request the server accepted for the simulation thread (Meshcat and the Context live there)."""

    action: str  # a key of ACTIONS or LOCAL_ACTIONS
    received_wall: float  # time.time() when the server got it [s]
    clicked_wall: float  # the browser's clock at the click [s] (same machine: same clock), or NaN
    index: int = -1  # shot: which one
    name: str = ""  # save_shot: its name


_MAX_BODY = 4096  # bytes: a command is a few dozen


class _Shared:
    """What the HTTP threads and the simulation exchange, under one lock."""

    def __init__(self, page: str, token: str | None):
        self.lock = threading.Lock()
        self.page = page.encode()
        self.token = token
        self.vehicle = None  # the MavlinkVehicle (RequestEngage/RequestHold/RequestLand), if any
        self.jpeg: bytes | None = None
        self.status: dict = {"ready": False, "mode": "starting", "mode_text": "starting..."}
        self.clicks: deque[Click] = deque(maxlen=64)
        self.controller: str | None = None  # the controlling browser's id
        self.controller_seen = -math.inf  # time.monotonic() of its last request
        self.shots: list[dict] = []
        self.recording = False  # what the operator asked for (the segment follows at the next frame)
        self.can_record = False

    def push_click(self, click: Click) -> None:
        with self.lock:
            self.clicks.append(click)

    def pop_click(self) -> Click | None:
        """The oldest click not yet latched (one per poll, so each becomes a command of its own)."""
        with self.lock:
            return self.clicks.popleft() if self.clicks else None

    def seat(self, client: str, now: float) -> str:
        """'you' (controlling), 'free' (nobody is, or the controller went quiet) or 'taken'."""
        if self.controller == client:
            return "you"
        if self.controller is None or now - self.controller_seen > CONTROL_TIMEOUT:
            return "free"
        return "taken"


class _RefusedError(Exception):
    def __init__(self, code: HTTPStatus, message: str):
        super().__init__(message)
        self.code, self.message = code, message


def _query(path: str) -> dict[str, str]:
    return {k: v[-1] for k, v in parse_qs(urlsplit(path).query).items()}


class _Handler(BaseHTTPRequestHandler):
    server_version = "ttl_drake-ui"
    timeout = 5.0  # a client that stops sending mid-request loses its thread, not the server
    # Keep-alive: the page's polls and commands reuse their connections (and handler threads), so a
    # Stop does not wait for a new connection to be accepted and a thread to start.
    protocol_version = "HTTP/1.1"

    def log_message(self, format, *args):
        pass  # one line per polled frame would drown the terminal

    def _send(self, code, body: bytes, content_type: str) -> None:
        if code >= 400:
            self.close_connection = True  # a refused request's unread body must not become the next
        self.send_response(code)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def _json(self, value, code=HTTPStatus.OK) -> None:
        self._send(code, json.dumps(value).encode(), "application/json")

    def _authorized(self, shared: _Shared) -> bool:
        """With a token (a non-loopback --host), every request must carry it: ``?token=`` or the
        ``X-TTL-Token`` header, compared in constant time. Without one (loopback), the Host must be
        a loopback name: a page elsewhere that renames its host to 127.0.0.1 (DNS rebinding) is
        refused."""
        if shared.token is None:
            host = urlsplit("//" + self.headers.get("Host", "")).hostname or ""
            if host in LOOPBACK_HOSTS:
                return True
            self._json(
                {"accepted": False, "message": f"Host {host!r} is not this machine"}, HTTPStatus.FORBIDDEN
            )
            return False
        given = self.headers.get("X-TTL-Token") or _query(self.path).get("token", "")
        if hmac.compare_digest(given.encode(), shared.token.encode()):
            return True
        self._json(
            {"accepted": False, "message": "access token missing or wrong: open the URL ttl-drake printed"},
            HTTPStatus.FORBIDDEN,
        )
        return False

    def do_GET(self):  # noqa: N802 (http.server's name)
        shared: _Shared = self.server.shared
        if not self._authorized(shared):
            return
        path = urlsplit(self.path).path
        if path in ("/", "/index.html"):
            self._send(HTTPStatus.OK, shared.page, "text/html; charset=utf-8")
        elif path == "/frame.jpg":
            with shared.lock:
                jpeg = shared.jpeg
            if jpeg is None:
                self._send(HTTPStatus.SERVICE_UNAVAILABLE, b"no frame yet", "text/plain")
            else:
                self._send(HTTPStatus.OK, jpeg, "image/jpeg")
        elif path == "/status.json":
            client = _query(self.path).get("client", "")
            now = time.monotonic()
            with shared.lock:
                status = dict(shared.status)
                if client and shared.controller == client:
                    shared.controller_seen = now
                status["control"] = shared.seat(client, now)
                status["shots"] = list(shared.shots)
                status["recording"] = shared.recording
            self._json(status)
        else:
            self._send(HTTPStatus.NOT_FOUND, b"not found", "text/plain")

    def _read_body(self) -> dict:
        # A command is JSON with our own header: a form or a "simple" request from another site
        # (which a browser sends without asking) cannot carry it, so it cannot command the drone.
        if self.headers.get("X-TTL-Request") != "1" or not self.headers.get("Content-Type", "").startswith(
            "application/json"
        ):
            raise _RefusedError(
                HTTPStatus.FORBIDDEN, "a command needs Content-Type: application/json and X-TTL-Request: 1"
            )
        # Read exactly the announced body, never "until the client leaves": a missing, negative or
        # huge Content-Length is refused before anything is read.
        try:
            length = int(self.headers.get("Content-Length", ""))
        except ValueError:
            raise _RefusedError(HTTPStatus.LENGTH_REQUIRED, "Content-Length required") from None
        if not 0 <= length <= _MAX_BODY:
            code = HTTPStatus.REQUEST_ENTITY_TOO_LARGE if length > _MAX_BODY else HTTPStatus.BAD_REQUEST
            raise _RefusedError(code, f"Content-Length {length} outside 0..{_MAX_BODY}")
        try:
            body = json.loads(self.rfile.read(length) or b"{}")
        except ValueError as e:
            raise _RefusedError(HTTPStatus.BAD_REQUEST, f"bad request: {e}") from None
        if not isinstance(body, dict):
            raise _RefusedError(
                HTTPStatus.BAD_REQUEST, f"bad request: a JSON object is expected, got {type(body).__name__}"
            )
        return body

    def do_POST(self):  # noqa: N802
        shared: _Shared = self.server.shared
        received = time.time()
        if not self._authorized(shared):
            return
        if urlsplit(self.path).path != "/command":
            self._send(HTTPStatus.NOT_FOUND, b"not found", "text/plain")
            return
        try:
            reply = self._command(shared, self._read_body(), received)
        except _RefusedError as e:
            self._json({"accepted": False, "message": e.message}, e.code)
            return
        self._json(reply)

    def _command(self, shared: _Shared, body: dict, received: float) -> dict:
        """Validates one posted command and hands it on; raises _RefusedError with the reason."""
        action = body.get("action", "")
        if not isinstance(action, str) or action not in ALL_ACTIONS:
            raise _RefusedError(
                HTTPStatus.BAD_REQUEST, f"unknown action {action!r}; known: {', '.join(ALL_ACTIONS)}"
            )
        client = body.get("client", "")
        if not isinstance(client, str) or len(client) > 64:
            raise _RefusedError(HTTPStatus.BAD_REQUEST, "client must be a string of at most 64 characters")
        try:
            clicked = float(body.get("clicked_at_ms", "nan")) / 1e3
        except (TypeError, ValueError, OverflowError):
            raise _RefusedError(HTTPStatus.BAD_REQUEST, "clicked_at_ms must be a number") from None
        index, name = -1, ""
        if action == "shot":
            index = body.get("index")
            if not isinstance(index, int) or isinstance(index, bool):
                raise _RefusedError(HTTPStatus.BAD_REQUEST, "shot needs an integer index")
        if action == "save_shot":
            name = body.get("name", "")
            if not isinstance(name, str) or len(name) > 40:
                raise _RefusedError(
                    HTTPStatus.BAD_REQUEST, "a shot's name is a string of at most 40 characters"
                )
        vehicle = shared.vehicle
        if action in VEHICLE_ACTIONS and vehicle is None:
            raise _RefusedError(
                HTTPStatus.BAD_REQUEST, f"{action}: this run has no vehicle to command (a simulation)"
            )
        now = time.monotonic()
        with shared.lock:
            seat = shared.seat(client, now)
            ready = shared.status.get("ready", False)
            # Stop is every browser's and claims nothing: anyone watching may stop the drone,
            # only the controlling browser may fly it.
            if action != "stop":
                if seat == "taken":
                    raise _RefusedError(
                        HTTPStatus.CONFLICT, "view only: another browser is in control (Stop still works)"
                    )
                shared.controller, shared.controller_seen = client, now
            if action == "shot" and not 0 <= index < len(shared.shots):
                raise _RefusedError(HTTPStatus.BAD_REQUEST, f"no shot {index}: {len(shared.shots)} saved")
            if action == "save_shot" and len(shared.shots) >= MAX_SHOTS:
                raise _RefusedError(HTTPStatus.CONFLICT, f"{MAX_SHOTS} shots saved already")
            if action == "record_start" and shared.recording:
                raise _RefusedError(HTTPStatus.CONFLICT, "already recording")
            if action == "record_stop" and not shared.recording:
                raise _RefusedError(HTTPStatus.CONFLICT, "not recording")
            if action == "record_start" and not shared.can_record:
                raise _RefusedError(HTTPStatus.CONFLICT, "recording needs a run folder (log_folder)")
            if action in ("record_start", "record_stop"):
                # The simulation thread opens and closes the segment at its next frame.
                shared.recording = action == "record_start"
                return {"accepted": True, "message": "recording" if shared.recording else "recording stopped"}
        if action == "take_control":
            return {"accepted": True, "message": "you are in control"}
        if action == "stop" and vehicle is not None:
            # Straight to the supervisor from this thread: the hold does not wait for the UI's poll
            # nor for the subject to be localized.
            vehicle.RequestHold()
            if ready:
                shared.push_click(Click(action, received, clicked))
            return {"accepted": True, "message": "stop: holding"}
        if action == "engage":
            vehicle.RequestEngage()
            return {"accepted": True, "message": "engage requested"}
        if action == "land":
            if not vehicle.RequestLand():
                raise _RefusedError(HTTPStatus.CONFLICT, "land: only with --allow-arming")
            return {"accepted": True, "message": "land requested"}
        if action in ("view", "track", "stop", "shot") and not ready:
            return {"accepted": False, "message": "not yet: the subject is not localized"}
        shared.push_click(Click(action, received, clicked, index, name))
        return {"accepted": True}


# --- The system -----------------------------------------------------------------------------------


class ThroughTheLensUI(LeafSystem):
    """The browser UI as the diagram's user-command source (paper Fig. 5).

    .. pydrake_system::

        name: ThroughTheLensUI
        input_ports:
        - camera_pose_history
        - color_image
        - joints_2d
        - pose_3d_normalized
        - scale
        - localization
        - mapper_state
        - plan_status
        - link_status (only with ``vehicle``)
        output_ports:
        - user_command

    Args:
        camera_fps: the frame rate of ``color_image`` (the view samples whole frames at the video
            writer's times, so a frame is rendered once for both).
        camera_width: the width of the images ``joints_2d`` is in [px] (the overlay is scaled
            from it to ``color_image``'s width; None: the same).
        aspect: the camera image's width / height (the page's layout).
        fov_y_deg: the real lens's vertical field of view (the preview camera's).
        host, port: where the page is served; 127.0.0.1 unless asked otherwise, port 0 = any free.
        meshcat: a Meshcat to draw the preview in (default: a new one on ``host``).
        poll_period: how often clicks are latched [s] (bounds the click-to-command delay).
        view_rate: camera-view frames and preview updates per second.
        jpeg_quality: of the camera-view frames (0-100).
        log_folder: also write ``ui_commands.json`` (every latched command) and ``shots.json`` there,
            and the recorded segments in ``recordings/`` (``segments.json`` lists them with times).
        hardware: a real flight: the page shows the ``link_status`` input (mode, armed, link,
            battery, GPS, engagement, failsafes) and has Engage / Take off and Land. The vehicle
            (a MavlinkVehicle) is attached with ``attach_vehicle`` once the diagram is built; from
            then Stop also holds it at once (from the HTTP thread, whatever the pipeline's state).
        allow_arming: the run may arm, take off and land (``fly --allow-arming``).
        token: the access token every request must carry; default: a random one when ``host`` is
            not loopback, none on loopback.
    """

    def __init__(
        self,
        *,
        camera_fps: float,
        camera_width: int | None = None,
        aspect: float = 16 / 9,
        fov_y_deg: float = 50.0,
        host: str = "127.0.0.1",
        port: int = 0,
        meshcat: Meshcat | None = None,
        # 10 ms: a click reaches the trajectory in ~25 ms (target 33); the 5 ms grid took 9 % of
        # the simulation's time on 2 cores and kept `simulate --ui` below real time.
        poll_period: float = 0.01,
        view_rate: float = 10.0,
        jpeg_quality: int = 80,
        log_folder: str | Path | None = None,
        hardware: bool = False,
        allow_arming: bool = False,
        token: str | None = None,
    ):
        super().__init__()
        self._history = self.DeclareAbstractInputPort(
            "camera_pose_history", AbstractValue.Make(PoseHistory())
        )
        self._color = self.DeclareAbstractInputPort("color_image", AbstractValue.Make(ImageRgba8U()))
        self._joints_2d = self.DeclareAbstractInputPort("joints_2d", AbstractValue.Make(Skeleton2d()))
        self._pose = self.DeclareAbstractInputPort("pose_3d_normalized", AbstractValue.Make(Skeleton3d()))
        self._scale = self.DeclareVectorInputPort("scale", SCALE_SIZE)
        self._localization = self.DeclareVectorInputPort("localization", LOC_SIZE)
        self._mapper = self.DeclareAbstractInputPort("mapper_state", AbstractValue.Make(MapperState()))
        self._plan = self.DeclareAbstractInputPort("plan_status", AbstractValue.Make(PlanStatus()))
        self._link_status = None
        if hardware:
            from ttl_drake.hardware.mavlink_vehicle import LinkStatus

            self._link_status = self.DeclareAbstractInputPort("link_status", AbstractValue.Make(LinkStatus()))
        self._command = self.DeclareAbstractState(AbstractValue.Make(UserCommand()))
        # Read by MakeSimDiagram / MakeHardwareDiagram: the mapper and the planner poll on this grid.
        self.poll_period = float(poll_period)
        self.DeclarePeriodicUnrestrictedUpdateEvent(poll_period, 0.0, self._update_command)
        # Every camera frame, at the video writer's times, so the image is rendered once; every
        # ``_every``-th frame is used.
        self._fps = camera_fps
        self._camera_width = camera_width
        self._every = max(1, int(round(camera_fps / view_rate)))
        self.DeclarePeriodicPublishEvent(1.0 / camera_fps, 0.0, self._publish_view)
        self.DeclareStateOutputPort("user_command", self._command)

        self._jpeg_quality = int(jpeg_quality)
        self._folder = Path(log_folder) if log_folder is not None else None
        self._log_file = self._folder / "ui_commands.json" if self._folder is not None else None
        self._allow_arming = bool(allow_arming)
        self._segment = None  # the VideoFile being recorded
        self._segment_start = (math.nan, math.nan)  # its first frame's (sim time, wall time)
        self.segments: list[dict] = []
        self._path_W: deque[np.ndarray] = deque(maxlen=int(30 * view_rate))  # the last 30 s
        self._ground_o = -1.0  # the preview's ground height below the pelvis [m] (until a model)
        # Side data for reports and tests, like the video writer's timings: every latched command.
        self.command_log: list[dict] = []
        self._message = ""
        self._preview_camera_set = False
        self._meshcat = meshcat or Meshcat(MeshcatParams(host=host, show_stats_plot=False))
        self._fov_y_deg = fov_y_deg
        self._setup_preview()

        if token is None and needs_token(host):
            token = secrets.token_urlsafe(16)
        self._token = token
        self._shared = _Shared(
            render_page(self._meshcat.port(), aspect, fov_y_deg, hardware, self._allow_arming), token
        )
        self._shared.can_record = self._folder is not None
        self._server = ThreadingHTTPServer((host, port), _Handler)
        self._server.daemon_threads = True
        self._server.shared = self._shared
        self._host = host
        self._thread = threading.Thread(target=self._server.serve_forever, name="ttl-ui-http", daemon=True)
        self._thread.start()

    # --- public ---------------------------------------------------------------------------------

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self._host in ("", "0.0.0.0", "*") else self._host
        if ":" in host:
            host = f"[{host}]"
        query = f"?token={self._token}" if self._token else ""
        return f"http://{host}:{self._server.server_address[1]}/{query}"

    @property
    def token(self) -> str | None:
        return self._token

    def attach_vehicle(self, vehicle) -> None:
        """A real flight's MavlinkVehicle, for Stop / Engage / Land (MakeHardwareDiagram calls it)."""
        self._shared.vehicle = vehicle

    @property
    def meshcat(self) -> Meshcat:
        return self._meshcat

    @property
    def command_times(self) -> list[float]:
        """Simulated time of each latched command (for the planning summary's ``responses``)."""
        return [c["sim_time"] for c in self.command_log]

    def stop_recording(self) -> None:
        """Closes a segment still being recorded (the end of a run); call from the simulation's
        thread once it stopped."""
        with self._shared.lock:
            self._shared.recording = False
        self._close_segment()

    def close(self) -> None:
        """Stops the page's server (the preview's Meshcat stops when this system is deleted)."""
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=5)
        self._close_segment()
        self._write_log()

    # --- events ---------------------------------------------------------------------------------

    def _update_command(self, context, state):
        # One click per poll, in order: two clicks within a poll are two commands, 10 ms apart
        # (the mapper sees each; none is lost behind a later one).
        click = self._shared.pop_click()
        if click is None:
            return EventStatus.DidNothing()
        if click.action in LOCAL_ACTIONS:
            self._local_action(context, click)
            return EventStatus.DidNothing()
        mapper: MapperState = self._mapper.Eval(context)
        command: UserCommand = context.get_abstract_state(self._command).get_value()
        t = context.get_time()
        if mapper.mode == INITIALIZING:
            self._message = f"'{click.action}' ignored: the subject is not localized yet"
            return EventStatus.DidNothing()
        entry = {"action": click.action, "preview_camera_o": None}
        azimuth = elevation = distance = None
        mode = VIEW if click.action == "shot" else ACTIONS[click.action]
        if click.action == "view":
            X_oC = self._meshcat.GetTrackedCameraPose()
            if X_oC is not None:
                p = X_oC.translation()
                entry["preview_camera_o"] = [float(x) for x in p]
                azimuth, elevation, distance = view_from_preview_camera(p)
            elif mapper.virtual is not None:
                # The browser has not reported a camera (it never moved): fly to the virtual
                # camera the preview was set to.
                v = mapper.virtual
                azimuth, elevation, distance = np.degrees(v.azimuth), np.degrees(v.elevation), v.distance
            self._message = (
                "fly to the current view"
                if azimuth is None
                else f"fly to azimuth {azimuth:.1f} deg, elevation {elevation:.1f} deg, "
                f"distance {distance:.2f} m"
            )
        elif click.action == "shot":
            with self._shared.lock:
                shot = dict(self._shared.shots[click.index])
            azimuth, elevation, distance = shot["azimuth_deg"], shot["elevation_deg"], shot["distance"]
            entry["shot"] = shot["name"]
            self._set_preview_view(azimuth, elevation, distance)
            self._message = f"fly to shot '{shot['name']}'"
        else:
            self._message = "track the subject" if click.action == "track" else "stop: hold position"
        command = UserCommand(mode, azimuth, elevation, distance, None, command.command_id + 1, t)
        entry.update(
            command_id=command.command_id,
            mode=command.mode,
            azimuth_deg=azimuth,
            elevation_deg=elevation,
            distance=distance,
            sim_time=t,
            clicked_wall=click.clicked_wall if np.isfinite(click.clicked_wall) else None,
            received_wall=click.received_wall,
            latched_wall=time.time(),
            frame_heading=float(mapper.frame_heading) if np.isfinite(mapper.frame_heading) else None,
        )
        self.command_log.append(entry)
        state.get_mutable_abstract_state(self._command).set_value(command)
        self._write_log()
        return EventStatus.Succeeded()

    def _local_action(self, context, click: Click) -> None:
        """The page's actions that change no command: they act on the preview and the shots."""
        if click.action == "save_shot":
            view = self._current_view(context)
            if view is None:
                self._message = "no view to save yet"
                return
            with self._shared.lock:
                if len(self._shared.shots) >= MAX_SHOTS:  # (several saves queued at once)
                    self._message = f"{MAX_SHOTS} shots saved already"
                    return
                name = click.name or f"Shot {len(self._shared.shots) + 1}"
                shot = {"name": name, "azimuth_deg": view[0], "elevation_deg": view[1], "distance": view[2]}
                self._shared.shots.append(shot)
                shots = list(self._shared.shots)
            self._message = (
                f"saved '{name}': azimuth {view[0]:.1f} deg, elevation {view[1]:.1f} deg, "
                f"distance {view[2]:.2f} m"
            )
            if self._folder is not None:
                self._folder.mkdir(parents=True, exist_ok=True)
                (self._folder / "shots.json").write_text(json.dumps(shots, indent=1))
        elif click.action == "preview_drone":
            drone = self._drone_in_frame_o(context)
            if drone is None:
                self._message = "the drone's view needs the subject localized"
                return
            self._meshcat.SetCameraPose(drone, [0.0, 0.0, 0.0])
            self._message = "preview from the drone's view"

    def _current_view(self, context) -> tuple[float, float, float] | None:
        """The preview camera's virtual view (azimuth deg, elevation deg, distance m), or the
        mapper's virtual camera while the browser has not reported one."""
        X_oC = self._meshcat.GetTrackedCameraPose()
        if X_oC is not None:
            return view_from_preview_camera(X_oC.translation())
        v = self._mapper.Eval(context).virtual
        if v is None:
            return None
        return float(np.degrees(v.azimuth)), float(np.degrees(v.elevation)), float(v.distance)

    def _set_preview_view(self, azimuth_deg: float, elevation_deg: float, distance: float) -> None:
        v = VirtualCamera(
            np.radians(azimuth_deg), np.radians(elevation_deg), distance, np.radians(self._fov_y_deg)
        )
        self._meshcat.SetCameraPose(v.position(), [0.0, 0.0, 0.0])

    def _drone_in_frame_o(self, context) -> np.ndarray | None:
        """The real camera's position relative to the localized subject, in frame o."""
        history: PoseHistory = self._history.Eval(context)
        mapper: MapperState = self._mapper.Eval(context)
        loc = self._localization.Eval(context)
        p_WS = np.asarray(loc[LOC_POSITION])
        if len(history.rows) == 0 or loc[LOC_STATUS] != LocalizationStatus.LOCALIZED:
            return None
        X_now = history.at(history.rows[-1, 0])
        if X_now is None or not np.all(np.isfinite(p_WS)) or not np.isfinite(mapper.frame_heading):
            return None
        return rotation_z(-mapper.frame_heading) @ (X_now.translation() - p_WS)

    def _publish_view(self, context):
        frame = int(round(context.get_time() * self._fps))
        self._record(context)
        if frame % self._every:
            return
        self._publish_camera(context)
        virtual = self._publish_preview(context)
        self._publish_status(context, virtual)

    # --- camera view ----------------------------------------------------------------------------

    def _publish_camera(self, context) -> None:
        image = self._color.Eval(context)
        if image.width() == 0:
            return
        bgr = cv2.cvtColor(image.data, cv2.COLOR_RGBA2BGR)
        detection = self._joints_2d.Eval(context)
        if detection.person_found:
            scale = 1.0 if self._camera_width is None else image.width() / self._camera_width
            draw_detection(bgr, detection, scale)
        ok, jpeg = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, self._jpeg_quality])
        if ok:
            with self._shared.lock:
                self._shared.jpeg = jpeg.tobytes()

    # --- recording ------------------------------------------------------------------------------

    def _record(self, context) -> None:
        """Every camera frame while the operator records: the clean image (no overlay) into the
        current segment; a segment opens and closes at the first frame after Record / Stop."""
        with self._shared.lock:
            wanted = self._shared.recording
        if not wanted:
            self._close_segment()
            return
        image = self._color.Eval(context)
        if image.width() == 0:
            return
        if self._segment is None:
            folder = self._folder / "recordings"
            folder.mkdir(parents=True, exist_ok=True)
            name = f"segment_{len(self.segments) + 1:03d}.mp4"
            self._segment = VideoFile(folder / name, self._fps, (image.width(), image.height()))
            self._segment_start = (context.get_time(), time.time())
        self._segment.write(cv2.cvtColor(image.data, cv2.COLOR_RGBA2BGR))
        self._segment_end = context.get_time()

    def _close_segment(self) -> None:
        if self._segment is None:
            return
        self._segment.close()
        start, start_wall = self._segment_start
        self.segments.append(
            {
                "file": f"recordings/{self._segment.filename.name}",
                "frames": self._segment.frames,
                "start_time": start,
                "end_time": self._segment_end,
                "start_wall": start_wall,
                "end_wall": time.time(),
                "codec": self._segment.codec,
            }
        )
        self._segment = None
        (self._folder / "recordings" / "segments.json").write_text(json.dumps(self.segments, indent=1))

    # --- 3D preview -----------------------------------------------------------------------------

    def _setup_preview(self) -> None:
        m = self._meshcat
        m.SetProperty("/Axes", "visible", False)
        m.SetProperty("/Cameras/default/rotated/<object>", "fov", float(self._fov_y_deg))
        for k, (_, _, colour) in enumerate(SEGMENTS):
            m.SetObject(f"/model/bones/{k}", Cylinder(0.035, 1.0), colour)
        for k in range(sk.NUM_JOINTS):
            colour = (
                _RIGHT if "right" in sk.JOINT_NAMES[k] else _LEFT if "left" in sk.JOINT_NAMES[k] else _CENTRE
            )
            m.SetObject(f"/model/joints/{k}", Sphere(0.05 if k else 0.11), colour)
        m.SetObject("/drone/real", Box(0.35, 0.35, 0.08), Rgba(0.15, 0.15, 0.18, 1.0))
        m.SetObject("/drone/target", Sphere(0.12), Rgba(0.2, 0.85, 0.4, 0.6))
        # The estimated subject's heading (an arrow on the ground) and its path over the last 30 s.
        m.SetObject("/subject/heading", Cylinder(0.03, 1.0), _HEADING)
        for path in ("/model", "/drone/real", "/drone/target", "/subject"):
            m.SetProperty(path, "visible", False)
        # Until the subject is localized: a frontal view at about the drone's distance.
        m.SetCameraPose([5.0, 0.0, 1.2], [0.0, 0.0, 0.0])

    def _publish_preview(self, context) -> tuple[float, float, float] | None:
        """Draws the model and the drone in frame o; returns the preview camera's virtual view."""
        m = self._meshcat
        history: PoseHistory = self._history.Eval(context)
        if len(history.rows) == 0:
            return None
        mapper: MapperState = self._mapper.Eval(context)
        X_now = history.at(history.rows[-1, 0])
        heading = mapper.frame_heading
        if not np.isfinite(heading):
            if X_now is None:
                return None
            heading = provisional_heading(X_now.rotation().matrix())
        scale = self._scale.Eval(context)
        height = (
            scale[SCALE_HEIGHT] if scale[SCALE_VALID] > 0.5 and np.isfinite(scale[SCALE_HEIGHT]) else None
        )
        pose: Skeleton3d = self._pose.Eval(context)
        X_capture = history.at(pose.time) if pose.valid else None
        if X_capture is not None and np.all(np.isfinite(pose.joints)):
            h = height or NOMINAL_HEIGHT
            joints = model_joints_o(pose.joints, X_capture.rotation().matrix(), h, heading)
            points = np.vstack([joints, sk.mid_shoulder(joints), sk.mid_hip(joints)])
            for k, (i, j, _) in enumerate(SEGMENTS):
                m.SetTransform(f"/model/bones/{k}", segment_matrix(points[i], points[j]))
            for k in range(sk.NUM_JOINTS):
                m.SetTransform(f"/model/joints/{k}", RigidTransform(joints[k]))
            self._ground_o = ground_height_o(joints, h)
            m.SetTransform("/Grid", RigidTransform([0.0, 0.0, self._ground_o]))
            m.SetProperty("/model", "visible", True)
        if mapper.mode != INITIALIZING and mapper.virtual is not None and not self._preview_camera_set:
            # First localized: the preview camera starts at the real drone's view (frame o,
            # azimuth 0, its elevation and distance).
            m.SetCameraPose(mapper.virtual.position(), [0.0, 0.0, 0.0])
            self._preview_camera_set = True
        loc = self._localization.Eval(context)
        p_WS = np.asarray(loc[LOC_POSITION])
        if (
            loc[LOC_STATUS] == LocalizationStatus.LOCALIZED
            and np.all(np.isfinite(p_WS))
            and X_now is not None
        ):
            R_oW = rotation_z(-heading)
            self._draw_subject_track(p_WS, R_oW, mapper.subject_heading - heading)
            m.SetTransform("/drone/real", RigidTransform(R_oW @ (X_now.translation() - p_WS)))
            m.SetProperty("/drone/real", "visible", True)
            if mapper.desired_camera_W is not None and mapper.mode != INITIALIZING:
                m.SetTransform("/drone/target", RigidTransform(R_oW @ (mapper.desired_camera_W - p_WS)))
                m.SetProperty("/drone/target", "visible", True)
        X_oC = m.GetTrackedCameraPose()
        return view_from_preview_camera(X_oC.translation()) if X_oC is not None else None

    def _draw_subject_track(self, p_WS: np.ndarray, R_oW: np.ndarray, heading_o: float) -> None:
        """The subject's estimated path (the last 30 s) and heading, on the preview's ground."""
        m = self._meshcat
        self._path_W.append(np.array(p_WS, float))
        ground = np.array([0.0, 0.0, self._ground_o])
        if len(self._path_W) >= 2:
            path_o = (np.array(self._path_W) - p_WS) @ R_oW.T
            path_o[:, 2] = self._ground_o
            m.SetLine("/subject/path", path_o.T, 3.0, _PATH)
        if np.isfinite(heading_o):
            tip = ground + HEADING_ARROW_M * np.array([np.cos(heading_o), np.sin(heading_o), 0.0])
            m.SetTransform("/subject/heading", segment_matrix(ground, tip))
        m.SetProperty("/subject", "visible", True)

    # --- status ---------------------------------------------------------------------------------

    def _publish_status(self, context, virtual) -> None:
        mapper: MapperState = self._mapper.Eval(context)
        plan: PlanStatus = self._plan.Eval(context)
        scale = self._scale.Eval(context)
        loc = self._localization.Eval(context)
        status = LocalizationStatus(int(loc[LOC_STATUS])).name.lower()
        windows = int(scale[SCALE_WINDOWS]) if np.isfinite(scale[SCALE_WINDOWS]) else 0
        height_valid = bool(scale[SCALE_VALID] > 0.5 and np.isfinite(scale[SCALE_HEIGHT]))
        ready = mapper.mode != INITIALIZING
        clock = f"t = {context.get_time():.1f} s"
        if ready:
            mode_text = f"Mode: {mapper.mode} ({mapper.note}), {clock}"
        else:
            mode_text = f"Initializing: {mapper.note}; scale windows accepted: {windows}, {clock}"
        p = loc[LOC_POSITION]
        localization_text = f"Localization: {status}" + (
            f", subject at ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) m" if np.all(np.isfinite(p)) else ""
        )
        height_text = (
            f"Estimated height: {scale[SCALE_HEIGHT]:.2f} m ({windows} window{'s' * (windows != 1)})"
            if height_valid
            else "Estimated height: not yet (fly the initialization manoeuvre)"
        )
        virtual_text = (
            f"Preview camera: azimuth {virtual[0]:.1f} deg, elevation {virtual[1]:.1f} deg, "
            f"distance {virtual[2]:.2f} m"
            if virtual is not None
            else "Preview camera: not reported yet"
        )
        if plan.last_request_id < 0:
            plan_text = "No viewpoint requested yet"
        elif plan.feasible:
            plan_text = f"Request {plan.last_request_id}: feasible ({plan.reason})"
        else:
            plan_text = f"Request {plan.last_request_id} infeasible: {plan.reason}"
        value = {
            "sim_time": context.get_time(),
            "ready": ready,
            "mode": mapper.mode,
            "note": mapper.note,
            "mode_text": mode_text,
            "localization": status,
            "localization_text": localization_text,
            "subject_position_W": [float(x) for x in p] if np.all(np.isfinite(p)) else None,
            "height_m": float(scale[SCALE_HEIGHT]) if height_valid else None,
            "height_text": height_text,
            "scale_windows": windows,
            "virtual_camera": None
            if virtual is None
            else {"azimuth_deg": virtual[0], "elevation_deg": virtual[1], "distance": virtual[2]},
            "virtual_text": virtual_text,
            "frame_heading": mapper.frame_heading if np.isfinite(mapper.frame_heading) else None,
            "plan_request": plan.last_request_id,
            "plan_feasible": bool(plan.feasible),
            "plan_reason": plan.reason,
            "plan_text": plan_text,
            "adjusted": list(mapper.adjusted),
            "adjusted_text": ("Adjusted: " + "; ".join(mapper.adjusted)) if mapper.adjusted else "",
            "message": self._message,
            "commands": list(self.command_log),
            "segments": list(self.segments),
            "vehicle": None,
        }
        if self._link_status is not None and self._link_status.HasValue(context):
            value["vehicle"] = vehicle_status(self._link_status.Eval(context), self._allow_arming)
        with self._shared.lock:
            self._shared.status = value

    def _write_log(self) -> None:
        if self._log_file is not None:
            self._log_file.parent.mkdir(parents=True, exist_ok=True)
            self._log_file.write_text(json.dumps(self.command_log, indent=1))


def MakeThroughTheLensUI(scenario, *, host: str = "127.0.0.1", port: int = 0, log_folder=None, **kwargs):
    """A ThroughTheLensUI sized for ``scenario``'s camera, its frames at the video's rate."""
    from ttl_drake.scenario import video_format

    c = scenario.camera
    _, fps = video_format(scenario.output, c)
    return ThroughTheLensUI(
        camera_fps=fps,
        camera_width=c.width,
        aspect=c.width / c.height,
        fov_y_deg=c.fov_y_deg,
        host=host,
        port=port,
        log_folder=log_folder,
        **kwargs,
    )
