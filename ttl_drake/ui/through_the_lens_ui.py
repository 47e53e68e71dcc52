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

import json
import threading
import time
from collections import deque
from dataclasses import dataclass
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import cv2
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import Box, Cylinder, Meshcat, MeshcatParams, Rgba, Sphere
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import EventStatus, LeafSystem
from pydrake.systems.sensors import ImageRgba8U

from ttl_drake import skeleton as sk
from ttl_drake.geometry import rotation_z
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
from ttl_drake.recording import draw_detection
from ttl_drake.ui.page import render_page

# The page's buttons and the UserCommand mode each one sends.
ACTIONS = {"view": VIEW, "track": TRACK, "stop": HOLD}
# The model's height before the scale estimator has one [m] (only its size in the preview).
NOMINAL_HEIGHT = 1.7
# Elevations the mapper accepts (the scenario's View commands are checked against the same range).
MAX_ELEVATION_DEG = 89.0

_CENTRE, _RIGHT, _LEFT = Rgba(0.92, 0.85, 0.55, 1.0), Rgba(0.88, 0.28, 0.22, 1.0), Rgba(0.25, 0.5, 0.95, 1.0)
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


# --- The page's server ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Click:
    """A button press as the server received it."""

    action: str  # a key of ACTIONS
    received_wall: float  # time.time() when the server got it [s]
    clicked_wall: float  # the browser's clock at the click [s] (same machine: same clock), or NaN


_MAX_BODY = 4096  # bytes: a command is a few dozen


class _Shared:
    """What the HTTP threads and the simulation exchange, under one lock."""

    def __init__(self, page: str):
        self.lock = threading.Lock()
        self.page = page.encode()
        self.jpeg: bytes | None = None
        self.status: dict = {"ready": False, "mode": "starting", "mode_text": "starting..."}
        self.clicks: deque[Click] = deque(maxlen=64)

    def push_click(self, click: Click) -> None:
        with self.lock:
            self.clicks.append(click)

    def pop_click(self) -> Click | None:
        """The oldest click not yet latched (one per poll, so each becomes a command of its own)."""
        with self.lock:
            return self.clicks.popleft() if self.clicks else None


class _Handler(BaseHTTPRequestHandler):
    server_version = "ttl_drake-ui"
    timeout = 5.0  # a client that stops sending mid-request loses its thread, not the server

    def log_message(self, format, *args):
        pass  # one line per polled frame would drown the terminal

    def _send(self, code, body: bytes, content_type: str) -> None:
        self.send_response(code)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def _json(self, value, code=HTTPStatus.OK) -> None:
        self._send(code, json.dumps(value).encode(), "application/json")

    def do_GET(self):  # noqa: N802 (http.server's name)
        shared: _Shared = self.server.shared
        path = self.path.split("?", 1)[0]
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
            with shared.lock:
                status = dict(shared.status)
            self._json(status)
        else:
            self._send(HTTPStatus.NOT_FOUND, b"not found", "text/plain")

    def do_POST(self):  # noqa: N802
        shared: _Shared = self.server.shared
        received = time.time()
        if self.path.split("?", 1)[0] != "/command":
            self._send(HTTPStatus.NOT_FOUND, b"not found", "text/plain")
            return
        # Read exactly the announced body, never "until the client leaves": a missing, negative or
        # huge Content-Length is refused before anything is read.
        try:
            length = int(self.headers.get("Content-Length", ""))
        except ValueError:
            self._json({"accepted": False, "message": "Content-Length required"}, HTTPStatus.LENGTH_REQUIRED)
            return
        if not 0 <= length <= _MAX_BODY:
            self._json(
                {"accepted": False, "message": f"Content-Length {length} outside 0..{_MAX_BODY}"},
                HTTPStatus.REQUEST_ENTITY_TOO_LARGE if length > _MAX_BODY else HTTPStatus.BAD_REQUEST,
            )
            return
        try:
            body = json.loads(self.rfile.read(length) or b"{}")
            if not isinstance(body, dict):
                raise TypeError(f"a JSON object is expected, got {type(body).__name__}")
            action = str(body.get("action", ""))
            clicked = float(body.get("clicked_at_ms", "nan")) / 1e3
        except (ValueError, TypeError) as e:
            self._json({"accepted": False, "message": f"bad request: {e}"}, HTTPStatus.BAD_REQUEST)
            return
        if action not in ACTIONS:
            self._json({"accepted": False, "message": f"unknown action {action!r}"}, HTTPStatus.BAD_REQUEST)
            return
        with shared.lock:
            ready = shared.status.get("ready", False)
        if not ready:
            self._json({"accepted": False, "message": "not yet: the subject is not localized"})
            return
        shared.push_click(Click(action, received, clicked))
        self._json({"accepted": True})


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
        output_ports:
        - user_command

    Args:
        camera_fps: the camera's frame rate (the view samples whole frames, with the video writer).
        aspect: the camera image's width / height (the page's layout).
        fov_y_deg: the real lens's vertical field of view (the preview camera's).
        host, port: where the page is served; 127.0.0.1 unless asked otherwise, port 0 = any free.
        meshcat: a Meshcat to draw the preview in (default: a new one on ``host``).
        poll_period: how often clicks are latched [s] (bounds the click-to-command delay).
        view_rate: camera-view frames and preview updates per second.
        jpeg_quality: of the camera-view frames (0-100).
        log_folder: also write ``ui_commands.json`` (every latched command) there.
    """

    def __init__(
        self,
        *,
        camera_fps: float,
        aspect: float = 16 / 9,
        fov_y_deg: float = 50.0,
        host: str = "127.0.0.1",
        port: int = 0,
        meshcat: Meshcat | None = None,
        poll_period: float = 0.005,
        view_rate: float = 10.0,
        jpeg_quality: int = 80,
        log_folder: str | Path | None = None,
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
        self._command = self.DeclareAbstractState(AbstractValue.Make(UserCommand()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(poll_period, 0.0, self._update_command)
        # Every camera frame, at the video writer's times, so the image is rendered once; every
        # ``_every``-th frame is used.
        self._fps = camera_fps
        self._every = max(1, int(round(camera_fps / view_rate)))
        self.DeclarePeriodicPublishEvent(1.0 / camera_fps, 0.0, self._publish_view)
        self.DeclareStateOutputPort("user_command", self._command)

        self._jpeg_quality = int(jpeg_quality)
        self._log_file = Path(log_folder) / "ui_commands.json" if log_folder is not None else None
        # Side data for reports and tests, like the video writer's timings: every latched command.
        self.command_log: list[dict] = []
        self._message = ""
        self._preview_camera_set = False
        self._meshcat = meshcat or Meshcat(MeshcatParams(host=host, show_stats_plot=False))
        self._fov_y_deg = fov_y_deg
        self._setup_preview()

        self._shared = _Shared(render_page(self._meshcat.port(), aspect))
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
        return f"http://{host}:{self._server.server_address[1]}/"

    @property
    def meshcat(self) -> Meshcat:
        return self._meshcat

    @property
    def command_times(self) -> list[float]:
        """Simulated time of each latched command (for the planning summary's ``responses``)."""
        return [c["sim_time"] for c in self.command_log]

    def close(self) -> None:
        """Stops the page's server (the preview's Meshcat stops when this system is deleted)."""
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=5)
        self._write_log()

    # --- events ---------------------------------------------------------------------------------

    def _update_command(self, context, state):
        # One click per poll, in order: two clicks within a poll are two commands, 10 ms apart
        # (the mapper sees each; none is lost behind a later one).
        click = self._shared.pop_click()
        clicks = [click] if click is not None else []
        if not clicks:
            return EventStatus.DidNothing()
        mapper: MapperState = self._mapper.Eval(context)
        command: UserCommand = context.get_abstract_state(self._command).get_value()
        t = context.get_time()
        latched = False
        for click in clicks:
            if mapper.mode == INITIALIZING:
                self._message = f"'{click.action}' ignored: the subject is not localized yet"
                continue
            entry = {"action": click.action, "preview_camera_o": None}
            azimuth = elevation = distance = None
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
            else:
                self._message = "track the subject" if click.action == "track" else "stop: hold position"
            command = UserCommand(
                ACTIONS[click.action], azimuth, elevation, distance, None, command.command_id + 1, t
            )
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
            latched = True
        if not latched:
            return EventStatus.DidNothing()
        state.get_mutable_abstract_state(self._command).set_value(command)
        self._write_log()
        return EventStatus.Succeeded()

    def _publish_view(self, context):
        frame = int(round(context.get_time() * self._fps))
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
            draw_detection(bgr, detection)
        ok, jpeg = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, self._jpeg_quality])
        if ok:
            with self._shared.lock:
                self._shared.jpeg = jpeg.tobytes()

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
        for path in ("/model", "/drone/real", "/drone/target"):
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
            m.SetTransform("/Grid", RigidTransform([0.0, 0.0, ground_height_o(joints, h)]))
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
            m.SetTransform("/drone/real", RigidTransform(R_oW @ (X_now.translation() - p_WS)))
            m.SetProperty("/drone/real", "visible", True)
            if mapper.desired_camera_W is not None and mapper.mode != INITIALIZING:
                m.SetTransform("/drone/target", RigidTransform(R_oW @ (mapper.desired_camera_W - p_WS)))
                m.SetProperty("/drone/target", "visible", True)
        X_oC = m.GetTrackedCameraPose()
        return view_from_preview_camera(X_oC.translation()) if X_oC is not None else None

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
        }
        with self._shared.lock:
            self._shared.status = value

    def _write_log(self) -> None:
        if self._log_file is not None:
            self._log_file.parent.mkdir(parents=True, exist_ok=True)
            self._log_file.write_text(json.dumps(self.command_log, indent=1))


def MakeThroughTheLensUI(scenario, *, host: str = "127.0.0.1", port: int = 0, log_folder=None, **kwargs):
    """A ThroughTheLensUI sized for ``scenario``'s camera."""
    c = scenario.camera
    return ThroughTheLensUI(
        camera_fps=c.fps,
        aspect=c.width / c.height,
        fov_y_deg=c.fov_y_deg,
        host=host,
        port=port,
        log_folder=log_folder,
        **kwargs,
    )
