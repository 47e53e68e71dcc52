"""The stabilized gimbal: its response law, and a world-fixed aim through airframe manoeuvres."""

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import SceneGraph
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantValueSource, ConstantVectorSource
from pydrake.trajectories import PiecewisePolynomial

from ttl_drake.control.tracking_controller import TrajectorySetpoint
from ttl_drake.diagrams import MakeSimVehicle
from ttl_drake.scenario import GimbalSpec, IdealTracking, Scenario, SimVehicle
from ttl_drake.world.gimbal import camera_rotation, gimbal_step, look_angles


def test_camera_rotation_axes_by_hand():
    # Level, heading +x: optical axis +x, image right is -y (world), image down is -z.
    R = camera_rotation(0.0, 0.0).matrix()
    np.testing.assert_allclose(R[:, 2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R[:, 0], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(R[:, 1], [0, 0, -1], atol=1e-12)
    # Straight down (-90 deg) with heading +y: axis -z and the image top points along +y.
    R = camera_rotation(np.pi / 2, -np.pi / 2).matrix()
    np.testing.assert_allclose(R[:, 2], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(-R[:, 1], [0, 1, 0], atol=1e-12)
    assert np.isclose(np.linalg.det(R), 1.0)


def test_look_angles_by_hand():
    yaw, pitch = look_angles([0, 0, 2], [3, 3, 2 - np.sqrt(18)])
    assert np.isclose(yaw, np.pi / 4) and np.isclose(pitch, -np.pi / 4)


def test_first_order_response_matches_exponential():
    spec = GimbalSpec(time_constant=0.1, max_rate_deg=1e6)
    angles, dt = np.zeros(2), 0.005
    for _ in range(40):  # 0.2 s = two time constants
        angles = gimbal_step(angles, np.array([0.5, -0.3]), spec, dt)
    np.testing.assert_allclose(angles, np.array([0.5, -0.3]) * (1 - np.exp(-2.0)), rtol=1e-9)


def test_rate_limit_and_pitch_limits():
    spec = GimbalSpec(time_constant=0.0, max_rate_deg=100.0, pitch_min_deg=-90, pitch_max_deg=30)
    a = gimbal_step(np.zeros(2), np.array([1.0, 1.0]), spec, 0.01)
    np.testing.assert_allclose(a, np.radians([1.0, 1.0]))  # 100 deg/s for 10 ms
    a = np.zeros(2)
    for _ in range(200):
        a = gimbal_step(a, np.array([0.0, np.radians(80)]), spec, 0.01)
    assert np.isclose(a[1], np.radians(30))  # clamped to the mechanical limit


def test_yaw_takes_the_short_way_round():
    spec = GimbalSpec(time_constant=0.0, max_rate_deg=10.0)
    a = gimbal_step(np.radians([-170.0, 0.0]), np.radians([170.0, 0.0]), spec, 0.1)
    assert np.isclose(np.degrees(a[0]), -171.0)  # through +-180, not 340 deg the long way


def test_non_finite_command_holds():
    a = gimbal_step(np.array([0.2, -0.1]), np.array([np.nan, 0.0]), GimbalSpec(), 0.01)
    np.testing.assert_array_equal(a, [0.2, -0.1])


def _aggressive_trajectory():
    # Side-to-side at 0.8 Hz and fore-aft at 0.55 Hz: ~35 deg of roll and pitch from the controller.
    t = np.linspace(0, 6, 241)
    x = 0.25 * np.sin(2 * np.pi * 0.55 * t)
    y = 0.3 * np.sin(2 * np.pi * 0.8 * t)
    samples = np.vstack([x, y, np.full_like(t, 3.0), 0.4 * np.sin(2 * np.pi * 0.2 * t)])
    return PiecewisePolynomial.CubicWithContinuousSecondDerivatives(
        t, samples, np.zeros((4, 1)), np.zeros((4, 1))
    )


def test_gimbal_holds_world_fixed_aim_through_roll_and_pitch():
    builder = DiagramBuilder()
    scene_graph = builder.AddSystem(SceneGraph())
    command = np.radians([30.0, -20.0])
    # The airframe must tilt hard: no autopilot model, and the safety layer's limits opened up
    # (its 2.5 m/s^2 keeps a real vehicle within ~15 degrees of tilt).
    airframe = SimVehicle(autopilot=IdealTracking(), max_speed=20.0, max_acceleration=20.0, max_jerk=50.0)
    scenario = Scenario(vehicle=airframe)
    trajectory = _aggressive_trajectory()
    x0 = np.zeros(12)
    x0[0:3] = trajectory.value(0).ravel()[:3]
    vehicle = builder.AddSystem(
        MakeSimVehicle(scenario, scene_graph, initial_gimbal=command, initial_state=x0)
    )
    geometry = vehicle.GetSubsystemByName("vehicle_geometry")
    builder.Connect(
        vehicle.GetOutputPort("geometry_pose"), scene_graph.get_source_pose_port(geometry.source_id)
    )
    builder.Connect(scene_graph.get_query_output_port(), vehicle.GetInputPort("query_object"))
    source = builder.AddSystem(ConstantValueSource(AbstractValue.Make(trajectory)))
    setpoint = builder.AddSystem(TrajectorySetpoint())
    builder.Connect(source.get_output_port(), setpoint.GetInputPort("trajectory"))
    builder.Connect(setpoint.GetOutputPort("setpoint"), vehicle.GetInputPort("setpoint"))
    builder.Connect(
        builder.AddSystem(ConstantVectorSource(command)).get_output_port(),
        vehicle.GetInputPort("gimbal_command"),
    )
    diagram = builder.Build()

    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    vehicle.GetSubsystemByName("quadrotor").GetMyMutableContextFromRoot(context).SetContinuousState(x0)
    sg_context = scene_graph.GetMyContextFromRoot(context)
    # The commanded optical axis, worked out by hand from yaw and pitch.
    expected_axis = np.array(
        [np.cos(command[1]) * np.cos(command[0]), np.cos(command[1]) * np.sin(command[0]), np.sin(command[1])]
    )
    max_tilt, max_error = 0.0, 0.0
    for t in np.arange(0.1, 6.0, 0.05):
        simulator.AdvanceTo(t)
        state = vehicle.GetOutputPort("vehicle_state").Eval(vehicle.GetMyContextFromRoot(context))
        max_tilt = max(max_tilt, np.degrees(np.max(np.abs(state[3:5]))))
        query = scene_graph.get_query_output_port().Eval(sg_context)
        X_WC = query.GetPoseInWorld(geometry.camera_frame_id)
        axis = X_WC.rotation().matrix()[:, 2]
        max_error = max(max_error, np.degrees(np.arccos(np.clip(axis @ expected_axis, -1, 1))))
        # Image "up" stays in the vertical plane of the axis: no roll leaks through.
        assert abs(X_WC.rotation().matrix()[2, 0]) < np.sin(np.radians(0.5))
    assert max_tilt > 20.0, "the manoeuvre must actually roll/pitch the airframe"
    assert max_error <= 0.5
