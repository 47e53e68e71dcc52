"""Structured messages that travel on the planning stages' abstract ports."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# request_id of "no request yet".
NO_REQUEST = -1


def _nan3() -> np.ndarray:
    return np.full(3, np.nan)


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
    """

    camera_position_W: np.ndarray = field(default_factory=_nan3)
    camera_yaw: float = float("nan")
    subject_position_W: np.ndarray = field(default_factory=_nan3)
    request_id: int = NO_REQUEST
    time: float = float("nan")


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
