"""SubjectStateEstimator: the subject's position and velocity from per-frame localization fixes.

The SubjectLocalizer (Eq. 6) gives one independent fix per detected frame. Used raw, its error
jumps by tens of centimetres between frames, mostly along the line of sight (the depth comes from
the lifted pose's proportions and the scale), and it is ~0.35 s old when it arrives (the compute
budgets). This filter is a constant-velocity Kalman filter on the pelvis position with
white-acceleration process noise, a measurement covariance that is long along the camera ray and
thin across it, and Mahalanobis gating of outliers (wrong detections, left/right flips of the
lifted pose that move the depth). Its output is predicted to the current time, so everything
downstream plans from where the subject is now rather than where it was at capture.

The math is in plain functions (``predict``, ``fix_covariance``, ``update``) so it can be checked
in isolation against closed-form references.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem

from ttl_drake.localization.camera_pose_history import PoseHistory
from ttl_drake.localization.localizer import (
    LOC_FIX_TIME,
    LOC_HEIGHT,
    LOC_POSITION,
    LOC_SIZE,
    LOC_STATUS,
    LocalizationStatus,
)

# Layout of the `subject_state` output: the first LOC_SIZE entries mean what `localization`'s do.
STATE_POSITION = slice(0, 3)
STATE_HEIGHT, STATE_STATUS, STATE_FIX_TIME = 3, 4, 5
STATE_VELOCITY = slice(6, 9)
STATE_POSITION_STD = slice(9, 12)
STATE_VELOCITY_STD = slice(12, 15)
STATE_ACCEPTED, STATE_REJECTED = 15, 16
STATE_SIZE = 17


@dataclass(frozen=True)
class SubjectFilterConfig:
    """Noise model of the subject filter (units in the names).

    The fix noise comes from the default scenario's rendered run (BlazePose + lifter, 6 m): the
    raw fixes' error along the line of sight has a standard deviation of ~10 % of the range
    (0.6 m, heavy tailed: the gate takes the tails) and a median of ~2 % across it (0.12 m).
    """

    # White-acceleration noise [m/s^2]: low, so the filter smooths the pelvis's sway and follows
    # its travel (0.05 gives 4.5 cm median jitter standing; 0.3 gives 7.6 cm).
    acceleration_std: float = 0.05
    lateral_std_per_m: float = 0.02  # fix error across the line of sight, per metre of range
    depth_std_per_m: float = 0.08  # and along it (depth from the pose's proportions)
    gate: float = 16.27  # chi-square, 3 degrees of freedom, 99.9 %: beyond it a fix is an outlier
    max_consecutive_rejections: int = 3  # then the filter, not the fixes, is wrong: restart
    max_prediction: float = 0.5  # s: predict at most this far past the last accepted fix
    initial_speed_std: float = 1.0  # m/s: a person's speed before any fix says otherwise


def predict(x: np.ndarray, P: np.ndarray, dt: float, acceleration_std: float):
    """Constant-velocity prediction by ``dt`` seconds with continuous white-acceleration noise.

    x = [p (3), v (3)]; Q is the exact discretization of acceleration noise of spectral density
    acceleration_std^2 (Bar-Shalom, Li, Kirubarajan, Sec. 6.2.2).
    """
    dt = max(float(dt), 0.0)
    F = np.eye(6)
    F[:3, 3:] = dt * np.eye(3)
    q = acceleration_std**2
    Q = np.zeros((6, 6))
    Q[:3, :3] = q * dt**3 / 3 * np.eye(3)
    Q[:3, 3:] = Q[3:, :3] = q * dt**2 / 2 * np.eye(3)
    Q[3:, 3:] = q * dt * np.eye(3)
    return F @ x, F @ P @ F.T + Q


def fix_covariance(p_fix: np.ndarray, p_camera: np.ndarray, lateral_std_per_m: float, depth_std_per_m: float):
    """Covariance of one localization fix: ``depth_std_per_m * range`` along the camera ray and
    ``lateral_std_per_m * range`` across it."""
    ray = np.asarray(p_fix, float) - np.asarray(p_camera, float)
    distance = max(float(np.linalg.norm(ray)), 1e-3)
    u = ray / distance
    lateral, depth = (lateral_std_per_m * distance) ** 2, (depth_std_per_m * distance) ** 2
    return lateral * np.eye(3) + (depth - lateral) * np.outer(u, u)


def update(x: np.ndarray, P: np.ndarray, z: np.ndarray, R: np.ndarray, gate: float):
    """Kalman update with a position fix z of covariance R, gated on the Mahalanobis distance.

    Returns (x, P, accepted, d2): a fix with d2 > gate leaves x and P unchanged.
    """
    H = np.hstack([np.eye(3), np.zeros((3, 3))])
    innovation = np.asarray(z, float) - H @ x
    S = H @ P @ H.T + R
    d2 = float(innovation @ np.linalg.solve(S, innovation))
    if not d2 <= gate:
        return x, P, False, d2
    K = np.linalg.solve(S, H @ P).T  # P H^T S^-1 (S and P symmetric)
    I_KH = np.eye(6) - K @ H
    # Joseph form: stays symmetric positive definite under rounding.
    return x + K @ innovation, I_KH @ P @ I_KH.T + K @ R @ K.T, True, d2


@dataclass(frozen=True)
class FilterState:
    x: np.ndarray | None = None  # [p, v] at `time`; None until the first fix
    P: np.ndarray | None = None
    time: float = float("nan")  # time of x (the last accepted fix's capture time)
    height: float = float("nan")  # the scale the fixes were made with
    fix_time: float = float("nan")  # capture time of the last fix looked at
    accepted: int = 0
    rejected: int = 0
    consecutive_rejections: int = 0


class SubjectStateEstimator(LeafSystem):
    """Filters the SubjectLocalizer's fixes into a position and velocity, predicted to now.

    .. pydrake_system::

        name: SubjectStateEstimator
        input_ports:
        - localization
        - camera_pose_history
        output_ports:
        - localization
        - subject_state

    ``localization`` has the SubjectLocalizer's layout and meaning (so the mapper and the gimbal
    aim take either), with the filtered position predicted to the update time. ``subject_state``
    adds the velocity, the standard deviations of position and velocity, and the counts of
    accepted and rejected fixes (see the STATE_* layout).

    A new scale (the height changes) moves every fix along its ray: the filter restarts at the
    next fix rather than reading the jump as motion. Without an accepted fix for
    ``lost_timeout`` the status is LOST and the estimate is held at its last prediction.
    """

    def __init__(
        self, period: float, config: SubjectFilterConfig | None = None, lost_timeout: float = 1.0, offset=0.0
    ):
        super().__init__()
        self._config = config or SubjectFilterConfig()
        self._lost_timeout = lost_timeout
        self._fix = self.DeclareVectorInputPort("localization", LOC_SIZE)
        self._history = self.DeclareAbstractInputPort(
            "camera_pose_history", AbstractValue.Make(PoseHistory())
        )
        self._state = self.DeclareAbstractState(AbstractValue.Make(FilterState()))
        initial = np.full(STATE_SIZE, np.nan)
        initial[STATE_STATUS] = LocalizationStatus.INITIALIZING
        initial[STATE_ACCEPTED] = initial[STATE_REJECTED] = 0
        self._out = self.DeclareDiscreteState(initial)
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, offset, self._update)
        self.DeclareVectorOutputPort(
            "localization",
            BasicVector(LOC_SIZE),
            lambda context, output: output.SetFromVector(
                context.get_discrete_state(self._out).value()[:LOC_SIZE]
            ),
            prerequisites_of_calc={self.discrete_state_ticket(self._out)},
        )
        self.DeclareStateOutputPort("subject_state", self._out)

    def filter_state(self, context) -> FilterState:
        return context.get_abstract_state(self._state).get_value()

    def _update(self, context, state):
        c = self._config
        s: FilterState = context.get_abstract_state(self._state).get_value()
        fix = self._fix.Eval(context)
        t = context.get_time()
        fresh = (
            fix[LOC_STATUS] == LocalizationStatus.LOCALIZED
            and np.all(np.isfinite(fix[LOC_POSITION]))
            and np.isfinite(fix[LOC_FIX_TIME])
            and not fix[LOC_FIX_TIME] <= s.fix_time
        )
        if fresh:
            s = self._absorb(s, fix, self._history.Eval(context))
        out = np.full(STATE_SIZE, np.nan)
        out[STATE_ACCEPTED], out[STATE_REJECTED] = s.accepted, s.rejected
        if s.x is None:
            out[STATE_STATUS] = LocalizationStatus.INITIALIZING
        else:
            ahead = min(t - s.time, c.max_prediction)
            x, P = predict(s.x, s.P, ahead, c.acceleration_std)
            out[STATE_POSITION], out[STATE_VELOCITY] = x[:3], x[3:]
            out[STATE_POSITION_STD] = np.sqrt(np.diag(P)[:3])
            out[STATE_VELOCITY_STD] = np.sqrt(np.diag(P)[3:])
            out[STATE_HEIGHT], out[STATE_FIX_TIME] = s.height, s.time
            lost = t - s.time > self._lost_timeout
            out[STATE_STATUS] = LocalizationStatus.LOST if lost else LocalizationStatus.LOCALIZED
        state.get_mutable_abstract_state(self._state).set_value(s)
        state.get_mutable_discrete_state().set_value(self._out, out)

    def _absorb(self, s: FilterState, fix: np.ndarray, history: PoseHistory) -> FilterState:
        c = self._config
        t_fix, z = float(fix[LOC_FIX_TIME]), np.array(fix[LOC_POSITION])
        X_WC = history.at(t_fix)
        if X_WC is None:
            return replace(s, fix_time=t_fix, rejected=s.rejected + 1)  # no ray to weigh it by
        R = fix_covariance(z, X_WC.translation(), c.lateral_std_per_m, c.depth_std_per_m)
        new_scale = not np.isclose(fix[LOC_HEIGHT], s.height, rtol=1e-6)
        restart = s.x is None or new_scale or s.consecutive_rejections >= c.max_consecutive_rejections
        if restart:
            P = np.zeros((6, 6))
            P[:3, :3] = R
            P[3:, 3:] = c.initial_speed_std**2 * np.eye(3)
            v = np.zeros(3) if s.x is None or not new_scale else s.x[3:]  # the scale moves, not the speed
            return replace(
                s,
                x=np.concatenate([z, v]),
                P=P,
                time=t_fix,
                height=float(fix[LOC_HEIGHT]),
                fix_time=t_fix,
                accepted=s.accepted + 1,
                consecutive_rejections=0,
            )
        x, P = predict(s.x, s.P, t_fix - s.time, c.acceleration_std)
        x, P, accepted, _ = update(x, P, z, R, c.gate)
        if not accepted:
            return replace(
                s,
                fix_time=t_fix,
                rejected=s.rejected + 1,
                consecutive_rejections=s.consecutive_rejections + 1,
            )
        return replace(
            s,
            x=x,
            P=P,
            time=t_fix,
            fix_time=t_fix,
            accepted=s.accepted + 1,
            consecutive_rejections=0,
        )
