"""Typed scenario files: one YAML file describes one diagram you can run.

Loaded with ``pydrake.common.yaml.yaml_load_typed`` (unknown keys and wrong types fail there),
then every field with a ``range`` is checked here, so a bad file fails before anything is built
and the error names the field. Union fields pick their type with a YAML tag, e.g.
``path: !WalkPath {waypoints: [[0, 0], [4, 0]]}``.

Frames: world W is z-up with the ground at z = 0. Angles in files are degrees.
"""

import dataclasses
import math
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path

from pydrake.common.yaml import yaml_load, yaml_load_typed
from pydrake.systems.analysis import SimulatorConfig

from ttl_drake.control.autopilot_model import ArduCopterGuided, Px4Offboard
from ttl_drake.errors import UserError
from ttl_drake.hardware.config import CheckMavlinkVehicle, MavlinkVehicle, SafetyEnvelope
from ttl_drake.localization.scale_math import SCALE_METHODS
from ttl_drake.resources import scenarios_dir

DEFAULT_SCENARIO = scenarios_dir() / "default.yaml"


class ScenarioError(UserError):
    """A scenario file that cannot be run; the message names the file and the field."""


def _bounded(default, lo: float, hi: float, **kwargs):
    """A dataclass field whose value must lie in [lo, hi] (checked by ValidateScenario)."""
    return field(default=default, metadata={"range": (lo, hi)}, **kwargs)


def _vector(default: list[float], size: int, lo: float = -math.inf, hi: float = math.inf):
    """A list-of-floats field with a fixed length and optional element bounds."""
    return field(default_factory=lambda: list(default), metadata={"size": size, "range": (lo, hi)})


@dataclass(kw_only=True)
class CameraSpec:
    # Full sensor resolution; the paper's Zenmuse X3 records 1280x720.
    width: int = _bounded(1280, 16, 4096)
    height: int = _bounded(720, 16, 4096)
    # Vertical field of view of the (fixed) lens.
    fov_y_deg: float = _bounded(50.0, 10.0, 150.0)
    # Resolution the perception stages process (the paper downsizes to 304x176).
    processing_width: int = _bounded(304, 16, 4096)
    processing_height: int = _bounded(176, 16, 4096)
    # Frame rate of the camera (video and detector input).
    fps: float = _bounded(30.0, 1.0, 120.0)
    # Render clipping range [m].
    near: float = _bounded(0.1, 0.01, 10.0)
    far: float = _bounded(100.0, 1.0, 1000.0)
    # VTK render backend: "EGL" works headless; "GLX" needs a display.
    render_backend: str = "EGL"


@dataclass(kw_only=True)
class GimbalSpec:
    # First-order response time constant of yaw and pitch [s].
    time_constant: float = _bounded(0.08, 0.0, 2.0)
    # Slew-rate limit of each axis [deg/s].
    max_rate_deg: float = _bounded(120.0, 1.0, 1000.0)
    # Pitch range, negative is looking down (Zenmuse X3: -90 to +30).
    pitch_min_deg: float = _bounded(-90.0, -90.0, 0.0)
    pitch_max_deg: float = _bounded(30.0, 0.0, 90.0)
    # Gimbal pivot in the airframe body frame [m] (hangs under the centre).
    mount_offset: list[float] = _vector([0.06, 0.0, -0.08], 3, -1.0, 1.0)
    # Update period of the gimbal's stabilization loop [s].
    period: float = _bounded(0.005, 1e-4, 0.1)


@dataclass(kw_only=True)
class IdealTracking:
    """No autopilot model: the targets go straight to the quadrotor's tracking controller, which
    follows them to millimetres (the paper's simulation; controlled perception experiments)."""


@dataclass(kw_only=True)
class SimVehicle(SafetyEnvelope):
    """The simulated quadrotor (pydrake.examples.QuadrotorPlant) behind a simulated autopilot.

    The plan reaches it as it reaches a real one: a safety layer streams limited targets at
    ``stream_rate_hz`` (the limits below are ``MavlinkVehicle``'s, with its defaults), an
    autopilot model flies them as ArduCopter GUIDED or PX4 OFFBOARD would
    (``ttl_drake/control/autopilot_model.py``), and the quadrotor follows the model's motion."""

    # Control loop period of the trajectory-tracking controller [s].
    controller_period: float = _bounded(0.004, 1e-4, 0.05)
    # How the autopilot flies the targets: !ArduCopterGuided {...}, !Px4Offboard {...} (their
    # parameters, the autopilots' names in the comments) or !IdealTracking {} (no model).
    autopilot: ArduCopterGuided | Px4Offboard | IdealTracking = field(default_factory=ArduCopterGuided)
    # Rate of the target stream [Hz] (the MAVLink link's SET_POSITION_TARGET_LOCAL_NED rate).
    stream_rate_hz: float = _bounded(20.0, 5.0, 100.0)
    # The safety limits of every target: SafetyEnvelope's fields (hardware/config.py), inherited.


@dataclass(kw_only=True)
class Native:
    """The clip's own root motion, rotated to start at `position` facing `heading_deg`."""

    position: list[float] = _vector([0.0, 0.0], 2, -1000.0, 1000.0)
    heading_deg: float = _bounded(0.0, -360.0, 360.0)


@dataclass(kw_only=True)
class Standing:
    """The clip played in place (its horizontal root travel removed)."""

    position: list[float] = _vector([0.0, 0.0], 2, -1000.0, 1000.0)
    heading_deg: float = _bounded(0.0, -360.0, 360.0)


@dataclass(kw_only=True)
class Turning:
    """In place, the body turning at a constant rate."""

    position: list[float] = _vector([0.0, 0.0], 2, -1000.0, 1000.0)
    heading_deg: float = _bounded(0.0, -360.0, 360.0)
    yaw_rate_deg: float = _bounded(20.0, -180.0, 180.0)


@dataclass(kw_only=True)
class WalkPath:
    """In place, carried along a polyline of (x, y) waypoints, facing the direction of travel."""

    waypoints: list[list[float]] = field(default_factory=lambda: [[0.0, 0.0], [4.0, 0.0]])
    # Ground speed [m/s]; 0 means the clip's own average speed.
    speed: float = _bounded(0.0, 0.0, 5.0)
    # Return to the first waypoint and repeat.
    closed: bool = False
    # Stand at the first waypoint (the clip playing in place, facing along the path) until this
    # time [s], then walk: the paper starts the initialization while the subject is fairly static.
    start_s: float = _bounded(0.0, 0.0, 3600.0)


@dataclass(kw_only=True)
class SubjectSpec:
    # Motion clip in models/motions/ (see `ttl-drake clips`), or the path of a clip .npz converted
    # by scripts/import_mocap.py (the fetched corpus).
    clip: str = "dance_b"
    # Whose proportions: a body of models/bodies/bodies.json (`ttl-drake clips --bodies`), e.g.
    # "cmu02"; the clip is re-posed onto it. Empty: the clip's own body.
    body: str = ""
    # Stature of the subject [m]; the paper's search range is 1.4-2.2 m.
    height: float = _bounded(1.75, 1.4, 2.2)
    # Playback speed factor of the clip.
    speed: float = _bounded(1.0, 0.05, 5.0)
    # Where the body goes.
    path: Native | Standing | Turning | WalkPath = field(default_factory=Standing)
    # Clothing colours, RGB in [0, 1] (BlazePose needs a visible face and limbs).
    skin_rgb: list[float] = _vector([0.87, 0.70, 0.58], 3, 0.0, 1.0)
    shirt_rgb: list[float] = _vector([0.80, 0.18, 0.16], 3, 0.0, 1.0)
    trousers_rgb: list[float] = _vector([0.15, 0.22, 0.45], 3, 0.0, 1.0)


@dataclass(kw_only=True)
class ScriptedOrbit:
    """Ground-truth shortcut until planning lands: orbit the subject's start position."""

    radius: float = _bounded(5.0, 1.5, 50.0)
    # Altitude of the drone above the ground [m]; never below the 1 m safety floor.
    altitude: float = _bounded(2.0, 1.0, 100.0)
    # Angular rate once up to speed [deg/s]; positive is counter-clockwise seen from above.
    angular_rate_deg: float = _bounded(14.0, -60.0, 60.0)
    # Start angle about the subject, from the subject's facing direction [deg].
    start_azimuth_deg: float = _bounded(0.0, -360.0, 360.0)
    # Time to ramp up (and down) the angular rate smoothly [s].
    ramp_time: float = _bounded(3.0, 0.1, 60.0)
    # Speed limit of the drone [m/s] (paper: 1.5); the orbit is rejected if it exceeds it.
    max_speed: float = _bounded(1.5, 0.1, 20.0)


@dataclass(kw_only=True)
class View:
    """Set the virtual camera (frame o: azimuth 0 = the real camera's view when the subject was
    first localized). Fields left out keep their value."""

    at: float = _bounded(0.0, 0.0, 3600.0)
    azimuth_deg: float | None = None
    elevation_deg: float | None = None
    # Virtual camera distance [m at the model's estimated scale].
    distance: float | None = None
    # Zoom factor of the virtual camera's field of view (2: subject twice as large).
    zoom: float | None = None


@dataclass(kw_only=True)
class Track:
    """Switch to subject-oriented tracking from the current viewpoint (paper Sec. IV-B)."""

    at: float = _bounded(0.0, 0.0, 3600.0)


@dataclass(kw_only=True)
class Hold:
    """Stop: hold the current position."""

    at: float = _bounded(0.0, 0.0, 3600.0)


@dataclass(kw_only=True)
class ThroughTheLens:
    """The paper's loop: initialize the scale with a sideways move, then fly the user's commands."""

    # Where the drone is launched, relative to the subject's start: distance [m], direction from
    # the subject's facing [deg], altitude [m] (the only use of the subject's true position).
    start_distance: float = _bounded(5.0, 2.0, 30.0)
    start_azimuth_deg: float = _bounded(0.0, -360.0, 360.0)
    start_altitude: float = _bounded(2.0, 1.0, 50.0)
    # Distance amplification for safety (Eq. 7).
    beta: float = _bounded(1.0, 0.5, 5.0)
    # Sideways initialization manoeuvre (paper: no elevation change) [m] and when it starts [s].
    init_displacement: float = _bounded(1.2, 0.2, 5.0)
    init_start: float = _bounded(0.5, 0.0, 60.0)
    # Speed and acceleration limits of the trajectory [m/s, m/s^2] (paper: 1.5, 2.5).
    max_speed: float = _bounded(1.5, 0.1, 10.0)
    max_acceleration: float = _bounded(2.5, 0.1, 20.0)
    # Jerk limit of the trajectory [m/s^3] (ours; the paper checks none). Plans that changed their
    # acceleration at up to 29 m/s^3 were flown 40 % faster than planned by ArduCopter SITL (1.83
    # on 1.34 m/s); the vehicle's max_jerk (5) smooths what is sent. At 3 tracking a turning subject
    # lost 73 deg of its view (refused follower plans), at 8: 14 deg, flown at 1.54 on 1.31 m/s.
    max_jerk: float = _bounded(8.0, 0.5, 100.0)
    # Never below this altitude [m] (paper: 1 m) nor closer to the subject than min_distance [m].
    min_altitude: float = _bounded(1.0, 0.5, 100.0)
    min_distance: float = _bounded(2.0, 1.0, 50.0)
    # Subject-oriented tracking replans when the desired viewpoint moves more than this [m].
    tracking_replan_distance: float = _bounded(0.15, 0.01, 5.0)
    # Tracking requests lead the moving viewpoint by this [s] and, with tracking_moving_goal,
    # carry its velocity: each plan passes the request moving with it (then brakes, if no newer
    # plan replaces it) instead of stopping there. Off by default: on Table II's motions it
    # tracked no better (dance 0.70 against 0.68 m) and a subject that stops leaves the drone
    # its braking distance past the view. (tracking_follower, on by default, implies it.)
    tracking_lookahead: float = _bounded(0.6, 0.0, 3.0)
    tracking_moving_goal: bool = False
    # Tracking plans shaped by a saturated PD follower of the moving viewpoint (PlannerConfig.
    # follower, FollowerTiming's defaults); implies tracking_moving_goal. Tried before the
    # intercept horizons and the limits' timing; requests then go out every frame (the
    # replan distance is not used). On by default: over Table II's walk and 35 CMU dances it
    # tracked better on 24 of 38 (walk 0.09 -> 0.05 m, dances' mean 2.06 -> 1.77 m, worst 4.08
    # -> 3.32 m, a steadily turning dancer 3.16 -> 0.70 m) though not on all (the shipped salsa
    # 1.26 -> 1.42 m, the slow dance 0.34 -> 0.35 m).
    tracking_follower: bool = True
    # Tracking plans reach their (moving) request in the shortest of these times [s] the limits
    # allow, instead of the limits' own trapezoid timing (see PlannerConfig.intercept_horizons);
    # implies tracking_moving_goal. Empty: off (Table II: walk and slow dance better, the dance
    # worse; numbers in PlannerConfig).
    tracking_intercept_horizons: list[float] = field(default_factory=list, metadata={"range": (0.2, 10.0)})
    # A tracking request moves at most this far from the last one [m]: the estimate's noise
    # does not make the flight jump about. At the paper's 4.6 Hz, 0.3 m lets the requests follow
    # a viewpoint at up to 1.4 m/s (0.2 m: 0.9 m/s, too slow for a subject turning 15 deg/s
    # filmed from 5 m).
    tracking_max_request_step: float = _bounded(0.3, 0.05, 5.0)
    # The user's commands, by time.
    commands: list[View | Track | Hold] = field(default_factory=list)


@dataclass(kw_only=True)
class BlazePoseDetector:
    """MediaPipe BlazePose on the rendered pixels."""

    # "downscale": the whole frame at the processing resolution (paper); "crop": around the last
    # detection, upscaled (sees the subject farther away).
    mode: str = "crop"
    # The last frame's landmarks give this frame's region (MediaPipe's tracking): the pose
    # detector then runs only when the person is lost. false: every frame from scratch.
    track: bool = True
    # torch threads while BlazePose's networks run (0: every core). On 2 idle cores 2 threads
    # take ~18 ms a frame, 1 thread ~25 ms; with another busy process on the cores 2 threads
    # take ~42 ms: use 1 there.
    threads: int = _bounded(0, 0, 256)


@dataclass(kw_only=True)
class ProjectedDetector:
    """Ground-truth joints projected with the camera, with noise (for controlled experiments)."""

    noise_px: float = _bounded(1.5, 0.0, 100.0)
    dropout: float = _bounded(0.02, 0.0, 1.0)
    outlier_probability: float = _bounded(0.0, 0.0, 1.0)
    outlier_px: float = _bounded(40.0, 0.0, 1000.0)


@dataclass(kw_only=True)
class PerceptionSpec:
    detector: BlazePoseDetector | ProjectedDetector = field(default_factory=BlazePoseDetector)
    # Lifter weights; empty: models/lifter/lifter.pt.
    lifter_weights: str = ""


@dataclass(kw_only=True)
class LocalizationSpec:
    # Frames per scale window and the window's time span (paper: 15 frames in 2 s).
    window_size: int = _bounded(15, 3, 200)
    window_duration: float = _bounded(2.0, 0.2, 30.0)
    # "errors_in_variables" (Eq. 1 for a standing subject, with the noise of the lifted depth and
    # of the navigation: unbiased), "anchored" (Eq. 4 over the whole window, biased low by the
    # depth noise), "least_squares" (Eq. 4) or "eq5" (the paper's ratio mean).
    method: str = "errors_in_variables"
    # Standard deviation of the navigation position noise [m] (paper Fig. 3: 0-0.12).
    nav_noise_std: float = _bounded(0.0, 0.0, 5.0)
    # Rate of the navigation estimate [s].
    nav_period: float = _bounded(0.02, 0.001, 1.0)
    # No usable detection for this long: status LOST [s].
    lost_timeout: float = _bounded(1.0, 0.05, 60.0)
    # Filter the per-frame fixes into a position and velocity predicted to now (a constant-velocity
    # Kalman filter with outlier gating: ttl_drake/localization/subject_filter.py); false uses each
    # fix raw, as the paper does.
    subject_filter: bool = True


@dataclass(kw_only=True)
class StageBudget:
    # How often the stage runs [s] and how long its result takes to appear [s].
    period: float = _bounded(0.1, 0.001, 10.0)
    latency: float = _bounded(0.0, 0.0, 10.0)


@dataclass(kw_only=True)
class ComputeBudget:
    """Periods and latencies of the onboard stages (paper Table I); see ttl_drake/budgets.py."""

    # "paper" (Table I), "measured" (this machine) or "custom" (the stage fields below).
    preset: str = "paper"
    detector: StageBudget = field(default_factory=StageBudget)
    lifter: StageBudget = field(default_factory=StageBudget)
    scale: StageBudget = field(default_factory=StageBudget)
    localization: StageBudget = field(default_factory=StageBudget)
    viewpoint: StageBudget = field(default_factory=StageBudget)
    planning: StageBudget = field(default_factory=StageBudget)


@dataclass(kw_only=True)
class SceneSpec:
    ground_rgb: list[float] = _vector([0.42, 0.55, 0.33], 3, 0.0, 1.0)
    sky_rgb: list[float] = _vector([0.62, 0.76, 0.92], 3, 0.0, 1.0)
    # A few boxes scattered around for parallax and context.
    num_props: int = _bounded(12, 0, 200)


@dataclass(kw_only=True)
class OutputSpec:
    # Write the camera video (MP4).
    video: bool = True
    # The video's own size and rate. The simulation renders it with a second camera of this size
    # (same field of view; the camera's aspect ratio), so the full-resolution image is rendered
    # only when the detector samples it: on 2 cores a 1280x720 frame costs ~60 ms to render,
    # 640x360 ~20 ms. At most the camera's size and rate; with `recording` the camera's (the
    # clean frames are the camera's).
    video_width: int = _bounded(640, 16, 4096)
    video_height: int = _bounded(360, 16, 4096)
    video_fps: float = _bounded(15.0, 1.0, 120.0)
    # MP4 codec: "mp4v" (fast, plays in desktop players) or "vp09" (plays in browsers too, ~10x
    # slower to encode on this CPU).
    video_codec: str = "mp4v"
    # Draw the ground-truth skeleton (projected) on the video.
    overlay_ground_truth: bool = True
    # Also write recording/ (clean video, camera poses, ground truth) for `ttl-drake localize`.
    recording: bool = False
    # Rate of the signal logs [Hz].
    log_rate: float = _bounded(30.0, 1.0, 1000.0)


def video_format(
    output: OutputSpec, camera: CameraSpec, recording: bool | None = None
) -> tuple[tuple[int, int], float]:
    """The video's (width, height) and frame rate: the requested ones, at most the camera's (a
    frame cannot be sharper or come more often than the camera's); the camera's when recording
    (``recording``, default ``output.recording``: the clean frames are the camera's)."""
    recording = output.recording if recording is None else recording
    if recording or output.video_width >= camera.width:
        size = (camera.width, camera.height)
    else:
        size = (output.video_width, output.video_height)
    fps = camera.fps if recording else min(output.video_fps, camera.fps)
    return size, fps


@dataclass(kw_only=True)
class Scenario:
    # Simulated time [s].
    duration: float = _bounded(20.0, 0.0, 3600.0)
    random_seed: int = _bounded(0, 0, 2**31 - 1)
    simulator: SimulatorConfig = field(
        default_factory=lambda: SimulatorConfig(integration_scheme="runge_kutta3", accuracy=1e-3)
    )
    camera: CameraSpec = field(default_factory=CameraSpec)
    gimbal: GimbalSpec = field(default_factory=GimbalSpec)
    # The simulated quadrotor, or a real one over MAVLink (`ttl-drake fly`).
    vehicle: SimVehicle | MavlinkVehicle = field(default_factory=SimVehicle)
    subject: SubjectSpec = field(default_factory=SubjectSpec)
    # The flight: the paper's through-the-lens loop, or a ground-truth orbit (perception tests).
    flight: ScriptedOrbit | ThroughTheLens = field(default_factory=ScriptedOrbit)
    perception: PerceptionSpec = field(default_factory=PerceptionSpec)
    localization: LocalizationSpec = field(default_factory=LocalizationSpec)
    budget: ComputeBudget = field(default_factory=ComputeBudget)
    scene: SceneSpec = field(default_factory=SceneSpec)
    output: OutputSpec = field(default_factory=OutputSpec)


def LoadScenario(filename: str | Path | None = None, *, data: str | None = None) -> Scenario:
    """Loads and validates a scenario; with no arguments, the embedded default.

    Raises:
        ScenarioError: naming the file and the offending field.
    """
    if data is None:
        filename = Path(filename) if filename is not None else DEFAULT_SCENARIO
        data = _read_scenario_file(filename)
    where = str(filename) if filename is not None else "<string>"
    if not data.strip() or all(not ln.strip() or ln.lstrip().startswith("#") for ln in data.splitlines()):
        raise ScenarioError(f"{where}: the file is empty (no fields); with no file the default scenario runs")
    try:
        scenario = yaml_load_typed(schema=Scenario, data=data)
    except Exception as e:
        # Drake's message names unknown fields and tags, but not a scalar that failed to parse.
        detail = _find_unparsable_scalar(data) or _drake_message(e)
        raise ScenarioError(f"{where}: {detail}") from e
    if isinstance(scenario.vehicle, MavlinkVehicle) and scenario.vehicle.allow_arming:
        # Arming is the operator's decision at the moment of flight, never a file's.
        raise ScenarioError(
            f"{where}: vehicle.allow_arming cannot be set in a file: arming is allowed only by "
            "`ttl-drake fly --allow-arming` on the command line"
        )
    ValidateScenario(scenario, where=where)
    return scenario


def _read_scenario_file(filename: Path) -> str:
    """The text of a scenario file, or a ScenarioError that says why it cannot be read."""
    if not filename.exists():
        raise ScenarioError(f"scenario file not found: {filename}")
    if not filename.is_file():
        raise ScenarioError(f"{filename} is not a file (a scenario is one YAML file)")
    try:
        return filename.read_text(encoding="utf-8")
    except PermissionError:
        raise ScenarioError(f"{filename}: permission denied (cannot read it)") from None
    except UnicodeDecodeError:
        raise ScenarioError(f"{filename}: not a text file (a scenario is YAML, UTF-8)") from None


def ValidateScenario(scenario: Scenario, *, where: str = "scenario") -> None:
    """Checks every bounded field and the cross-field rules; raises ScenarioError."""
    problems = list(_check_fields(scenario, "")) + list(_check_rules(scenario))
    if problems:
        raise ScenarioError(f"{where}: " + "; ".join(problems))


def _check_fields(obj, prefix: str):
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        path = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            yield from _check_fields(value, path + ".")
            continue
        size = f.metadata.get("size")
        lo, hi = f.metadata.get("range", (-math.inf, math.inf))
        values = value if isinstance(value, list) else [value]
        if size is not None and len(values) != size:
            yield f"{path} must have {size} elements, got {len(values)}"
        for v in values:
            if isinstance(v, bool) or not isinstance(v, int | float):
                continue
            if not math.isfinite(v) or not lo <= v <= hi:
                yield f"{path} = {value} is outside [{lo}, {hi}]"
                break


def _check_rules(s: Scenario):
    if s.camera.processing_width > s.camera.width or s.camera.processing_height > s.camera.height:
        yield "camera.processing_width/height must not exceed camera.width/height"
    if s.camera.near >= s.camera.far:
        yield "camera.near must be less than camera.far"
    if s.gimbal.pitch_min_deg >= s.gimbal.pitch_max_deg:
        yield "gimbal.pitch_min_deg must be less than gimbal.pitch_max_deg"
    if s.camera.render_backend not in ("EGL", "GLX"):
        yield f"camera.render_backend = {s.camera.render_backend!r} must be 'EGL' or 'GLX'"
    camera_aspect = s.camera.width / s.camera.height
    video_aspect = s.output.video_width / s.output.video_height
    if abs(video_aspect / camera_aspect - 1.0) > 0.01:
        yield (
            f"output.video_width x video_height = {s.output.video_width}x{s.output.video_height} must keep "
            f"the camera's aspect ratio {s.camera.width}:{s.camera.height} (the same field of view)"
        )
    if s.output.video_codec not in ("mp4v", "vp09"):
        yield f"output.video_codec = {s.output.video_codec!r} must be 'mp4v' or 'vp09'"
    clip = s.subject.clip
    if clip.endswith(".npz"):
        if not Path(clip).is_file():
            yield f"subject.clip = {clip!r}: no such file (a clip .npz of scripts/import_mocap.py)"
    else:
        from ttl_drake.motion.clips import available_clips

        if clip not in available_clips():
            shipped = ", ".join(available_clips())
            yield f"subject.clip = {clip!r} is not a shipped clip ({shipped}: `ttl-drake clips`)"
    if s.subject.body:
        from ttl_drake.motion.bodies import load_bodies

        known = load_bodies()
        if s.subject.body not in known:
            examples = ", ".join(list(known)[:4])
            yield f"subject.body = {s.subject.body!r} is not in models/bodies/bodies.json (e.g. {examples})"
    path = s.subject.path
    if isinstance(path, WalkPath):
        if len(path.waypoints) < 2:
            yield "subject.path.waypoints needs at least 2 points"
        for i, w in enumerate(path.waypoints):
            if len(w) != 2 or not all(math.isfinite(x) for x in w):
                yield f"subject.path.waypoints[{i}] = {w} must be 2 finite numbers (x, y)"
    if isinstance(s.flight, ScriptedOrbit):
        # The orbit's top speed is radius times angular rate: refuse rather than fly too fast.
        orbit_speed = s.flight.radius * math.radians(abs(s.flight.angular_rate_deg))
        if orbit_speed > s.flight.max_speed:
            yield (
                f"flight: radius {s.flight.radius} m x angular_rate {s.flight.angular_rate_deg} deg/s gives "
                f"{orbit_speed:.2f} m/s, above flight.max_speed {s.flight.max_speed} m/s"
            )
    else:
        for i, c in enumerate(s.flight.commands):
            if isinstance(c, View):
                if c.zoom is not None and not 0.1 <= c.zoom <= 10:
                    yield f"flight.commands[{i}].zoom = {c.zoom} is outside [0.1, 10]"
                if c.distance is not None and not 0.5 <= c.distance <= 100:
                    yield f"flight.commands[{i}].distance = {c.distance} is outside [0.5, 100]"
                if c.elevation_deg is not None and not -89 <= c.elevation_deg <= 89:
                    yield f"flight.commands[{i}].elevation_deg = {c.elevation_deg} is outside [-89, 89]"
            if c.at > s.duration:
                yield f"flight.commands[{i}].at = {c.at} s is after the end of the run ({s.duration} s)"
    if isinstance(s.vehicle, MavlinkVehicle):
        yield from CheckMavlinkVehicle(s.vehicle)
        if isinstance(s.flight, ScriptedOrbit):
            yield "flight: !ScriptedOrbit needs ground truth; a real vehicle flies !ThroughTheLens"
        if isinstance(s.perception.detector, ProjectedDetector):
            yield "perception.detector: !ProjectedDetector needs ground truth; use !BlazePoseDetector"
    detector = s.perception.detector
    if isinstance(detector, BlazePoseDetector) and detector.mode not in ("crop", "downscale"):
        yield f"perception.detector.mode = {detector.mode!r} must be 'crop' or 'downscale'"
    if s.localization.method not in SCALE_METHODS:
        yield f"localization.method = {s.localization.method!r} must be one of {', '.join(SCALE_METHODS)}"
    if s.budget.preset not in ("paper", "measured", "custom"):
        yield f"budget.preset = {s.budget.preset!r} must be 'paper', 'measured' or 'custom'"
    if s.budget.preset == "custom":
        for name in ("detector", "lifter", "scale", "localization", "viewpoint", "planning"):
            stage = getattr(s.budget, name)
            if stage.latency > stage.period:
                # A processor cannot start a frame before it has finished the last one.
                yield f"budget.{name}.latency = {stage.latency} s exceeds its period {stage.period} s"
    if s.simulator.integration_scheme not in _INTEGRATION_SCHEMES:
        scheme = s.simulator.integration_scheme
        yield f"simulator.integration_scheme = {scheme!r} is not one of {_INTEGRATION_SCHEMES}"


_INTEGRATION_SCHEMES = (
    "explicit_euler",
    "implicit_euler",
    "semi_explicit_euler",
    "runge_kutta2",
    "runge_kutta3",
    "runge_kutta5",
    "bogacki_shampine3",
    "radau1",
    "radau3",
    "velocity_implicit_euler",
    "convex",
)


def _find_unparsable_scalar(data: str) -> str | None:
    """Walks the raw YAML beside the schema to name a scalar of the wrong type."""
    try:
        raw = yaml_load(data=data)
    except Exception as e:
        # PyYAML's message spans lines (context, a caret); one line with the position is enough.
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        return f"not valid YAML{where}: {getattr(e, 'problem', None) or str(e).splitlines()[0]}"
    if not isinstance(raw, dict):
        return f"the file must be a mapping of fields (e.g. `duration: 20`), not a {type(raw).__name__}"
    return _walk_scalars(raw, Scenario, "")


def _drake_message(error: Exception) -> str:
    """Drake's yaml_load_typed message in the file's own words (tags as written, one line)."""
    text = str(error).splitlines()[0]
    found = re.search(
        r"type tag value '(\w+)' did not match any of the allowed type options for '(\w+)' \((.*)\)", text
    )
    if found:
        tag, name, options = found.groups()
        names = re.findall(r"\.(\w+)'>", options)
        return f"{name}: unknown tag !{tag} (one of {', '.join('!' + n for n in names)})"
    return text


def _walk_scalars(raw, schema, prefix: str) -> str | None:
    if not isinstance(raw, dict) or not dataclasses.is_dataclass(schema):
        return None
    hints = typing.get_type_hints(schema)
    for key, value in raw.items():
        hint = hints.get(key)
        path = f"{prefix}{key}"
        if hint is None:
            return f"unknown field {path}"
        if hint in (float, int) and not isinstance(value, bool):
            try:
                hint(value)
            except (TypeError, ValueError):
                return f"{path} = {value!r} is not a number"
        elif dataclasses.is_dataclass(hint):
            found = _walk_scalars(value, hint, path + ".")
            if found:
                return found
    return None
