"""``MavlinkVehicle``: a real drone (ArduPilot or PX4 over MAVLink) behind the vehicle block's ports.

Three pieces, each testable alone:

* ``limit_setpoint`` (pure): every target passes the safety limits before it is sent: an altitude
  band (never below 1 m), a geofence cylinder about the start point, a minimum distance to the
  subject, and a speed/acceleration-shaped "carrot" so that the target itself never moves faster
  than ``max_speed`` nor changes speed faster than ``max_acceleration``.
* ``supervise`` (pure): the engagement state machine, ``connecting -> engaging -> engaged`` and
  ``hold``. Link loss, stale (> ``stale_timeout``) or non-finite telemetry, a disarm or a mode change
  by the pilot put it in ``hold``: it stops streaming targets and (unless the pilot took over)
  asks for the autopilot's hold mode (ArduPilot BRAKE, PX4 AUTO.LOITER = HOLD) until the vehicle is
  in it (then the mode is the pilot's again; asked again after a reconnection). It stays in hold,
  also after the link comes back, until ``RequestEngage()``.
* ``MavlinkVehicle`` (LeafSystem): latches the link's newest telemetry into its Context in a
  periodic unrestricted update (>= 20 Hz), runs ``supervise``, and in a periodic publish event just
  after it (its only side effect) hands the result to the link: the intents (mode, arm, takeoff),
  the SET_POSITION_TARGET_LOCAL_NED and the gimbal target.

Why this split: network I/O that waits (COMMAND_ACK retries, arming backoff, heartbeats, the
link-loss timer, draining the socket) lives in ``MavlinkLink``'s thread, so neither a slow stage
stalls it nor it the simulation. Values from that thread enter the diagram only through the periodic
latch (Drake values from outside the Context must be latched in a periodic event), so every output
is a function of the Context. Sending is non-blocking (one UDP datagram) and idempotent (a setpoint
stream, a desired mode), so sending from a publish event is safe.

Run the diagram with ``Simulator.set_target_realtime_rate(1)``. The carrot's step uses the wall
time between updates (capped at two periods), so it never outruns ``max_speed`` in real time even if
the simulator runs faster or slower.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from ttl_drake.control.tracking_controller import (
    SETPOINT_ACCELERATION,
    SETPOINT_POSITION,
    SETPOINT_SIZE,
    SETPOINT_VELOCITY,
    SETPOINT_YAW,
    SETPOINT_YAW_RATE,
)
from ttl_drake.hardware import config, frames
from ttl_drake.hardware.mavlink_link import (
    HOLD_MODE,
    OFFBOARD_MODE,
    TYPE_MASK_FULL,
    LinkSnapshot,
    MavlinkLink,
)
from ttl_drake.world.gimbal import camera_pose, camera_rotation

STATE_SIZE = 12
# The publish event runs this long after the update event, so it sends what that update computed.
_PUBLISH_DELAY = 1e-4
# Below this height above the local origin the vehicle is on the ground [m].
_LANDED_HEIGHT = 0.5
_EPS = 1e-9


# --- Safety limits -------------------------------------------------------------------------------
@dataclass(frozen=True)
class SafetyLimits:
    """Limits every sent target obeys (world frame W, metres, seconds, radians)."""

    center_xy: tuple[float, float] = (0.0, 0.0)  # the geofence's centre: the start point
    geofence_radius: float = 30.0
    min_altitude: float = 1.0
    max_altitude: float = 20.0
    min_subject_distance: float = 2.0
    max_speed: float = 1.5
    max_acceleration: float = 2.5
    max_yaw_rate: float = math.radians(90.0)

    @classmethod
    def FromSpec(cls, spec: config.MavlinkVehicle, center_xy) -> SafetyLimits:
        return cls(
            center_xy=(float(center_xy[0]), float(center_xy[1])),
            geofence_radius=spec.geofence_radius,
            min_altitude=max(1.0, spec.min_altitude),  # the project's 1 m floor, whatever the file says
            max_altitude=spec.max_altitude,
            min_subject_distance=spec.min_subject_distance,
            max_speed=spec.max_speed,
            max_acceleration=spec.max_acceleration,
            max_yaw_rate=math.radians(spec.max_yaw_rate_deg),
        )


@dataclass(frozen=True, eq=False)
class SafeTarget:
    """A target that passed the limits (W). ``carrot_velocity`` is the target's own motion."""

    position: np.ndarray
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    acceleration: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw: float = 0.0
    yaw_rate: float = 0.0
    carrot_velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    limited: tuple[str, ...] = ()  # which limits changed the request


def _clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v * (limit / n) if n > limit else v


def project_position(p, limits: SafetyLimits, subject=None, away_from=None) -> tuple[np.ndarray, list[str]]:
    """The nearest-ish safe position to ``p``: altitude band, then subject distance (horizontally,
    so the altitude stays as decided), then the geofence (which wins a conflict with the subject).

    ``away_from`` gives the direction to push in when ``p`` is straight above/below the subject.
    """
    p = np.array(p, float)
    why = []
    z = min(max(p[2], limits.min_altitude), limits.max_altitude)
    if z != p[2]:
        why.append("altitude")
        p[2] = z
    if subject is not None and np.all(np.isfinite(subject)) and limits.min_subject_distance > 0:
        s = np.asarray(subject, float)
        dz = p[2] - s[2]
        need = limits.min_subject_distance**2 - dz**2
        d_xy = p[:2] - s[:2]
        if need > 0 and d_xy @ d_xy < need:
            direction = d_xy
            if np.linalg.norm(direction) < 1e-6 and away_from is not None:
                direction = np.asarray(away_from, float)[:2] - s[:2]
            if np.linalg.norm(direction) < 1e-6:
                direction = np.array([1.0, 0.0])
            p[:2] = s[:2] + direction / np.linalg.norm(direction) * math.sqrt(need) * (1 + 1e-9)
            why.append("subject distance")
    c = np.asarray(limits.center_xy, float)
    r = p[:2] - c
    if np.linalg.norm(r) > limits.geofence_radius:
        p[:2] = c + r / np.linalg.norm(r) * limits.geofence_radius
        why.append("geofence")
    return p, why


def _remove_outward(v: np.ndarray, p: np.ndarray, limits: SafetyLimits, subject) -> np.ndarray:
    """Drops the components of a velocity/acceleration that push through an active limit."""
    v = np.array(v, float)
    if p[2] <= limits.min_altitude + 1e-6 and v[2] < 0:
        v[2] = 0.0
    if p[2] >= limits.max_altitude - 1e-6 and v[2] > 0:
        v[2] = 0.0
    r = p[:2] - np.asarray(limits.center_xy, float)
    rn = np.linalg.norm(r)
    if rn >= limits.geofence_radius - 1e-6 and rn > 0:
        out = v[:2] @ (r / rn)
        if out > 0:
            v[:2] -= out * r / rn
    if subject is not None and np.all(np.isfinite(subject)) and limits.min_subject_distance > 0:
        d = p - np.asarray(subject, float)
        dn = np.linalg.norm(d)
        if 0 < dn <= limits.min_subject_distance + 1e-6:
            inward = v @ (d / dn)
            if inward < 0:
                v -= inward * d / dn
    return v


def limit_setpoint(
    setpoint,
    previous: SafeTarget | None,
    current_position,
    current_yaw: float,
    limits: SafetyLimits,
    dt: float,
    subject=None,
) -> SafeTarget:
    """The target to send for a flat ``setpoint`` [p, v, a, j, yaw, yaw_rate] (W), one step of ``dt``.

    1. The requested position is projected into the safe set (``project_position``).
    2. The target moves toward it like a carrot: at most ``max_speed``, braking so that it can stop
       within ``max_acceleration`` (speed <= ~sqrt(2 a d)), changing its velocity by at most
       ``max_acceleration * dt`` per step, starting from the previous target (or the vehicle).
    3. The velocity and acceleration feedforward are the setpoint's while the carrot keeps up
       (else the carrot's own), norm-clipped, without components through an active limit.
    4. The yaw rate is clipped; a non-finite yaw keeps the previous one.

    A non-finite setpoint position holds the previous target (velocity zero).
    """
    sp = np.asarray(setpoint, float)
    why: list[str] = []
    if previous is not None:
        p0, u0, yaw0 = previous.position, previous.carrot_velocity, previous.yaw
    else:
        p0, _ = project_position(current_position, limits, subject)
        u0, yaw0 = np.zeros(3), float(current_yaw) if np.isfinite(current_yaw) else 0.0
    dt = max(float(dt), _EPS)
    if sp.shape != (SETPOINT_SIZE,) or not np.all(np.isfinite(sp[SETPOINT_POSITION])):
        why.append("non-finite setpoint: hold")
        goal, v_ff, a_ff = p0, np.zeros(3), np.zeros(3)
    else:
        goal, w = project_position(sp[SETPOINT_POSITION], limits, subject, away_from=p0)
        why += w
        v_ff = np.nan_to_num(sp[SETPOINT_VELOCITY])
        a_ff = np.nan_to_num(sp[SETPOINT_ACCELERATION])

    # The carrot: a speed- and acceleration-limited approach to the goal.
    d = goal - p0
    dist = float(np.linalg.norm(d))
    # The fastest speed from which steps slowing by a*dt each still stop within dist: the steps
    # cover v dt + (v - a dt) dt + ... <= v dt + v^2 / (2a) (the discrete form of sqrt(2 a d)).
    a_dt = limits.max_acceleration * dt
    braking = math.sqrt(a_dt * a_dt + 2 * limits.max_acceleration * dist) - a_dt
    speed = min(limits.max_speed, braking, dist / dt)
    u_des = d / dist * speed if dist > _EPS else np.zeros(3)
    u = _clip_norm(u0 + _clip_norm(u_des - u0, limits.max_acceleration * dt), limits.max_speed)
    p, w = project_position(p0 + u * dt, limits, subject, away_from=p0)
    keeping_up = float(np.linalg.norm(goal - p)) <= limits.max_speed * dt + 1e-6
    if not keeping_up:
        why.append("speed")
        v_ff, a_ff = u, (u - u0) / dt
    why += [x for x in w if x not in why]
    v = _remove_outward(_clip_norm(v_ff, limits.max_speed), p, limits, subject)
    a = _remove_outward(_clip_norm(a_ff, limits.max_acceleration), p, limits, subject)
    if (
        np.linalg.norm(v_ff) > limits.max_speed + 1e-9
        or np.linalg.norm(a_ff) > limits.max_acceleration + 1e-9
    ):
        why.append("velocity/acceleration feedforward")

    yaw = float(sp[SETPOINT_YAW]) if sp.shape == (SETPOINT_SIZE,) and np.isfinite(sp[SETPOINT_YAW]) else yaw0
    yaw_rate = float(sp[SETPOINT_YAW_RATE]) if sp.shape == (SETPOINT_SIZE,) else 0.0
    yaw_rate = 0.0 if not np.isfinite(yaw_rate) else yaw_rate
    if abs(yaw_rate) > limits.max_yaw_rate:
        why.append("yaw rate")
        yaw_rate = math.copysign(limits.max_yaw_rate, yaw_rate)
    return SafeTarget(
        p, v, a, float(frames.wrap_angle(yaw)), yaw_rate, (p - p0) / dt, tuple(dict.fromkeys(why))
    )


# --- Telemetry and supervision -----------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Telemetry:
    """The vehicle's state in W from the newest LOCAL_POSITION_NED + ATTITUDE_QUATERNION."""

    state: np.ndarray = field(default_factory=lambda: np.full(STATE_SIZE, np.nan))
    good: bool = False
    reason: str = "no telemetry yet"
    age: float = float("inf")
    gimbal_angles: np.ndarray | None = None  # as reported by the gimbal (fresh), else None


def telemetry_from_snapshot(snap: LinkSnapshot, stale_timeout: float) -> Telemetry:
    pos = snap.messages.get("LOCAL_POSITION_NED")
    att = snap.messages.get("ATTITUDE_QUATERNION")
    if pos is None or att is None:
        missing = [n for n, m in (("LOCAL_POSITION_NED", pos), ("ATTITUDE_QUATERNION", att)) if m is None]
        return Telemetry(reason="no " + " / ".join(missing) + " yet")
    p, a = pos.msg, att.msg
    state = frames.vehicle_state_from_ned(
        [p.x, p.y, p.z], [p.vx, p.vy, p.vz], [a.q1, a.q2, a.q3, a.q4], [a.rollspeed, a.pitchspeed, a.yawspeed]
    )
    ages = {"LOCAL_POSITION_NED": snap.time - pos.time, "ATTITUDE_QUATERNION": snap.time - att.time}
    age = max(ages.values())
    gimbal = None
    g = snap.messages.get("GIMBAL_DEVICE_ATTITUDE_STATUS")
    if g is not None and snap.time - g.time <= stale_timeout:
        angles = frames.gimbal_angles_from_device_quaternion(
            g.msg.q, int(g.msg.flags), frames.yaw_world_to_ned(state[5])
        )
        gimbal = angles if np.all(np.isfinite(angles)) else None
    if not np.all(np.isfinite(state)):
        return Telemetry(state, False, "non-finite telemetry", age, gimbal)
    if age > stale_timeout:
        oldest = max(ages, key=ages.get)
        return Telemetry(state, False, f"stale telemetry: {oldest} is {age:.2f} s old", age, gimbal)
    return Telemetry(state, True, "", age, gimbal)


@dataclass(frozen=True, eq=False)
class Supervision:
    """The engagement state machine's state (see ``supervise``)."""

    phase: str = "connecting"  # connecting, engaging, engaged, hold
    reason: str = "waiting for the vehicle's HEARTBEAT and telemetry"
    took_control: bool = False  # we switched the vehicle's mode at least once
    command_hold: bool = True  # in hold, ask for the autopilot's hold mode
    hold_mode_reached: bool = False  # it was reached: do not fight a pilot who leaves it later
    origin_xy: tuple[float, float] | None = None  # the geofence centre (first good position)
    engage_seen: int = 0  # RequestEngage() calls consumed
    engaging_since: float = math.nan  # wall clock
    engage_point: np.ndarray | None = None  # where engaging started (PX4 streams a hover there)
    takeoff_needed: bool = False
    target: SafeTarget | None = None  # what to send now
    mode_wanted: str | None = None
    arm_wanted: bool = False
    takeoff_altitude: float | None = None
    failsafe_reason: str = ""
    failsafe_count: int = 0
    last_update: float = math.nan  # wall clock


def supervise(
    sup: Supervision,
    snap: LinkSnapshot,
    tele: Telemetry,
    setpoint,
    subject,
    spec: config.MavlinkVehicle,
    engage_requests: int,
) -> Supervision:
    """One step of the engagement state machine (pure; wall time from ``snap.time``).

    * connecting -> engaging once connected with good telemetry (or -> hold, waiting for
      ``RequestEngage()``, when ``engage_on_start`` is false).
    * engaging: ask for GUIDED (ArduPilot) / OFFBOARD (PX4, after streaming hover setpoints for
      1 s, which PX4 requires), arming if disarmed (the link only arms when ``allow_arming``),
      and ArduPilot's takeoff when on the ground. -> engaged in that mode, armed, and at 90 % of
      the takeoff height if it took off.
    * engaged: stream ``limit_setpoint(setpoint)``.
    * any of those -> hold on link loss, stale or non-finite telemetry, a disarm or a mode change
      by someone else; hold -> engaging only on a new ``RequestEngage()``.
    """
    now = snap.time
    period = 1.0 / spec.stream_rate_hz
    dt = period if math.isnan(sup.last_update) else min(max(now - sup.last_update, 0.0), 2 * period)
    s = dataclasses.replace(sup, last_update=now, target=None, mode_wanted=None, arm_wanted=False)
    s = dataclasses.replace(s, takeoff_altitude=None)
    if s.origin_xy is None and tele.good:
        s = dataclasses.replace(s, origin_xy=(float(tele.state[0]), float(tele.state[1])))
    ap = snap.autopilot
    offboard = OFFBOARD_MODE.get(ap)
    hold_mode = spec.hold_mode or HOLD_MODE.get(ap)
    # A request made before the vehicle is there stays pending; later ones are consumed at once
    # (one made while the link is down does not re-engage when it comes back).
    engage_now = engage_requests > sup.engage_seen
    if sup.phase != "connecting":
        s = dataclasses.replace(s, engage_seen=engage_requests)

    failsafe, command_hold = "", True
    if sup.phase in ("engaging", "engaged"):
        if not snap.connected:
            failsafe = "link lost" + (
                f" ({snap.last_error})" if snap.last_error.startswith("link lost") else ""
            )
        elif not tele.good:
            failsafe = tele.reason
        elif offboard is None:
            failsafe = f"unsupported autopilot {ap!r}"
        elif sup.phase == "engaged" and not snap.armed:
            failsafe, command_hold = "vehicle disarmed", False
        elif sup.phase == "engaged" and snap.mode != offboard:
            failsafe, command_hold = f"mode changed to {snap.mode} by the pilot or autopilot", False
    if failsafe:
        s = dataclasses.replace(
            s,
            phase="hold",
            reason=failsafe + "; hold until RequestEngage()",
            failsafe_reason=failsafe,
            failsafe_count=sup.failsafe_count + 1,
            command_hold=command_hold,
            hold_mode_reached=False,
        )
    elif sup.phase == "connecting" and snap.connected and tele.good:
        if spec.engage_on_start:
            s = dataclasses.replace(s, phase="engaging")
        else:
            s = dataclasses.replace(s, phase="hold", reason="waiting for RequestEngage()", command_hold=False)
    elif sup.phase == "hold" and engage_now and snap.connected and tele.good and offboard is not None:
        s = dataclasses.replace(s, phase="engaging")
    elif sup.phase == "hold" and sup.took_control and not snap.connected:
        # Ask for the hold mode again once the link is back (the vehicle may have changed it).
        s = dataclasses.replace(s, reason="link lost; hold until RequestEngage()", hold_mode_reached=False)
    elif sup.phase == "hold" and sup.reason.startswith("link lost") and snap.connected:
        s = dataclasses.replace(s, reason="link back after a loss; holding until RequestEngage()")

    z = float(tele.state[2])
    if s.phase == "engaging" and sup.phase != "engaging":
        s = dataclasses.replace(
            s,
            engaging_since=now,
            engage_point=np.array(tele.state[0:3]),
            takeoff_needed=z < _LANDED_HEIGHT,
            took_control=True,
            command_hold=True,
        )
    limits = SafetyLimits.FromSpec(spec, s.origin_xy or (0.0, 0.0))
    current, yaw = tele.state[0:3], float(tele.state[5])

    if s.phase == "engaging":
        reasons = []
        streaming = ap == "px4"
        if streaming:
            hover = np.array(s.engage_point)
            if s.takeoff_needed:
                hover[2] = max(hover[2], spec.takeoff_altitude)
            sp = np.zeros(SETPOINT_SIZE)
            sp[SETPOINT_POSITION], sp[SETPOINT_YAW] = hover, yaw
            s = dataclasses.replace(
                s, target=limit_setpoint(sp, sup.target, current, yaw, limits, dt, subject)
            )
        if not streaming or now - s.engaging_since >= 1.0:
            s = dataclasses.replace(s, mode_wanted=offboard)
        if snap.mode != offboard:
            reasons.append(f"switching to {offboard} (now {snap.mode})")
        if not snap.armed:
            s = dataclasses.replace(s, arm_wanted=True)
            reasons.append(
                "arming: " + (snap.arming or "requested")
                if spec.allow_arming
                else "disarmed and allow_arming is false: arm it yourself"
            )
        if ap == "ardupilot" and s.takeoff_needed:
            s = dataclasses.replace(s, takeoff_altitude=spec.takeoff_altitude)
        high_enough = not s.takeoff_needed or z >= 0.9 * spec.takeoff_altitude
        if s.takeoff_needed and not high_enough:
            reasons.append(f"taking off to {spec.takeoff_altitude:g} m (at {z:.2f} m)")
        if snap.mode == offboard and snap.armed and high_enough:
            s = dataclasses.replace(s, phase="engaged", reason="")
        else:
            s = dataclasses.replace(s, reason="; ".join(reasons) or "engaging")
    if s.phase == "engaged":
        previous = sup.target if sup.phase in ("engaging", "engaged") else None
        target = limit_setpoint(setpoint, previous, current, yaw, limits, dt, subject)
        s = dataclasses.replace(s, target=target, mode_wanted=offboard)
    if s.phase == "hold" and s.took_control and s.command_hold and snap.connected:
        # Ask until the vehicle is in the hold mode, then leave the mode to the pilot.
        reached = s.hold_mode_reached or snap.mode == hold_mode
        s = dataclasses.replace(s, hold_mode_reached=reached, mode_wanted=None if reached else hold_mode)
    return s


@dataclass(frozen=True)
class LinkStatus:
    """The ``link_status`` output: what the link and the supervisor are doing."""

    connected: bool = False
    autopilot: str = ""
    mode: str = ""
    armed: bool = False
    phase: str = "connecting"
    reason: str = ""
    failsafe_reason: str = ""  # the last failsafe ("" if none yet)
    failsafe_count: int = 0
    last_error: str = ""
    gimbal_protocol: str = ""
    arming: str = ""
    telemetry_age: float = float("inf")
    link_lost_count: int = 0
    lost_at: float | None = None  # time.monotonic() when the link was last detected lost
    lost_detection_delay: float = 0.0
    statustext: str = ""  # the vehicle's newest STATUSTEXT
    limits_applied: tuple[str, ...] = ()
    counters: tuple[tuple[str, int], ...] = ()
    dry_run: bool = False


class MavlinkVehicle(LeafSystem):
    """A MAVLink vehicle with a gimbal, behind the vehicle block's ports (minus the camera image).

    .. pydrake_system::

        name: MavlinkVehicle
        input_ports:
        - setpoint
        - gimbal_command
        - subject_position_W (optional)
        output_ports:
        - vehicle_state
        - gimbal_angles
        - X_WC
        - link_status

    ``setpoint``: the flat setpoint [p(3), v(3), a(3), j(3), yaw, yaw_rate] (W, z up; jerk unused).
    ``gimbal_command`` / ``gimbal_angles``: [yaw, pitch] in W (rad); the angles are the gimbal's
    GIMBAL_DEVICE_ATTITUDE_STATUS while it reports, else the last command. ``subject_position_W``:
    when connected, targets keep ``min_subject_distance`` from it. ``vehicle_state``: 12-vector in
    QuadrotorPlant's layout from LOCAL_POSITION_NED + ATTITUDE_QUATERNION (NaN until the first
    telemetry; the last finite value after). ``X_WC``: ``gimbal.camera_pose``. ``link_status``:
    ``LinkStatus``.

    Side effects: constructing it opens the connection (``spec.url``) and starts the link's thread,
    which heartbeats and reads telemetry but commands nothing. Commands leave only from the periodic
    publish event, from what the periodic update latched. ``close()`` ends the link.
    """

    def __init__(self, spec: config.MavlinkVehicle, gimbal_spec, *, link: MavlinkLink | None = None):
        super().__init__()
        self._spec = spec
        self._gimbal_spec = gimbal_spec
        self._mount = np.array(gimbal_spec.mount_offset, float)
        self._pitch_range = np.radians([gimbal_spec.pitch_min_deg, gimbal_spec.pitch_max_deg])
        self._link = link if link is not None else MavlinkLink.FromSpec(spec)
        self._link.start()
        self._engage_lock = threading.Lock()
        self._engage_requests = 0
        period = 1.0 / spec.stream_rate_hz

        self._setpoint = self.DeclareVectorInputPort("setpoint", SETPOINT_SIZE)
        self._gimbal_command = self.DeclareVectorInputPort("gimbal_command", 2)
        self._subject = self.DeclareVectorInputPort("subject_position_W", 3)
        self._vehicle_state = self.DeclareDiscreteState(np.full(STATE_SIZE, np.nan))
        self._gimbal_angles = self.DeclareDiscreteState(np.zeros(2))
        self._status = self.DeclareAbstractState(AbstractValue.Make(LinkStatus()))
        self._supervision = self.DeclareAbstractState(AbstractValue.Make(Supervision()))
        self.DeclareInitializationUnrestrictedUpdateEvent(self._update)
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._update)
        self.DeclarePeriodicPublishEvent(period, _PUBLISH_DELAY, self._publish)
        self.DeclareStateOutputPort("vehicle_state", self._vehicle_state)
        self.DeclareStateOutputPort("gimbal_angles", self._gimbal_angles)
        self.DeclareAbstractOutputPort(
            "X_WC",
            lambda: AbstractValue.Make(RigidTransform()),
            self._calc_camera_pose,
            prerequisites_of_calc={self.xd_ticket()},
        )
        self.DeclareStateOutputPort("link_status", self._status)

    @property
    def link(self) -> MavlinkLink:
        return self._link

    def RequestEngage(self) -> None:
        """Leave hold and fly the setpoints again (thread-safe; latched by the next update)."""
        with self._engage_lock:
            self._engage_requests += 1

    def WaitForTelemetry(self, timeout: float = 10.0) -> bool:
        """Blocks (wall clock) until the link is connected with good telemetry; call before simulating."""
        stale = self._spec.stale_timeout
        return (
            self._link.wait_for(lambda s: s.connected and telemetry_from_snapshot(s, stale).good, timeout)
            is not None
        )

    def ReleaseToHold(self, timeout: float = 3.0) -> bool:
        """At the end of a run (or on Ctrl-C): if the vehicle is still in GUIDED/OFFBOARD, ask for the
        hold mode and wait (wall clock) until it is in it. Call it after the last AdvanceTo, before
        ``close()``; True if the vehicle is in hold (or was not ours)."""
        snap = self._link.snapshot()
        if not snap.connected or snap.mode != OFFBOARD_MODE.get(snap.autopilot):
            return True
        hold = self._spec.hold_mode or HOLD_MODE[snap.autopilot]
        self._link.set_intents(mode=hold)
        return self._link.wait_for(lambda s: s.mode == hold, timeout) is not None

    def close(self) -> None:
        self._link.close()

    def _vector_input(self, port, context, size):
        return np.asarray(port.Eval(context), float) if port.HasValue(context) else np.full(size, np.nan)

    def _update(self, context, state):
        spec = self._spec
        snap = self._link.snapshot()
        tele = telemetry_from_snapshot(snap, spec.stale_timeout)
        with self._engage_lock:
            engage_requests = self._engage_requests
        sup = context.get_abstract_state(self._supervision).get_value()
        setpoint = self._vector_input(self._setpoint, context, SETPOINT_SIZE)
        subject = self._vector_input(self._subject, context, 3)
        new = supervise(
            sup,
            snap,
            tele,
            setpoint,
            subject if np.all(np.isfinite(subject)) else None,
            spec,
            engage_requests,
        )
        state.get_mutable_abstract_state(self._supervision).set_value(new)

        if np.all(np.isfinite(tele.state)):
            state.get_mutable_discrete_state(self._vehicle_state).set_value(tele.state)
        angles = np.array(context.get_discrete_state(self._gimbal_angles).get_value())
        command = self._vector_input(self._gimbal_command, context, 2)
        if tele.gimbal_angles is not None:
            angles = tele.gimbal_angles
        elif np.all(np.isfinite(command)):
            angles = np.array([frames.wrap_angle(command[0]), np.clip(command[1], *self._pitch_range)])
        state.get_mutable_discrete_state(self._gimbal_angles).set_value(angles)

        newest_text = snap.statustexts[-1][2] if snap.statustexts else ""
        status = LinkStatus(
            connected=snap.connected,
            autopilot=snap.autopilot,
            mode=snap.mode,
            armed=snap.armed,
            phase=new.phase,
            reason=new.reason,
            failsafe_reason=new.failsafe_reason,
            failsafe_count=new.failsafe_count,
            last_error=snap.last_error,
            gimbal_protocol=snap.gimbal_protocol,
            arming=snap.arming,
            telemetry_age=tele.age,
            link_lost_count=snap.counters.get("link_lost", 0),
            lost_at=snap.lost_at,
            lost_detection_delay=snap.lost_detection_delay,
            statustext=newest_text,
            limits_applied=new.target.limited if new.target is not None else (),
            counters=tuple(sorted(snap.counters.items())),
            dry_run=self._link.dry_run,
        )
        state.get_mutable_abstract_state(self._status).set_value(status)

    def _publish(self, context):
        sup = context.get_abstract_state(self._supervision).get_value()
        link = self._link
        link.set_intents(mode=sup.mode_wanted, arm=sup.arm_wanted, takeoff_altitude=sup.takeoff_altitude)
        t = sup.target
        if t is not None:
            link.send_position_target(
                t.position, t.velocity, t.acceleration, t.yaw, t.yaw_rate, TYPE_MASK_FULL
            )
        command = self._vector_input(self._gimbal_command, context, 2)
        if np.all(np.isfinite(command)):
            link.set_gimbal_target(float(command[0]), float(np.clip(command[1], *self._pitch_range)))

    def _calc_camera_pose(self, context, output):
        x = context.get_discrete_state(self._vehicle_state).get_value()
        angles = context.get_discrete_state(self._gimbal_angles).get_value()
        if np.all(np.isfinite(x)):
            output.set_value(camera_pose(x, angles, self._mount))
        else:
            output.set_value(RigidTransform(camera_rotation(angles[0], angles[1]), np.full(3, np.nan)))


# --- Dry run ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class DryRunReport:
    """What ``DryRun`` saw and what the block would have sent."""

    connected: bool
    autopilot: str
    mode: str
    armed: bool
    telemetry: str  # "ok" or why not
    vehicle_state: np.ndarray
    gimbal_angles: np.ndarray | None
    would_send: tuple[dict, ...]
    limits_applied: tuple[str, ...]
    statustexts: tuple[str, ...]

    def summary(self) -> str:
        x = self.vehicle_state
        lines = [
            f"link: {'connected' if self.connected else 'NOT connected'} to {self.autopilot or '?'} "
            f"in {self.mode or '?'}, {'armed' if self.armed else 'disarmed'}",
            f"telemetry: {self.telemetry}; position W {np.round(x[0:3], 2)} m, "
            f"yaw {math.degrees(x[5]):.1f} deg",
        ]
        lines += [f"STATUSTEXT: {t}" for t in self.statustexts[-5:]]
        lines.append("would send (nothing was):")
        for m in self.would_send:
            lines.append("  " + ", ".join(f"{k}={v}" for k, v in m.items()))
        if self.limits_applied:
            lines.append("safety limits applied: " + ", ".join(self.limits_applied))
        return "\n".join(lines)


def DryRun(
    spec: config.MavlinkVehicle,
    gimbal_spec,
    *,
    setpoint=None,
    gimbal_command=None,
    subject_position_W=None,
    timeout: float = 5.0,
    link: MavlinkLink | None = None,
) -> DryRunReport:
    """Connects, reads telemetry and reports what engaging would send, without sending it.

    Only HEARTBEAT and MAV_CMD_SET_MESSAGE_INTERVAL go out (telemetry needs them). The reported
    messages are the ones the block builds: the engaging intents (mode, arm, takeoff) and one
    SET_POSITION_TARGET_LOCAL_NED for ``setpoint`` (default: hover where the vehicle is), after the
    safety limits, plus the gimbal command for ``gimbal_command``.
    """
    spec = dataclasses.replace(spec, dry_run=True, engage_on_start=True)
    own = link is None
    link = MavlinkLink.FromSpec(spec) if own else link
    link.dry_run = True
    link.start()
    try:
        link.wait_for(lambda s: s.connected and telemetry_from_snapshot(s, spec.stale_timeout).good, timeout)
        snap = link.snapshot()
        tele = telemetry_from_snapshot(snap, spec.stale_timeout)
        limited: tuple[str, ...] = ()
        if snap.connected and tele.good:
            sup = supervise(Supervision(), snap, tele, np.full(SETPOINT_SIZE, np.nan), None, spec, 0)
            sup = supervise(sup, snap, tele, np.full(SETPOINT_SIZE, np.nan), None, spec, 0)
            link.set_intents(
                mode=OFFBOARD_MODE.get(snap.autopilot),
                arm=sup.arm_wanted,
                takeoff_altitude=sup.takeoff_altitude,
            )
            if setpoint is None:
                setpoint = np.zeros(SETPOINT_SIZE)
                setpoint[SETPOINT_POSITION], setpoint[SETPOINT_YAW] = tele.state[0:3], tele.state[5]
            limits = SafetyLimits.FromSpec(spec, tele.state[0:2])
            t = limit_setpoint(
                setpoint,
                None,
                tele.state[0:3],
                tele.state[5],
                limits,
                1.0 / spec.stream_rate_hz,
                subject_position_W,
            )
            limited = t.limited
            msg = link.position_target_message(t.position, t.velocity, t.acceleration, t.yaw, t.yaw_rate)
            link.send_control(msg)  # dry run: recorded, not sent
            if gimbal_command is not None:
                link.set_gimbal_target(*gimbal_command)
            # Let the thread record the intents' commands.
            time.sleep(0.2)
        return DryRunReport(
            connected=snap.connected,
            autopilot=snap.autopilot,
            mode=snap.mode,
            armed=snap.armed,
            telemetry="ok" if tele.good else tele.reason,
            vehicle_state=tele.state,
            gimbal_angles=tele.gimbal_angles,
            would_send=tuple(link.would_send),
            limits_applied=limited,
            statustexts=tuple(t for _, _, t in snap.statustexts),
        )
    finally:
        if own:
            link.close()
