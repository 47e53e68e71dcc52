"""The ``!MavlinkVehicle`` scenario spec: a real drone over MAVLink instead of the simulated one.

A plain ``@dataclass(kw_only=True)`` like the ones in ``ttl_drake/scenario.py`` (that module
will hold ``vehicle: SimVehicle | MavlinkVehicle``). It deliberately does not import
``ttl_drake.scenario`` (which imports it), so it declares its own ``_bounded`` with the same
``{"range": (lo, hi)}`` metadata that ``ValidateScenario``'s field walk checks; the choice fields are
checked by ``CheckMavlinkVehicle``, for ``_check_rules`` to yield from.

Distances are metres, in the world frame W (ENU, origin = the autopilot's local NED origin, see
``frames.py``); altitudes are heights above that origin.
"""

# No `from __future__ import annotations`: pydrake's yaml_load_typed needs real field types.
from dataclasses import dataclass, field
from pathlib import Path

AUTOPILOTS = ("auto", "ardupilot", "px4")
GIMBAL_PROTOCOLS = ("auto", "v2", "mount")
VIDEO_PACING = ("wall", "sim")


def _bounded(default, lo: float, hi: float, **kwargs):
    """A field whose value must lie in [lo, hi] (checked by scenario.ValidateScenario)."""
    return field(default=default, metadata={"range": (lo, hi)}, **kwargs)


@dataclass(kw_only=True)
class SafetyEnvelope:
    """The safety limits of every target, the same for a real vehicle (MavlinkVehicle) and the
    simulated one (scenario.SimVehicle): a cylinder about the start point, an altitude band, the
    distance to the subject, speed, acceleration, yaw rate and jerk."""

    geofence_radius: float = _bounded(30.0, 1.0, 10000.0)
    # A height to film people from, not to get lost at: perception that puts the subject in the air
    # cannot take the drone up further than this (PX4 SITL climbed to 20.6 m under a 20 m default).
    max_altitude: float = _bounded(10.0, 1.5, 1000.0)
    min_altitude: float = _bounded(1.0, 1.0, 100.0)
    min_subject_distance: float = _bounded(2.0, 0.0, 100.0)
    max_speed: float = _bounded(1.5, 0.1, 20.0)
    max_acceleration: float = _bounded(2.5, 0.1, 20.0)
    max_yaw_rate_deg: float = _bounded(90.0, 1.0, 720.0)
    # How fast the sent acceleration may change [m/s^3]: within the autopilot's own shaping (ArduCopter
    # PSC_JERK_NE 5 m/s^3), so its position-tracking shaper follows the targets instead of lagging
    # and then overshooting them.
    max_jerk: float = _bounded(5.0, 0.5, 50.0)


@dataclass(kw_only=True)
class MavlinkVehicle(SafetyEnvelope):
    """A MAVLink vehicle (ArduPilot or PX4), its gimbal and its video stream."""

    # pymavlink connection string: "udpin:0.0.0.0:14550" (listen, as a GCS does), "udpout:HOST:PORT",
    # "tcp:HOST:PORT", "/dev/ttyACM0" (serial; baud rate in `baud`).
    url: str = "udpin:127.0.0.1:14550"
    baud: int = _bounded(57600, 1200, 4000000)
    # Our own MAVLink ids (255/190: a ground station) and the vehicle's (0: the first autopilot heard).
    source_system: int = _bounded(255, 1, 255)
    source_component: int = _bounded(190, 1, 255)
    target_system: int = _bounded(0, 0, 255)
    target_component: int = _bounded(0, 0, 255)
    # "auto": from the HEARTBEAT's autopilot field; or "ardupilot" / "px4".
    autopilot: str = "auto"
    # Never arm unless this is true; then arming is retried (with backoff) until accepted.
    allow_arming: bool = False
    # Seconds before the first arming retry (doubling up to 5 s) and before giving up.
    arming_retry_interval: float = _bounded(1.0, 0.05, 10.0)
    arming_timeout: float = _bounded(120.0, 1.0, 3600.0)
    # Take off to this height when engaged on the ground [m].
    takeoff_altitude: float = _bounded(2.5, 1.0, 100.0)
    # Switch to GUIDED/OFFBOARD and fly as soon as telemetry is good (else wait for RequestEngage()).
    engage_on_start: bool = True
    # Set the autopilot's own speed, acceleration and target-timeout parameters to ours while
    # engaging (ArduCopter WPNAV_*, GUID_TIMEOUT; PX4 MPC_*: hardware/mavlink_protocol.py), each
    # confirmed, and restore them at the end of the run; engagement is refused if one cannot be.
    set_autopilot_limits: bool = True
    # A file holding the MAVLink 2 signing key: 32 raw bytes, 64 hex digits, or a passphrase
    # (SHA-256 of it, as MAVProxy's `signing setup`). Empty: no signing.
    signing_key_file: str = ""
    # Gimbal protocol: "auto" (v2 if MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW is ACCEPTED, else
    # MAV_CMD_DO_MOUNT_CONTROL), or "v2" / "mount".
    gimbal: str = "auto"
    # Video: a file, a device index ("0") or a URL (rtsp://, udp://...) for OpenCV; empty: black frames.
    video: str = ""
    # A file source is paced by the wall clock at the file's fps ("wall") or by simulated time ("sim").
    video_pace: str = "wall"
    video_loop: bool = False
    # Rate of SET_POSITION_TARGET_LOCAL_NED and of the block's telemetry latch [Hz] (>= 20).
    stream_rate_hz: float = _bounded(20.0, 20.0, 100.0)
    # Rates requested with MAV_CMD_SET_MESSAGE_INTERVAL [Hz].
    telemetry_rate_hz: float = _bounded(30.0, 1.0, 100.0)
    gimbal_rate_hz: float = _bounded(10.0, 1.0, 50.0)
    heartbeat_rate_hz: float = _bounded(5.0, 1.0, 20.0)
    # Telemetry older than this holds the vehicle [s]; no message from the vehicle for link_timeout
    # (or no HEARTBEAT for heartbeat_timeout) is a lost link [s].
    stale_timeout: float = _bounded(0.5, 0.05, 5.0)
    link_timeout: float = _bounded(0.8, 0.1, 10.0)
    heartbeat_timeout: float = _bounded(2.5, 0.5, 30.0)
    # The autopilot's mode for holding: empty = BRAKE (ArduPilot) or AUTO.LOITER, i.e. HOLD (PX4).
    hold_mode: str = ""
    # Connect and read telemetry only; never send a mode change, arming, target or gimbal command.
    dry_run: bool = False
    # A telemetry log (.tlog: every message received, each with its arrival time) to append to;
    # empty: none. `ttl-drake fly` writes <run folder>/flight.tlog (`ttl-drake localize --log`).
    telemetry_log: str = ""


# The name the scenario's union tag uses is the class name; this alias reads better in code.
MavlinkVehicleSpec = MavlinkVehicle


def CheckMavlinkVehicle(spec: MavlinkVehicle, prefix: str = "vehicle."):
    """Yields a message for each choice or cross-field rule ``spec`` breaks (the range checks are the
    scenario's field walk)."""
    if spec.autopilot not in AUTOPILOTS:
        yield f"{prefix}autopilot = {spec.autopilot!r} must be one of {AUTOPILOTS}"
    if spec.gimbal not in GIMBAL_PROTOCOLS:
        yield f"{prefix}gimbal = {spec.gimbal!r} must be one of {GIMBAL_PROTOCOLS}"
    if spec.video_pace not in VIDEO_PACING:
        yield f"{prefix}video_pace = {spec.video_pace!r} must be one of {VIDEO_PACING}"
    if not spec.url:
        yield f"{prefix}url must not be empty"
    video = spec.video
    # A file, a device index, a URL, "render" (software in the loop) or "" (black frames).
    is_stream = not video or video == "render" or video.isdigit() or "://" in video
    if not is_stream and not Path(video).is_file():
        yield (
            f"{prefix}video = {video!r}: no such file (a video file, a camera index 0, 1, ..., "
            "an rtsp:// or udp:// URL, or 'render')"
        )
    if spec.signing_key_file and not Path(spec.signing_key_file).is_file():
        yield f"{prefix}signing_key_file = {spec.signing_key_file!r}: no such file"
    if spec.min_altitude >= spec.max_altitude:
        yield f"{prefix}min_altitude must be less than max_altitude"
    if not spec.min_altitude <= spec.takeoff_altitude <= spec.max_altitude:
        yield f"{prefix}takeoff_altitude = {spec.takeoff_altitude} must lie in [min_altitude, max_altitude]"
