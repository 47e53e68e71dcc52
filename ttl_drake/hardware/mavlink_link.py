"""A MAVLink 2 link to one autopilot (ArduPilot or PX4), over pymavlink, with its own I/O thread.

Why a thread: the link's timing must not depend on the Drake simulator's progress. HEARTBEAT goes
out at 1 Hz, a lost link is detected within ``link_timeout`` (0.8 s), COMMAND_LONG retries wait for
their COMMAND_ACK for up to seconds, position targets stream at a steady rate, and the receive
buffer is drained continuously so that only the newest of each message is kept (never a backlog).
**Only this thread touches the connection**: the Drake side (``MavlinkVehicle``) calls the
non-blocking methods below, which copy state under a lock and return at once — ``snapshot()``,
``set_intents()``, ``set_position_target()``, ``set_gimbal_target()``. No call from the diagram can
block on the network, on any transport.

What the thread does, per loop (every ``poll_period``, or sooner when bytes arrive):

* (re)open the connection when it is down: pymavlink's own auto-reconnect is off (on TCP it blocks
  inside send and receive for seconds); a TCP connect is one attempt bounded by 0.5 s, retried every
  second; a TCP peer that closes or resets drops the connection at once.
* drain every pending message; keep the newest of each type from the vehicle; drop older or
  duplicate time-stamped messages (``time_boot_ms``), count BAD_DATA (bad CRC, bad signature,
  garbage) and handler errors instead of raising.
* send our HEARTBEAT (MAV_TYPE_GCS) at 1 Hz;
* liveness: the vehicle is the first HEARTBEAT whose autopilot is not MAV_AUTOPILOT_INVALID (or the
  configured ``target_system``). The link is *connected* while that system sent any message within
  ``link_timeout`` and a HEARTBEAT within ``heartbeat_timeout`` (``snapshot()`` checks the ages
  itself too, so a stalled thread still reads as lost); on each (re)connection the telemetry is
  requested with MAV_CMD_SET_MESSAGE_INTERVAL (a fresh autopilot streams only HEARTBEAT).
* COMMAND_LONG transactions: one in flight per command id, resent with an incremented
  ``confirmation`` when no ack arrives, finished only by a COMMAND_ACK for that command id from the
  vehicle (addressed to us, if the ack says); MAV_RESULT_IN_PROGRESS extends the wait.
* **control** (see ``set_intents``): while we control the vehicle, the thread asks for our flight
  mode (once per request: retried until its mode report shows it, never re-asked after), arms (only
  if ``allow_arming``; retried with backoff; the STATUSTEXT reasons kept, also those that arrive
  just after the refusal) and sends ArduPilot's MAV_CMD_NAV_TAKEOFF. **Pilot authority**: a mode
  change we did not ask for, a disarm, or an autopilot reboot ends our control at once, on the
  HEARTBEAT that shows it: no more targets, gimbal commands, mode requests or arming, until the user
  engages again (a new engagement number). That includes a mode the autopilot chose on its own
  (a failsafe RTL/LAND), also one seen only after a link loss.
* stream the position target at ``stream_rate_hz`` while in control, extrapolated along its
  velocity for up to ``target_hold_time`` if the diagram is late; after that the vehicle is told
  to stop where the target got to (position only).
* stream the gimbal target: MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW (gimbal protocol v2, after taking
  control of the gimbal manager with MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, as PX4 requires) or
  MAV_CMD_DO_MOUNT_CONTROL, whichever was configured or was the first to be ACCEPTED.

With a signing key, outgoing messages are signed and unsigned incoming ones are rejected
(pymavlink ``setup_signing``). In ``dry_run`` mode only HEARTBEAT and
MAV_CMD_SET_MESSAGE_INTERVAL are sent; every other message is recorded in ``would_send``.
"""

from __future__ import annotations

import contextlib
import socket
import struct
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ttl_drake.hardware import frames
from ttl_drake.hardware.mavlink_protocol import (
    DRY_RUN_ALLOWED_COMMANDS,
    GIMBAL_MANAGER_FLAGS_EARTH_LOCKED,
    HOLD_MODE,
    LAND_MODE,
    NON_VEHICLE_TYPES,
    PARAM_RETRY_INTERVAL,
    PARAM_TRIES,
    REBOOT_JUMP_MS,
    TYPE_MASK_FULL,
    TYPE_MASK_POSITION_YAW,
    autopilot_name,
    load_signing_key,
    mavlink,
    mavutil,
    message_fields,
    mode_name,
    param_value_from_wire,
    param_value_to_wire,
    params_equal,
    result_name,
    set_mode_params,
)

# A TCP connect is one attempt of at most this long [s]; a lost connection is reopened this often.
_CONNECT_TIMEOUT = 0.5
_RECONNECT_INTERVAL = 1.0
# STATUSTEXT arriving this long after a refused arming ack still explains it (ArduPilot sends the
# FAILED ack first and the "PreArm: ..." text in the same millisecond, after it).
_REASON_GRACE = 0.5
# A requested mode not shown by the HEARTBEAT within this long is given up (and reported).
_MODE_TIMEOUT = 10.0
# The operator's Stop: its hold mode is asked for again this soon without an ack, this many times
# (then the usual backoff): a lost command costs 0.1 s, not the ack timeout.
_STOP_ACK_TIMEOUT = 0.1
_STOP_RETRIES = 5
# After an accepted Stop, how long the HEARTBEAT may take to show the hold before it is asked for
# again (we ask for HEARTBEAT at 5 Hz; PX4's CURRENT_MODE at CURRENT_MODE_RATE_HZ).
_STOP_HEARTBEAT_WAIT = 0.3
# PX4 only: CURRENT_MODE's rate [Hz], asked on every connection (it is sent only when it changes).
CURRENT_MODE_RATE_HZ = 20.0


# How long the link extrapolates the diagram's last target before telling the vehicle to stop [s].
LINK_TARGET_HOLD_TIME = 0.3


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
    reasons: tuple[str, ...] = ()  # STATUSTEXT received while waiting (not for gimbal commands)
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
    landed_state: int = 0  # EXTENDED_SYS_STATE.landed_state (0: undefined / not reported)
    heartbeat_age: float = float("inf")
    message_age: float = float("inf")  # since any message from the vehicle
    messages: Mapping[str, Received] = field(default_factory=dict)
    statustexts: tuple[tuple[float, int, str], ...] = ()
    gimbal_protocol: str = ""  # "v2", "mount", "none" (neither accepted), "" (not yet known)
    gimbal_note: str = ""  # how the gimbal protocol was chosen
    arming: str = ""  # the arming intent's progress, with the autopilot's reasons
    arming_failed: bool = False
    last_error: str = ""
    lost_at: float | None = None  # when the link was last detected lost
    lost_detection_delay: float = 0.0  # silence before it was declared lost [s]
    engagement: int = 0  # the engagement the control state below belongs to
    in_control: bool = False  # we may command the vehicle (see set_intents)
    takeover: str = ""  # why our control ended ("" if it did not): the pilot's or autopilot's act
    takeover_at: float | None = None
    events: tuple[tuple[float, str], ...] = ()  # timeline: mode, armed, link, control (monotonic)
    counters: Mapping[str, int] = field(default_factory=dict)
    # The autopilot limits asked for this engagement: name -> "confirmed", "pending ..." or
    # "failed: ..." (set_intents' params); their values before we set them.
    params: Mapping[str, str] = field(default_factory=dict)
    params_original: Mapping[str, float] = field(default_factory=dict)
    # The last position target sent: (time.monotonic, p, v, a) in W, None before the first.
    last_sent: tuple | None = None

    @property
    def params_confirmed(self) -> bool:
        return all(v == "confirmed" for v in self.params.values())

    @property
    def params_failed(self) -> str:
        return "; ".join(f"{k} {v}" for k, v in self.params.items() if v.startswith("failed"))

    def age(self, message_type: str) -> float:
        r = self.messages.get(message_type)
        return float("inf") if r is None else self.time - r.time


class _Transaction:
    """One COMMAND_LONG and its retries, owned by the I/O thread."""

    def __init__(self, command, params, retries, ack_timeout, on_done=None, label="", reasons=True):
        self.command = int(command)
        self.params = tuple(float(p) for p in params) + (0.0,) * (7 - len(params))
        self.retries = retries
        self.ack_timeout = ack_timeout
        self.on_done = on_done
        self.label = label or str(command)
        self.collects_reasons = reasons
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


class _TcpConnection(mavutil.mavtcp):
    """pymavlink's TCP client without its auto-reconnect, which blocks send and receive for
    seconds: one connect attempt bounded by ``_CONNECT_TIMEOUT``; a peer that closes or resets the
    connection marks it ``dead`` (the link's thread opens a new one)."""

    def __init__(self, device: str, **kwargs):
        self.dead = ""
        super().__init__(device, autoreconnect=False, retries=0, **kwargs)

    def do_connect(self):
        self.port = socket.create_connection(self.destination_addr, timeout=_CONNECT_TIMEOUT)
        self.port.setblocking(False)
        self.port.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def handle_eof(self):
        self.dead = "the vehicle closed the TCP connection"

    def handle_disconnect(self):
        self.dead = "the TCP connection was reset"

    def reconnect(self):
        pass  # never from inside recv/write: the link's thread reopens

    def recv(self, n=None):
        return b"" if self.dead else super().recv(n)

    def write(self, buf):
        if self.dead or self.port is None:
            raise ConnectionError(self.dead or "not connected")
        try:
            self.port.send(buf)  # non-blocking: a full buffer raises BlockingIOError (counted)
        except (ConnectionResetError, BrokenPipeError) as e:
            self.dead = f"TCP send: {e}"
            raise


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
        stream_rate_hz: rate of the position-target stream.
        target_hold_time: how long a target is extrapolated when the diagram sends no new one [s].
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
        stream_rate_hz: float = 20.0,
        target_hold_time: float = LINK_TARGET_HOLD_TIME,
        baud: int = 57600,
        dry_run: bool = False,
        poll_period: float = 0.01,
        clock: Callable[[], float] = time.monotonic,
        telemetry_log: str | Path | None = None,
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
                mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
                mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,  # battery, for the operator only
                mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,  # GPS fix, for the operator only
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
        # A tenth early: a busy Python process wakes this thread up to ~15 ms late (the GIL), and
        # the autopilot must see at least stream_rate_hz (PX4 leaves OFFBOARD below 2 Hz).
        self._stream_period = 0.9 / stream_rate_hz
        self._target_hold_time = target_hold_time
        self._baud = baud
        self.dry_run = bool(dry_run)
        self._poll = poll_period
        self._clock = clock
        # A .tlog (QGroundControl's and MAVProxy's format): each received message after its
        # arrival time, big-endian uint64 microseconds since the epoch. Written here, not by
        # pymavlink's setup_logfile, which its UDP connections ignore.
        self._telemetry_log = Path(telemetry_log) if telemetry_log else None
        self._telemetry_file = None
        # Builds message objects anywhere; packing (sequence, signing) happens in _send, always
        # under the lock (the link thread's loop, and an operator's Stop from its own thread).
        self._encoder = mavlink.MAVLink(None, srcSystem=self._ids[0], srcComponent=self._ids[1])

        self._lock = threading.RLock()  # everything below, shared with callers
        self._conn = None
        self._conn_note = "not opened yet"
        self._next_open = 0.0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._t0 = clock()
        self._latest: dict[str, Received] = {}
        self._statustexts: deque[tuple[float, int, str]] = deque(maxlen=32)
        self._text_chunks: dict[int, list[bytes]] = {}
        self._events: deque[tuple[float, str]] = deque(maxlen=500)
        self._counters: Counter[str] = Counter()
        self._last_error = ""
        self._autopilot = ""
        self._custom_mode = 0
        self._base_mode = 0
        self._system_status = 0
        self._landed_state = 0
        self._heard_mode: str | None = None  # the vehicle's mode (last HEARTBEAT or CURRENT_MODE)
        self._heard_armed: bool | None = None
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
        # Control (set_intents): the engagement it belongs to and what we ask of the vehicle.
        self._engagement = 0
        self._in_control = False
        self._takeover = ""
        self._takeover_at: float | None = None
        # The operator's Stop (operator_hold): the engagement it stopped and the mode it asked for.
        self._operator_hold: tuple[int, str] | None = None
        self._modes_asked: set[str] = set()  # asked for in this engagement (a late one is ours)
        self._mode_request: str | None = None  # asked for, not yet shown by the HEARTBEAT
        self._mode_requested_at = 0.0
        self._mode_next_try = 0.0
        self._mode_backoff = 0.5
        self._want_armed = False
        self._armed_seen = False
        self._armed_at = -np.inf
        self._arming_started: float | None = None
        self._arming_next_try = 0.0
        self._arming_attempts = 0
        self._arming_status = ""
        self._arming_reasons: list[str] = []
        self._arming_reasons_until = -np.inf
        self._arming_failed = False
        self._want_takeoff: float | None = None
        self._takeoff_done = False
        self._takeoff_next_try = 0.0
        # The autopilot's own limits for this engagement: name -> wanted value; what it reported
        # before we first set it (restored at the end); name -> "confirmed" or why not yet.
        self._params_wanted: dict[str, float] = {}
        self._params_original: dict[str, float] = {}
        self._params_reported: dict[str, float] = {}
        self._params_state: dict[str, str] = {}
        self._params_tries: dict[str, int] = {}
        self._params_next_try = 0.0
        # Position-target stream: (p, v, a, yaw, yaw_rate, time set) in W, or None.
        self._stream_target: tuple | None = None
        self._next_stream = 0.0
        self._stream_times: deque[float] = deque(maxlen=20000)
        self._stream_log: deque[tuple] = deque(maxlen=20000)  # (time, p, v, a) sent, in W
        # Gimbal.
        self._gimbal_protocol = gimbal if gimbal in ("v2", "mount") else ""
        self._gimbal_note = f"configured: {gimbal}" if self._gimbal_protocol else ""
        self._gimbal_configured = False  # v2: we took control of the gimbal manager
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
                mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
                mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,  # battery, for the operator only
                mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,  # GPS fix, for the operator only
            },
            link_timeout=spec.link_timeout,
            heartbeat_timeout=spec.heartbeat_timeout,
            arming_retry_interval=spec.arming_retry_interval,
            arming_timeout=spec.arming_timeout,
            gimbal=spec.gimbal,
            gimbal_rate_hz=spec.gimbal_rate_hz,
            stream_rate_hz=spec.stream_rate_hz,
            baud=spec.baud,
            dry_run=spec.dry_run,
            telemetry_log=spec.telemetry_log or None,
        )
        kwargs.update(overrides)
        return cls(spec.url, **kwargs)

    def start(self) -> MavlinkLink:
        """Opens the connection (one bounded attempt; the thread retries) and starts the I/O thread
        (idempotent)."""
        if self._thread is not None:
            return self
        self._open(self._clock())
        self._thread = threading.Thread(target=self._run, name=f"mavlink {self.url}", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stops the thread and closes the connection (and the telemetry log)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._drop_connection("closed")
        if self._telemetry_file is not None:
            self._telemetry_file.close()
            self._telemetry_file = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    def _open(self, now: float) -> None:
        """One attempt to open the connection (called by start() and then by the thread only)."""
        self._next_open = now + _RECONNECT_INTERVAL
        try:
            if self.url.startswith("tcp:"):
                conn = _TcpConnection(self.url[4:], source_system=self._ids[0], source_component=self._ids[1])
            else:
                conn = mavutil.mavlink_connection(
                    self.url,
                    baud=self._baud,
                    source_system=self._ids[0],
                    source_component=self._ids[1],
                    autoreconnect=False,
                )
        except Exception as e:
            with self._lock:
                self._counters["open_failures"] += 1
                self._conn_note = f"cannot open {self.url}: {type(e).__name__}: {e}"
                self._last_error = self._conn_note
            return
        sock = getattr(conn, "port", None)
        if hasattr(sock, "setsockopt"):
            # Room for telemetry bursts after a stall (best effort: the kernel may cap it).
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        if self._signing_key is not None:
            conn.setup_signing(self._signing_key, sign_outgoing=True, allow_unsigned_callback=None)
        with self._lock:
            if self._counters["opened"]:
                self._event(now, f"connection to {self.url} reopened")
            self._counters["opened"] += 1
            self._conn, self._conn_note = conn, ""

    def _drop_connection(self, why: str) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            with contextlib.suppress(Exception):
                conn.close()

        with self._lock:
            self._conn_note = why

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
            # Checked here too: a thread that stalls must not keep the link looking alive.
            connected = self._connected and now - self._last_message <= self._link_timeout
            return LinkSnapshot(
                time=now,
                connected=connected,
                ever_connected=self._ever_connected,
                target_system=self._target[0],
                target_component=self._target[1],
                autopilot=self._autopilot,
                mode=self._heard_mode or "",
                armed=bool(self._base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED),
                system_status=self._system_status,
                landed_state=self._landed_state,
                heartbeat_age=now - self._last_heartbeat,
                message_age=now - self._last_message,
                messages=dict(self._latest),
                statustexts=tuple(self._statustexts),
                gimbal_protocol=self._gimbal_protocol,
                gimbal_note=self._gimbal_note,
                arming=self._arming_description(),
                arming_failed=self._arming_failed,
                last_error=self._last_error,
                lost_at=self._lost_at,
                lost_detection_delay=self._lost_delay,
                engagement=self._engagement,
                in_control=self._in_control,
                takeover=self._takeover,
                takeover_at=self._takeover_at,
                events=tuple(self._events),
                counters=dict(self._counters),
                params=dict(self._params_state),
                params_original=dict(self._params_original),
                last_sent=self._stream_log[-1] if self._stream_log else None,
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

    def stream_times(self) -> np.ndarray:
        """time.monotonic() of every position target sent (the last 20000)."""
        with self._lock:
            return np.array(self._stream_times)

    def stream_log(self) -> np.ndarray:
        """(N, 10): time.monotonic(), position, velocity, acceleration (W) of each target sent."""
        with self._lock:
            rows = [np.concatenate([[t], p, v, a]) for t, p, v, a in self._stream_log]
        return np.array(rows).reshape(-1, 10)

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
        self,
        *,
        mode: str | None,
        arm: bool = False,
        takeoff_altitude: float | None = None,
        engagement: int = 1,
        control: bool = True,
        params: Mapping[str, float] | None = None,
    ) -> None:
        """What the vehicle should be doing; the thread reconciles (idempotent, non-blocking).

        Args:
            mode: the flight mode to be in (None: ask for none). It is asked for once (retried
                until the HEARTBEAT shows it); after that a change to any other mode is the
                pilot's (or the autopilot's) and ends our control.
            arm: be armed (only acted upon if ``allow_arming``; never again once it was armed in
                this engagement: a disarm ends our control).
            takeoff_altitude: ArduPilot: send MAV_CMD_NAV_TAKEOFF to this height once armed in
                GUIDED (None: no takeoff).
            engagement: which engagement this is (the user's "engage" count). Control that ended
                by a takeover comes back only with a new engagement number.
            control: False releases the vehicle: nothing is asked of it any more (the mode is the
                pilot's), but a takeover is still reported.
            params: autopilot parameters to set (PARAM_SET, each confirmed by the autopilot's
                PARAM_VALUE echo, retried, its value before kept for ``restore_params``); the
                snapshot's ``params`` says which are confirmed. Set once per engagement.
        """
        with self._lock:
            now = self._clock()
            if engagement != self._engagement:
                self._engagement = engagement
                self._takeover, self._takeover_at = "", None
                self._armed_seen = False
                self._arming_started, self._arming_attempts, self._arming_failed = None, 0, False
                self._arming_next_try, self._arming_status, self._arming_reasons = 0.0, "", []
                self._takeoff_done, self._takeoff_next_try = False, 0.0
                self._mode_request = None
                self._operator_hold = None
                self._modes_asked = set()
                # A new engagement tries the limits that failed in the last one again.
                for name, state in list(self._params_state.items()):
                    if state.startswith("failed"):
                        del self._params_state[name]
            keep_mode = False
            if self._operator_hold is not None and self._operator_hold[0] == engagement:
                # Stopped by the operator: in this engagement nothing but holding or landing. A
                # publish computed before the Stop must not ask for GUIDED, arm or take off again:
                # any other mode leaves what is being asked for as it is.
                keep_mode = mode not in (self._operator_hold[1], LAND_MODE.get(self._autopilot))
                arm, takeoff_altitude = False, None
            if self._takeover or not control:
                if self._in_control:
                    self._event(now, "control released" if not self._takeover else "control ended")
                self._in_control = False
                self._mode_request, self._want_armed, self._want_takeoff = None, False, None
                self._stream_target = None
                return
            if not self._in_control:
                self._event(now, f"control taken (engagement {engagement})")
            self._in_control = True
            if params is not None:
                self._want_params(params, now)
            if keep_mode:
                pass
            elif mode is None:
                self._mode_request = None
            elif mode != self._heard_mode and mode != self._mode_request:
                self._mode_request, self._mode_requested_at = mode, now
                self._mode_next_try, self._mode_backoff = 0.0, 0.5
            if arm and not self._want_armed and not self._armed_seen:
                self._arming_started, self._arming_attempts, self._arming_failed = None, 0, False
                self._arming_next_try = 0.0
            self._want_armed = bool(arm) and not self._armed_seen
            if takeoff_altitude != self._want_takeoff:
                self._want_takeoff, self._takeoff_done, self._takeoff_next_try = takeoff_altitude, False, 0.0

    def operator_hold(self, mode: str | None = None) -> bool:
        """The operator's Stop, from any thread, at once (not at the diagram's next update): stop
        streaming targets and ask for the hold mode (``mode``, default BRAKE / AUTO.LOITER). Until
        the next engagement, ``set_intents`` asks for nothing else and no target is streamed.
        False if the vehicle is not ours to command (never engaged, released or taken over)."""
        with self._lock:
            now = self._clock()
            hold = mode or HOLD_MODE.get(self._autopilot)
            if not self._in_control or self._takeover or hold is None:
                return False
            self._operator_hold = (self._engagement, hold)
            self._stream_target = None
            self._want_armed, self._want_takeoff = False, None
            # Nothing asked before the Stop may still go out: queued mode, arming and takeoff
            # commands are dropped and those awaiting their ack are given up (no more retries).
            acting = {
                mavlink.MAV_CMD_DO_SET_MODE,
                mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                mavlink.MAV_CMD_NAV_TAKEOFF,
            }
            self._queue = deque(tx for tx in self._queue if tx.command not in acting)
            for command in acting & set(self._inflight):
                self._finish(self._inflight[command], None, "cancelled by the operator's stop")
            if hold != self._heard_mode:
                self._mode_request, self._mode_requested_at = hold, now
                self._mode_next_try, self._mode_backoff = 0.0, 0.5
            else:
                self._mode_request = None  # already holding: nothing asked before the Stop goes out
            self._event(now, f"operator stop: asking for mode {hold}")
            if self._connected:
                # Sent from this thread, now: the Stop must not wait for the link thread's next
                # loop, nor for whatever that thread is blocked on (a slow disk under the
                # telemetry log, a long C++ call holding the GIL). Its retries are the link's.
                self._service_mode(now)
                self._service_transactions(now)
            return True

    def _stopped(self) -> bool:
        return self._operator_hold is not None and self._operator_hold[0] == self._engagement

    def release(self) -> None:
        """Ask nothing more of the vehicle (the end of a run, a hold reached)."""
        with self._lock:
            engagement = self._engagement
        self.set_intents(mode=None, engagement=engagement, control=False)

    def set_gimbal_target(self, yaw_W: float, pitch: float) -> None:
        """The gimbal [yaw, pitch] in W to stream (non-finite values are ignored)."""
        if np.isfinite(yaw_W) and np.isfinite(pitch):
            with self._lock:
                self._gimbal_target = (float(yaw_W), float(pitch))

    # --- autopilot parameters ---------------------------------------------------------------------
    def _want_params(self, params: Mapping[str, float], now: float) -> None:
        """Asked on every publish: only a new value (or a new engagement, see set_intents) starts
        a parameter's tries again; one already confirmed, pending or failed is left as it is."""
        for name, value in params.items():
            value = float(value)
            if self._params_wanted.get(name) == value and name in self._params_state:
                continue
            self._params_wanted[name] = value
            self._params_state[name] = "pending: not yet read"
            self._params_tries[name] = 0
            self._params_next_try = min(self._params_next_try, now)

    def restore_params(self, timeout: float = 2.0) -> dict[str, str]:
        """Sets every parameter we changed back to the value it had before (wall clock, blocking up
        to ``timeout``); name -> "restored" or why not. Call at the end of a run."""
        with self._lock:
            originals = {k: v for k, v in self._params_original.items() if k in self._params_wanted}
            if not originals:
                return {}
            self._params_wanted = dict(originals)
            for name in originals:
                self._params_state[name] = "pending: restoring"
                self._params_tries[name] = 0
            self._params_next_try = 0.0
        done = self.wait_for(lambda s: all(s.params.get(k) == "confirmed" for k in originals), timeout)
        with self._lock:
            states = {k: self._params_state.get(k, "") for k in originals}
            result = {k: "restored" if v == "confirmed" else v for k, v in states.items()}
            self._params_wanted = {}
        if done is None:
            self._event(self._clock(), f"parameters not restored: {result}")
        return result

    def _handle_param_value(self, msg, now: float) -> None:
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id
        value = param_value_from_wire(msg.param_value, int(msg.param_type), self._autopilot)
        self._params_reported[name] = value
        wanted = self._params_wanted.get(name)
        if wanted is None:
            return
        if name not in self._params_original:
            self._params_original[name] = value
        if params_equal(value, wanted):
            if self._params_state.get(name) != "confirmed":
                self._event(now, f"parameter {name} = {value:g} confirmed")
            self._params_state[name] = "confirmed"
        elif self._params_state.get(name, "").startswith("pending: not yet read"):
            self._params_state[name] = "pending: set sent"

    def _service_params(self, now: float) -> None:
        if now < self._params_next_try or self.dry_run:
            return
        self._params_next_try = now + PARAM_RETRY_INTERVAL
        for name, wanted in self._params_wanted.items():
            state = self._params_state.get(name, "")
            if state == "confirmed" or state.startswith("failed"):
                continue
            tries = self._params_tries.get(name, 0)
            if tries >= PARAM_TRIES:
                reported = self._params_reported.get(name)
                self._params_state[name] = (
                    f"failed: not confirmed after {tries} tries (asked {wanted:g}, the autopilot reports "
                    + (f"{reported:g})" if reported is not None else "nothing)")
                )
                self._event(now, f"parameter {name}: {self._params_state[name]}")
                continue
            self._params_tries[name] = tries + 1
            if name not in self._params_original and tries == 0:
                # Its value before ours, to restore at the end (the PARAM_VALUE answers).
                self._send(self._encoder.param_request_read_encode(*self._target, name.encode(), -1))
            raw, kind = param_value_to_wire(wanted, name, self._autopilot)
            self._send(self._encoder.param_set_encode(*self._target, name.encode(), raw, kind))

    # --- streaming ------------------------------------------------------------------------------
    def position_target_message(
        self, p_W, v_W=(0, 0, 0), a_W=(0, 0, 0), yaw_W=0.0, yaw_rate_W=0.0, type_mask=TYPE_MASK_FULL
    ):
        """SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED) for a target given in W."""
        p, v, a = frames.world_to_ned(p_W), frames.world_to_ned(v_W), frames.world_to_ned(a_W)
        return self._encoder.set_position_target_local_ned_encode(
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

    def command_message(self, command: int, params=()):
        """The COMMAND_LONG for ``command`` (to the vehicle), for reports and the dry run."""
        params = tuple(float(p) for p in params) + (0.0,) * (7 - len(params))
        return self._encoder.command_long_encode(*self._target, int(command), 0, *params)

    def set_position_target(self, p_W, v_W, a_W, yaw_W, yaw_rate_W) -> bool:
        """The target to stream from now on (W); False if it will not be sent (not connected, not
        in control, dry run: then it is only recorded)."""
        target = tuple(np.array(x, float) for x in (p_W, v_W, a_W)) + (float(yaw_W), float(yaw_rate_W))
        with self._lock:
            if self.dry_run:
                self.would_send.append(message_fields(self.position_target_message(*target)))
                self._counters["dry_run_suppressed"] += 1
                return False
            if not self._in_control or self._takeover or self._stopped():
                self._stream_target = None
                return False
            self._stream_target = (*target, self._clock())
            return self._connected

    def clear_position_target(self) -> None:
        """Stop streaming targets."""
        with self._lock:
            self._stream_target = None

    # --- internals: sending (under the lock: the link thread, or operator_hold's caller) ---------
    def _time_boot_ms(self) -> int:
        return int((self._clock() - self._t0) * 1000) & 0xFFFFFFFF

    def _send(self, msg) -> bool:
        conn = self._conn
        if conn is None:
            self._counters["send_errors"] += 1
            return False
        try:
            conn.mav.send(msg)
            return True
        except Exception as e:  # a full buffer, a closed socket, a serial error: report, never raise
            self._counters["send_errors"] += 1
            self._last_error = f"send failed: {type(e).__name__}: {e}"
            return False

    def _send_command(self, tx: _Transaction, now: float) -> None:
        msg = self._encoder.command_long_encode(
            self._target[0], self._target[1], tx.command, min(tx.attempts, 255), *tx.params
        )
        tx.attempts += 1
        tx.deadline = now + tx.ack_timeout
        if self.dry_run and tx.command not in DRY_RUN_ALLOWED_COMMANDS:
            self.would_send.append(message_fields(msg))
            self._finish(tx, None, "dry run: not sent")
            return
        self._send(msg)

    def _send_heartbeat(self) -> None:
        self._send(
            self._encoder.heartbeat_encode(
                mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE
            )
        )

    def _event(self, now: float, text: str) -> None:
        self._events.append((now, text))

    # --- internals: the thread ------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            now = self._clock()
            conn = self._conn
            if conn is not None and getattr(conn, "dead", ""):
                self._drop_connection(conn.dead)
                conn = None
            if conn is None:
                if now >= self._next_open:
                    self._open(now)
                else:
                    time.sleep(self._poll)
            else:
                try:
                    conn.select(self._poll)
                except Exception:
                    time.sleep(self._poll)
            try:
                if self._conn is not None:
                    self._drain()
                self._tick(self._clock())
            except Exception as e:  # keep the link alive whatever happens in one iteration
                with self._lock:
                    self._counters["loop_errors"] += 1
                    self._last_error = f"link loop: {type(e).__name__}: {e}"

    def _drain(self, limit: int = 2000) -> None:
        """Parses everything that has arrived; each message is handled as it comes (newest wins)."""
        conn = self._conn
        for _ in range(limit):
            try:
                msg = conn.recv_msg()
            except Exception as e:  # pymavlink raises on some malformed input even when robust
                with self._lock:
                    self._counters["parse_errors"] += 1
                    self._last_error = f"parse: {type(e).__name__}: {e}"
                if isinstance(e, OSError) and not isinstance(e, BlockingIOError):
                    self._drop_connection(f"receive failed: {e}")  # a serial port that went away
                    return
                continue
            if msg is None:
                if getattr(conn, "dead", "") or not conn.select(0):
                    return
                continue
            if self._telemetry_log is not None and msg.get_type() != "BAD_DATA":
                self._log_message(msg)
            try:
                self._handle(msg, self._clock())
            except Exception as e:
                with self._lock:
                    self._counters["handler_errors"] += 1
                    self._last_error = f"handling {msg.get_type()}: {type(e).__name__}: {e}"

    def _log_message(self, msg) -> None:
        try:
            if self._telemetry_file is None:
                self._telemetry_log.parent.mkdir(parents=True, exist_ok=True)
                self._telemetry_file = open(self._telemetry_log, "ab")  # noqa: SIM115 (closed in close())
            usec = int(time.time() * 1e6) & ~3  # pymavlink's tlog stamp
            self._telemetry_file.write(struct.pack(">Q", usec) + msg.get_msgbuf())
        except OSError as e:
            with self._lock:
                self._last_error = f"cannot write the telemetry log {self._telemetry_log}: {e}"
            self._telemetry_log = None  # once: the flight goes on without it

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
                self._handle_heartbeat(msg, now)
            elif kind == "CURRENT_MODE":
                # The same custom_mode as HEARTBEAT's (PX4: both from nav_state_display), sent when
                # it changes: a pilot's mode change seen within 1 / CURRENT_MODE_RATE_HZ, not at the
                # next 1 Hz HEARTBEAT. Only after a HEARTBEAT said which autopilot this is.
                if src_comp != self._target[1] or self._heard_mode is None:
                    return
                self._custom_mode = int(msg.custom_mode)
                self._mode_heard(now, mode_name(self._autopilot, self._custom_mode))
            elif kind == "COMMAND_ACK":
                self._handle_ack(msg, now)
            elif kind == "STATUSTEXT":
                text = self._statustext(msg)
                if text is None:
                    return  # the first chunks of a long text: wait for its end
                self._statustexts.append((now, int(msg.severity), text))
                for tx in self._inflight.values():
                    if tx.collects_reasons:
                        tx.reasons.append(text)
                if now <= self._arming_reasons_until:
                    self._arming_reasons.append(text)
            elif kind == "EXTENDED_SYS_STATE":
                self._landed_state = int(msg.landed_state)
            elif kind == "PARAM_VALUE":
                self._handle_param_value(msg, now)
            boot_ms = getattr(msg, "time_boot_ms", None)
            previous = self._latest.get(kind)
            if boot_ms is not None and previous is not None:
                old = previous.msg.time_boot_ms
                if boot_ms == old:
                    self._counters["duplicates"] += 1
                    return
                if boot_ms < old:
                    # A small step back is a reordered packet; a big one, or any after a silence
                    # (a reboot takes longer than the link timeout), is the autopilot restarting.
                    if old - boot_ms < REBOOT_JUMP_MS and self._connected:
                        self._counters["out_of_order"] += 1
                        return
                    self._counters["time_resets"] += 1
                    if kind == "LOCAL_POSITION_NED":
                        self._end_control(now, "the autopilot rebooted (its clock restarted)")
            self._latest[kind] = Received(msg, now)

    def _statustext(self, msg) -> str | None:
        """The text of a STATUSTEXT; a long one comes in 50-character chunks with the same ``id``
        (MAVLink 2; PX4 splits its arming denials so): None until its last, shorter chunk."""
        raw = msg.text.encode() if isinstance(msg.text, str) else bytes(msg.text)
        raw = raw.split(b"\x00", 1)[0]
        text_id = int(getattr(msg, "id", 0) or 0)
        if text_id == 0:
            return raw.decode(errors="replace").strip()
        chunks = self._text_chunks.setdefault(text_id, [])
        chunks.append(raw)
        if len(raw) == 50 and len(chunks) < 20:
            return None
        del self._text_chunks[text_id]
        return b"".join(chunks).decode(errors="replace").strip()

    def _handle_heartbeat(self, msg, now: float) -> None:
        self._last_heartbeat = now
        found = autopilot_name(msg.autopilot)
        self._autopilot = found if self._autopilot_config == "auto" else self._autopilot_config
        if self._autopilot_config != "auto" and found != self._autopilot_config:
            self._last_error = f"configured autopilot {self._autopilot_config} but HEARTBEAT says {found}"
        self._custom_mode, self._base_mode = int(msg.custom_mode), int(msg.base_mode)
        self._system_status = int(msg.system_status)
        mode = mode_name(self._autopilot, self._custom_mode)
        armed = bool(self._base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        previous_armed = self._heard_armed
        self._heard_armed = armed
        if self._heard_mode is None:
            self._heard_mode = mode
            self._event(now, f"vehicle in {mode}, {'armed' if armed else 'disarmed'}")
            return
        self._mode_heard(now, mode)
        if armed != previous_armed:
            self._event(now, "armed" if armed else "disarmed")
            if armed and self._in_control:
                self._armed_seen, self._armed_at, self._want_armed = True, now, False
            if not armed:
                self._takeoff_done = False
        # Disarmed after it was armed in this engagement (by its HEARTBEAT or our accepted ack; a
        # HEARTBEAT sent just before the ack may still say disarmed: 20 ms of grace).
        if not armed and self._in_control and self._armed_seen and now - self._armed_at > 0.02:
            self._end_control(now, "the vehicle was disarmed")

    def _mode_heard(self, now: float, mode: str) -> None:
        """The vehicle's mode as a HEARTBEAT or CURRENT_MODE reports it: a change that is not ours
        is the pilot's, and ends our control."""
        previous_mode = self._heard_mode
        self._heard_mode = mode
        if mode != previous_mode:
            self._event(now, f"mode {previous_mode} -> {mode}")
            if mode == self._mode_request:
                self._mode_request = None  # reached: never asked again in this engagement
            elif self._stopped() and mode in self._modes_asked:
                # Our own request from before the operator's Stop, arriving late: not the pilot's;
                # ask for the hold mode again.
                self._event(
                    now, f"mode {mode} (asked before the stop) arrived late: asking for the hold again"
                )
                self._mode_request, self._mode_requested_at = self._operator_hold[1], now
                self._mode_next_try = 0.0
            elif self._in_control:
                during = (
                    " (seen after a link loss)" if self._lost_at is not None and not self._connected else ""
                )
                self._end_control(now, f"mode changed from {previous_mode} to {mode}{during}")

    def _end_control(self, now: float, why: str) -> None:
        """Pilot authority: what the vehicle did ends our control until the next engagement."""
        if not self._in_control or self._takeover:
            return
        self._takeover, self._takeover_at = why, now
        self._in_control = False
        self._mode_request, self._want_armed, self._want_takeoff = None, False, None
        self._stream_target = None
        self._gimbal_target = None
        # Nothing queued that acts on the vehicle may still go out.
        acting = {
            mavlink.MAV_CMD_DO_SET_MODE,
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
            mavlink.MAV_CMD_NAV_TAKEOFF,
        }
        self._queue = deque(tx for tx in self._queue if tx.command not in acting)
        self._counters["takeovers"] += 1
        self._event(now, f"control ended: {why}")

    def _is_vehicle_heartbeat(self, msg, src_sys: int, src_comp: int) -> bool:
        if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID or msg.type in NON_VEHICLE_TYPES:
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
            connection_up = self._conn is not None
            if connection_up and now >= self._next_heartbeat:
                self._next_heartbeat = now + self._heartbeat_period
                self._send_heartbeat()
            self._update_liveness(now)
            self._service_transactions(now)
            if self._connected:
                if self._params_wanted:
                    self._service_params(now)
                if self._in_control:
                    self._service_mode(now)
                    self._service_arming(now)
                    self._service_takeoff(now)
                    self._service_stream(now)
                # The camera may be aimed without flight control (a pilot flies, we frame), but
                # not after a takeover: the pilot has the vehicle, gimbal included.
                if not self._takeover:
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
                self._event(now, "link back")
            self._ever_connected = True
            self._gimbal_configured = False
            rates = dict(self._rates)
            if self._autopilot == "px4":
                # PX4 refuses a faster HEARTBEAT (1 Hz); its CURRENT_MODE, sent on change at the
                # rate asked, shows a pilot's mode change within 1 / CURRENT_MODE_RATE_HZ.
                rates.setdefault(mavlink.MAVLINK_MSG_ID_CURRENT_MODE, CURRENT_MODE_RATE_HZ)
            for msg_id, hz in rates.items():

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
            if self._conn_note:
                self._last_error += f" ({self._conn_note})"
            self._event(now, self._last_error)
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

    def _busy(self, command: int) -> bool:
        return command in self._inflight or any(tx.command == command for tx in self._queue)

    def _service_mode(self, now: float) -> None:
        want = self._mode_request
        if want is None or self._busy(mavlink.MAV_CMD_DO_SET_MODE) or now < self._mode_next_try:
            return
        if now - self._mode_requested_at > _MODE_TIMEOUT:
            self._last_error = f"mode {want}: not shown by the vehicle within {_MODE_TIMEOUT:g} s; given up"
            self._event(now, self._last_error)
            self._mode_request = None
            return
        try:
            params = set_mode_params(self._autopilot, want)
        except ValueError as e:
            self._last_error = str(e)
            self._mode_request = None
            return

        # The operator's hold is retried after _STOP_ACK_TIMEOUT, not the usual ack timeout: one
        # lost datagram (a radio link loses some) must not delay a Stop by half a second.
        # DO_SET_MODE is idempotent, so a retry that crosses a late ack does no harm.
        stop = self._stopped() and want == self._operator_hold[1]

        def done(result: CommandResult, want=want, stop=stop):
            # Accepted: give the next HEARTBEAT time to show it before asking again. Acks carry
            # only the command's id, so the Stop's "accepted" may be a late ack of the DO_SET_MODE
            # it cancelled: it asks again after a HEARTBEAT period (5 Hz), not a second.
            accepted_delay = _STOP_HEARTBEAT_WAIT if stop else 1.0
            delay = accepted_delay if result.accepted else self._mode_backoff
            self._mode_backoff = 0.5 if result.accepted else min(2 * self._mode_backoff, 5.0)
            self._mode_next_try = self._clock() + delay
            if not result.accepted and result.note != "link lost":
                self._last_error = f"mode {want}: {result.describe()}"

        timeout = min(self._ack_timeout, _STOP_ACK_TIMEOUT) if stop else self._ack_timeout
        retries = max(self._retries, _STOP_RETRIES) if stop else self._retries
        self._event(now, f"asking for mode {want}")
        self._modes_asked.add(want)
        self._queue.append(_Transaction(mavlink.MAV_CMD_DO_SET_MODE, params, retries, timeout, done, want))

    def _arming_description(self) -> str:
        status = self._arming_status
        if self._arming_reasons and not status.startswith("armed"):
            status += ": " + "; ".join(dict.fromkeys(self._arming_reasons[-4:]))
        return status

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
        if self._arming_started is None:
            self._arming_started = now
        if now - self._arming_started > self._arming_timeout:
            self._arming_failed = True
            self._arming_status = f"failed after {self._arming_attempts} attempts ({self._arming_status})"
            self._last_error = f"arming {self._arming_description()}"
            self._event(now, self._last_error)
            return
        self._arming_attempts += 1
        attempt = self._arming_attempts
        self._arming_reasons, self._arming_reasons_until = [], np.inf

        def done(result: CommandResult):
            self._arming_reasons_until = self._clock() + _REASON_GRACE
            if result.accepted:
                # Armed from now on in this engagement: a disarm, even before the next HEARTBEAT
                # shows it armed, is the pilot's.
                self._armed_seen, self._armed_at, self._want_armed = True, self._clock(), False
                self._arming_status = f"armed (accepted on attempt {attempt})"
                return
            backoff = min(self._arming_retry * 2 ** (attempt - 1), self._arming_max_backoff)
            self._arming_next_try = self._clock() + backoff
            self._arming_status = (
                f"attempt {attempt} refused, retry in {backoff:.1f} s: {result_name(result.result)}"
            )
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
        if self._heard_mode != "GUIDED" or now < self._takeoff_next_try:
            return
        if self._busy(mavlink.MAV_CMD_NAV_TAKEOFF):
            return

        def done(result: CommandResult):
            if result.accepted:
                self._takeoff_done = True
            else:
                self._takeoff_next_try = self._clock() + 1.0
                self._last_error = f"takeoff: {result.describe()}"

        self._event(now, f"takeoff to {alt:g} m")
        self._queue.append(
            _Transaction(
                mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, alt), self._retries, self._ack_timeout, done
            )
        )

    def _service_stream(self, now: float) -> None:
        target = self._stream_target
        if target is None or now < self._next_stream:
            return
        # Keep the rate, not the phase: a late loop sends now and the next one a period later.
        self._next_stream = max(self._next_stream + self._stream_period, now + 0.5 * self._stream_period)
        p, v, a, yaw, yaw_rate, t_set = target
        age = now - t_set
        if age <= self._target_hold_time:
            # The diagram's target is a state along a smooth path: follow it for the time since.
            p = p + v * age + 0.5 * a * age * age
            v = v + a * age
            msg = self.position_target_message(p, v, a, yaw + yaw_rate * age, yaw_rate)
            sent = (p, v, a)
        else:
            # The diagram stopped producing targets: stop where the target got to.
            h = self._target_hold_time
            p_stop = p + v * h + 0.5 * a * h * h
            msg = self.position_target_message(
                p_stop, yaw_W=yaw + yaw_rate * h, type_mask=TYPE_MASK_POSITION_YAW
            )
            sent = (p_stop, np.zeros(3), np.zeros(3))
            self._counters["stale_targets"] += 1
        if self._send(msg):
            self._counters["targets_sent"] += 1
            self._stream_times.append(now)
            self._stream_log.append((now, *sent))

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

    def gimbal_configure_params(self) -> tuple:
        """MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE: we (this system and component) take primary control
        of every gimbal of the manager; secondary control unchanged (-1)."""
        return (self._ids[0], self._ids[1], -1, -1, 0, 0, 0)

    def gimbal_commands(self, yaw_W: float, pitch: float) -> list[tuple[int, tuple]]:
        """The first gimbal commands for [yaw_W, pitch]: the configure + pitch/yaw of protocol v2 (or
        of the chosen protocol), for the dry run."""
        protocol = self._gimbal_protocol if self._gimbal_protocol in ("v2", "mount") else "v2"
        first = [(mavlink.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, self.gimbal_configure_params())]
        return (first if protocol == "v2" else []) + [self._gimbal_command(protocol, yaw_W, pitch)]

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
            for command, params in self.gimbal_commands(*target):
                self.would_send.append(message_fields(self.command_message(command, params)))
            self._gimbal_sent = (*target, now)
            self._gimbal_protocol = self._gimbal_protocol or "v2"
            return
        if not self._gimbal_protocol:
            self._discover_gimbal(target)
            return
        if self._gimbal_protocol == "v2" and not self._gimbal_configured:
            self._configure_gimbal_manager()
            return
        command, params = self._gimbal_command(self._gimbal_protocol, *target)
        # Streamed without waiting for acks (they are counted as unmatched); discovery checked support.
        self._send(self._encoder.command_long_encode(*self._target, command, 0, *params))
        self._gimbal_sent = (*target, now)
        self._counters["gimbal_commands"] += 1

    def _configure_gimbal_manager(self, then=None) -> None:
        """Takes control of the gimbal manager (PX4 denies PITCHYAW until a GCS has)."""
        self._gimbal_configured = True  # one attempt per connection; a refusal is only noted

        def done(result: CommandResult):
            if not result.accepted:
                self._gimbal_note += f"; DO_GIMBAL_MANAGER_CONFIGURE {result.describe()}"
            if then is not None:
                then()

        self._queue.append(
            _Transaction(
                mavlink.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE,
                self.gimbal_configure_params(),
                1,
                self._ack_timeout,
                done,
                "gimbal configure",
                reasons=False,
            )
        )

    def _discover_gimbal(self, target) -> None:
        """Takes control of the gimbal manager, then tries v2, then the mount protocol; the first
        ACCEPTED one is used from then on."""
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
                    self._gimbal_note = "; ".join(notes)
                elif i + 1 < len(order):
                    attempt(i + 1)
                    return
                else:
                    self._gimbal_protocol = "none"
                    self._gimbal_note = "no gimbal protocol accepted: " + "; ".join(notes)
                    self._last_error = self._gimbal_note
                self._gimbal_discovering = False

            self._queue.append(
                _Transaction(command, params, 1, self._ack_timeout, done, f"gimbal {protocol}")
            )

        self._configure_gimbal_manager(then=lambda: attempt(0))
