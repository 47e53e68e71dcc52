"""ViewpointMapper: user commands to world viewpoint requests (paper Sec. IV-A, IV-B; Eq. 7-9).

Modes, in order:

Nothing is requested while the vehicle is not engaged (``engagement``: a real vehicle before its
takeoff, or after the pilot took over); the clock of ``init_start`` starts at the engagement, and a
new engagement during the initialization flies the manoeuvre again from where the vehicle is.

1. INITIALIZING: ``init_start`` after engaging, once the lifter outputs valid poses, it asks for the
   sideways manoeuvre (an arc about a guessed
   subject position 5 m along the optical axis, at constant altitude), so the scale estimator sees
   the camera move; it waits until the subject is localized.
2. VIEW: the virtual camera starts where the real one is (frame o, azimuth 0); each user command
   changes it and the mapped world viewpoint (Eq. 7) is requested once.
3. TRACKING: the current viewpoint is recorded in the subject frame (Eq. 8) and re-mapped every
   update as the subject moves and turns (Eq. 9); a new request goes out when the desired
   viewpoint has moved by more than ``replan_distance``.
4. HOLD: one request to stay where the camera is.

Timing: the whole update runs once per camera frame (``period``, as the paper's Manifold). A user
command is an event of its own: with ``command_period`` a fast poll applies a new command at once
(Eq. 7 needs no new frame), so a click does not wait up to a frame for the next update. Only the
command is handled there; the tracking and heading filters stay on the frame period, where their
gains are tuned (running the whole update at 100 Hz fed the tracking velocity filter zero motion
between frames and spikes at frames, which skewed the lookahead). Every request shows on
``viewpoint_request`` exactly ``latency`` after it was issued (the stage's run time): the port is
a function of the state and the time, so a consumer polling just after that instant sees it
without waiting for another of the mapper's events.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from ttl_drake import skeleton as sk
from ttl_drake.geometry import rotation_z
from ttl_drake.localization.camera_pose_history import PoseHistory
from ttl_drake.localization.localizer import LOC_POSITION, LOC_SIZE, LOC_STATUS, LocalizationStatus
from ttl_drake.perception.messages import Skeleton3d
from ttl_drake.planning.commands import HOLD, TRACK, UserCommand, engagement_of
from ttl_drake.planning.messages import ViewpointRequest, shared_when_copied
from ttl_drake.planning.viewpoint import ViewpointLimits, VirtualCamera, record_in_frame, to_world

INITIALIZING, VIEWING, TRACKING, HOLDING = "initializing", "view", "tracking", "hold"


@shared_when_copied
@dataclass(frozen=True)
class MapperState:
    mode: str = INITIALIZING
    request: ViewpointRequest = ViewpointRequest()  # the airframe's target (camera minus mount)
    desired_camera_W: np.ndarray | None = None  # the camera position asked for
    frame_heading: float = float("nan")  # heading of frame o
    virtual: VirtualCamera | None = None  # in frame o
    tracking_view: VirtualCamera | None = None  # in the subject frame s
    subject_heading: float = float("nan")  # filtered facing heading
    heading_time: float = -np.inf  # capture time of the last pose used for it
    heading_outliers: int = 0  # consecutive measurements rejected as left/right flips
    target_W: np.ndarray | None = None  # tracking: the last computed desired camera position
    target_velocity_W: np.ndarray | None = None  # and its filtered rate of change
    target_time: float = float("nan")
    last_command_id: int = -1
    init_requested: bool = False
    init_time: float = float("nan")  # when the last manoeuvre was requested
    init_direction: float = 1.0  # +1 counter-clockwise about the guessed subject, -1 back
    engaged_since: float = float("nan")  # the engagement this state has seen
    note: str = "waiting to start the initialization manoeuvre"
    adjusted: tuple[str, ...] = ()


def subject_heading_W(pose: Skeleton3d, R_WC: np.ndarray) -> float:
    """The subject's facing heading in world from the lifted pose (rotation only: scale-free)."""
    return sk.body_facing_heading(np.asarray(pose.joints) @ np.asarray(R_WC).T)


class ViewpointMapper(LeafSystem):
    """Maps user commands to world viewpoint requests for the TrajectoryPlanner.

    .. pydrake_system::

        name: ViewpointMapper
        input_ports:
        - user_command
        - localization
        - pose_3d_normalized
        - camera_pose_history
        - engagement (optional)
        output_ports:
        - viewpoint_request
        - mapper_state
        - camera_follows_subject
    """

    def __init__(
        self,
        period: float,
        fov_y: float,
        beta: float = 1.0,
        limits: ViewpointLimits | None = None,
        init_displacement: float = 1.2,
        init_start: float = 0.5,
        replan_distance: float = 0.15,
        heading_time_constant: float = 1.2,
        offset: float = 0.0,
        mount_offset=(0.0, 0.0, 0.0),
        init_retry: float = 5.0,
        lookahead: float = 0.6,
        moving_goal: bool = False,
        max_request_step: float = 0.3,
        command_period: float | None = None,
        latency: float = 0.0,
        command_offset: float | None = None,
    ):
        """``command_period``: how often new user commands and due requests are polled [s] (None:
        only at the frame updates), from ``command_offset`` (None: ``offset``); ``latency``: from
        issuing a request to publishing it [s]; ``lookahead``: how far ahead of the moving
        viewpoint tracking requests are [s]; ``moving_goal``: tracking requests carry the
        viewpoint's velocity, to be passed with it (False: every plan ends at rest there);
        ``max_request_step``: a tracking request moves at most this far from the last one [m]."""
        super().__init__()
        if latency > 0.0 and command_period is None:
            raise ValueError(
                "a mapper latency needs a command_period (the pipeline's ZOH models it otherwise)"
            )
        self._latency = float(latency)
        # The planner flies the airframe: a requested camera position becomes the body position
        # that puts the gimbal's pivot there (mount_offset in the body frame, level flight).
        self._mount = np.asarray(mount_offset, float)
        self._period, self._fov, self._beta = period, fov_y, beta
        self._offset = float(offset)
        self._limits = limits or ViewpointLimits()
        self._init_displacement, self._init_start = init_displacement, init_start
        # Seconds after a manoeuvre before another is flown if the subject is still not localized
        # (the manoeuvre, then a full window of frames: 15 at the paper's 4.6 Hz take 3.3 s).
        self._init_retry = init_retry
        self._replan_distance = replan_distance
        # Low-pass on the subject's heading: the lifted shoulders jitter by a few degrees a frame.
        self._heading_time_constant = heading_time_constant
        self._lookahead = lookahead
        self._moving_goal = bool(moving_goal)
        self._max_request_step = float(max_request_step)
        self._velocity_gain = 1.0 - np.exp(-period / 0.8)
        self._command = self.DeclareAbstractInputPort("user_command", AbstractValue.Make(UserCommand()))
        self._localization = self.DeclareVectorInputPort("localization", LOC_SIZE)
        self._pose = self.DeclareAbstractInputPort("pose_3d_normalized", AbstractValue.Make(Skeleton3d()))
        self._history = self.DeclareAbstractInputPort(
            "camera_pose_history", AbstractValue.Make(PoseHistory())
        )
        self._engagement = self.DeclareVectorInputPort("engagement", 2)
        self._state = self.DeclareAbstractState(AbstractValue.Make(MapperState()))
        # What ``viewpoint_request`` showed when the latest request was issued (it shows that
        # one until ``latency`` has passed).
        self._previous = self.DeclareAbstractState(AbstractValue.Make(ViewpointRequest()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, offset, self._update)
        if command_period is not None:
            first = offset if command_offset is None else command_offset
            self.DeclarePeriodicUnrestrictedUpdateEvent(command_period, first, self._poll)
        self.DeclareAbstractOutputPort(
            "viewpoint_request",
            lambda: AbstractValue.Make(ViewpointRequest()),
            self._calc_request,
            prerequisites_of_calc={self.time_ticket(), self.all_state_ticket()},
        )
        self.DeclareStateOutputPort("mapper_state", self._state)
        # 1 while tracking: the camera's motion then follows the subject's, and the scale
        # estimator must not take windows (they cannot tell the two motions apart).
        self.DeclareVectorOutputPort(
            "camera_follows_subject",
            1,
            self._calc_follows,
            prerequisites_of_calc={self.abstract_state_ticket(self._state)},
        )

    def _visible(self, context, s: MapperState) -> ViewpointRequest:
        """The request consumers see at the context's time when the state is ``s``."""
        if s.request.time + self._latency <= context.get_time() + 1e-9:
            return s.request
        return context.get_abstract_state(self._previous).get_value()

    def _calc_follows(self, context, output) -> None:
        s: MapperState = context.get_abstract_state(self._state).get_value()
        output.SetAtIndex(0, 1.0 if s.mode == TRACKING else 0.0)

    def _calc_request(self, context, output) -> None:
        output.set_value(self._visible(context, context.get_abstract_state(self._state).get_value()))

    def _store(self, context, state, new: MapperState) -> None:
        """Writes the mapper's new state; a newly issued request keeps what was visible before."""
        old: MapperState = context.get_abstract_state(self._state).get_value()
        if new is old:
            return
        if new.request.request_id != old.request.request_id:
            state.get_mutable_abstract_state(self._previous).set_value(self._visible(context, old))
        state.get_mutable_abstract_state(self._state).set_value(new)

    def _issue(
        self, s: MapperState, t, p_WC, yaw, p_WS, note, adjusted=(), velocity=None, position_time=np.nan
    ) -> MapperState:
        p_WB = np.asarray(p_WC, float) - rotation_z(yaw) @ self._mount
        request = ViewpointRequest(
            camera_position_W=p_WB,
            camera_yaw=float(yaw),
            subject_position_W=np.asarray(p_WS, float),
            request_id=s.request.request_id + 1,
            time=t,
            camera_velocity_W=np.zeros(3) if velocity is None else np.asarray(velocity, float),
            position_time=float(position_time) if velocity is not None else float("nan"),
        )
        return replace(
            s, request=request, desired_camera_W=np.asarray(p_WC, float), note=note, adjusted=tuple(adjusted)
        )

    def _subject_fix(self, context) -> tuple[np.ndarray, bool]:
        """The subject's position from ``localization`` and whether it is a usable fix."""
        loc = self._localization.Eval(context)
        p_WS = np.array(loc[LOC_POSITION])
        return p_WS, bool(loc[LOC_STATUS] == LocalizationStatus.LOCALIZED and np.all(np.isfinite(p_WS)))

    def _poll(self, context, state):
        """Between frames: a new user command applied at once."""
        t = context.get_time()
        frame = round((t - self._offset) / self._period)
        if frame >= 0 and abs(t - (self._offset + frame * self._period)) < 1e-9:
            # The frame update runs now too and does all of this. Both handlers would read the
            # same old state and the last to write would win, so this one stands aside.
            return
        s: MapperState = context.get_abstract_state(self._state).get_value()
        engaged, since = engagement_of(self._engagement, context)
        command = self._command.Eval(context)
        fresh = command.command_id != s.last_command_id and command.command_id >= 0
        if fresh and engaged and since == s.engaged_since and s.mode != INITIALIZING:
            history = self._history.Eval(context)
            X_now = history.at(history.rows[-1, 0]) if len(history.rows) else None
            if X_now is not None:
                p_WS, localized = self._subject_fix(context)
                s = self._apply(
                    replace(s, last_command_id=command.command_id),
                    command,
                    t,
                    X_now.translation(),
                    p_WS,
                    localized,
                )
                self._store(context, state, s)

    def _update(self, context, state):
        s: MapperState = context.get_abstract_state(self._state).get_value()
        t = context.get_time()
        engaged, since = engagement_of(self._engagement, context)
        if not engaged:
            if s.note != "waiting for the vehicle to be engaged":
                state.get_mutable_abstract_state(self._state).set_value(
                    replace(s, note="waiting for the vehicle to be engaged")
                )
            return
        if since != s.engaged_since:
            # A new engagement: the planner starts from the measured state; fly the manoeuvre
            # (again) from there, and re-request the tracked view.
            s = replace(s, engaged_since=since, init_requested=False, desired_camera_W=None)
        history = self._history.Eval(context)
        if len(history.rows) == 0:
            return
        X_now = history.at(history.rows[-1, 0])
        if X_now is None:
            return  # no finite navigation pose: issue nothing new
        p_cam, axis = X_now.translation(), X_now.rotation().matrix()[:, 2]
        p_WS, localized = self._subject_fix(context)
        new = s

        if s.mode == INITIALIZING:
            # Start the manoeuvre once the lifter gives poses, so the scale window sees it.
            pose_ready = self._pose.Eval(context).valid
            if not s.init_requested and t - since >= self._init_start and pose_ready:
                new = self._initialization_request(s, t, p_cam, axis)
            elif s.init_requested and t - s.init_time > self._init_retry and pose_ready and not localized:
                # The windows so far were rejected (paper: slide the window and restart): fly the
                # manoeuvre again, back the other way.
                new = self._initialization_request(
                    replace(s, init_direction=-s.init_direction), t, p_cam, axis
                )
            if localized:
                # The virtual camera starts at the real view: frame o's x points from the subject
                # to the camera, so this view has azimuth 0.
                heading_o = float(np.arctan2(*(p_cam - p_WS)[[1, 0]]))
                virtual = record_in_frame(p_cam, p_WS, heading_o, self._fov)
                virtual = replace(virtual, distance=virtual.distance / self._beta)
                new = replace(
                    new, mode=VIEWING, frame_heading=heading_o, virtual=virtual, note="localized: view mode"
                )

        if new.mode != INITIALIZING:
            new = self._heading_filter(new, context, history)
            command = self._command.Eval(context)
            if command.command_id != new.last_command_id and command.command_id >= 0:
                new = self._apply(
                    replace(new, last_command_id=command.command_id), command, t, p_cam, p_WS, localized
                )
            elif new.mode == TRACKING and localized and np.isfinite(new.subject_heading):
                new = self._track(new, t, p_WS)

        self._store(context, state, new)

    def _track(self, s: MapperState, t: float, p_WS: np.ndarray) -> MapperState:
        """Eq. 9 every update; requests lead the moving viewpoint by ``lookahead`` seconds (the
        pipeline's latency and the flight to the request put the drone behind) and, with
        ``moving_goal``, carry its filtered velocity: the plan passes the request moving with the
        viewpoint instead of stopping there."""
        target = to_world(s.tracking_view, p_WS, s.subject_heading, 1.0, self._fov, self._limits)
        velocity = np.zeros(3) if s.target_velocity_W is None else s.target_velocity_W
        if s.target_W is not None and t > s.target_time:
            measured = (target.p_WC - s.target_W) / (t - s.target_time)
            velocity = velocity + self._velocity_gain * (measured - velocity)
        s = replace(s, target_W=target.p_WC, target_velocity_W=velocity, target_time=t)
        lead = target.p_WC + self._lookahead * velocity
        lead[2] = max(lead[2], self._limits.min_altitude)
        previous = s.desired_camera_W
        moved = np.inf if previous is None else np.linalg.norm(lead - previous)
        if moved > self._replan_distance:
            if np.isfinite(moved) and moved > self._max_request_step:
                # The estimate's frame-to-frame noise (decimetres for a dancer) must not make the
                # requests, and with them the flight, jump about: at most this far per request.
                lead = previous + (lead - previous) * (self._max_request_step / moved)
            goal_velocity = velocity if self._moving_goal else None
            # The lead is where the viewpoint will be in `lookahead` s (the planner may aim
            # elsewhere on its path, see FollowerTiming).
            s = self._issue(
                s, t, lead, target.yaw, p_WS, "tracking", target.adjusted, goal_velocity, t + self._lookahead
            )
        return s

    def _initialization_request(self, s, t, p_cam, axis) -> MapperState:
        # The subject is somewhere along the optical axis: orbit a guess 5 m out, level, so the
        # move is sideways to the line of sight with no elevation change (paper Sec. III-B).
        horizontal = np.array([axis[0], axis[1], 0.0])
        horizontal /= max(np.linalg.norm(horizontal), 1e-9)
        guess = p_cam + 5.0 * horizontal
        radius = np.linalg.norm((p_cam - guess)[:2])
        angle = s.init_direction * self._init_displacement / radius
        p_des = guess + rotation_z(angle) @ (p_cam - guess)
        yaw = float(np.arctan2(*(guess - p_des)[[1, 0]]))
        guess = np.array([guess[0], guess[1], max(guess[2] - 1.0, 0.5)])
        s = self._issue(s, t, p_des, yaw, guess, "initialization manoeuvre")
        return replace(s, init_requested=True, init_time=t)

    def _heading_filter(self, s: MapperState, context, history) -> MapperState:
        pose = self._pose.Eval(context)
        X = history.at(pose.time) if pose.valid else None
        if X is None or not np.all(np.isfinite(pose.joints)):
            return s
        if not pose.time > s.heading_time:
            return s  # this pose was used already
        h = subject_heading_W(pose, X.rotation().matrix())
        if not np.isfinite(s.subject_heading):
            return replace(s, subject_heading=h, heading_time=pose.time)
        step = float(np.angle(np.exp(1j * (h - s.subject_heading))))
        # A jump of more than 100 deg between frames is a left/right flip of the lifted pose, not a
        # turn; three in a row mean the filter is wrong, so start over from the measurement.
        if abs(step) > np.radians(100):
            if s.heading_outliers < 2:
                return replace(s, heading_outliers=s.heading_outliers + 1, heading_time=pose.time)
            return replace(s, subject_heading=h, heading_outliers=0, heading_time=pose.time)
        # Filter on the circle: step a fraction of the wrapped difference, by the time since the
        # last measurement (the mapper may run faster than poses arrive).
        gain = 1.0 - np.exp(-max(pose.time - s.heading_time, 0.0) / self._heading_time_constant)
        heading = float(s.subject_heading + gain * step)
        return replace(s, subject_heading=heading, heading_outliers=0, heading_time=pose.time)

    def _apply(self, s: MapperState, command: UserCommand, t, p_cam, p_WS, localized) -> MapperState:
        if command.mode == HOLD:
            yaw = s.request.camera_yaw if np.isfinite(s.request.camera_yaw) else 0.0
            return replace(self._issue(s, t, p_cam, yaw, p_WS, "hold"), mode=HOLDING)
        if not localized:
            return replace(s, note="command ignored: the subject is not localized")
        if command.mode == TRACK:
            if not np.isfinite(s.subject_heading):
                return replace(s, note="tracking needs the subject's orientation: no 3D pose yet")
            # Record the current desired viewpoint (or the camera) in the subject frame (Eq. 8).
            p_ref = s.desired_camera_W if s.mode == VIEWING and s.desired_camera_W is not None else p_cam
            view = record_in_frame(p_ref, p_WS, s.subject_heading, self._fov)
            return replace(s, mode=TRACKING, tracking_view=view, note="tracking")
        v = s.virtual
        v = VirtualCamera(
            np.radians(command.azimuth_deg) if command.azimuth_deg is not None else v.azimuth,
            np.radians(command.elevation_deg) if command.elevation_deg is not None else v.elevation,
            command.distance if command.distance is not None else v.distance,
            2 * np.arctan(np.tan(0.5 * self._fov) / command.zoom) if command.zoom is not None else v.fov_y,
        )
        target = to_world(v, p_WS, s.frame_heading, self._beta, self._fov, self._limits)
        s = replace(s, mode=VIEWING, virtual=v)
        return self._issue(s, t, target.p_WC, target.yaw, p_WS, "view", target.adjusted)
