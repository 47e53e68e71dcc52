"""A MAVLink 2 link to one autopilot (ArduPilot or PX4), over pymavlink, with its own I/O thread.

Why a thread: the link's timing must not depend on the Drake simulator's progress. HEARTBEAT goes
out at 1 Hz, a lost link is detected within ``link_timeout`` (0.8 s), COMMAND_LONG retries wait for
their COMMAND_ACK for up to seconds, and the receive buffer is drained continuously so that only the
newest of each message is kept (never a backlog). None of that may block or wait for a periodic
event. The Drake side (``MavlinkVehicle``) only calls the non-blocking methods below: ``snapshot()``
(a copy of the newest state, which it latches into its Context), ``set_intents()`` and
``set_gimbal_target()`` (idempotent requests the thread reconciles), and ``send_position_target()``
(one UDP send under the send lock).

What the thread does, per loop (every ``poll_period``, or sooner when bytes arrive):

* drain every pending message; keep the newest of each type from the vehicle; drop older or
  duplicate time-stamped messages (``time_boot_ms``), count BAD_DATA (bad CRC, bad signature,
  garbage) and handler errors instead of raising. (pymavlink parses datagrams as one byte
  stream, so a garbage header can hide the next few messages; newer telemetry replaces them.)
* send our HEARTBEAT (MAV_TYPE_GCS) at 1 Hz;
* liveness: the vehicle is the first HEARTBEAT whose autopilot is not MAV_AUTOPILOT_INVALID (or the
  configured ``target_system``). The link is *connected* while that system sent any message within
  ``link_timeout`` and a HEARTBEAT within ``heartbeat_timeout``; HEARTBEAT itself is requested at
  ``heartbeat_rate_hz`` (5 Hz) so that a 1 Hz heartbeat is not the only sign of life;
* on each (re)connection, request the telemetry with MAV_CMD_SET_MESSAGE_INTERVAL (a fresh
  autopilot streams only HEARTBEAT);
* run COMMAND_LONG transactions: one in flight per command id, resent with an incremented
  ``confirmation`` when no ack arrives, finished only by a COMMAND_ACK for that command id from the
  vehicle (addressed to us, if the ack says); MAV_RESULT_IN_PROGRESS extends the wait; STATUSTEXT
  received meanwhile is attached as the reasons;
* reconcile the intents: the flight mode (MAV_CMD_DO_SET_MODE with the autopilot's custom mode),
  arming (MAV_CMD_COMPONENT_ARM_DISARM, only if ``allow_arming``; retried with backoff, with the
  STATUSTEXT reasons, until accepted or ``arming_timeout``), ArduPilot's MAV_CMD_NAV_TAKEOFF;
* stream the gimbal target: MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW (gimbal protocol v2) or
  MAV_CMD_DO_MOUNT_CONTROL, whichever was configured or was the first to be ACCEPTED.

MAVLink 2 is forced: importing this module sets ``MAVLINK20=1`` for the process (pymavlink's
switch) and selects the ``ardupilotmega`` dialect (a superset of ``common``). With a signing key,
outgoing messages are signed and unsigned incoming ones are rejected (pymavlink ``setup_signing``).

In ``dry_run`` mode only HEARTBEAT and MAV_CMD_SET_MESSAGE_INTERVAL are sent (without them a fresh
autopilot sends no telemetry); every other message is recorded in ``would_send`` instead.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import socket
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402  (after MAVLINK20: pymavlink reads it on dialect load)

mavutil.set_dialect("ardupilotmega")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from ttl_drake.hardware import frames  # noqa: E402

# --- Flight modes -------------------------------------------------------------------------------
# ArduCopter's custom_mode numbers (ArduCopter/mode.h).
ARDUCOPTER_MODES = {
    "STABILIZE": 0,
    "ACRO": 1,
    "ALT_HOLD": 2,
    "AUTO": 3,
    "GUIDED": 4,
    "LOITER": 5,
    "RTL": 6,
    "CIRCLE": 7,
    "LAND": 9,
    "DRIFT": 11,
    "SPORT": 13,
    "FLIP": 14,
    "AUTOTUNE": 15,
    "POSHOLD": 16,
    "BRAKE": 17,
    "THROW": 18,
    "GUIDED_NOGPS": 20,
    "SMART_RTL": 21,
}
# PX4's custom_mode packs main_mode in bits 16-23 and sub_mode in bits 24-31 (px4_custom_mode.h).
PX4_MAIN_MODES = {
    "MANUAL": 1,
    "ALTCTL": 2,
    "POSCTL": 3,
    "AUTO": 4,
    "ACRO": 5,
    "OFFBOARD": 6,
    "STABILIZED": 7,
}
PX4_AUTO_SUB_MODES = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6}

# The mode we fly in and the one we hold in, per autopilot (PX4's "HOLD" is AUTO.LOITER).
OFFBOARD_MODE = {"ardupilot": "GUIDED", "px4": "OFFBOARD"}
HOLD_MODE = {"ardupilot": "BRAKE", "px4": "AUTO.LOITER"}

# --- SET_POSITION_TARGET_LOCAL_NED type_mask (POSITION_TARGET_TYPEMASK in common.xml) -------------
# A set bit means "ignore this field": X/Y/Z 1, 2, 4; VX/VY/VZ 8, 16, 32; AX/AY/AZ 64, 128, 256;
# FORCE_SET 512 (afx..afz are forces: never used); YAW 1024; YAW_RATE 2048.
TYPE_MASK_POSITION_IGNORE = (
    mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
)
TYPE_MASK_VELOCITY_IGNORE = (
    mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
)
TYPE_MASK_ACCELERATION_IGNORE = (
    mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
)
TYPE_MASK_FORCE_SET = mavlink.POSITION_TARGET_TYPEMASK_FORCE_SET
TYPE_MASK_YAW_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
TYPE_MASK_YAW_RATE_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
# Position + velocity + acceleration (as accelerations, FORCE_SET clear) + yaw + yaw rate: no bit set.
TYPE_MASK_FULL = 0
# Position + yaw only (a hold): velocity, acceleration and yaw rate ignored, 8|16|...|256|2048 = 2552.
TYPE_MASK_POSITION_YAW = TYPE_MASK_VELOCITY_IGNORE | TYPE_MASK_ACCELERATION_IGNORE | TYPE_MASK_YAW_RATE_IGNORE

# GIMBAL_MANAGER_FLAGS for our commands: roll and pitch horizon-stabilized, yaw locked to north
# (earth frame), which is how our gimbal angles are defined (see world/gimbal.py).
GIMBAL_MANAGER_FLAGS_EARTH_LOCKED = (
    mavlink.GIMBAL_MANAGER_FLAGS_ROLL_LOCK
    | mavlink.GIMBAL_MANAGER_FLAGS_PITCH_LOCK
    | mavlink.GIMBAL_MANAGER_FLAGS_YAW_LOCK
)

# HEARTBEAT types that are not the vehicle itself.
_NON_VEHICLE_TYPES = {
    mavlink.MAV_TYPE_GCS,
    mavlink.MAV_TYPE_GIMBAL,
    mavlink.MAV_TYPE_CAMERA,
    mavlink.MAV_TYPE_ADSB,
    mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
    mavlink.MAV_TYPE_ANTENNA_TRACKER,
    mavlink.MAV_TYPE_CHARGING_STATION,
    mavlink.MAV_TYPE_FLARM,
    mavlink.MAV_TYPE_SERVO,
}
# An older time_boot_ms is a reordered packet, unless it is this much older: the autopilot rebooted.
_REBOOT_JUMP_MS = 10_000
# Commands sent even in dry-run mode (they only configure telemetry).
_DRY_RUN_ALLOWED_COMMANDS = {mavlink.MAV_CMD_SET_MESSAGE_INTERVAL}
_RESULT_NAMES = {
    mavlink.MAV_RESULT_ACCEPTED: "ACCEPTED",
    mavlink.MAV_RESULT_TEMPORARILY_REJECTED: "TEMPORARILY_REJECTED",
    mavlink.MAV_RESULT_DENIED: "DENIED",
    mavlink.MAV_RESULT_UNSUPPORTED: "UNSUPPORTED",
    mavlink.MAV_RESULT_FAILED: "FAILED",
    mavlink.MAV_RESULT_IN_PROGRESS: "IN_PROGRESS",
}


def result_name(result: int | None) -> str:
    return "no ack" if result is None else _RESULT_NAMES.get(result, f"MAV_RESULT {result}")


def autopilot_name(autopilot: int) -> str:
    """'ardupilot' / 'px4' / 'unknown' from HEARTBEAT.autopilot."""
    if autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return "ardupilot"
    if autopilot == mavlink.MAV_AUTOPILOT_PX4:
        return "px4"
    return "unknown"


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """PX4's HEARTBEAT.custom_mode for (main_mode, sub_mode)."""
    return (main_mode & 0xFF) << 16 | (sub_mode & 0xFF) << 24


def px4_modes_from_custom(custom_mode: int) -> tuple[int, int]:
    """(main_mode, sub_mode) of a PX4 custom_mode."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def mode_name(autopilot: str, custom_mode: int) -> str:
    """A readable flight mode ('GUIDED', 'OFFBOARD', 'AUTO.LOITER', ...) from HEARTBEAT.custom_mode."""
    if autopilot == "ardupilot":
        names = {v: k for k, v in ARDUCOPTER_MODES.items()}
        return names.get(custom_mode, f"MODE_{custom_mode}")
    if autopilot == "px4":
        main, sub = px4_modes_from_custom(custom_mode)
        mains = {v: k for k, v in PX4_MAIN_MODES.items()}
        name = mains.get(main, f"MAIN_{main}")
        if main == PX4_MAIN_MODES["AUTO"]:
            subs = {v: k for k, v in PX4_AUTO_SUB_MODES.items()}
            name += "." + subs.get(sub, f"SUB_{sub}")
        return name
    return f"MODE_{custom_mode}"


def set_mode_params(autopilot: str, name: str) -> tuple[float, float, float]:
    """MAV_CMD_DO_SET_MODE's (param1, param2, param3) for mode ``name``.

    param1 is MAV_MODE_FLAG_CUSTOM_MODE_ENABLED; ArduPilot takes its mode number in param2; PX4 its
    main mode in param2 and sub mode in param3 (OFFBOARD: 6, 0; AUTO.LOITER: 4, 3).

    Raises:
        ValueError: an unknown mode or autopilot.
    """
    flag = float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    if autopilot == "ardupilot":
        if name not in ARDUCOPTER_MODES:
            raise ValueError(f"unknown ArduCopter mode {name!r}")
        return flag, float(ARDUCOPTER_MODES[name]), 0.0
    if autopilot == "px4":
        main, _, sub = name.partition(".")
        if main not in PX4_MAIN_MODES or (sub and sub not in PX4_AUTO_SUB_MODES):
            raise ValueError(f"unknown PX4 mode {name!r}")
        return flag, float(PX4_MAIN_MODES[main]), float(PX4_AUTO_SUB_MODES[sub] if sub else 0)
    raise ValueError(f"cannot set a mode on autopilot {autopilot!r}")


def load_signing_key(path: str | Path) -> bytes:
    """A 32-byte MAVLink 2 signing key from a file: raw 32 bytes, 64 hex digits, or a passphrase
    (its SHA-256, MAVProxy's convention)."""
    data = Path(path).read_bytes()
    if len(data) == 32:
        return data
    text = data.decode("utf-8", errors="replace").strip()
    try:
        key = bytes.fromhex(text)
        if len(key) == 32:
            return key
    except ValueError:
        pass
    if not text:
        raise ValueError(f"signing key file {path} is empty")
    return hashlib.sha256(text.encode()).digest()


@dataclass(frozen=True)
class Received:
    """The newest message of a type and when it arrived (time.monotonic)."""

    msg: object
    time: float


@dataclass(frozen=True)
class CommandResult:
    """How a COMMAND_LONG transaction ended."""

    command: int
    result: int | None  # MAV_RESULT, or None: no ack (after every retry), link lost, dry run
    attempts: int
    reasons: tuple[str, ...] = ()  # STATUSTEXT received while waiting
    note: str = ""

    @property
    def accepted(self) -> bool:
        return self.result == mavlink.MAV_RESULT_ACCEPTED

    def describe(self) -> str:
        text = f"{result_name(self.result)} after {self.attempts} attempt(s)"
        if self.note:
            text += f" ({self.note})"
        if self.reasons:
            text += ": " + "; ".join(self.reasons[-3:])
        return text


@dataclass(frozen=True)
class LinkSnapshot:
    """A consistent copy of the link's state at ``time`` (time.monotonic)."""

    time: float = 0.0
    connected: bool = False
    ever_connected: bool = False
    target_system: int = 0
    target_component: int = 0
    autopilot: str = ""  # "ardupilot", "px4", "unknown"; "" before the first HEARTBEAT
    mode: str = ""
    armed: bool = False
    system_status: int = 0
    heartbeat_age: float = float("inf")
    message_age: float = float("inf")  # since any message from the vehicle
    messages: Mapping[str, Received] = field(default_factory=dict)
    statustexts: tuple[tuple[float, int, str], ...] = ()
    gimbal_protocol: str = ""  # "v2", "mount", "none" (neither accepted), "" (not yet known)
    arming: str = ""  # the arming intent's progress, with the autopilot's reasons
    last_error: str = ""
    lost_at: float | None = None  # when the link was last detected lost
    lost_detection_delay: float = 0.0  # silence before it was declared lost [s]
    counters: Mapping[str, int] = field(default_factory=dict)

    def age(self, message_type: str) -> float:
        r = self.messages.get(message_type)
        return float("inf") if r is None else self.time - r.time


class _Transaction:
    """One COMMAND_LONG and its retries, owned by the I/O thread."""

    def __init__(self, command, params, retries, ack_timeout, on_done=None, label=""):
        self.command = int(command)
        self.params = tuple(float(p) for p in params) + (0.0,) * (7 - len(params))
        self.retries = retries
        self.ack_timeout = ack_timeout
        self.on_done = on_done
        self.label = label or str(command)
        self.attempts = 0
        self.deadline = 0.0
        self.reasons: list[str] = []
        self.result: CommandResult | None = None
        self.done = threading.Event()


class CommandHandle:
    """A COMMAND_LONG in progress; ``wait()`` blocks the caller (never the I/O thread)."""

    def __init__(self, tx: _Transaction):
        self._tx = tx

    def done(self) -> bool:
        return self._tx.done.is_set()

    def wait(self, timeout: float | None = None) -> CommandResult | None:
        self._tx.done.wait(timeout)
        return self._tx.result


class MavlinkLink:
    """The connection to one vehicle. Construct, ``start()``, use, ``close()``.

    Args:
        url: pymavlink connection string (``udpin:127.0.0.1:14550``, ``udpout:...``, ``tcp:...``,
            a serial device). ``udpin:127.0.0.1:0`` binds a free port (see ``local_port``).
        source_system, source_component: our ids (255/190: a ground station).
        target_system, target_component: the vehicle's; 0 = the first autopilot HEARTBEAT heard.
        autopilot: "auto" (from HEARTBEAT), "ardupilot" or "px4".
        allow_arming: without it, arming is never sent (the intent is reported as not allowed).
        signing_key: 32 bytes to sign with (and require signatures), or None.
        message_rates: {message id: Hz} to request on every (re)connection.
        gimbal: "auto", "v2" or "mount".
        dry_run: send only HEARTBEAT and SET_MESSAGE_INTERVAL; record everything else.
    """

    def __init__(
        self,
        url: str,
        *,
        source_system: int = 255,
        source_component: int = 190,
        target_system: int = 0,
        target_component: int = 0,
        autopilot: str = "auto",
        allow_arming: bool = False,
        signing_key: bytes | None = None,
        message_rates: Mapping[int, float] | None = None,
        link_timeout: float = 0.8,
        heartbeat_timeout: float = 2.5,
        ack_timeout: float = 0.5,
        command_retries: int = 3,
        arming_retry_interval: float = 1.0,
        arming_max_backoff: float = 5.0,
        arming_timeout: float = 120.0,
        gimbal: str = "auto",
        gimbal_rate_hz: float = 10.0,
        heartbeat_period: float = 1.0,
        baud: int = 57600,
        dry_run: bool = False,
        poll_period: float = 0.01,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.url = url
        self._ids = (int(source_system), int(source_component))
        self._target = [int(target_system), int(target_component)]
        self._autopilot_config = autopilot
        self.allow_arming = bool(allow_arming)
        self._signing_key = signing_key
        self._rates = dict(
            message_rates
            if message_rates is not None
            else {
                mavlink.MAVLINK_MSG_ID_HEARTBEAT: 5.0,
                mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
                mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 30.0,
                mavlink.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS: 10.0,
            }
        )
        self._link_timeout = link_timeout
        self._heartbeat_timeout = heartbeat_timeout
        self._ack_timeout = ack_timeout
        self._retries = command_retries
        self._arming_retry = arming_retry_interval
        self._arming_max_backoff = arming_max_backoff
        self._arming_timeout = arming_timeout
        self._gimbal_period = 1.0 / gimbal_rate_hz
        self._heartbeat_period = heartbeat_period
        self._baud = baud
        self.dry_run = bool(dry_run)
        self._poll = poll_period
        self._clock = clock

        self._lock = threading.RLock()  # everything below, shared with callers
        self._send_lock = threading.Lock()  # pymavlink's sequence number and signing state
        self._conn = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._t0 = clock()
        self._latest: dict[str, Received] = {}
        self._statustexts: deque[tuple[float, int, str]] = deque(maxlen=32)
        self._counters: Counter[str] = Counter()
        self._last_error = ""
        self._autopilot = ""
        self._custom_mode = 0
        self._base_mode = 0
        self._system_status = 0
        self._last_heartbeat = -np.inf
        self._last_message = -np.inf
        self._connected = False
        self._ever_connected = False
        self._lost_at: float | None = None
        self._lost_delay = 0.0
        self._next_heartbeat = 0.0
        self._inflight: dict[int, _Transaction] = {}
        self._queue: deque[_Transaction] = deque()
        self.would_send: deque[dict] = deque(maxlen=500)
        # Intents (set by callers, reconciled by the thread).
        self._want_mode: str | None = None
        self._mode_next_try = 0.0
        self._mode_backoff = 0.5
        self._want_armed = False
        self._arming_started: float | None = None
        self._arming_next_try = 0.0
        self._arming_attempts = 0
        self._arming_status = ""
        self._arming_failed = False
        self._want_takeoff: float | None = None
        self._takeoff_done = False
        self._takeoff_next_try = 0.0
        self._dry_run_noted: set[str] = set()
        # Gimbal.
        self._gimbal_protocol = gimbal if gimbal in ("v2", "mount") else ""
        self._gimbal_target: tuple[float, float] | None = None
        self._gimbal_sent: tuple[float, float, float] | None = None  # yaw, pitch, time
        self._gimbal_discovering = False

    # --- lifecycle ------------------------------------------------------------------------------
    @classmethod
    def FromSpec(cls, spec, **overrides) -> MavlinkLink:
        """A link configured from a ``config.MavlinkVehicle`` spec."""
        key = load_signing_key(spec.signing_key_file) if spec.signing_key_file else None
        kwargs = dict(
            source_system=spec.source_system,
            source_component=spec.source_component,
            target_system=spec.target_system,
            target_component=spec.target_component,
            autopilot=spec.autopilot,
            allow_arming=spec.allow_arming,
            signing_key=key,
            message_rates={
                mavlink.MAVLINK_MSG_ID_HEARTBEAT: spec.heartbeat_rate_hz,
                mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: spec.telemetry_rate_hz,
                mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: spec.telemetry_rate_hz,
                mavlink.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS: spec.gimbal_rate_hz,
            },
            link_timeout=spec.link_timeout,
            heartbeat_timeout=spec.heartbeat_timeout,
            arming_retry_interval=spec.arming_retry_interval,
            arming_timeout=spec.arming_timeout,
            gimbal=spec.gimbal,
            gimbal_rate_hz=spec.gimbal_rate_hz,
            baud=spec.baud,
            dry_run=spec.dry_run,
        )
        kwargs.update(overrides)
        return cls(spec.url, **kwargs)

    def start(self) -> MavlinkLink:
        """Opens the connection and starts the I/O thread (idempotent)."""
        if self._thread is not None:
            return self
        self._conn = mavutil.mavlink_connection(
            self.url,
            baud=self._baud,
            source_system=self._ids[0],
            source_component=self._ids[1],
            autoreconnect=True,
        )
        sock = getattr(self._conn, "port", None)
        if hasattr(sock, "setsockopt"):
            # Room for telemetry bursts after a stall (best effort: the kernel may cap it).
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        if self._signing_key is not None:
            self._conn.setup_signing(self._signing_key, sign_outgoing=True, allow_unsigned_callback=None)
        self._thread = threading.Thread(target=self._run, name=f"mavlink {self.url}", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stops the thread and closes the connection."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._conn is not None:
            with contextlib.suppress(Exception):
                self._conn.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    @property
    def local_port(self) -> int | None:
        """The local UDP port (useful with ``udpin:...:0``)."""
        sock = getattr(self._conn, "port", None)
        try:
            return sock.getsockname()[1]
        except Exception:
            return None

    @property
    def started(self) -> bool:
        return self._thread is not None

    # --- reading --------------------------------------------------------------------------------
    def snapshot(self) -> LinkSnapshot:
        now = self._clock()
        with self._lock:
            return LinkSnapshot(
                time=now,
                connected=self._connected,
                ever_connected=self._ever_connected,
                target_system=self._target[0],
                target_component=self._target[1],
                autopilot=self._autopilot,
                mode=mode_name(self._autopilot, self._custom_mode) if self._autopilot else "",
                armed=bool(self._base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED),
                system_status=self._system_status,
                heartbeat_age=now - self._last_heartbeat,
                message_age=now - self._last_message,
                messages=dict(self._latest),
                statustexts=tuple(self._statustexts),
                gimbal_protocol=self._gimbal_protocol,
                arming=self._arming_status,
                last_error=self._last_error,
                lost_at=self._lost_at,
                lost_detection_delay=self._lost_delay,
                counters=dict(self._counters),
            )

    def wait_for(self, predicate: Callable[[LinkSnapshot], bool], timeout: float) -> LinkSnapshot | None:
        """Polls snapshots (wall clock) until ``predicate`` holds; the snapshot, or None on timeout."""
        deadline = time.monotonic() + timeout
        while True:
            s = self.snapshot()
            if predicate(s):
                return s
            if time.monotonic() > deadline:
                return None
            time.sleep(0.01)

    # --- commands -------------------------------------------------------------------------------
    def command_long(
        self,
        command: int,
        params=(),
        *,
        retries: int | None = None,
        ack_timeout: float | None = None,
        on_done=None,
    ) -> CommandHandle:
        """Queues a COMMAND_LONG transaction (non-blocking); see the module docstring."""
        tx = _Transaction(
            command,
            params,
            self._retries if retries is None else retries,
            self._ack_timeout if ack_timeout is None else ack_timeout,
            on_done,
        )
        with self._lock:
            self._queue.append(tx)
        return CommandHandle(tx)

    def command(self, command: int, params=(), timeout: float = 5.0, **kwargs) -> CommandResult | None:
        """A blocking COMMAND_LONG for scripts (never call it from a Drake event)."""
        return self.command_long(command, params, **kwargs).wait(timeout)

    def set_intents(
        self, *, mode: str | None, arm: bool = False, takeoff_altitude: float | None = None
    ) -> None:
        """What the vehicle should be doing; the thread reconciles (idempotent, non-blocking).

        Args:
            mode: the flight mode to be in (None: leave the mode alone).
            arm: be armed (only acted upon if ``allow_arming``).
            takeoff_altitude: ArduPilot: send MAV_CMD_NAV_TAKEOFF to this height once armed in
                GUIDED on the ground (None: no takeoff).
        """
        with self._lock:
            if mode != self._want_mode:
                self._want_mode, self._mode_next_try, self._mode_backoff = mode, 0.0, 0.5
            if arm and not self._want_armed:
                self._arming_started, self._arming_attempts, self._arming_failed = None, 0, False
                self._arming_next_try = 0.0
            if not arm and self._want_armed:
                self._arming_status = ""
            self._want_armed = bool(arm)
            if takeoff_altitude != self._want_takeoff:
                self._want_takeoff, self._takeoff_done, self._takeoff_next_try = takeoff_altitude, False, 0.0

    def takeoff_accepted(self) -> bool:
        with self._lock:
            return self._takeoff_done

    def set_gimbal_target(self, yaw_W: float, pitch: float) -> None:
        """The gimbal [yaw, pitch] in W to stream (non-finite values are ignored)."""
        if np.isfinite(yaw_W) and np.isfinite(pitch):
            with self._lock:
                self._gimbal_target = (float(yaw_W), float(pitch))

    # --- streaming ------------------------------------------------------------------------------
    def position_target_message(
        self, p_W, v_W=(0, 0, 0), a_W=(0, 0, 0), yaw_W=0.0, yaw_rate_W=0.0, type_mask=TYPE_MASK_FULL
    ):
        """SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED) for a target given in W."""
        p, v, a = frames.world_to_ned(p_W), frames.world_to_ned(v_W), frames.world_to_ned(a_W)
        return self._conn.mav.set_position_target_local_ned_encode(
            self._time_boot_ms(),
            self._target[0],
            self._target[1],
            mavlink.MAV_FRAME_LOCAL_NED,
            int(type_mask),
            *map(float, p),
            *map(float, v),
            *map(float, a),
            frames.yaw_world_to_ned(yaw_W),
            float(frames.yaw_rate_world_to_ned(yaw_rate_W)),
        )

    def send_position_target(self, p_W, v_W, a_W, yaw_W, yaw_rate_W, type_mask=TYPE_MASK_FULL) -> bool:
        """Sends one target now (from the caller's thread); False if not connected or dry run."""
        with self._lock:
            if not self._connected:
                return False
        msg = self.position_target_message(p_W, v_W, a_W, yaw_W, yaw_rate_W, type_mask)
        sent = self.send_control(msg)
        if sent:
            with self._lock:
                self._counters["targets_sent"] += 1
        return sent

    # --- internals: sending ---------------------------------------------------------------------
    def _time_boot_ms(self) -> int:
        return int((self._clock() - self._t0) * 1000) & 0xFFFFFFFF

    def _send(self, msg) -> None:
        try:
            with self._send_lock:
                self._conn.mav.send(msg)
        except Exception as e:  # a closed socket, a serial error: report, never raise into Drake
            with self._lock:
                self._counters["send_errors"] += 1
                self._last_error = f"send failed: {e}"

    def send_control(self, msg) -> bool:
        """Sends a message that acts on the vehicle, unless dry run (then it is recorded in
        ``would_send``); True if sent."""
        if self.dry_run:
            with self._lock:
                self.would_send.append({"mavpackettype": msg.get_type(), **_fields(msg)})
                self._counters["dry_run_suppressed"] += 1
            return False
        self._send(msg)
        return True

    def _send_command(self, tx: _Transaction, now: float) -> None:
        msg = self._conn.mav.command_long_encode(
            self._target[0], self._target[1], tx.command, min(tx.attempts, 255), *tx.params
        )
        tx.attempts += 1
        tx.deadline = now + tx.ack_timeout
        if self.dry_run and tx.command not in _DRY_RUN_ALLOWED_COMMANDS:
            self.send_control(msg)
            self._finish(tx, None, "dry run: not sent")
            return
        self._send(msg)

    def _send_heartbeat(self) -> None:
        self._send(
            self._conn.mav.heartbeat_encode(
                mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE
            )
        )

    # --- internals: the thread ------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._conn.select(self._poll)
            except Exception:
                time.sleep(self._poll)
            try:
                self._drain()
                self._tick(self._clock())
            except Exception as e:  # keep the link alive whatever happens in one iteration
                with self._lock:
                    self._counters["loop_errors"] += 1
                    self._last_error = f"link loop: {type(e).__name__}: {e}"

    def _drain(self, limit: int = 2000) -> None:
        """Parses everything that has arrived; each message is handled as it comes (newest wins)."""
        for _ in range(limit):
            try:
                msg = self._conn.recv_msg()
            except Exception as e:  # pymavlink raises on some malformed input even when robust
                with self._lock:
                    self._counters["parse_errors"] += 1
                    self._last_error = f"parse: {type(e).__name__}: {e}"
                continue
            if msg is None:
                if not self._conn.select(0):
                    return
                continue
            try:
                self._handle(msg, self._clock())
            except Exception as e:
                with self._lock:
                    self._counters["handler_errors"] += 1
                    self._last_error = f"handling {msg.get_type()}: {type(e).__name__}: {e}"

    def _handle(self, msg, now: float) -> None:
        kind = msg.get_type()
        with self._lock:
            self._counters["received"] += 1
            if kind == "BAD_DATA":
                self._counters["bad_data"] += 1
                return
            src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
            if kind == "HEARTBEAT" and self._is_vehicle_heartbeat(msg, src_sys, src_comp):
                if self._target[0] == 0:
                    self._target[0] = src_sys
                if self._target[1] == 0:
                    self._target[1] = src_comp
            if self._target[0] == 0 or src_sys != self._target[0]:
                self._counters["other_system"] += 1
                return
            self._last_message = now
            if kind == "HEARTBEAT":
                if src_comp != self._target[1]:
                    return
                self._last_heartbeat = now
                found = autopilot_name(msg.autopilot)
                self._autopilot = found if self._autopilot_config == "auto" else self._autopilot_config
                if self._autopilot_config != "auto" and found != self._autopilot_config:
                    self._last_error = (
                        f"configured autopilot {self._autopilot_config} but HEARTBEAT says {found}"
                    )
                self._custom_mode, self._base_mode = int(msg.custom_mode), int(msg.base_mode)
                self._system_status = int(msg.system_status)
                if not self._base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED:
                    self._takeoff_done = False
            elif kind == "COMMAND_ACK":
                self._handle_ack(msg, now)
            elif kind == "STATUSTEXT":
                text = msg.text.decode(errors="replace") if isinstance(msg.text, bytes) else str(msg.text)
                text = text.rstrip("\x00").strip()
                self._statustexts.append((now, int(msg.severity), text))
                for tx in self._inflight.values():
                    tx.reasons.append(text)
            boot_ms = getattr(msg, "time_boot_ms", None)
            previous = self._latest.get(kind)
            if boot_ms is not None and previous is not None:
                old = previous.msg.time_boot_ms
                if boot_ms == old:
                    self._counters["duplicates"] += 1
                    return
                if boot_ms < old:
                    if old - boot_ms < _REBOOT_JUMP_MS:
                        self._counters["out_of_order"] += 1
                        return
                    self._counters["time_resets"] += 1
            self._latest[kind] = Received(msg, now)

    def _is_vehicle_heartbeat(self, msg, src_sys: int, src_comp: int) -> bool:
        if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID or msg.type in _NON_VEHICLE_TYPES:
            return False
        if self._target[0] not in (0, src_sys):
            return False
        return self._target[1] in (0, src_comp)

    def _handle_ack(self, msg, now: float) -> None:
        # MAVLink 2 acks may say whom they answer; a non-zero target that is not us is someone else's.
        if getattr(msg, "target_system", 0) not in (0, self._ids[0]):
            self._counters["acks_for_others"] += 1
            return
        tx = self._inflight.get(int(msg.command))
        if tx is None or tx.attempts == 0:
            self._counters["unmatched_acks"] += 1
            return
        if msg.result == mavlink.MAV_RESULT_IN_PROGRESS:
            tx.deadline = now + 10 * tx.ack_timeout
            return
        self._finish(tx, int(msg.result))

    def _finish(self, tx: _Transaction, result: int | None, note: str = "") -> None:
        self._inflight.pop(tx.command, None)
        tx.result = CommandResult(tx.command, result, tx.attempts, tuple(tx.reasons), note)
        tx.done.set()
        if tx.on_done is not None:
            tx.on_done(tx.result)

    def _tick(self, now: float) -> None:
        with self._lock:
            if now >= self._next_heartbeat:
                self._next_heartbeat = now + self._heartbeat_period
                self._send_heartbeat()
            self._update_liveness(now)
            self._service_transactions(now)
            if self._connected:
                self._service_mode(now)
                self._service_arming(now)
                self._service_takeoff(now)
                self._service_gimbal(now)

    def _update_liveness(self, now: float) -> None:
        alive = (
            self._target[0] != 0
            and now - self._last_message <= self._link_timeout
            and now - self._last_heartbeat <= self._heartbeat_timeout
        )
        if alive and not self._connected:
            self._connected = True
            if self._ever_connected:
                self._counters["reconnects"] += 1
            self._ever_connected = True
            for msg_id, hz in self._rates.items():

                def done(result: CommandResult, msg_id=msg_id):
                    if not result.accepted and result.note != "link lost":
                        self._counters["intervals_refused"] += 1
                        self._last_error = f"SET_MESSAGE_INTERVAL {msg_id}: {result.describe()}"

                self._queue.append(
                    _Transaction(
                        mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                        (msg_id, 1e6 / hz),
                        self._retries,
                        self._ack_timeout,
                        done,
                    )
                )
        elif not alive and self._connected:
            self._connected = False
            self._lost_at = now
            self._lost_delay = now - self._last_message
            self._counters["link_lost"] += 1
            self._last_error = f"link lost: no message from the vehicle for {self._lost_delay:.2f} s"
            for tx in list(self._inflight.values()):
                self._finish(tx, None, "link lost")

    def _service_transactions(self, now: float) -> None:
        for tx in list(self._inflight.values()):
            if now >= tx.deadline:
                if tx.attempts <= tx.retries:
                    self._counters["command_retries"] += 1
                    self._send_command(tx, now)
                else:
                    self._finish(tx, None)
        if not self._connected:
            return
        # Callbacks of transactions finished below may queue new ones: they go to the fresh queue.
        pending, self._queue = self._queue, deque()
        for tx in pending:
            if tx.command in self._inflight:
                self._queue.append(tx)
            else:
                self._inflight[tx.command] = tx
                self._send_command(tx, now)

    def _dry_note(self, what: str) -> bool:
        """In dry run, record an intended action once and report True (do nothing else)."""
        if not self.dry_run:
            return False
        if what not in self._dry_run_noted:
            self._dry_run_noted.add(what)
            self.would_send.append({"mavpackettype": "COMMAND_LONG", "intent": what})
        return True

    def _busy(self, command: int) -> bool:
        return command in self._inflight or any(tx.command == command for tx in self._queue)

    def _service_mode(self, now: float) -> None:
        want = self._want_mode
        if want is None or self._autopilot not in OFFBOARD_MODE:
            return
        current = mode_name(self._autopilot, self._custom_mode)
        if current == want or now < self._mode_next_try or self._busy(mavlink.MAV_CMD_DO_SET_MODE):
            return
        if self._dry_note(f"DO_SET_MODE {want}"):
            return
        try:
            params = set_mode_params(self._autopilot, want)
        except ValueError as e:
            self._last_error = str(e)
            self._mode_next_try = now + 5.0
            return

        def done(result: CommandResult, want=want):
            # Accepted: give the next HEARTBEAT time to show it before asking again.
            delay = 1.0 if result.accepted else self._mode_backoff
            self._mode_backoff = 0.5 if result.accepted else min(2 * self._mode_backoff, 5.0)
            self._mode_next_try = self._clock() + delay
            if not result.accepted and result.note != "link lost":
                self._last_error = f"mode {want}: {result.describe()}"

        self._queue.append(
            _Transaction(mavlink.MAV_CMD_DO_SET_MODE, params, self._retries, self._ack_timeout, done, want)
        )

    def _service_arming(self, now: float) -> None:
        armed = bool(self._base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        if not self._want_armed:
            return
        if armed:
            if not self._arming_status.startswith("armed"):
                n = self._arming_attempts
                self._arming_status = f"armed (accepted on attempt {n})" if n else "armed"
            return
        if not self.allow_arming:
            self._arming_status = "not allowed (allow_arming is false): not attempted"
            return
        if self._arming_failed or now < self._arming_next_try:
            return
        if self._busy(mavlink.MAV_CMD_COMPONENT_ARM_DISARM):
            return
        if self._dry_note("COMPONENT_ARM_DISARM arm"):
            return
        if self._arming_started is None:
            self._arming_started = now
        if now - self._arming_started > self._arming_timeout:
            self._arming_failed = True
            self._arming_status = f"failed after {self._arming_attempts} attempts: {self._arming_status}"
            self._last_error = f"arming {self._arming_status}"
            return
        self._arming_attempts += 1
        attempt = self._arming_attempts

        def done(result: CommandResult):
            if result.accepted:
                # Wait for a HEARTBEAT to show it before asking again.
                self._arming_next_try = self._clock() + 1.0
                self._arming_status = f"armed (accepted on attempt {attempt})"
                return
            backoff = min(self._arming_retry * 2 ** (attempt - 1), self._arming_max_backoff)
            self._arming_next_try = self._clock() + backoff
            self._arming_status = f"attempt {attempt} refused, retry in {backoff:.1f} s: {result.describe()}"
            self._counters["arming_refused"] += 1

        self._arming_status = f"attempt {attempt} in progress"
        # Arming is retried by the backoff above, not by resending: one COMMAND_LONG per attempt.
        self._queue.append(
            _Transaction(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1,), 0, 2 * self._ack_timeout, done, "arm")
        )

    def _service_takeoff(self, now: float) -> None:
        alt = self._want_takeoff
        armed = bool(self._base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        if alt is None or self._takeoff_done or not armed or self._autopilot != "ardupilot":
            return
        if mode_name(self._autopilot, self._custom_mode) != "GUIDED" or now < self._takeoff_next_try:
            return
        if self._busy(mavlink.MAV_CMD_NAV_TAKEOFF) or self._dry_note(f"NAV_TAKEOFF {alt:g} m"):
            return

        def done(result: CommandResult):
            if result.accepted:
                self._takeoff_done = True
            else:
                self._takeoff_next_try = self._clock() + 1.0
                self._last_error = f"takeoff: {result.describe()}"

        self._queue.append(
            _Transaction(
                mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, alt), self._retries, self._ack_timeout, done
            )
        )

    def _gimbal_command(self, protocol: str, yaw_W: float, pitch: float) -> tuple[int, tuple]:
        """COMMAND_LONG (command, params) pointing the gimbal at [yaw_W, pitch] with ``protocol``."""
        yaw_ned = frames.yaw_world_to_ned(yaw_W)
        if protocol == "v2":
            # Pitch up positive, yaw clockwise from north (YAW_LOCK: earth frame), degrees; rates NaN.
            params = (
                np.degrees(pitch),
                np.degrees(yaw_ned),
                np.nan,
                np.nan,
                GIMBAL_MANAGER_FLAGS_EARTH_LOCKED,
                0,
                0,
            )
            return mavlink.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, params
        # DO_MOUNT_CONTROL (MAV_MOUNT_MODE_MAVLINK_TARGETING): pitch, roll, yaw in degrees, yaw
        # relative to the vehicle's heading (ArduPilot's body-frame yaw).
        att = self._latest.get("ATTITUDE_QUATERNION")
        vehicle_yaw = 0.0
        if att is not None:
            m = att.msg
            R = frames.rotation_from_quaternion([m.q1, m.q2, m.q3, m.q4])
            vehicle_yaw = float(np.arctan2(R[1, 0], R[0, 0])) if np.all(np.isfinite(R)) else 0.0
        yaw_body = float(frames.wrap_angle(yaw_ned - vehicle_yaw))
        params = (
            np.degrees(pitch),
            0.0,
            np.degrees(yaw_body),
            0,
            0,
            0,
            mavlink.MAV_MOUNT_MODE_MAVLINK_TARGETING,
        )
        return mavlink.MAV_CMD_DO_MOUNT_CONTROL, params

    def _service_gimbal(self, now: float) -> None:
        target = self._gimbal_target
        if target is None or self._gimbal_discovering or self._gimbal_protocol == "none":
            return
        if self._gimbal_sent is not None:
            yaw, pitch, t = self._gimbal_sent
            changed = abs(frames.wrap_angle(target[0] - yaw)) > 1e-3 or abs(target[1] - pitch) > 1e-3
            # The mount protocol's yaw is relative to the heading: it changes as the vehicle turns.
            changed = changed or self._gimbal_protocol == "mount"
            if now - t < self._gimbal_period or (not changed and now - t < 1.0):
                return
        if self.dry_run:
            protocol = self._gimbal_protocol or "v2"
            command, params = self._gimbal_command(protocol, *target)
            self.send_control(self._conn.mav.command_long_encode(*self._target, command, 0, *params))
            self._gimbal_sent = (*target, now)
            return
        if not self._gimbal_protocol:
            self._discover_gimbal(target)
            return
        command, params = self._gimbal_command(self._gimbal_protocol, *target)
        # Streamed without waiting for acks (they are counted as unmatched); discovery checked support.
        self._send(self._conn.mav.command_long_encode(*self._target, command, 0, *params))
        self._gimbal_sent = (*target, now)
        self._counters["gimbal_commands"] += 1

    def _discover_gimbal(self, target) -> None:
        """Tries v2, then the mount protocol; the first ACCEPTED one is used from then on."""
        self._gimbal_discovering = True
        order = ["v2", "mount"]
        notes = []

        def attempt(i: int):
            protocol = order[i]
            command, params = self._gimbal_command(protocol, *target)

            def done(result: CommandResult):
                notes.append(f"{protocol}: {result.describe()}")
                if result.accepted:
                    self._gimbal_protocol = protocol
                    self._gimbal_sent = (*target, self._clock())
                elif i + 1 < len(order):
                    attempt(i + 1)
                    return
                else:
                    self._gimbal_protocol = "none"
                    self._last_error = "no gimbal protocol accepted: " + "; ".join(notes)
                self._gimbal_discovering = False

            self._queue.append(
                _Transaction(command, params, 1, self._ack_timeout, done, f"gimbal {protocol}")
            )

        attempt(0)


def _fields(msg) -> dict:
    d = msg.to_dict()
    d.pop("mavpackettype", None)
    return d
