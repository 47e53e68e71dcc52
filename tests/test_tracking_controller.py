"""Tests for ttl_drake.control.tracking_controller.

References are independent of the controller: the plant's own CalcTimeDerivatives, Drake's
RollPitchYaw, finite differences, and the commanded trajectory itself.
"""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from pydrake.examples import QuadrotorPlant
from pydrake.math import RollPitchYaw
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantValueSource, LogVectorOutput
from pydrake.trajectories import PiecewisePolynomial

from ttl_drake.control.tracking_controller import (
    SETPOINT_SIZE,
    TrackingController,
    TrackingGains,
    TrajectorySetpoint,
    attitude_error,
    body_rates_from_rpy_rates,
    desired_attitude,
    desired_body_rates,
    hover_setpoint,
    make_setpoint,
    mixer_matrix,
    rotation_from_rpy,
    setpoint_from_trajectory,
    tracking_forces,
    vehicle_params,
)

# Non-unit constants so that a misplaced kF or kM in the mixer cannot cancel out.
CUSTOM_INERTIA = np.diag([0.0021, 0.0032, 0.0047])


def _custom_plant() -> QuadrotorPlant:
    return QuadrotorPlant(0.9, 0.2, CUSTOM_INERTIA, 1.7, 0.031)


def _plant_derivatives(plant: QuadrotorPlant, state, forces) -> np.ndarray:
    context = plant.CreateDefaultContext()
    context.SetContinuousState(state)
    plant.get_input_port().FixValue(context, forces)
    derivatives = plant.AllocateTimeDerivatives()
    plant.CalcTimeDerivatives(context, derivatives)
    return derivatives.CopyToVector()


@pytest.mark.parametrize("plant", [QuadrotorPlant(), _custom_plant()], ids=["default", "custom"])
def test_mixer_inverse_reproduces_wrench_in_plant_dynamics(plant):
    mixer = mixer_matrix(plant)
    m, g, inertia = plant.m(), plant.g(), plant.inertia()
    rng = np.random.default_rng(0)
    # At rest and level, rpy accelerations equal body angular accelerations and w x Iw = 0.
    level = np.zeros(12)
    level[:3] = [1.0, -2.0, 3.0]
    for _ in range(5):
        wrench = np.array([m * g * rng.uniform(0.5, 1.5), *rng.uniform(-0.05, 0.05, 3)])
        forces = np.linalg.solve(mixer, wrench)
        xdot = _plant_derivatives(plant, level, forces)
        np.testing.assert_allclose(xdot[8], wrench[0] / m - g, atol=1e-12)
        np.testing.assert_allclose(xdot[6:8], 0.0, atol=1e-12)
        np.testing.assert_allclose(xdot[9:12], np.linalg.solve(inertia, wrench[1:]), rtol=1e-12, atol=1e-12)


def test_rotation_helpers_match_drake():
    rng = np.random.default_rng(1)
    for _ in range(5):
        rpy = rng.uniform(-1.2, 1.2, 3)
        rpy_dot = rng.normal(size=3)
        drake_rpy = RollPitchYaw(rpy)
        np.testing.assert_allclose(rotation_from_rpy(rpy), drake_rpy.ToRotationMatrix().matrix(), atol=1e-14)
        np.testing.assert_allclose(
            body_rates_from_rpy_rates(rpy, rpy_dot),
            drake_rpy.CalcAngularVelocityInChildFromRpyDt(rpy_dot),
            atol=1e-14,
        )


def test_attitude_error_is_sine_of_angle_about_axis():
    r_d = rotation_from_rpy([0.2, -0.3, 1.0])
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    angle = 0.4
    # R = R_d Rot(axis, angle): a body-frame rotation away from the desired attitude.
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rot = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
    np.testing.assert_allclose(attitude_error(r_d @ rot, r_d), np.sin(angle) * axis, atol=1e-14)
    np.testing.assert_allclose(attitude_error(r_d, r_d), 0.0, atol=1e-15)


def test_desired_attitude_points_thrust_and_heading():
    force = np.array([2.0, -1.0, 8.0])
    yaw = 0.7
    r_d = desired_attitude(force, yaw)
    np.testing.assert_allclose(r_d.T @ r_d, np.eye(3), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(r_d), 1.0, atol=1e-14)
    np.testing.assert_allclose(r_d[:, 2], force / np.linalg.norm(force), atol=1e-14)
    # Mellinger & Kumar's construction: the heading x_C lies in the body x-z plane, ahead of x_B.
    x_c = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    np.testing.assert_allclose(r_d[:, 1] @ x_c, 0.0, atol=1e-14)
    assert r_d[:, 0] @ x_c > 0.9


def test_desired_body_rates_match_finite_difference_of_desired_attitude():
    mass, gravity = 0.775, 9.81

    def flat(t):
        """Force m (a + g), jerk, yaw and yaw rate of a closed-form flat output."""
        acc = np.array([1.5 * np.sin(1.3 * t), -2.0 * np.cos(0.9 * t), 0.8 * np.sin(2.0 * t)])
        jerk = np.array([1.95 * np.cos(1.3 * t), 1.8 * np.sin(0.9 * t), 1.6 * np.cos(2.0 * t)])
        yaw, yaw_rate = 0.5 + 0.9 * np.sin(0.7 * t), 0.63 * np.cos(0.7 * t)
        return mass * (acc + [0.0, 0.0, gravity]), jerk, yaw, yaw_rate

    def attitude_at(t):
        force, _, yaw, _ = flat(t)
        return desired_attitude(force, yaw)

    h = 1e-5
    for t in (0.0, 0.8, 2.1, 3.7):
        force, jerk, yaw, yaw_rate = flat(t)
        r_d = attitude_at(t)
        # R_d^T dR_d/dt = [w]x, with w in the desired frame.
        skew = r_d.T @ (attitude_at(t + h) - attitude_at(t - h)) / (2 * h)
        expected = np.array([skew[2, 1], skew[0, 2], skew[1, 0]])
        np.testing.assert_allclose(
            desired_body_rates(r_d, force, jerk, yaw, yaw_rate, mass), expected, atol=1e-7
        )


@pytest.mark.parametrize("plant", [QuadrotorPlant(), _custom_plant()], ids=["default", "custom"])
def test_hover_forces_at_equilibrium(plant):
    params = vehicle_params(plant)
    for yaw in (0.0, 1.0, -2.5):
        p = np.array([1.0, -2.0, 3.0])
        state = np.zeros(12)
        state[:3] = p
        state[5] = yaw
        forces = tracking_forces(state, hover_setpoint(p, yaw), params, TrackingGains())
        np.testing.assert_allclose(forces, plant.m() * plant.g() / (4 * plant.force_constant()), atol=1e-6)
        np.testing.assert_allclose(_plant_derivatives(plant, state, forces), 0.0, atol=1e-9)


def _build_closed_loop(trajectory, x0, period=1 / 250, log_period=0.01):
    builder = DiagramBuilder()
    plant = builder.AddSystem(QuadrotorPlant())
    controller = builder.AddSystem(TrackingController(plant, period))
    setpoint = builder.AddSystem(TrajectorySetpoint())
    source = builder.AddSystem(ConstantValueSource(AbstractValue.Make(trajectory)))
    builder.Connect(source.get_output_port(), setpoint.get_trajectory_input_port())
    builder.Connect(setpoint.get_setpoint_output_port(), controller.get_setpoint_input_port())
    builder.Connect(plant.get_output_port(), controller.get_state_input_port())
    builder.Connect(controller.get_propeller_forces_output_port(), plant.get_input_port())
    state_log = LogVectorOutput(plant.get_output_port(), builder, log_period)
    force_log = LogVectorOutput(controller.get_propeller_forces_output_port(), builder, log_period)
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    plant.GetMyMutableContextFromRoot(context).SetContinuousState(x0)
    simulator.get_mutable_integrator().set_target_accuracy(1e-3)
    return simulator, plant, controller, state_log, force_log


def _wrap(angle):
    return np.angle(np.exp(1j * np.asarray(angle)))


def test_hover_converges_from_offset_start():
    p, yaw = np.array([1.0, 2.0, 3.0]), 0.3
    trajectory = PiecewisePolynomial(np.r_[p, yaw].reshape(4, 1))
    x0 = np.zeros(12)
    x0[:3] = p + [0.5, 0.0, 0.0]
    x0[5] = yaw + np.deg2rad(20.0)
    simulator, plant, controller, state_log, force_log = _build_closed_loop(trajectory, x0)
    simulator.AdvanceTo(6.0)
    context = simulator.get_context()
    states = state_log.FindLog(context).data()
    forces = force_log.FindLog(context).data()
    final = states[:, -1]
    np.testing.assert_allclose(final[:3], p, atol=1e-4)
    assert abs(_wrap(final[5] - yaw)) < 1e-4
    np.testing.assert_allclose(final[6:], 0.0, atol=1e-4)
    np.testing.assert_allclose(forces[:, -1], plant.m() * plant.g() / 4, atol=1e-6)
    max_force = controller.gains.max_force_ratio * plant.m() * plant.g() / 4
    assert np.all(forces >= 0.0) and np.all(forces <= max_force + 1e-12)


def _smootherstep(u):
    u = np.clip(u, 0.0, 1.0)
    return u**3 * (10.0 - 15.0 * u + 6.0 * u**2)


def _smootherstep_integral(u):
    """Integral of the smootherstep from 0 to u (continued with slope 1 past u = 1)."""
    uc = np.clip(u, 0.0, 1.0)
    return uc**6 - 3.0 * uc**5 + 2.5 * uc**4 + np.maximum(u - 1.0, 0.0)


def _circle_trajectory(radius=3.0, speed=1.5, duration=15.0, ramp=3.0, climb=1.5, knot_step=0.1):
    """A circle flown at ``speed`` with smooth speed ramps at both ends, a smooth climb, and the
    yaw facing the circle's centre (a 1.2-turn yaw sweep), as a C2 cubic spline."""
    t = np.linspace(0.0, duration, round(duration / knot_step) + 1)
    arc = (
        speed
        * ramp
        * (_smootherstep_integral(t / ramp) - _smootherstep_integral((t - duration + ramp) / ramp))
    )
    phase = arc / radius
    samples = np.vstack(
        [
            radius * np.cos(phase),
            radius * np.sin(phase),
            1.0 + climb * _smootherstep(t / duration),
            phase + np.pi,
        ]
    )
    zero = np.zeros((4, 1))
    return PiecewisePolynomial.CubicWithContinuousSecondDerivatives(t, samples, zero, zero)


def test_tracks_circle_at_1_5_m_per_s():
    trajectory = _circle_trajectory()
    times = np.linspace(trajectory.start_time(), trajectory.end_time(), 1501)
    speeds = [np.linalg.norm(trajectory.EvalDerivative(t, 1)[:3, 0]) for t in times]
    assert 1.48 <= max(speeds) <= 1.55

    start = trajectory.value(0.0)[:, 0]
    x0 = np.zeros(12)
    x0[:3] = start[:3]
    x0[5] = start[3]
    simulator, _, controller, state_log, _ = _build_closed_loop(trajectory, x0)
    simulator.AdvanceTo(trajectory.end_time())
    log = state_log.FindLog(simulator.get_context())
    reference = np.array([trajectory.value(t)[:, 0] for t in log.sample_times()])
    position_error = np.linalg.norm(log.data()[:3].T - reference[:, :3], axis=1)
    yaw_error = _wrap(log.data()[5] - reference[:, 3])
    rms = np.sqrt(np.mean(position_error**2))
    assert rms <= 0.05, f"RMS position error {rms:.4f} m"
    assert position_error.max() <= 0.05
    assert np.abs(yaw_error).max() <= np.deg2rad(2.0)
    rejected = controller.get_rejected_sample_count_output_port().Eval(
        controller.GetMyContextFromRoot(simulator.get_context())
    )
    assert rejected[0] == 0


def test_non_finite_samples_hold_last_command():
    plant = QuadrotorPlant()
    controller = TrackingController(plant)
    context = controller.CreateDefaultContext()
    forces_port = controller.get_propeller_forces_output_port()
    rejected_port = controller.get_rejected_sample_count_output_port()
    np.testing.assert_allclose(forces_port.Eval(context), plant.m() * plant.g() / 4)

    def step(state, setpoint):
        controller.get_state_input_port().FixValue(context, state)
        controller.get_setpoint_input_port().FixValue(context, setpoint)
        context.SetDiscreteState(controller.EvalUniquePeriodicDiscreteUpdate(context))
        return forces_port.Eval(context).copy(), rejected_port.Eval(context)[0]

    state = np.zeros(12)
    state[:3] = [0.1, -0.2, 0.9]
    state[9] = 0.3
    setpoint = hover_setpoint([0.0, 0.0, 1.0], 0.2)
    finite_forces, rejected = step(state, setpoint)
    assert rejected == 0 and np.all(np.isfinite(finite_forces))
    assert not np.allclose(finite_forces, plant.m() * plant.g() / 4)

    nan_state = state.copy()
    nan_state[4] = np.nan
    forces, rejected = step(nan_state, setpoint)
    np.testing.assert_array_equal(forces, finite_forces)
    assert rejected == 1
    inf_setpoint = setpoint.copy()
    inf_setpoint[SETPOINT_SIZE - 1] = np.inf
    forces, rejected = step(state, inf_setpoint)
    np.testing.assert_array_equal(forces, finite_forces)
    assert rejected == 2

    # Finite samples resume control.
    forces, rejected = step(state, setpoint)
    np.testing.assert_allclose(forces, finite_forces)
    assert rejected == 2


def test_controller_rejects_non_positive_period():
    with pytest.raises(ValueError):
        TrackingController(QuadrotorPlant(), period=0.0)


def test_trajectory_setpoint_evaluates_and_clamps():
    breaks = [1.0, 2.0, 4.0]
    samples = np.array([[0.0, 1.0, 3.0], [0.0, -1.0, 0.5], [1.0, 1.5, 2.0], [0.0, 0.4, 1.0]])
    trajectory = PiecewisePolynomial.CubicWithContinuousSecondDerivatives(
        breaks, samples, np.ones((4, 1)), np.zeros((4, 1))
    )
    system = TrajectorySetpoint()
    context = system.CreateDefaultContext()
    system.get_trajectory_input_port().FixValue(context, AbstractValue.Make(trajectory))

    def output_at(t):
        context.SetTime(t)
        return system.get_setpoint_output_port().Eval(context)

    t = 2.7
    expected = make_setpoint(
        trajectory.value(t)[:3, 0],
        trajectory.EvalDerivative(t, 1)[:3, 0],
        trajectory.EvalDerivative(t, 2)[:3, 0],
        trajectory.EvalDerivative(t, 3)[:3, 0],
        trajectory.value(t)[3, 0],
        trajectory.EvalDerivative(t, 1)[3, 0],
    )
    np.testing.assert_allclose(output_at(t), expected, atol=1e-12)
    # At the start the clamped end condition gives unit velocity; before it, the point is held.
    np.testing.assert_allclose(output_at(1.0)[3:6], 1.0, atol=1e-12)
    np.testing.assert_allclose(output_at(0.0), hover_setpoint(samples[:3, 0], samples[3, 0]), atol=1e-12)
    np.testing.assert_allclose(output_at(10.0), hover_setpoint(samples[:3, -1], samples[3, -1]), atol=1e-12)


def test_trajectory_setpoint_rejects_wrong_shape():
    with pytest.raises(ValueError):
        setpoint_from_trajectory(PiecewisePolynomial(np.zeros((3, 1))), 0.0)
    with pytest.raises(ValueError):
        setpoint_from_trajectory(PiecewisePolynomial(), 0.0)
