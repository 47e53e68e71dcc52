"""Structured messages that travel on the planning stages' abstract ports."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

# request_id of "no request yet".
NO_REQUEST = -1


def shared_when_copied(cls):
    """Class decorator for a frozen message: Drake's state copies share it instead of deep-copying.

    Drake copies a system's whole state (each abstract value by ``copy.deepcopy``) before every
    unrestricted update; with the UI's command polls every 5 ms that was ~4 % of the simulation's time
    spent copying values nobody changes. A frozen dataclass whose arrays are read-only (copied
    and locked at construction here) cannot change, so one instance serves every copy.
    """
    original_post_init = getattr(cls, "__post_init__", None)

    def lock_arrays(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, np.ndarray):
                locked = np.array(value)
                locked.setflags(write=False)
                object.__setattr__(self, f.name, locked)
        if original_post_init is not None:
            original_post_init(self)

    cls.__post_init__ = lock_arrays
    cls.__copy__ = lambda self: self
    cls.__deepcopy__ = lambda self, memo: self
    return cls


def _nan3() -> np.ndarray:
    return np.full(3, np.nan)


@shared_when_copied
@dataclass(frozen=True, eq=False)
class ViewpointRequest:
    """A desired camera viewpoint in the world frame (the output of paper Eq. 7 / 9).

    Attributes:
        camera_position_W: (3,) desired camera position, m.
        camera_yaw: desired camera (vehicle) yaw, rad; any multiple of 2 pi (the planner turns the
            short way).
        subject_position_W: (3,) subject position the waypoints orbit (Eq. 10), m.
        request_id: increments with every new user command; ``NO_REQUEST`` (-1) before the first.
        time: when the request was issued, s.
        camera_velocity_W: (3,) velocity to pass the viewpoint with, m/s: the viewpoint's own when
            it moves with a tracked subject (a moving goal); zero: arrive at rest.
        position_time: for a moving goal, when the viewpoint is at ``camera_position_W`` (it
            moves at ``camera_velocity_W`` around then), s; NaN: not given.
    """

    camera_position_W: np.ndarray = field(default_factory=_nan3)
    camera_yaw: float = float("nan")
    subject_position_W: np.ndarray = field(default_factory=_nan3)
    request_id: int = NO_REQUEST
    time: float = float("nan")
    camera_velocity_W: np.ndarray = field(default_factory=lambda: np.zeros(3))
    position_time: float = float("nan")


@shared_when_copied
@dataclass(frozen=True)
class PlanStatus:
    """What the planner did with the latest request.

    Attributes:
        active_request_id: request the commanded trajectory flies to (``NO_REQUEST``: the initial
            hover).
        last_request_id: latest request handled (equals ``active_request_id`` unless it was
            rejected).
        feasible: whether the latest request gave a feasible plan (True for the initial hover).
        iterations: QP solves for the latest request (0 for the hover).
        reason: "ok", "hover", or why the latest request was rejected.
        solver_name: solver of the latest plan ("" for the hover).
        start_time: when the active plan took over (planned at t, in effect from t + latency);
            NaN for the hover and in a rejection's status.
    """

    active_request_id: int = NO_REQUEST
    last_request_id: int = NO_REQUEST
    feasible: bool = True
    iterations: int = 0
    reason: str = "hover"
    solver_name: str = ""
    start_time: float = float("nan")
