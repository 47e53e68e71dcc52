"""ScaleEstimator (paper Sec. III-B) and SubjectLocalizer (Sec. III-C, Eq. 6) as LeafSystems.

Both consume the lifter's ``pose_3d_normalized`` (which carries the 2D skeleton it was lifted
from) and pair it with the camera pose at that skeleton's capture time from
``camera_pose_history``. Inputs that cannot be used (no person, an incomplete skeleton, a NaN or
missing navigation pose) are skipped and counted; they never reach the outputs.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from enum import IntEnum

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem

from ttl_drake.localization.camera_pose_history import PoseHistory
from ttl_drake.localization.scale_math import (
    DEFAULT_NAV_SIGMA,
    camera_travel,
    estimate_scale,
    normalized_stature,
    subject_position,
    subject_reference,
)
from ttl_drake.perception.messages import Skeleton3d

# Layout of the ScaleEstimator's `scale` output.
SCALE_ALPHA, SCALE_HEIGHT, SCALE_VALID, SCALE_UNCERTAINTY, SCALE_WINDOWS = range(5)
SCALE_SIZE = 5


class LocalizationStatus(IntEnum):
    INITIALIZING = 0  # no valid scale yet: the initialization manoeuvre is under way
    LOCALIZED = 1
    LOST = 2  # no usable detection (or navigation pose) for longer than the timeout


# Layout of the SubjectLocalizer's `localization` output.
LOC_POSITION = slice(0, 3)
LOC_HEIGHT, LOC_STATUS, LOC_FIX_TIME = 3, 4, 5
LOC_SIZE = 6


@dataclass(frozen=True)
class Observation:
    """One usable frame: the camera pose at capture and the subject's reference point (the pelvis
    in camera coordinates per metre of stature, ``subject_reference``), so alpha is the height."""

    time: float
    R_WC: np.ndarray
    p_WC: np.ndarray
    T_hat: np.ndarray
    unit_std_stature: float  # the lifted (unit-std) pose's stature: converts to the paper's units


def observe(pose: Skeleton3d, history: PoseHistory, K: np.ndarray) -> tuple[Observation | None, str]:
    """Turns a lifted pose into an Observation, or says why it can't be used."""
    if not pose.valid or pose.source is None:
        return None, "no valid 3D pose"
    skeleton = pose.source
    if not skeleton.person_found or not skeleton.complete:
        return None, "no complete 2D skeleton"
    if not np.all(np.isfinite(pose.joints)):
        return None, "non-finite 3D pose"
    X_WC = history.at(pose.time)
    if X_WC is None:
        return None, f"no finite navigation pose at t = {pose.time:.3f} s"
    p_v = skeleton.uv - K[:2, 2]
    try:
        T_hat = subject_reference(p_v, pose.joints, K[0, 0], K[1, 1], pose.depth_bias)
    except ValueError as e:
        return None, str(e)
    stature = normalized_stature(pose.joints)
    return Observation(pose.time, X_WC.rotation().matrix(), X_WC.translation(), T_hat, stature), "ok"


@dataclass(frozen=True)
class ScaleState:
    window: tuple[Observation, ...] = ()
    alpha: float = float("nan")
    height: float = float("nan")
    uncertainty: float = float("nan")
    windows_accepted: int = 0
    weight: float = 0.0  # sum of the accepted windows' weights
    last_reason: str = "waiting for detections"
    rejected_inputs: int = 0
    last_input_time: float = -np.inf  # newest pose looked at, used or not
    history: tuple = field(default=())  # (time, alpha, height, valid, reason) per window attempt
    inconsistent: int = 0  # windows rejected for disagreeing with the running estimate


_FOLLOWING = "the camera follows the subject (tracking): no windows"


class ScaleEstimator(LeafSystem):
    """Estimates the subject's scale alpha and height from the camera's motion (Eq. 1-5).

    .. pydrake_system::

        name: ScaleEstimator
        input_ports:
        - pose_3d_normalized
        - camera_pose_history
        - camera_follows_subject (optional)
        output_ports:
        - scale

    ``scale`` = [alpha, height (m), valid (0/1), uncertainty of alpha, windows accepted].

    A window holds ``window_size`` frames spread over ``window_duration`` (paper: 15 frames in
    2 s). A window whose height is outside 1.4-2.2 m, whose ratio variance exceeds 0.4 or whose
    camera hardly moved is rejected and slides on by one frame (paper). Accepted windows keep
    refining the estimate: their alphas are averaged by inverse variance (the errors-in-variables
    fit's sigma; the output's uncertainty is then the running estimate's), or for the
    least-squares methods weighted by the squared camera travel (the window's spread). A window
    whose alpha differs from the running estimate by more than ``consistency_sigma`` combined
    sigmas is rejected like an invalid one (a subject dancing through a window flown during
    tracking gave 1.44 +- 0.03 m against 1.68 +- 0.02 m, and pulled the height 10 cm down).
    Such windows are not believed even when they keep coming: a camera that follows a moving
    subject is moved *by* the subject, which biases every window the same way (restarting from
    three in a row gave 1.53 m on the default run), so the first, static-subject estimate stays.
    For the same reason no window is taken while ``camera_follows_subject`` (the mapper's, 1 in
    tracking; unconnected: never) is set once there is an estimate: the paper estimates the
    scale while "the subject is fairly static" and the drone flies its own manoeuvre.

    With ``min_step`` [m] a frame also joins the window, sooner than the time spacing, once the
    camera has moved that far since the window's last frame: windows by baseline, so a short,
    fast or high-rate recording fills them (offline localization; the live loop's manoeuvre is
    planned for the time spacing).
    """

    def __init__(
        self,
        K,
        period: float,
        window_size: int = 15,
        window_duration: float = 2.0,
        method: str = "errors_in_variables",
        offset: float = 0.0,
        min_step: float | None = None,
        nav_sigma: float = DEFAULT_NAV_SIGMA,
        consistency_sigma: float = 3.0,
    ):
        super().__init__()
        self._consistency_sigma = consistency_sigma
        self._K = np.asarray(K, float)
        self._window_size = window_size
        self._min_spacing = 0.9 * window_duration / (window_size - 1)
        self._min_step = min_step
        self._method = method
        self._nav_sigma = nav_sigma
        self._pose = self.DeclareAbstractInputPort("pose_3d_normalized", AbstractValue.Make(Skeleton3d()))
        self._history = self.DeclareAbstractInputPort(
            "camera_pose_history", AbstractValue.Make(PoseHistory())
        )
        self._follows = self.DeclareVectorInputPort("camera_follows_subject", 1)
        self._state = self.DeclareAbstractState(AbstractValue.Make(ScaleState()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, offset, self._update)
        self.DeclareVectorOutputPort(
            "scale",
            BasicVector(SCALE_SIZE),
            self._calc_scale,
            prerequisites_of_calc={self.abstract_state_ticket(self._state)},
        )

    def state_of(self, context) -> ScaleState:
        return context.get_abstract_state(self._state).get_value()

    @property
    def window_size(self) -> int:
        return self._window_size

    @property
    def min_spacing(self) -> float:
        """The least time between two poses of a window [s] (unless min_step is met)."""
        return self._min_spacing

    @property
    def min_step(self) -> float | None:
        """Camera travel [m] after which a pose joins the window sooner than min_spacing."""
        return self._min_step

    def _too_soon(self, pose, window: tuple[Observation, ...], history: PoseHistory) -> bool:
        """Whether the pose comes too soon after the window's last frame: neither the time
        spacing nor (with min_step) the camera's travel since that frame is reached."""
        if not window or pose.time >= window[-1].time + self._min_spacing:
            return False
        if self._min_step is None:
            return True
        X_WC = history.at(pose.time)
        return X_WC is None or bool(np.linalg.norm(X_WC.translation() - window[-1].p_WC) < self._min_step)

    def _update(self, context, state):
        s: ScaleState = context.get_abstract_state(self._state).get_value()
        pose = self._pose.Eval(context)
        if not pose.time > s.last_input_time:
            return  # nothing new
        if (
            s.windows_accepted > 0
            and self._follows.HasValue(context)
            and self._follows.Eval(context)[0] > 0.5
        ):
            if s.window or s.last_reason != _FOLLOWING:
                state.get_mutable_abstract_state(self._state).set_value(
                    replace(s, window=(), last_reason=_FOLLOWING, last_input_time=pose.time)
                )
            return
        history = self._history.Eval(context)
        if self._too_soon(pose, s.window, history):
            return  # wait for a later frame
        s = replace(s, last_input_time=pose.time)
        obs, reason = observe(pose, history, self._K)
        if obs is None:
            s = replace(s, rejected_inputs=s.rejected_inputs + 1, last_reason=reason)
            state.get_mutable_abstract_state(self._state).set_value(s)
            return
        window = (*s.window, obs)
        if len(window) >= self._window_size:
            s = self._estimate(s, window[-self._window_size :])
        else:
            s = replace(s, window=window)
        state.get_mutable_abstract_state(self._state).set_value(s)

    def _estimate(self, s: ScaleState, window: tuple[Observation, ...]) -> ScaleState:
        R = np.array([o.R_WC for o in window])
        T_hat = np.array([o.T_hat for o in window])
        T_w = np.array([o.p_WC for o in window])
        est = estimate_scale(
            R,
            T_hat,
            T_w,
            np.ones(len(window)),
            self._method,
            [o.unit_std_stature for o in window],
            self._nav_sigma,
        )
        record = (window[-1].time, est.alpha, est.height, est.valid, est.reason)
        if not est.valid:
            # Paper: slide the window and try again.
            return replace(s, window=window[1:], last_reason=est.reason, history=(*s.history, record))
        # Inverse-variance weights where the fit has a noise model (errors in variables), so the
        # running estimate's sigma is 1 / sqrt(sum of weights); else the squared camera travel.
        inverse_variance = (
            np.isfinite(est.uncertainty) and est.uncertainty > 0 and self._method == ("errors_in_variables")
        )
        if inverse_variance and s.windows_accepted > 0:
            combined = float(np.hypot(est.uncertainty, s.uncertainty))
            if abs(est.alpha - s.alpha) > self._consistency_sigma * combined:
                reason = (
                    f"inconsistent: alpha {est.alpha:.3f} against the running {s.alpha:.3f}"
                    f" (more than {self._consistency_sigma:g} x {combined:.3f})"
                )
                record = (window[-1].time, est.alpha, est.height, False, reason)
                return replace(
                    s,
                    window=window[1:],
                    last_reason=reason,
                    history=(*s.history, record),
                    inconsistent=s.inconsistent + 1,
                )
        w = est.uncertainty**-2 if inverse_variance else camera_travel(T_w) ** 2
        alpha = est.alpha if s.weight == 0 else (s.alpha * s.weight + est.alpha * w) / (s.weight + w)
        height = est.height if s.weight == 0 else (s.height * s.weight + est.height * w) / (s.weight + w)
        if inverse_variance:
            uncertainty = float(np.sqrt(1.0 / (s.weight + w)))
        else:
            uncertainty = est.uncertainty / np.sqrt(s.windows_accepted + 1)
        return ScaleState(
            window=(),  # the next window starts afresh: independent windows average properly
            alpha=alpha,
            height=height,
            uncertainty=uncertainty,
            windows_accepted=s.windows_accepted + 1,
            weight=s.weight + w,
            last_reason="ok",
            rejected_inputs=s.rejected_inputs,
            last_input_time=s.last_input_time,
            history=(*s.history, record),
            inconsistent=s.inconsistent,
        )

    def _calc_scale(self, context, output):
        s = self.state_of(context)
        valid = s.windows_accepted > 0
        output.SetFromVector([s.alpha, s.height, float(valid), s.uncertainty, s.windows_accepted])


# A standing person's pelvis is at about this fraction of the stature above the ground.
PELVIS_HEIGHT_FRACTION = 0.53
# The smallest a person can be in the frame and still be detected [px of stature]: a fix that
# puts the subject farther than that allows is a wrong skeleton or scale (a 56 m fix of a real
# recording came from a skeleton carried across a cut).
MIN_PERSON_PIXELS = 40.0


@dataclass(frozen=True)
class FixLimits:
    """What a fix of a person may be: on the ground, in front of the camera, not too far to see.

    ``ground_z``: the ground's height in world [m] (NaN: unknown, e.g. footage without it; the
    ground rules are off). ``max_lift``: how far above a standing person's pelvis a fix may be [m]
    (a jump, a step up). ``max_depth_pixels``: the fix may be at most f * height / this far
    (the person at least that many pixels tall)."""

    ground_z: float = 0.0
    max_lift: float = 1.0
    below_ground: float = 0.3
    max_depth_pixels: float = MIN_PERSON_PIXELS


def implausible_fix(p_WS, height: float, p_WC, R_WC, focal: float, limits: FixLimits) -> str:
    """Why a fix cannot be a person ("" when it can): pelvis far above a standing person's or
    under the ground, behind the camera, or farther than a detectable person can be."""
    p_WS, p_WC = np.asarray(p_WS, float), np.asarray(p_WC, float)
    if not np.all(np.isfinite(p_WS)) or not np.isfinite(height):
        return "non-finite fix"
    depth = float((np.asarray(R_WC, float).T @ (p_WS - p_WC))[2])
    if depth <= 0.0:
        return f"behind the camera (depth {depth:.2f} m)"
    farthest = focal * height / limits.max_depth_pixels
    if depth > farthest:
        pixels = limits.max_depth_pixels
        return f"{depth:.1f} m away: a {height:.2f} m person there would be under {pixels:.0f} px"
    if np.isfinite(limits.ground_z):
        above = float(p_WS[2] - limits.ground_z)
        standing = PELVIS_HEIGHT_FRACTION * height
        if above > standing + limits.max_lift:
            return f"pelvis {above:.2f} m above the ground (a standing person's: {standing:.2f} m)"
        if above < -limits.below_ground:
            return f"pelvis {-above:.2f} m under the ground"
    return ""


def refused_fixes_summary(localizer) -> dict:
    """How many fixes a SubjectLocalizer refused, and the first few with their reasons."""
    refused = localizer.refused_fixes
    return {"count": len(refused), "first": [[round(t, 2), why] for t, why in refused[:5]]}


class SubjectLocalizer(LeafSystem):
    """Localizes the subject in world every frame once the scale is known (Eq. 6).

    .. pydrake_system::

        name: SubjectLocalizer
        input_ports:
        - pose_3d_normalized
        - camera_pose_history
        - scale
        output_ports:
        - localization

    ``localization`` = [p_WS (3), height (m), status (LocalizationStatus), time of the fix (s)],
    where p_WS is the subject's pelvis (mid-hip). Without a usable detection for
    ``lost_timeout`` seconds the status becomes LOST and the last position is held.
    """

    def __init__(
        self,
        K,
        period: float,
        lost_timeout: float = 1.0,
        offset: float = 0.0,
        fix_limits: FixLimits | None = None,
    ):
        super().__init__()
        self._K = np.asarray(K, float)
        self._lost_timeout = lost_timeout
        self._fix_limits = FixLimits() if fix_limits is None else fix_limits
        # (time, reason) of every fix refused as implausible (a side record for the summary).
        self.refused_fixes: list[tuple[float, str]] = []
        self._pose = self.DeclareAbstractInputPort("pose_3d_normalized", AbstractValue.Make(Skeleton3d()))
        self._history = self.DeclareAbstractInputPort(
            "camera_pose_history", AbstractValue.Make(PoseHistory())
        )
        self._scale = self.DeclareVectorInputPort("scale", SCALE_SIZE)
        initial = np.full(LOC_SIZE, np.nan)
        initial[LOC_STATUS] = LocalizationStatus.INITIALIZING
        self._loc = self.DeclareDiscreteState(initial)
        self.DeclarePeriodicDiscreteUpdateEvent(period, offset, self._update)
        self.DeclareStateOutputPort("localization", self._loc)

    def _update(self, context, discrete_state):
        loc = np.array(context.get_discrete_state(self._loc).get_value())
        scale = self._scale.Eval(context)
        if scale[SCALE_VALID] < 0.5 or not np.isfinite(scale[SCALE_ALPHA]):
            return  # still initializing
        pose = self._pose.Eval(context)
        obs, _ = observe(pose, self._history.Eval(context), self._K)
        t = context.get_time()
        fresh = obs is not None and (not np.isfinite(loc[LOC_FIX_TIME]) or obs.time > loc[LOC_FIX_TIME])
        if fresh:
            p_WS = subject_position(scale[SCALE_ALPHA], obs.R_WC, obs.T_hat, obs.p_WC)
            why = implausible_fix(
                p_WS, scale[SCALE_HEIGHT], obs.p_WC, obs.R_WC, self._K[1, 1], self._fix_limits
            )
            if why:
                # Never handed on: the planner and the safety limits keep the last plausible fix.
                if not self.refused_fixes or self.refused_fixes[-1][0] != obs.time:
                    self.refused_fixes.append((obs.time, why))
                fresh = False
        if fresh:
            loc[LOC_POSITION] = p_WS
            loc[LOC_HEIGHT] = scale[SCALE_HEIGHT]
            loc[LOC_STATUS] = LocalizationStatus.LOCALIZED
            loc[LOC_FIX_TIME] = obs.time
        elif not np.isfinite(loc[LOC_FIX_TIME]) or t - loc[LOC_FIX_TIME] > self._lost_timeout:
            loc[LOC_STATUS] = (
                LocalizationStatus.LOST if np.isfinite(loc[LOC_FIX_TIME]) else LocalizationStatus.INITIALIZING
            )
        discrete_state.set_value(self._loc, loc)
