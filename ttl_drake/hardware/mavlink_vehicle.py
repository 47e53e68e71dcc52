"""``MavlinkVehicle``: a real drone (ArduPilot or PX4 over MAVLink) behind the vehicle block's ports.

Three pieces, each testable alone:

* ``limit_setpoint`` (pure, ``ttl_drake/safety/limits.py``): every target passes the safety
  limits before it is sent. The target is
  a "carrot" — one smooth motion whose position, velocity and acceleration belong together — that
  follows the plan within ``max_speed``, ``max_acceleration`` and ``max_yaw_rate``, starting from
  the vehicle's measured state (never a jump, also at engagement), toward a goal projected into the
  safe set: an altitude band (never below 1 m; slower descents near the floor; only climbing when
  the vehicle is measured below it), a geofence cylinder about the start point, a minimum distance
  to the subject (pushed out at the speed limit, never faster, when the subject comes closer).
* ``supervise`` (pure): the engagement state machine, ``connecting -> engaging -> engaged`` and
  ``hold``. A takeover reported by the link (a mode change we did not ask for, a disarm, a reboot:
  the pilot's or the autopilot's decision), link loss, stale (> ``stale_timeout``) or non-finite
  telemetry, or a failed arming put it in ``hold``: it stops the targets and, after a link or
  telemetry failsafe, asks for the autopilot's hold mode (ArduPilot BRAKE, PX4 AUTO.LOITER) while
  the vehicle is still in our mode; a vehicle in any other mode is left alone. It stays in hold,
  also after the link comes back, until ``RequestEngage()``. Its ``engagement`` output tells the
  pipeline when the vehicle is ours to fly (the planner and the scripts start from then).
* ``MavlinkVehicle`` (LeafSystem): latches the link's newest telemetry into its Context in a
  periodic unrestricted update (>= 20 Hz), runs ``supervise``, and in a periodic publish event just
  after it (its only side effect) hands the result to the link: the intents (mode, arm, takeoff,
  with the engagement they belong to), the target to stream and the gimbal target.

Why this split: network I/O that waits (COMMAND_ACK retries, arming backoff, heartbeats, the
link-loss timer, draining the socket, the target stream itself) lives in ``MavlinkLink``'s thread,
so neither a slow stage stalls it nor it the simulation; the pilot-authority rule runs there too,
on the HEARTBEAT that shows the pilot's act. Values from that thread enter the diagram only through
the periodic latch (Drake values from outside the Context must be latched in a periodic event), so
every output is a function of the Context. Handing values to the link is a copy under a lock.

Run the diagram with ``Simulator.set_target_realtime_rate(1)``. The carrot's step uses the wall
time between updates (capped at two periods), so it never outruns ``max_speed`` in real time even if
the simulator runs faster or slower."""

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
    SETPOINT_POSITION,
    SETPOINT_SIZE,
    SETPOINT_YAW,
    advance_setpoint,
)
from ttl_drake.hardware import config, frames
from ttl_drake.hardware.mavlink_link import LINK_TARGET_HOLD_TIME, LinkSnapshot, MavlinkLink
from ttl_drake.hardware.mavlink_protocol import (
    HOLD_MODE,
    LAND_MODE,
    LANDED_STATE_NAMES,
    OFFBOARD_MODE,
    autopilot_limit_params,
    command_name,
    mavlink,
    message_fields,
    set_mode_params,
)
from ttl_drake.safety.limits import SafeTarget, SafetyLimits, limit_setpoint
from ttl_drake.world.gimbal import camera_pose, camera_rotation

STATE_SIZE = 12
# The publish event runs this long after the update event, so it sends what that update computed.
_PUBLISH_DELAY = 1e-4
# Below this height above the local origin the vehicle is on the ground [m].
_LANDED_HEIGHT = 0.5
_EPS = 1e-9
# How late a plan's sample may come and still be taken on to real time along the plan (as long
# as the link itself extrapolates a target); later, the loop brakes to a hold for it.
CATCH_UP_TIME = LINK_TARGET_HOLD_TIME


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
    engagement: int = 0  # engagements so far (the link's control belongs to the current one)
    took_control: bool = False  # we engaged at least once
    command_hold: bool = True  # in hold, ask for the autopilot's hold mode
    hold_mode_reached: bool = False  # it was reached (or the vehicle is not ours): leave the mode
    origin_xy: tuple[float, float] | None = None  # the geofence centre (first good position)
    engage_seen: int = 0  # RequestEngage() calls consumed
    hold_seen: int = 0  # RequestHold() calls consumed
    land_seen: int = 0  # RequestLand() calls consumed
    landing: bool = False  # the hold is the operator's landing: ask for LAND_MODE, not HOLD_MODE
    land_asked: bool = False  # we asked for the landing mode in this engagement (so it is ours)
    left_hold: bool = False  # the vehicle left the mode we held it in (someone else's doing)
    engaging_since: float = math.nan  # wall clock
    engage_point: np.ndarray | None = None  # where engaging started (PX4 streams a hover there)
    takeoff_needed: bool = False
    target: SafeTarget | None = None  # what to send now
    control: bool = False  # the link may command the vehicle (mode, arming, takeoff, targets)
    mode_wanted: str | None = None
    arm_wanted: bool = False
    takeoff_altitude: float | None = None
    failsafe_reason: str = ""
    failsafe_count: int = 0
    takeover: str = ""  # the pilot's (or autopilot's) act that ended our control, if any
    arming_failed: str = ""
    last_update: float = math.nan  # wall clock
    last_diagram_time: float = math.nan  # the diagram's clock at that update
    loop_lag: float = 0.0  # how far the diagram's clock (the plan's sample) is behind real time [s]
    behind: bool = False  # braking to hold because the loop fell behind
    behind_updates: int = 0  # updates that held for it
    caught_up_updates: int = 0  # late updates whose target was taken on along the plan to real time
    max_loop_lag: float = 0.0
    stalls: int = 0  # updates more than LINK_TARGET_HOLD_TIME after the last: the targets restarted
    last_note: str = ""  # why the last target was not the plan's (behind, stalled), "" when it was
    params_wanted: dict | None = None  # the autopilot's limits to set while engaging and engaged


def on_ground(snap: LinkSnapshot, z: float) -> bool:
    """The autopilot's landed state decides (EXTENDED_SYS_STATE); a disarmed multicopter is on the
    ground whatever its altitude reads; the altitude decides only when neither is known."""
    if snap.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND or not snap.armed:
        return True
    if snap.landed_state in (mavlink.MAV_LANDED_STATE_IN_AIR, mavlink.MAV_LANDED_STATE_LANDING):
        return False
    return z < _LANDED_HEIGHT


# After a stall, the targets go on from the link's last one when the vehicle is within this of it
# (it was following them), else from the vehicle's measured state [m].
RESTART_NEAR = 1.0


def _restart_target(snap: LinkSnapshot, measured, last: SafeTarget | None, period: float):
    """Where the targets go on after a stall: (previous target, step, what the note says)."""
    sent = snap.last_sent
    if (
        sent is not None
        and np.all(np.isfinite(measured))
        and np.linalg.norm(sent[1] - measured) <= RESTART_NEAR
    ):
        t_sent, p, v, a = sent
        yaw = last.yaw if last is not None else 0.0
        step = min(max(snap.time - t_sent, 0.0), period)
        return SafeTarget(np.array(p), np.array(v), np.array(a), yaw), step, "from the link's last target"
    return None, period, "from the measured state"


def supervise(
    sup: Supervision,
    snap: LinkSnapshot,
    tele: Telemetry,
    setpoint,
    subject,
    spec: config.MavlinkVehicle,
    engage_requests: int,
    hold_requests: int = 0,
    land_requests: int = 0,
    diagram_time: float = math.nan,
) -> Supervision:
    """One step of the engagement state machine (pure; wall time from ``snap.time``, the diagram's
    time from ``diagram_time``: when not given, it is taken to move one target period per update).

    * connecting -> engaging once connected with good telemetry (or -> hold, waiting for
      ``RequestEngage()``, when ``engage_on_start`` is false).
    * engaging: ask for GUIDED (ArduPilot) / OFFBOARD (PX4, after streaming hover setpoints for
      1 s, which PX4 requires), arming if disarmed (the link only arms when ``allow_arming``),
      and a takeoff when the autopilot says it is on the ground. -> engaged in that mode, armed,
      and at 90 % of the takeoff height if it took off.
    * engaged: stream ``limit_setpoint(setpoint)``.
    * any of those -> hold on a takeover reported by the link (a mode change we did not ask for, a
      disarm, a reboot: the pilot's or the autopilot's decision, never overridden), link loss, stale
      or non-finite telemetry, or a failed arming; hold -> engaging only on a new ``RequestEngage()``.
    * hold: after a link or telemetry failsafe, ask for the hold mode while the vehicle is still in
      our mode (GUIDED/OFFBOARD); a vehicle in any other mode (the pilot's, or the autopilot's own
      failsafe such as RTL) is left alone and reported.
    * The operator (``RequestHold()``, the UI's Stop): connecting, engaging or engaged -> hold, the
      hold mode asked for as after a failsafe (not counted as one) if we had engaged.
      ``RequestLand()`` (only with ``allow_arming``): -> hold asking for the landing mode (LAND /
      AUTO.LAND), from our flying or hold mode only (the pilot's mode is never commanded).
    Requests are counters: each call is acted upon once, the newest first (land over hold over
    engage when they arrive together: the most cautious wins).
    """
    now = snap.time
    period = 1.0 / spec.stream_rate_hz
    # The carrot steps by the wall time since the last update, the time the link went on
    # extrapolating the last target; after longer (a stalled loop) the link has told the vehicle
    # to stop, and the carrot restarts from the vehicle's measured state, never from an old one.
    since = period if math.isnan(sup.last_update) else max(now - sup.last_update, 0.0)
    stalled = since > LINK_TARGET_HOLD_TIME
    dt = period if stalled else since
    # The target the vehicle has: ours, which the link extrapolated for `since`; after a stall the
    # link's own last one (its stop point, or a late extrapolation), from which the targets go on
    # (restarting at the measured state instead jumped 0.23 m back behind a PX4 climbing 1.1 m/s).
    previous_target, restart = sup.target, ""
    if stalled:
        previous_target, dt, restart = _restart_target(snap, tele.state[0:3], sup.target, period)
    # How far the diagram's clock, and so the plan's sample, is behind real time: what the wall
    # clock moved beyond the diagram's, summed (ttl-drake fly moves the diagram's clock to real
    # time between steps, which brings it back to zero; a simulator that cannot keep up lets it
    # grow). More than a target period behind, the plan's sample is in the past: up to
    # CATCH_UP_TIME it is taken on to real time along its own derivatives (a min-snap plan's Taylor
    # step: at the 8 m/s^3 jerk limit, 8 x 0.3^3 / 6 = 36 mm off at most); further behind it is
    # stale: brake to a hold for it. Measured on 2 cores with BlazePose and the renderer in the
    # loop: each perception frame puts the update 0.15-0.3 s behind; braking for each cut a 1.2 m
    # manoeuvre to 0.2 m and braked 527 of 900 updates of an ArduCopter SITL flight.
    known = math.isfinite(diagram_time) and math.isfinite(sup.last_diagram_time)
    diagram_since = diagram_time - sup.last_diagram_time if known else period
    lag = 0.0 if math.isnan(sup.last_update) else max(sup.loop_lag + since - diagram_since, 0.0)
    late = period < lag and not stalled
    behind = late and lag > CATCH_UP_TIME
    catch_up = late and not behind
    s = dataclasses.replace(
        sup,
        last_update=now,
        last_diagram_time=diagram_time,
        target=None,
        mode_wanted=None,
        arm_wanted=False,
        takeoff_altitude=None,
        loop_lag=lag,
        max_loop_lag=max(sup.max_loop_lag, lag),
        behind=False,
        last_note="",
    )
    if s.origin_xy is None and tele.good:
        s = dataclasses.replace(s, origin_xy=(float(tele.state[0]), float(tele.state[1])))
    ap = snap.autopilot
    offboard = OFFBOARD_MODE.get(ap)
    hold_mode = spec.hold_mode or HOLD_MODE.get(ap)
    # A request made before the vehicle is there stays pending; later ones are consumed at once
    # (one made while the link is down does not re-engage when it comes back).
    engage_now = engage_requests > sup.engage_seen
    hold_now = hold_requests > sup.hold_seen
    land_now = land_requests > sup.land_seen
    if sup.phase != "connecting" or hold_now or land_now:
        s = dataclasses.replace(s, engage_seen=engage_requests)
    if hold_now or land_now:
        engage_now = False  # the most cautious request wins: an Engage with a Stop is dropped
    s = dataclasses.replace(s, hold_seen=hold_requests, land_seen=land_requests)
    ours = snap.engagement == sup.engagement and sup.engagement > 0

    failsafe, command_hold = "", True
    if sup.phase in ("engaging", "engaged"):
        if ours and snap.takeover:
            failsafe, command_hold = f"pilot took over: {snap.takeover}", False
        elif not snap.connected:
            failsafe = "link lost" + (
                f" ({snap.last_error})" if snap.last_error.startswith("link lost") else ""
            )
        elif not tele.good:
            failsafe = tele.reason
        elif offboard is None:
            failsafe = f"unsupported autopilot {ap!r}"
        elif sup.phase == "engaged" and not snap.armed:
            failsafe, command_hold = "pilot took over: the vehicle was disarmed", False
        elif sup.phase == "engaged" and snap.mode != offboard and not (hold_now and snap.mode == hold_mode):
            # (The operator's Stop reaches the link at once: its hold mode may show before this
            # update sees the request. That is the Stop, not the pilot.)
            failsafe, command_hold = f"pilot took over: mode changed to {snap.mode}", False
        elif ours and snap.arming_failed:
            failsafe, command_hold = f"arming failed: {snap.arming}", False
    if failsafe:
        s = dataclasses.replace(
            s,
            phase="hold",
            reason=failsafe + "; hold until RequestEngage()",
            failsafe_reason=failsafe,
            failsafe_count=sup.failsafe_count + 1,
            command_hold=command_hold,
            hold_mode_reached=False,
            takeover=failsafe if failsafe.startswith("pilot took over") else sup.takeover,
            arming_failed=failsafe if failsafe.startswith("arming failed") else sup.arming_failed,
        )
    elif (
        land_now
        and spec.allow_arming
        and sup.took_control
        and snap.connected
        and not (ours and snap.takeover)
        and (
            (sup.phase in ("engaging", "engaged") and snap.mode == offboard)
            # Held by us and never moved out of that mode since (another station's GUIDED or the
            # pilot's choice of the same mode after it is not ours to land).
            or (sup.phase == "hold" and sup.command_hold and not sup.left_hold and snap.mode == hold_mode)
        )
    ):
        s = dataclasses.replace(
            s,
            phase="hold",
            reason=f"operator: land ({LAND_MODE.get(ap)}); hold until RequestEngage()",
            command_hold=True,
            hold_mode_reached=False,
            landing=True,
            land_asked=True,
        )
    elif hold_now and (sup.phase in ("connecting", "engaging", "engaged") or sup.landing):
        # Before we ever engaged there is nothing to ask of the vehicle: just never engage on
        # our own (engage_on_start) until the operator says so.
        s = dataclasses.replace(
            s,
            phase="hold",
            reason="operator: stop (hold); hold until RequestEngage()",
            command_hold=True,
            hold_mode_reached=False,
            landing=False,
        )
    elif sup.phase == "connecting" and snap.connected and tele.good:
        if spec.engage_on_start:
            s = dataclasses.replace(s, phase="engaging")
        else:
            s = dataclasses.replace(s, phase="hold", reason="waiting for RequestEngage()", command_hold=False)
    elif sup.phase == "hold" and engage_now and snap.connected and tele.good and offboard is not None:
        s = dataclasses.replace(s, phase="engaging")
    elif (
        sup.phase == "hold"
        and sup.took_control
        and not snap.connected
        and not sup.reason.startswith("link lost")
    ):
        # A hold for stale telemetry becomes a link loss, and so does a new loss after the link came
        # back ("link back ..."); what to do is decided once it is back.
        s = dataclasses.replace(s, reason="link lost; hold until RequestEngage()", hold_mode_reached=False)
    elif sup.phase == "hold" and sup.reason.startswith("link lost") and snap.connected:
        s = dataclasses.replace(s, reason="link back after a loss; holding until RequestEngage()")

    z = float(tele.state[2])
    if s.phase == "engaging" and sup.phase != "engaging":
        s = dataclasses.replace(
            s,
            engagement=sup.engagement + 1,
            engaging_since=now,
            engage_point=np.array(tele.state[0:3]),
            takeoff_needed=on_ground(snap, z),
            took_control=True,
            command_hold=True,
            landing=False,
            land_asked=False,
            left_hold=False,
        )
    limits = SafetyLimits.FromSpec(spec, s.origin_xy or (0.0, 0.0))
    current, yaw, velocity = tele.state[0:3], float(tele.state[5]), tele.state[6:9]

    def px4_hover(state: Supervision) -> SafeTarget:
        """The hover at the engage point (or the takeoff height) PX4 needs streamed before OFFBOARD."""
        hover = np.array(state.engage_point)
        if state.takeoff_needed:
            hover[2] = max(hover[2], spec.takeoff_altitude)
        sp = np.zeros(SETPOINT_SIZE)
        sp[SETPOINT_POSITION], sp[SETPOINT_YAW] = hover, yaw
        return limit_setpoint(sp, previous_target, current, yaw, limits, dt, subject, velocity)

    wanted: dict[str, float] = {}
    if s.phase == "engaging":
        # First the autopilot's own limits, set to ours and confirmed; refused if they cannot be.
        wanted = autopilot_limit_params(ap, spec) if spec.set_autopilot_limits else {}
        s = dataclasses.replace(s, control=True, params_wanted=wanted or None)
        failed = "; ".join(
            f"{k} {snap.params[k]}" for k in wanted if snap.params.get(k, "").startswith("failed")
        )
        if failed:
            # Flying with the autopilot's limits other than ours is flying what we did not promise.
            s = dataclasses.replace(
                s,
                phase="hold",
                control=False,
                command_hold=False,
                params_wanted=None,
                reason=f"engagement refused: the autopilot's limits were not set ({failed}); "
                "hold until RequestEngage()",
                failsafe_reason=f"engagement refused: {failed}",
                failsafe_count=s.failsafe_count + 1,
            )
    limits_set = all(snap.params.get(k) == "confirmed" for k in wanted)
    if s.phase == "engaging" and not limits_set:
        pending = ", ".join(f"{k} = {v:g}" for k, v in wanted.items() if snap.params.get(k) != "confirmed")
        s = dataclasses.replace(s, reason=f"setting the autopilot's limits: {pending}")
        if ap == "px4":
            # The 1 s of streaming PX4 needs before OFFBOARD counts from when the limits are set.
            s = dataclasses.replace(s, target=px4_hover(s), engaging_since=now)
    elif s.phase == "engaging":
        reasons = []
        streaming = ap == "px4"
        if streaming:
            s = dataclasses.replace(s, target=px4_hover(s))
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
        high_enough = not s.takeoff_needed or (
            z >= 0.9 * spec.takeoff_altitude and snap.landed_state != mavlink.MAV_LANDED_STATE_ON_GROUND
        )
        if s.takeoff_needed and not high_enough:
            reasons.append(f"taking off to {spec.takeoff_altitude:g} m (at {z:.2f} m)")
        if snap.mode == offboard and snap.armed and high_enough:
            s = dataclasses.replace(s, phase="engaged", reason="")
        else:
            s = dataclasses.replace(s, reason="; ".join(reasons) or "engaging")
    if s.phase == "engaged":
        previous = previous_target if sup.phase in ("engaging", "engaged") else None
        note = ""
        if stalled and sup.phase == "engaged":
            note = f"loop stalled for {since:.2f} s: targets restart {restart}"
            s = dataclasses.replace(s, stalls=sup.stalls + 1)
        if behind:
            # A NaN position brakes the carrot to rest where it is (limit_setpoint's hold).
            setpoint = np.full(SETPOINT_SIZE, np.nan)
            note = f"loop {lag:.2f} s behind real time: braking to hold (no stale plan)"
            s = dataclasses.replace(s, behind=True, behind_updates=sup.behind_updates + 1)
        elif catch_up:
            setpoint = advance_setpoint(setpoint, lag)
            note = f"loop {lag:.2f} s late: the plan's target taken on to real time"
            s = dataclasses.replace(s, caught_up_updates=sup.caught_up_updates + 1)
        target = limit_setpoint(setpoint, previous, current, yaw, limits, dt, subject, velocity)
        s = dataclasses.replace(s, target=target, mode_wanted=offboard, control=True, last_note=note)
    if s.phase == "hold":
        s = dataclasses.replace(s, control=False)
        wanted = LAND_MODE.get(ap) if s.landing else hold_mode
        # Our modes: the flying one, and the hold and landing modes once we asked for a landing.
        ask_from = (offboard, hold_mode, LAND_MODE.get(ap)) if s.land_asked else (offboard,)
        if s.hold_mode_reached and s.command_hold and snap.connected and snap.mode != wanted:
            s = dataclasses.replace(s, left_hold=True)
        if s.took_control and s.command_hold and snap.connected and not s.hold_mode_reached:
            if snap.mode in ask_from and snap.mode != wanted and not (ours and snap.takeover):
                s = dataclasses.replace(s, mode_wanted=wanted, control=True)
            elif snap.mode == wanted:
                s = dataclasses.replace(s, hold_mode_reached=True)
            else:
                # Not ours any more (the pilot, or the autopilot's own failsafe): never override it.
                s = dataclasses.replace(
                    s,
                    hold_mode_reached=True,
                    reason=f"{s.reason}; the vehicle is in {snap.mode} (not ours): left to it",
                )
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
    takeover: str = ""  # the pilot's (or autopilot's) act that ended our control ("" if none)
    arming_failed: str = ""
    landed_state: int = 0  # EXTENDED_SYS_STATE.landed_state (0: not reported)
    gimbal_note: str = ""
    engagement: int = 0
    in_control: bool = False
    landing: bool = False  # the operator asked to land (the hold asks for the landing mode)
    # For the operator (nothing decides on them): SYS_STATUS and GPS_RAW_INT, NaN / -1 if unknown.
    battery_voltage: float = float("nan")  # [V]
    battery_remaining: float = float("nan")  # [%]
    gps_fix: int = -1  # GPS_FIX_TYPE (3: 3D fix)
    gps_satellites: int = -1
    # The one clock of a flight's record: the wall clock (time.monotonic) of this update, and how
    # far the diagram's clock was behind it; why the target was not the plan's (a stall, a lag).
    wall_time: float = float("nan")
    loop_lag: float = 0.0
    loop_note: str = ""
    behind_updates: int = 0
    caught_up_updates: int = 0
    stalls: int = 0
    max_loop_lag: float = 0.0


def battery_and_gps(snap: LinkSnapshot) -> dict:
    """The operator's battery and GPS fields of LinkStatus from the newest SYS_STATUS / GPS_RAW_INT
    (MAVLink's "unknown" values, UINT16_MAX mV, -1 %, 255 satellites, become NaN / -1)."""
    out = {}
    sys_status = snap.messages.get("SYS_STATUS")
    if sys_status is not None:
        mv, pct = int(sys_status.msg.voltage_battery), int(sys_status.msg.battery_remaining)
        out["battery_voltage"] = mv / 1000.0 if mv != 0xFFFF else float("nan")
        out["battery_remaining"] = float(pct) if pct >= 0 else float("nan")
    gps = snap.messages.get("GPS_RAW_INT")
    if gps is not None:
        out["gps_fix"] = int(gps.msg.fix_type)
        n = int(gps.msg.satellites_visible)
        out["gps_satellites"] = n if n != 255 else -1
    return out


# The ``engagement`` output: [engaged (1/0), engaged_since (the diagram time it last became engaged;
# NaN while not engaged)]. The pipeline's clocks (scripted commands, initialization manoeuvre) and
# the planner's seed start from it; the simulated vehicle is engaged from t = 0.
ENGAGEMENT_SIZE = 2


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
        - engagement

    ``setpoint``: the flat setpoint [p(3), v(3), a(3), j(3), yaw, yaw_rate] (W, z up; jerk unused).
    ``gimbal_command`` / ``gimbal_angles``: [yaw, pitch] in W (rad); the angles are the gimbal's
    GIMBAL_DEVICE_ATTITUDE_STATUS while it reports, else the last command. ``subject_position_W``:
    when connected, targets keep ``min_subject_distance`` from it. ``vehicle_state``: 12-vector in
    QuadrotorPlant's layout from LOCAL_POSITION_NED + ATTITUDE_QUATERNION (NaN until the first
    telemetry; the last finite value after). ``X_WC``: ``gimbal.camera_pose``. ``link_status``:
    ``LinkStatus``. ``engagement``: see ``ENGAGEMENT_SIZE``.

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
        # The autopilot's limits as they stood at the end (ReleaseToHold), and their restoring.
        self.params_set: dict[str, str] = {}
        self.params_restored: dict[str, str] = {}
        self._engage_requests = self._hold_requests = self._land_requests = 0
        period = 1.0 / spec.stream_rate_hz

        self._setpoint = self.DeclareVectorInputPort("setpoint", SETPOINT_SIZE)
        self._gimbal_command = self.DeclareVectorInputPort("gimbal_command", 2)
        self._subject = self.DeclareVectorInputPort("subject_position_W", 3)
        self._vehicle_state = self.DeclareDiscreteState(np.full(STATE_SIZE, np.nan))
        self._gimbal_angles = self.DeclareDiscreteState(np.zeros(2))
        self._engagement = self.DeclareDiscreteState(np.array([0.0, np.nan]))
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
        self.DeclareStateOutputPort("engagement", self._engagement)

    @property
    def link(self) -> MavlinkLink:
        return self._link

    def RequestEngage(self) -> None:
        """Leave hold and fly the setpoints again (thread-safe; latched by the next update)."""
        with self._engage_lock:
            self._engage_requests += 1

    def RequestHold(self) -> None:
        """The operator's Stop, from any thread: the link stops the targets and asks for the hold
        mode at once (``MavlinkLink.operator_hold``: a busy diagram does not delay it), and the
        supervisor goes to hold at its next update (thread-safe)."""
        with self._engage_lock:
            self._hold_requests += 1
        self._link.operator_hold(self._spec.hold_mode or None)

    def RequestLand(self) -> bool:
        """The operator's Land (thread-safe): the autopilot's landing mode, asked for only with
        ``allow_arming`` and only from our flying or hold mode. False if not allowed at all."""
        if not self._spec.allow_arming:
            return False
        with self._engage_lock:
            self._land_requests += 1
        return True

    @property
    def allow_arming(self) -> bool:
        return bool(self._spec.allow_arming)

    def WaitForTelemetry(self, timeout: float = 10.0) -> bool:
        """Blocks (wall clock) until the link is connected with good telemetry; call before simulating."""
        stale = self._spec.stale_timeout
        return (
            self._link.wait_for(lambda s: s.connected and telemetry_from_snapshot(s, stale).good, timeout)
            is not None
        )

    def ReleaseToHold(self, timeout: float = 3.0) -> bool:
        """At the end of a run (or on Ctrl-C): if we still control the vehicle and it is in
        GUIDED/OFFBOARD, ask for the hold mode and wait (wall clock) until it is in it; then release
        it. A vehicle the pilot or the autopilot took over is left alone. Call it after the last
        AdvanceTo, before ``close()``; True if the vehicle is in hold or not ours."""
        link = self._link
        snap = link.snapshot()
        try:
            if not snap.connected or not snap.in_control or snap.mode != OFFBOARD_MODE.get(snap.autopilot):
                return True
            hold = self._spec.hold_mode or HOLD_MODE[snap.autopilot]
            link.clear_position_target()
            link.set_intents(mode=hold, engagement=snap.engagement)
            return link.wait_for(lambda s: s.mode == hold or bool(s.takeover), timeout) is not None
        finally:
            # The autopilot's own limits back to what they were before us (whoever flies it now).
            end = link.snapshot()
            self.params_set = dict(end.params)
            if end.connected:
                self.params_restored = link.restore_params()
            link.release()

    def close(self) -> None:
        self._link.close()

    def _vector_input(self, port, context, size):
        return np.asarray(port.Eval(context), float) if port.HasValue(context) else np.full(size, np.nan)

    def _update(self, context, state):
        spec = self._spec
        snap = self._link.snapshot()
        tele = telemetry_from_snapshot(snap, spec.stale_timeout)
        with self._engage_lock:
            requests = (self._engage_requests, self._hold_requests, self._land_requests)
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
            *requests,
            diagram_time=context.get_time(),
        )
        state.get_mutable_abstract_state(self._supervision).set_value(new)
        if new.phase == "engaged" and sup.phase != "engaged":
            state.get_mutable_discrete_state(self._engagement).set_value([1.0, context.get_time()])
        elif new.phase != "engaged":
            state.get_mutable_discrete_state(self._engagement).set_value([0.0, np.nan])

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
            takeover=new.takeover,
            arming_failed=new.arming_failed,
            landed_state=snap.landed_state,
            gimbal_note=snap.gimbal_note,
            engagement=new.engagement,
            in_control=snap.in_control,
            landing=new.landing,
            **battery_and_gps(snap),
            wall_time=snap.time,
            loop_lag=new.loop_lag,
            loop_note=new.last_note,
            behind_updates=new.behind_updates,
            caught_up_updates=new.caught_up_updates,
            stalls=new.stalls,
            max_loop_lag=new.max_loop_lag,
        )
        state.get_mutable_abstract_state(self._status).set_value(status)

    def _publish(self, context):
        sup = context.get_abstract_state(self._supervision).get_value()
        link = self._link
        link.set_intents(
            mode=sup.mode_wanted,
            arm=sup.arm_wanted,
            takeoff_altitude=sup.takeoff_altitude,
            engagement=sup.engagement,
            control=sup.control,
            params=sup.params_wanted,
        )
        t = sup.target
        if t is not None:
            link.set_position_target(t.position, t.velocity, t.acceleration, t.yaw, t.yaw_rate)
        else:
            link.clear_position_target()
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
    """What ``DryRun`` saw and what the block would have sent first."""

    connected: bool
    autopilot: str
    mode: str
    armed: bool
    telemetry: str  # "ok" or why not
    vehicle_state: np.ndarray
    gimbal_angles: np.ndarray | None
    first_commands: tuple[tuple[str, dict, str], ...]  # (what, message fields, note), in order
    would_send: tuple[dict, ...]  # everything the link recorded instead of sending
    limits_applied: tuple[str, ...]
    statustexts: tuple[str, ...]
    landed_state: int = 0

    def summary(self) -> str:
        x = self.vehicle_state
        lines = [
            f"link: {'connected' if self.connected else 'NOT connected'} to {self.autopilot or '?'} "
            f"in {self.mode or '?'}, {'armed' if self.armed else 'disarmed'}, "
            f"landed state: {LANDED_STATE_NAMES.get(self.landed_state, self.landed_state)}",
            f"telemetry: {self.telemetry}; position W {np.round(x[0:3], 2)} m, "
            f"yaw {math.degrees(x[5]):.1f} deg",
        ]
        lines += [f"STATUSTEXT: {t}" for t in self.statustexts[-5:]]
        lines.append("would send first, in this order (nothing was sent):")
        for i, (what, fields, note) in enumerate(self.first_commands, 1):
            shown = {k: v for k, v in fields.items() if k not in ("target_system", "target_component")}
            if "command" in shown:
                shown["command"] = command_name(shown["command"])
            lines.append(f"  {i}. {what}: {note}")
            if shown:
                lines.append("     " + ", ".join(f"{k}={_short(v)}" for k, v in shown.items()))
        if self.limits_applied:
            lines.append("safety limits applied to the first target: " + ", ".join(self.limits_applied))
        return "\n".join(lines)


def _short(v):
    return f"{v:.4g}" if isinstance(v, float) else v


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
    """Connects, reads telemetry and reports what engaging would send first, without sending it.

    Only HEARTBEAT and MAV_CMD_SET_MESSAGE_INTERVAL go out (telemetry needs them). The report lists,
    in order, the commands the block would send on engaging now: the mode change, arming (or why
    not), the takeoff (when the autopilot says it is on the ground), the first
    SET_POSITION_TARGET_LOCAL_NED for ``setpoint`` (default: hover where the vehicle is, or at the
    takeoff height) after the safety limits, and the gimbal commands for ``gimbal_command``
    (default: level, ahead).
    """
    spec = dataclasses.replace(spec, dry_run=True, engage_on_start=True)
    own = link is None
    link = MavlinkLink.FromSpec(spec) if own else link
    link.dry_run = True
    link.start()
    try:
        start = time.monotonic()
        link.wait_for(lambda s: s.connected and telemetry_from_snapshot(s, spec.stale_timeout).good, timeout)
        # The landed state (EXTENDED_SYS_STATE, streamed at its own rate) decides whether a takeoff
        # comes first: give it up to a second of what is left, so the report shows it, not "undefined".
        left = min(1.0, max(timeout - (time.monotonic() - start), 0.0))
        link.wait_for(lambda s: "EXTENDED_SYS_STATE" in s.messages, left)
        snap = link.snapshot()
        tele = telemetry_from_snapshot(snap, spec.stale_timeout)
        limited: tuple[str, ...] = ()
        first: list[tuple[str, dict, str]] = []
        ap = snap.autopilot
        offboard = OFFBOARD_MODE.get(ap)
        if snap.connected and tele.good and offboard is not None:
            x = tele.state
            takeoff = on_ground(snap, float(x[2]))
            if snap.mode != offboard:
                msg = link.command_message(mavlink.MAV_CMD_DO_SET_MODE, set_mode_params(ap, offboard))
                note = f"{snap.mode} -> {offboard}" + (
                    " (after 1 s of streamed targets)" if ap == "px4" else ""
                )
                first.append(("mode", message_fields(msg, with_type=False), note))
            if not snap.armed:
                msg = link.command_message(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1,))
                note = (
                    "arm, retried with backoff until accepted or arming_timeout"
                    if spec.allow_arming
                    else "NOT sent: allow_arming is false (--allow-arming); arm it yourself"
                )
                first.append(("arm", message_fields(msg, with_type=False), note))
            if takeoff and ap == "ardupilot":
                msg = link.command_message(
                    mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, spec.takeoff_altitude)
                )
                first.append(
                    (
                        "takeoff",
                        message_fields(msg, with_type=False),
                        f"to {spec.takeoff_altitude:g} m, once armed in GUIDED",
                    )
                )
            elif takeoff:
                first.append(("takeoff", {}, f"climb to {spec.takeoff_altitude:g} m by the streamed targets"))
            if setpoint is None:
                setpoint = np.zeros(SETPOINT_SIZE)
                hover = np.array(x[0:3])
                if takeoff:
                    hover[2] = max(hover[2], spec.takeoff_altitude)
                setpoint[SETPOINT_POSITION], setpoint[SETPOINT_YAW] = hover, x[5]
            limits = SafetyLimits.FromSpec(spec, x[0:2])
            t = limit_setpoint(
                setpoint, None, x[0:3], x[5], limits, 1.0 / spec.stream_rate_hz, subject_position_W, x[6:9]
            )
            limited = t.limited
            msg = link.position_target_message(t.position, t.velocity, t.acceleration, t.yaw, t.yaw_rate)
            goal = np.round(np.asarray(setpoint, float)[SETPOINT_POSITION], 2)
            when = "after the takeoff" if takeoff and ap == "ardupilot" else "on engaging"
            first.append(
                (
                    "first target",
                    message_fields(msg, with_type=False),
                    f"{when}, toward {goal} m (W), at {spec.stream_rate_hz:g} Hz",
                )
            )
            yaw_pitch = gimbal_command if gimbal_command is not None else (float(x[5]), -0.2)
            for command, params in link.gimbal_commands(*yaw_pitch):
                first.append(
                    (
                        "gimbal",
                        message_fields(link.command_message(command, params), with_type=False),
                        "gimbal protocol v2 first",
                    )
                )
        return DryRunReport(
            connected=snap.connected,
            autopilot=snap.autopilot,
            mode=snap.mode,
            armed=snap.armed,
            telemetry="ok" if tele.good else tele.reason,
            vehicle_state=tele.state,
            gimbal_angles=tele.gimbal_angles,
            first_commands=tuple(first),
            would_send=tuple(link.would_send),
            limits_applied=limited,
            statustexts=tuple(t for _, _, t in snap.statustexts),
            landed_state=snap.landed_state,
        )
    finally:
        if own:
            link.close()
