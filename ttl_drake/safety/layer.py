"""``SafetyLayer``: the block between the planner and a simulated vehicle's autopilot.

It streams what ``ttl-drake fly`` streams to a real autopilot: every ``1 / stream_rate`` seconds
one target of the "carrot" (``limit_setpoint``: one smooth motion following the plan inside the
altitude band, the geofence and the keep-out, within the speed, acceleration and yaw-rate limits),
from the vehicle's measured state at the start. So the simulated autopilot receives the same kind
of targets as the real one, at the same rate, under the same rules.

.. pydrake_system::

    name: SafetyLayer
    input_ports:
    - setpoint
    - vehicle_state
    - subject_position_W
    output_ports:
    - target
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from ttl_drake.control.tracking_controller import SETPOINT_SIZE, make_setpoint
from ttl_drake.safety.limits import SafeTarget, SafetyLimits, limit_setpoint

# Discrete state: the carrot's p, v, a, yaw, yaw rate, and whether it has started.
_P, _V, _A, _YAW, _YAW_RATE, _STARTED = slice(0, 3), slice(3, 6), slice(6, 9), 9, 10, 11
_SIZE = 12


class SafetyLayer(LeafSystem):
    """Streams the limited targets (see the module docstring); ``interventions`` lists, for each
    stretch of time a limit changed the request, (start, end, reasons)."""

    def __init__(self, limits: SafetyLimits, stream_rate: float = 20.0, offset: float = 0.0):
        super().__init__()
        if not stream_rate > 0.0:
            raise ValueError(f"stream_rate must be positive, got {stream_rate}")
        self._limits = limits
        self._dt = 1.0 / stream_rate
        self._setpoint = self.DeclareVectorInputPort("setpoint", SETPOINT_SIZE)
        self._vehicle_state = self.DeclareVectorInputPort("vehicle_state", 12)
        self._subject = self.DeclareVectorInputPort("subject_position_W", 3)
        self._state = self.DeclareDiscreteState(_SIZE)
        self.DeclareInitializationDiscreteUpdateEvent(self._initialize)
        self.DeclarePeriodicDiscreteUpdateEvent(self._dt, offset, self._update)
        self.DeclareVectorOutputPort(
            "target", BasicVector(SETPOINT_SIZE), self._calc_target, prerequisites_of_calc={self.xd_ticket()}
        )
        self.interventions: list[list] = []

    def _update(self, context, discrete_state):
        x = context.get_discrete_state(self._state).get_value()
        state = self._vehicle_state.Eval(context)
        subject = self._subject.Eval(context) if self._subject.HasValue(context) else None
        previous = None
        if x[_STARTED] > 0.5:
            previous = SafeTarget(
                x[_P].copy(), x[_V].copy(), x[_A].copy(), float(x[_YAW]), float(x[_YAW_RATE])
            )
        target = limit_setpoint(
            self._setpoint.Eval(context),
            previous,
            state[0:3],
            float(state[5]),
            self._limits,
            self._dt,
            subject if subject is not None and np.all(np.isfinite(subject)) else None,
            state[6:9],
        )
        self._record(context.get_time(), target.limited)
        out = np.empty(_SIZE)
        out[_P], out[_V], out[_A] = target.position, target.velocity, target.acceleration
        out[_YAW], out[_YAW_RATE], out[_STARTED] = target.yaw, target.yaw_rate, 1.0
        discrete_state.set_value(self._state, out)

    def _initialize(self, context, discrete_state):
        # Until the first update: hold where the vehicle is (the first update starts from there).
        state = self._vehicle_state.Eval(context)
        out = np.zeros(_SIZE)
        out[_P], out[_YAW] = state[0:3], state[5]
        discrete_state.set_value(self._state, out)

    def _record(self, t: float, reasons: tuple[str, ...]) -> None:
        # One row per stretch with the same reasons (a new row when they change or stop).
        last = self.interventions[-1] if self.interventions else None
        if reasons and last is not None and last[2] == list(reasons) and t - last[1] <= 1.5 * self._dt:
            last[1] = t
        elif reasons:
            self.interventions.append([t, t, list(reasons)])

    def _calc_target(self, context, output):
        x = context.get_discrete_state(self._state).get_value()
        output.SetFromVector(
            make_setpoint(x[_P], x[_V], x[_A], yaw=float(x[_YAW]), yaw_rate=float(x[_YAW_RATE]))
        )


def interventions_summary(interventions: list[list]) -> dict:
    """Seconds each reason changed the request, and the stretches (for the timeline)."""
    seconds: dict[str, float] = {}
    for start, end, reasons in interventions:
        for reason in reasons:
            seconds[reason] = seconds.get(reason, 0.0) + (end - start)
    return {
        "seconds_by_reason": {k: round(v, 2) for k, v in sorted(seconds.items())},
        "stretches": [[round(a, 2), round(b, 2), r] for a, b, r in interventions[:200]],
        "count": len(interventions),
    }
