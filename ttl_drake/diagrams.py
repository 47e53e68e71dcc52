"""Diagram builders: the same pipeline around a simulated or (later) a hardware vehicle block.

The vehicle block exports the same port names in simulation and on hardware:

==================  ======  ===========================================================
port                dir     meaning
==================  ======  ===========================================================
setpoint            in      flat setpoint [p, v, a, j, yaw, yaw_rate] (control module)
gimbal_command      in      gimbal [yaw, pitch] in world (rad)
vehicle_state       out     12-vector (QuadrotorPlant layout): the navigation estimate
gimbal_angles       out     gimbal [yaw, pitch] in world (rad)
X_WC                out     camera pose (RigidTransform)
color_image         out     the gimbal camera's image (ImageRgba8U)
==================  ======  ===========================================================

The simulated block has two sim-only ports besides: ``query_object`` in (from SceneGraph, for
rendering) and ``geometry_pose`` out (the airframe and camera frames, to SceneGraph).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.examples import QuadrotorPlant
from pydrake.geometry import SceneGraph
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import ConstantValueSource, LogVectorOutput, VectorLogSink
from pydrake.trajectories import PiecewisePolynomial

from ttl_drake import skeleton as sk
from ttl_drake.camera import intrinsic_matrix
from ttl_drake.control.tracking_controller import TrackingController, TrajectorySetpoint
from ttl_drake.motion.human_motion import HumanMotion
from ttl_drake.planning.orbit import orbit_trajectory
from ttl_drake.recording import CameraVideoWriter
from ttl_drake.scenario import Scenario
from ttl_drake.world.gimbal import Gimbal, GimbalAimAtPoint, look_angles
from ttl_drake.world.mannequin import MannequinGeometry
from ttl_drake.world.scene import AddCameraSensor, AddGroundAndProps, AddRenderer, camera_info
from ttl_drake.world.vehicle_geometry import VehicleGeometry

# Signals of the simulation that still come from ground truth rather than the pipeline; each later
# stage (perception, localization, planning) removes its entry.
GROUND_TRUTH_SHORTCUTS = {
    "flight": "scripted orbit about the subject's true start position (planning not yet in the loop)",
    "gimbal_aim": "gimbal pointed at the subject's true skeleton centre (not yet from the image)",
    "subject_position": "the true pelvis position (localization not yet in the loop)",
    "navigation": "vehicle_state is the plant's exact state (no navigation noise)",
}


def initial_vehicle_state(trajectory: PiecewisePolynomial) -> np.ndarray:
    """Hover on the trajectory's first point with its yaw."""
    x0 = np.zeros(12)
    start = trajectory.value(trajectory.start_time()).ravel()
    x0[0:3], x0[5] = start[0:3], start[3]
    return x0


def MakeSimVehicle(scenario: Scenario, scene_graph: SceneGraph, initial_gimbal=(0.0, 0.0)) -> Diagram:
    """QuadrotorPlant + tracking controller + gimbal + camera, behind the vehicle block's ports."""
    builder = DiagramBuilder()
    plant = builder.AddNamedSystem("quadrotor", QuadrotorPlant())
    controller = builder.AddNamedSystem(
        "tracking_controller", TrackingController(plant, period=scenario.vehicle.controller_period)
    )
    gimbal = builder.AddNamedSystem("gimbal", Gimbal(scenario.gimbal, initial_gimbal))
    geometry = builder.AddNamedSystem("vehicle_geometry", VehicleGeometry(scene_graph))
    builder.Connect(plant.get_output_port(0), controller.GetInputPort("state"))
    builder.Connect(controller.GetOutputPort("propeller_forces"), plant.get_input_port(0))
    builder.Connect(plant.get_output_port(0), gimbal.GetInputPort("vehicle_state"))
    builder.Connect(plant.get_output_port(0), geometry.GetInputPort("vehicle_state"))
    builder.Connect(gimbal.GetOutputPort("X_WC"), geometry.GetInputPort("X_WC"))
    sensor = AddCameraSensor(builder, geometry.camera_frame_id, scenario.camera)

    builder.ExportInput(controller.GetInputPort("setpoint"), "setpoint")
    builder.ExportInput(gimbal.GetInputPort("attitude_command"), "gimbal_command")
    builder.ExportInput(sensor.query_object_input_port(), "query_object")
    builder.ExportOutput(plant.get_output_port(0), "vehicle_state")
    builder.ExportOutput(gimbal.GetOutputPort("gimbal_angles"), "gimbal_angles")
    builder.ExportOutput(gimbal.GetOutputPort("X_WC"), "X_WC")
    builder.ExportOutput(sensor.color_image_output_port(), "color_image")
    builder.ExportOutput(sensor.label_image_output_port(), "label_image")
    builder.ExportOutput(geometry.GetOutputPort("geometry_pose"), "geometry_pose")
    diagram = builder.Build()
    diagram.set_name("sim_vehicle")
    return diagram


@dataclass
class SimDiagram:
    """The built diagram and the pieces a caller needs to run it and write the results."""

    diagram: Diagram
    scenario: Scenario
    trajectory: PiecewisePolynomial
    initial_state: np.ndarray
    video_writer: CameraVideoWriter
    loggers: dict[str, VectorLogSink]
    ground_truth_shortcuts: dict[str, str]

    def SetInitialConditions(self, context) -> None:
        vehicle = self.diagram.GetSubsystemByName("vehicle")
        plant = vehicle.GetSubsystemByName("quadrotor")
        plant.GetMyMutableContextFromRoot(context).SetContinuousState(self.initial_state)


def MakeSimDiagram(scenario: Scenario, *, video_filename=None, meshcat=None) -> SimDiagram:
    """The full simulated filming diagram for ``scenario``.

    Args:
        video_filename: where to write the camera video (None: render and time frames only).
        meshcat: a pydrake Meshcat to visualize the scene in, or None.
    """
    builder = DiagramBuilder()
    scene_graph = builder.AddNamedSystem("scene_graph", SceneGraph())
    AddRenderer(scene_graph, scenario.camera, scenario.scene)
    AddGroundAndProps(scene_graph, scenario.scene, scenario.random_seed)

    human = builder.AddNamedSystem("human_motion", HumanMotion(scenario.subject))
    joints0 = human.joints_at(0.0)
    mannequin = builder.AddNamedSystem(
        "mannequin", MannequinGeometry(scene_graph, scenario.subject, joints0, human.clip.stature)
    )
    builder.Connect(human.GetOutputPort("joints_W"), mannequin.GetInputPort("joints_W"))
    builder.Connect(
        mannequin.GetOutputPort("geometry_pose"), scene_graph.get_source_pose_port(mannequin.source_id)
    )

    # Ground-truth flight: orbit the subject's start position, facing the way the subject faces.
    centre = sk.mid_hip(joints0)
    trajectory = orbit_trajectory(centre, sk.facing_heading(joints0), scenario.flight, scenario.duration)
    x0 = initial_vehicle_state(trajectory)
    gimbal0 = look_angles(x0[0:3], joints0.mean(axis=0))

    vehicle = builder.AddNamedSystem("vehicle", MakeSimVehicle(scenario, scene_graph, gimbal0))
    vehicle_geometry = vehicle.GetSubsystemByName("vehicle_geometry")
    builder.Connect(
        vehicle.GetOutputPort("geometry_pose"), scene_graph.get_source_pose_port(vehicle_geometry.source_id)
    )
    builder.Connect(scene_graph.get_query_output_port(), vehicle.GetInputPort("query_object"))

    trajectory_source = builder.AddNamedSystem(
        "flight_plan", ConstantValueSource(AbstractValue.Make(trajectory))
    )
    setpoint = builder.AddNamedSystem("trajectory_setpoint", TrajectorySetpoint())
    builder.Connect(trajectory_source.get_output_port(), setpoint.GetInputPort("trajectory"))
    builder.Connect(setpoint.GetOutputPort("setpoint"), vehicle.GetInputPort("setpoint"))

    aim = builder.AddNamedSystem("gimbal_aim", GimbalAimAtPoint(scenario.gimbal.mount_offset))
    builder.Connect(human.GetOutputPort("skeleton_centre_W"), aim.GetInputPort("target_W"))
    builder.Connect(vehicle.GetOutputPort("vehicle_state"), aim.GetInputPort("vehicle_state"))
    builder.Connect(aim.GetOutputPort("attitude_command"), vehicle.GetInputPort("gimbal_command"))

    info = camera_info(scenario.camera)
    writer = builder.AddNamedSystem(
        "video_writer",
        CameraVideoWriter(
            video_filename,
            scenario.camera.fps,
            intrinsic_matrix(info),
            (info.width(), info.height()),
            scenario.output.overlay_ground_truth,
            scenario.output.video_codec,
        ),
    )
    builder.Connect(vehicle.GetOutputPort("color_image"), writer.GetInputPort("color_image"))
    builder.Connect(vehicle.GetOutputPort("X_WC"), writer.GetInputPort("X_WC"))
    builder.Connect(human.GetOutputPort("joints_W"), writer.GetInputPort("joints_W"))

    period = 1.0 / scenario.output.log_rate
    loggers = {
        "vehicle_state": LogVectorOutput(vehicle.GetOutputPort("vehicle_state"), builder, period),
        "setpoint": LogVectorOutput(setpoint.GetOutputPort("setpoint"), builder, period),
        "gimbal_command": LogVectorOutput(aim.GetOutputPort("attitude_command"), builder, period),
        "gimbal_angles": LogVectorOutput(vehicle.GetOutputPort("gimbal_angles"), builder, period),
        "subject_position_W": LogVectorOutput(human.GetOutputPort("subject_position_W"), builder, period),
        "joints_W": LogVectorOutput(human.GetOutputPort("joints_W"), builder, period),
    }
    for name, logger in loggers.items():
        logger.set_name(f"log_{name}")

    if meshcat is not None:
        from pydrake.geometry import MeshcatVisualizer

        MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat)

    diagram = builder.Build()
    diagram.set_name("ttl_drake_sim")
    return SimDiagram(diagram, scenario, trajectory, x0, writer, loggers, dict(GROUND_TRUTH_SHORTCUTS))
