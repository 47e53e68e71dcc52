"""The pipeline waits for the vehicle: nothing is planned, requested or played before it is engaged,
and each engagement starts from where the vehicle is measured to be (a real copter was once flown
from 2.7 m down to the floor by a plan seeded on the ground before its takeoff)."""

from __future__ import annotations

import numpy as np
from pydrake.systems.analysis import Simulator

from ttl_drake.planning.commands import ScriptedUserCommands
from ttl_drake.planning.messages import ViewpointRequest
from ttl_drake.planning.planner import PlannerConfig, TrajectoryPlanner
from ttl_drake.scenario import Track, View

SUBJECT = np.array([6.0, 0.0, 1.0])


def _state(p, yaw=0.0):
    x = np.zeros(12)
    x[0:3], x[5] = p, yaw
    return x


def test_planner_hovers_at_the_measured_state_until_engaged_then_plans_from_there():
    dut = TrajectoryPlanner(period=0.05, config=PlannerConfig())
    context = dut.CreateDefaultContext()
    engagement = dut.GetInputPort("engagement")
    state = dut.GetInputPort("vehicle_state")
    engagement.FixValue(context, [0.0, np.nan])
    state.FixValue(context, _state([0, 0, 0.05]))  # on the ground
    request = ViewpointRequest(np.array([0.0, -1.2, 0.3]), 0.0, SUBJECT, 1, 0.0)
    dut.GetInputPort("viewpoint_request").FixValue(context, request)
    simulator = Simulator(dut, context)
    simulator.AdvanceTo(1.0)
    status = dut.GetOutputPort("plan_status").Eval(context)
    assert not status.feasible and "not engaged" in status.reason and status.last_request_id == 1
    # Taking off: the hover follows the measured state (never the state at the start).
    state.FixValue(context, _state([0.1, 0, 2.7]))
    simulator.AdvanceTo(1.5)
    trajectory = dut.GetOutputPort("trajectory").Eval(context)
    np.testing.assert_allclose(trajectory.value(1.5).ravel()[:3], [0.1, 0, 2.7])
    # Engaged at 2.7 m: the next request is planned from 2.7 m; the old one stays ignored.
    engagement.FixValue(context, [1.0, 1.5])
    simulator.AdvanceTo(2.0)
    trajectory = dut.GetOutputPort("trajectory").Eval(context)
    np.testing.assert_allclose(trajectory.value(2.0).ravel()[:3], [0.1, 0, 2.7], atol=1e-9)
    later = ViewpointRequest(np.array([0.1, -1.2, 2.7]), 0.0, SUBJECT, 2, 2.0)
    dut.GetInputPort("viewpoint_request").FixValue(context, later)
    simulator.AdvanceTo(2.2)
    trajectory = dut.GetOutputPort("trajectory").Eval(context)
    start = trajectory.value(trajectory.start_time()).ravel()
    assert abs(start[2] - 2.7) < 1e-6 and dut.GetOutputPort("plan_status").Eval(context).feasible
    end = trajectory.value(trajectory.end_time()).ravel()
    np.testing.assert_allclose(end[:3], [0.1, -1.2, 2.7], atol=1e-6)
    assert min(trajectory.value(t)[2, 0] for t in np.linspace(2.0, trajectory.end_time(), 50)) > 2.6


def test_scripted_commands_are_timed_from_the_first_engagement():
    dut = ScriptedUserCommands([View(at=1.0, azimuth_deg=30.0), Track(at=2.0)])
    context = dut.CreateDefaultContext()
    engagement = dut.GetInputPort("engagement")
    engagement.FixValue(context, [0.0, np.nan])
    simulator = Simulator(dut, context)
    simulator.AdvanceTo(3.0)
    assert dut.GetOutputPort("user_command").Eval(context).command_id == -1  # nothing while not ours
    engagement.FixValue(context, [1.0, 3.0])
    simulator.AdvanceTo(3.99)
    assert dut.GetOutputPort("user_command").Eval(context).command_id == -1
    simulator.AdvanceTo(4.01)
    command = dut.GetOutputPort("user_command").Eval(context)
    assert command.command_id == 0 and command.azimuth_deg == 30.0
    engagement.FixValue(context, [0.0, np.nan])  # the pilot took over: the script waits
    simulator.AdvanceTo(6.0)
    assert dut.GetOutputPort("user_command").Eval(context).command_id == 0
    engagement.FixValue(context, [1.0, 6.0])  # engaged again: what fell due plays now
    simulator.AdvanceTo(6.05)
    assert dut.GetOutputPort("user_command").Eval(context).mode == "track"


def test_unconnected_engagement_means_engaged_from_the_start():
    dut = ScriptedUserCommands([View(at=0.5, azimuth_deg=10.0)])
    context = dut.CreateDefaultContext()
    Simulator(dut, context).AdvanceTo(0.51)
    assert dut.GetOutputPort("user_command").Eval(context).command_id == 0
