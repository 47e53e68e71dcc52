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
engagement          out     [engaged (1/0), engaged_since]: when the vehicle is ours to fly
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
from pydrake.systems.primitives import (
    ConstantValueSource,
    ConstantVectorSource,
    LogVectorOutput,
    VectorLogSink,
    ZeroOrderHold,
)
from pydrake.trajectories import PiecewisePolynomial

from ttl_drake import skeleton as sk
from ttl_drake.budgets import STAGES, Budgets, ResolveBudgets
from ttl_drake.camera import intrinsic_matrix
from ttl_drake.control.autopilot_model import AutopilotPositionControl
from ttl_drake.control.gimbal_aim import GimbalAim
from ttl_drake.control.tracking_controller import TrackingController, TrajectorySetpoint
from ttl_drake.geometry import rotation_z
from ttl_drake.localization.camera_pose_history import CameraPoseHistory
from ttl_drake.localization.localizer import LOC_SIZE, SCALE_SIZE, ScaleEstimator, SubjectLocalizer
from ttl_drake.localization.scale_math import DEFAULT_NAV_SIGMA
from ttl_drake.localization.subject_filter import SubjectStateEstimator
from ttl_drake.motion.human_motion import HumanMotion
from ttl_drake.perception.detector import ProjectedKeypointDetector, SkeletonDetector2D
from ttl_drake.perception.lifter import PoseLifter
from ttl_drake.perception.messages import Skeleton2d, Skeleton3d
from ttl_drake.planning.commands import ScriptedUserCommands
from ttl_drake.planning.messages import PlanStatus, ViewpointRequest
from ttl_drake.planning.min_snap import KinematicLimits
from ttl_drake.planning.orbit import orbit_trajectory
from ttl_drake.planning.planner import FollowerTiming, PlannerConfig, TrajectoryPlanner
from ttl_drake.planning.viewpoint import ViewpointLimits
from ttl_drake.planning.viewpoint_mapper import MapperState, ViewpointMapper
from ttl_drake.recording import AbstractLogger, CameraVideoWriter
from ttl_drake.safety.layer import SafetyLayer
from ttl_drake.safety.limits import SafetyLimits
from ttl_drake.scenario import BlazePoseDetector, IdealTracking, Scenario, ScriptedOrbit, video_format
from ttl_drake.world.gimbal import Gimbal, GimbalAimAtPoint, look_angles
from ttl_drake.world.mannequin import MannequinGeometry
from ttl_drake.world.scene import AddCameraSensor, AddGroundAndProps, AddRenderer, camera_info
from ttl_drake.world.vehicle_geometry import VehicleGeometry

# Spacing of same-period events along the pipeline: a stage samples just after its input's
# release, and its own result is released just after it is computed (or after its latency).
_EPSILON = 1e-4


def initial_vehicle_state(trajectory: PiecewisePolynomial) -> np.ndarray:
    """Hover on the trajectory's first point with its yaw."""
    x0 = np.zeros(12)
    start = trajectory.value(trajectory.start_time()).ravel()
    x0[0:3], x0[5] = start[0:3], start[3]
    return x0


def MakeSimVehicle(
    scenario: Scenario, scene_graph: SceneGraph, initial_gimbal=(0.0, 0.0), initial_state=None
) -> Diagram:
    """Safety layer + autopilot model + QuadrotorPlant with its tracking controller + gimbal +
    camera, behind the vehicle block's ports (the MAVLink vehicle's: ``setpoint`` and
    ``subject_position_W`` in; ``target``, the stream as sent, out)."""
    spec = scenario.vehicle
    x0 = np.zeros(12) if initial_state is None else np.asarray(initial_state, float)
    builder = DiagramBuilder()
    plant = builder.AddNamedSystem("quadrotor", QuadrotorPlant())
    controller = builder.AddNamedSystem(
        "tracking_controller", TrackingController(plant, period=spec.controller_period)
    )
    safety = builder.AddNamedSystem(
        "safety_layer", SafetyLayer(SafetyLimits.FromSpec(spec, x0[0:2]), stream_rate=spec.stream_rate_hz)
    )
    builder.Connect(plant.get_output_port(0), safety.GetInputPort("vehicle_state"))
    builder.ExportInput(safety.GetInputPort("setpoint"), "setpoint")
    builder.ExportInput(safety.GetInputPort("subject_position_W"), "subject_position_W")
    builder.ExportOutput(safety.GetOutputPort("target"), "target")
    if isinstance(spec.autopilot, IdealTracking):
        builder.Connect(safety.GetOutputPort("target"), controller.GetInputPort("setpoint"))
    else:
        autopilot = builder.AddNamedSystem(
            "autopilot",
            AutopilotPositionControl(
                spec.autopilot,
                x0[0:3],
                float(x0[5]),
                max_speed=spec.max_speed,
                max_acceleration=spec.max_acceleration,
                stream_rate=spec.stream_rate_hz,
            ),
        )
        builder.Connect(safety.GetOutputPort("target"), autopilot.GetInputPort("target"))
        builder.Connect(autopilot.GetOutputPort("setpoint"), controller.GetInputPort("setpoint"))
    gimbal = builder.AddNamedSystem("gimbal", Gimbal(scenario.gimbal, initial_gimbal))
    geometry = builder.AddNamedSystem("vehicle_geometry", VehicleGeometry(scene_graph))
    builder.Connect(plant.get_output_port(0), controller.GetInputPort("state"))
    builder.Connect(controller.GetOutputPort("propeller_forces"), plant.get_input_port(0))
    builder.Connect(plant.get_output_port(0), gimbal.GetInputPort("vehicle_state"))
    builder.Connect(plant.get_output_port(0), geometry.GetInputPort("vehicle_state"))
    builder.Connect(gimbal.GetOutputPort("X_WC"), geometry.GetInputPort("X_WC"))
    sensor = AddCameraSensor(builder, geometry.camera_frame_id, scenario.camera)
    # The simulated vehicle is ours to fly from t = 0 (a real one from its engagement).
    engaged = builder.AddNamedSystem("engagement", ConstantVectorSource(np.array([1.0, 0.0])))
    builder.ExportOutput(engaged.get_output_port(), "engagement")

    builder.ExportInput(gimbal.GetInputPort("attitude_command"), "gimbal_command")
    builder.ExportInput(sensor.query_object_input_port(), "query_object")
    # The video's own camera when it is smaller: the full-resolution image is then rendered only
    # when the detector samples it.
    video_size, _ = video_format(scenario.output, scenario.camera)
    video = sensor
    if tuple(video_size) != (scenario.camera.width, scenario.camera.height):
        video = AddCameraSensor(
            builder, geometry.camera_frame_id, scenario.camera, size=video_size, name="video_camera"
        )
        builder.ConnectInput("query_object", video.query_object_input_port())
    builder.ExportOutput(plant.get_output_port(0), "vehicle_state")
    builder.ExportOutput(gimbal.GetOutputPort("gimbal_angles"), "gimbal_angles")
    builder.ExportOutput(gimbal.GetOutputPort("X_WC"), "X_WC")
    builder.ExportOutput(sensor.color_image_output_port(), "color_image")
    builder.ExportOutput(video.color_image_output_port(), "video_image")
    builder.ExportOutput(sensor.label_image_output_port(), "label_image")
    builder.ExportOutput(geometry.GetOutputPort("geometry_pose"), "geometry_pose")
    diagram = builder.Build()
    diagram.set_name("sim_vehicle")
    return diagram


def StageTimes(budgets: Budgets) -> dict[str, tuple[float, float]]:
    """(compute offset, release offset) of each stage in the pipeline's order.

    A stage samples its inputs just after the previous stage's result is released and its own
    result is released ``latency`` later (the Manifold runs one stage after another on each frame).

    A stage that runs back to back (latency = period: the detector) is released 2 epsilon before
    its next sample, not at it: the two periodic events' times are computed apart (offset + n
    period) and rounding decides which comes first when they are due together, so the release
    sometimes showed the new sample at once and the one before it was never released.
    """
    times, t = {}, 0.0
    for name in STAGES:
        stage = budgets.stage(name)
        if stage.period <= 3 * _EPSILON:
            raise ValueError(f"budget.{name}: period {stage.period} s is too short (> {3 * _EPSILON} s)")
        latency = min(max(stage.latency, _EPSILON), stage.period - 2 * _EPSILON)
        times[name] = (t, t + latency)
        t = times[name][1] + _EPSILON
    return times


@dataclass
class SimDiagram:
    """The built diagram and the pieces a caller needs to run it and write the results."""

    diagram: Diagram
    scenario: Scenario
    initial_state: np.ndarray
    video_writer: CameraVideoWriter
    loggers: dict[str, VectorLogSink]
    abstract_loggers: dict[str, AbstractLogger]
    ground_truth_shortcuts: dict[str, str]
    budgets: Budgets
    stage_times: dict[str, tuple[float, float]]
    trajectory: PiecewisePolynomial | None = None  # the scripted orbit, if that is the flight

    def SetInitialConditions(self, context) -> None:
        vehicle = self.diagram.GetSubsystemByName("vehicle")
        plant = vehicle.GetSubsystemByName("quadrotor")
        plant.GetMyMutableContextFromRoot(context).SetContinuousState(self.initial_state)


def _launch_state(scenario: Scenario, joints0: np.ndarray) -> np.ndarray:
    """Hover at the scenario's launch point, nose toward the subject."""
    f = scenario.flight
    centre = sk.mid_hip(joints0)
    heading = sk.facing_heading(joints0) + np.radians(f.start_azimuth_deg)
    p = centre + rotation_z(heading) @ np.array([f.start_distance, 0.0, 0.0])
    p[2] = f.start_altitude
    x0 = np.zeros(12)
    x0[0:3] = p
    x0[5] = np.arctan2(*(centre - p)[[1, 0]])
    return x0


def _log_abstract(builder, name, port, model, period, offset) -> AbstractLogger:
    """Records a structured signal once per ``period``, at ``offset`` (just after it changes)."""
    logger = builder.AddNamedSystem(f"log_{name}", AbstractLogger(AbstractValue.Make(model), period, offset))
    builder.Connect(port, logger.get_input_port())
    return logger


def _release(builder, name, port, period, offset, model=None, size=None):
    """A zero-order hold that makes a stage's result visible at its release time."""
    hold = ZeroOrderHold(period, model, offset) if model is not None else ZeroOrderHold(period, size, offset)
    hold = builder.AddNamedSystem(f"{name}_release", hold)
    builder.Connect(port, hold.get_input_port())
    return hold.get_output_port()


# Inputs a user-command source (e.g. the browser UI) may declare; MakeSimDiagram connects each
# one it has to the diagram's signal of that name.
USER_SOURCE_INPUTS = (
    "camera_pose_history",
    "color_image",
    "joints_2d",
    "pose_3d_normalized",
    "scale",
    "localization",
    "mapper_state",
    "plan_status",
    "link_status",  # a real flight only
)


@dataclass
class Pipeline:
    """The onboard pipeline's signals, as wired by _AddPipeline."""

    joints_2d: object
    pose_3d: object
    scale: object
    localization: object  # the localizer's raw per-frame fixes
    subject: object  # what the flight uses: the filtered fixes predicted to now, or the raw ones
    subject_state: object | None  # the filter's full state (None without the filter)
    setpoint: object  # the TrajectorySetpoint system
    aim: object  # the gimbal aim system
    abstract_loggers: dict
    shortcuts: dict


def _AddPipeline(
    builder, scenario: Scenario, budgets, times, vehicle, gimbal0, human=None, orbit=None, user_commands=None
):
    """Perception -> localization -> viewpoint -> planning -> setpoint and gimbal aim, around a
    vehicle block (simulated or hardware). ``human`` (simulation only) feeds the projected
    detector and the scripted orbit's ground-truth aim; ``orbit`` selects the scripted flight."""
    info = camera_info(scenario.camera)
    K = intrinsic_matrix(info)
    fov = np.radians(scenario.camera.fov_y_deg)
    scripted = orbit is not None
    # --- Perception (paper Sec. III-A) -------------------------------------------------------
    detector_spec = scenario.perception.detector
    b = budgets.detector
    if isinstance(detector_spec, BlazePoseDetector):
        processing = (scenario.camera.processing_width, scenario.camera.processing_height)
        detector = builder.AddNamedSystem(
            "detector",
            SkeletonDetector2D(
                b.period,
                detector_spec.mode,
                processing,
                offset=times["detector"][0],
                track=detector_spec.track,
                threads=detector_spec.threads or None,
            ),
        )
        builder.Connect(vehicle.GetOutputPort("color_image"), detector.GetInputPort("color_image"))
    else:
        detector = builder.AddNamedSystem(
            "detector",
            ProjectedKeypointDetector(
                K,
                (info.width(), info.height()),
                b.period,
                pixel_noise_std=detector_spec.noise_px,
                dropout_probability=detector_spec.dropout,
                outlier_probability=detector_spec.outlier_probability,
                outlier_magnitude=detector_spec.outlier_px,
                seed=scenario.random_seed,
                offset=times["detector"][0],
            ),
        )
        builder.Connect(human.GetOutputPort("joints_W"), detector.GetInputPort("joints_W"))
        builder.Connect(vehicle.GetOutputPort("X_WC"), detector.GetInputPort("X_WC"))
    joints_2d = _release(
        builder,
        "detector",
        detector.GetOutputPort("joints_2d"),
        b.period,
        times["detector"][1],
        AbstractValue.Make(Skeleton2d()),
    )
    lifter = builder.AddNamedSystem(
        "lifter",
        PoseLifter(
            scenario.perception.lifter_weights or None,
            period=budgets.lifter.period,
            offset=times["lifter"][0],
        ),
    )
    builder.Connect(joints_2d, lifter.GetInputPort("joints_2d"))
    pose_3d = _release(
        builder,
        "lifter",
        lifter.GetOutputPort("pose_3d_normalized"),
        budgets.lifter.period,
        times["lifter"][1],
        AbstractValue.Make(Skeleton3d()),
    )

    # --- Localization (Sec. III-B, III-C) ----------------------------------------------------
    loc_spec = scenario.localization
    history = builder.AddNamedSystem(
        "camera_pose_history",
        CameraPoseHistory(
            scenario.gimbal.mount_offset,
            loc_spec.nav_period,
            # The lifter looks up every frame of its window, up to W frame periods and the
            # pipeline's latency ago; 3 s did not cover a slow detector's window.
            horizon=max(3.0, (lifter.window + 2) * budgets.detector.period + 1.0),
            noise_std=loc_spec.nav_noise_std,
            seed=scenario.random_seed,
        ),
    )
    builder.Connect(vehicle.GetOutputPort("vehicle_state"), history.GetInputPort("vehicle_state"))
    builder.Connect(vehicle.GetOutputPort("gimbal_angles"), history.GetInputPort("gimbal_angles"))
    # The lifter reads the camera's attitude at each frame's capture time (which way is up).
    builder.Connect(history.GetOutputPort("camera_pose_history"), lifter.GetInputPort("camera_pose_history"))
    scale = builder.AddNamedSystem(
        "scale_estimator",
        ScaleEstimator(
            K,
            budgets.scale.period,
            loc_spec.window_size,
            loc_spec.window_duration,
            loc_spec.method,
            times["scale"][0],
            # The scale estimator weighs the navigation's noise: the simulated noise when there
            # is any, else what a GNSS/EKF position is good for between frames.
            nav_sigma=max(loc_spec.nav_noise_std, DEFAULT_NAV_SIGMA),
        ),
    )
    builder.Connect(pose_3d, scale.GetInputPort("pose_3d_normalized"))
    builder.Connect(history.get_output_port(), scale.GetInputPort("camera_pose_history"))
    scale_out = _release(
        builder,
        "scale",
        scale.GetOutputPort("scale"),
        budgets.scale.period,
        times["scale"][1],
        size=SCALE_SIZE,
    )
    localizer = builder.AddNamedSystem(
        "subject_localizer",
        SubjectLocalizer(K, budgets.localization.period, loc_spec.lost_timeout, times["localization"][0]),
    )
    builder.Connect(pose_3d, localizer.GetInputPort("pose_3d_normalized"))
    builder.Connect(history.get_output_port(), localizer.GetInputPort("camera_pose_history"))
    builder.Connect(scale_out, localizer.GetInputPort("scale"))
    localization = _release(
        builder,
        "localization",
        localizer.GetOutputPort("localization"),
        budgets.localization.period,
        times["localization"][1],
        size=LOC_SIZE,
    )
    subject, subject_state = localization, None
    if loc_spec.subject_filter:
        # Runs between the localization's release and the viewpoint stage (negligible compute).
        estimator = builder.AddNamedSystem(
            "subject_state_estimator",
            SubjectStateEstimator(
                budgets.localization.period,
                lost_timeout=loc_spec.lost_timeout,
                offset=times["localization"][1] + 0.5 * _EPSILON,
            ),
        )
        builder.Connect(localization, estimator.GetInputPort("localization"))
        builder.Connect(history.get_output_port(), estimator.GetInputPort("camera_pose_history"))
        subject = estimator.GetOutputPort("localization")
        subject_state = estimator.GetOutputPort("subject_state")

    # --- Flight: scripted ground-truth orbit, or the through-the-lens loop (Sec. IV) ---------
    setpoint = builder.AddNamedSystem("trajectory_setpoint", TrajectorySetpoint())
    abstract_loggers = {}
    if scripted:
        source = builder.AddNamedSystem("flight_plan", ConstantValueSource(AbstractValue.Make(orbit)))
        builder.Connect(source.get_output_port(), setpoint.GetInputPort("trajectory"))
        aim = builder.AddNamedSystem("gimbal_aim", GimbalAimAtPoint(scenario.gimbal.mount_offset))
        builder.Connect(human.GetOutputPort("skeleton_centre_W"), aim.GetInputPort("target_W"))
        builder.Connect(vehicle.GetOutputPort("vehicle_state"), aim.GetInputPort("vehicle_state"))
        shortcuts = {
            "flight": "scripted orbit about the subject's true start position (flight: !ScriptedOrbit)",
            "gimbal_aim": "gimbal pointed at the subject's true skeleton centre (flight: !ScriptedOrbit)",
        }
    else:
        f = scenario.flight
        source = user_commands if user_commands is not None else ScriptedUserCommands(f.commands)
        commands = builder.AddNamedSystem("user_commands", source)
        # An interactive source (the browser UI) latches clicks on a grid of its own: the mapper
        # and the planner then poll on that grid too, so a click is planned within a few polls
        # instead of waiting for the next camera frame. A scripted source keeps the once-a-frame
        # pipeline (extra events cost simulation time: ~9 % at the UI's 10 ms poll).
        poll = getattr(source, "poll_period", None)
        limits = ViewpointLimits(min_altitude=f.min_altitude, min_distance=f.min_distance)
        mapper = builder.AddNamedSystem(
            "viewpoint_mapper",
            ViewpointMapper(
                budgets.viewpoint.period,
                fov,
                f.beta,
                limits,
                f.init_displacement,
                f.init_start,
                # A follower-shaped plan is good for its first knots only: a request every frame.
                0.0 if f.tracking_follower else f.tracking_replan_distance,
                offset=times["viewpoint"][0],
                mount_offset=scenario.gimbal.mount_offset,
                lookahead=f.tracking_lookahead,
                moving_goal=f.tracking_moving_goal
                or bool(f.tracking_intercept_horizons)
                or f.tracking_follower,
                max_request_step=f.tracking_max_request_step,
                # Half a poll after the UI's latch, so the click is seen at once.
                command_period=poll,
                command_offset=None if poll is None else 0.5 * poll,
                latency=0.0 if poll is None else budgets.viewpoint.latency,
            ),
        )
        builder.Connect(commands.GetOutputPort("user_command"), mapper.GetInputPort("user_command"))
        builder.Connect(
            mapper.GetOutputPort("camera_follows_subject"), scale.GetInputPort("camera_follows_subject")
        )
        engagement = vehicle.GetOutputPort("engagement")
        builder.Connect(engagement, mapper.GetInputPort("engagement"))
        if commands.HasInputPort("engagement"):
            builder.Connect(engagement, commands.GetInputPort("engagement"))
        builder.Connect(subject, mapper.GetInputPort("localization"))
        builder.Connect(pose_3d, mapper.GetInputPort("pose_3d_normalized"))
        builder.Connect(history.get_output_port(), mapper.GetInputPort("camera_pose_history"))
        if poll is None:
            request = _release(
                builder,
                "viewpoint",
                mapper.GetOutputPort("viewpoint_request"),
                budgets.viewpoint.period,
                times["viewpoint"][1],
                AbstractValue.Make(ViewpointRequest()),
            )
        else:  # the mapper's port shows each request exactly its latency after issuing it
            request = mapper.GetOutputPort("viewpoint_request")
        config = PlannerConfig(
            limits=KinematicLimits(
                max_speed=f.max_speed,
                max_acceleration=f.max_acceleration,
                min_altitude=f.min_altitude,
                max_jerk=f.max_jerk,
            ),
            min_distance=f.min_distance,
            intercept_horizons=tuple(f.tracking_intercept_horizons),
            follower=FollowerTiming() if f.tracking_follower else None,
        )
        planner = builder.AddNamedSystem(
            "trajectory_planner",
            # With a poll, new requests are checked on the UI's grid, not once a frame: a click
            # is planned when it arrives (the plan still takes the planning latency).
            TrajectoryPlanner(
                budgets.planning.period, config, budgets.planning.latency, offset=times["planning"][0]
            )
            if poll is None
            # Just after the mapper's request shows (its poll, then its latency): a click is
            # planned in the same poll period.
            else TrajectoryPlanner(
                poll,
                config,
                budgets.planning.latency,
                offset=(0.5 * poll + budgets.viewpoint.latency + _EPSILON) % poll,
            ),
        )
        builder.Connect(request, planner.GetInputPort("viewpoint_request"))
        builder.Connect(vehicle.GetOutputPort("vehicle_state"), planner.GetInputPort("vehicle_state"))
        builder.Connect(engagement, planner.GetInputPort("engagement"))
        builder.Connect(planner.GetOutputPort("trajectory"), setpoint.GetInputPort("trajectory"))
        aim = builder.AddNamedSystem(
            "gimbal_aim", GimbalAim(K, budgets.detector.period, gimbal0, offset=times["lifter"][0])
        )
        builder.Connect(joints_2d, aim.GetInputPort("joints_2d"))
        builder.Connect(history.get_output_port(), aim.GetInputPort("camera_pose_history"))
        builder.Connect(subject, aim.GetInputPort("localization"))
        abstract_loggers["plan_status"] = _log_abstract(
            builder,
            "plan_status",
            planner.GetOutputPort("plan_status"),
            PlanStatus(),
            budgets.planning.period,
            times["planning"][0] + 0.5 * _EPSILON,
        )
        abstract_loggers["mapper_state"] = _log_abstract(
            builder,
            "mapper_state",
            mapper.GetOutputPort("mapper_state"),
            MapperState(),
            budgets.viewpoint.period,
            times["viewpoint"][0] + 0.5 * _EPSILON,
        )
        shortcuts = {}
        signals = {
            "camera_pose_history": history.get_output_port(),
            # The UI shows the video (the simulation renders it at its own, smaller size).
            "color_image": vehicle.GetOutputPort(
                "video_image" if vehicle.HasOutputPort("video_image") else "color_image"
            ),
            "joints_2d": joints_2d,
            "pose_3d_normalized": pose_3d,
            "scale": scale_out,
            "localization": subject,  # the UI shows what the flight uses
            "mapper_state": mapper.GetOutputPort("mapper_state"),
            "plan_status": planner.GetOutputPort("plan_status"),
        }
        if vehicle.HasOutputPort("link_status"):
            signals["link_status"] = vehicle.GetOutputPort("link_status")
        for name in USER_SOURCE_INPUTS:
            if commands.HasInputPort(name):
                builder.Connect(signals[name], commands.GetInputPort(name))
    builder.Connect(setpoint.GetOutputPort("setpoint"), vehicle.GetInputPort("setpoint"))
    builder.Connect(aim.GetOutputPort("attitude_command"), vehicle.GetInputPort("gimbal_command"))
    if loc_spec.nav_noise_std == 0:
        shortcuts["navigation"] = (
            "the navigation pose is the plant's exact state (localization.nav_noise_std: 0)"
        )
    if not isinstance(detector_spec, BlazePoseDetector):
        shortcuts["detector"] = (
            "2D joints projected from the true joints (perception.detector: !ProjectedDetector)"
        )

    return Pipeline(
        joints_2d,
        pose_3d,
        scale_out,
        localization,
        subject,
        subject_state,
        setpoint,
        aim,
        abstract_loggers,
        shortcuts,
    )


def _AddWorld(builder, scenario: Scenario):
    """The rendered world: SceneGraph with the renderer, ground and props, and the subject (its
    motion and the mannequin that shows it). Returns (scene_graph, human_motion)."""
    scene_graph = builder.AddNamedSystem("scene_graph", SceneGraph())
    AddRenderer(scene_graph, scenario.camera, scenario.scene)
    AddGroundAndProps(scene_graph, scenario.scene, scenario.random_seed)
    human = builder.AddNamedSystem("human_motion", HumanMotion(scenario.subject))
    mannequin = builder.AddNamedSystem(
        "mannequin",
        MannequinGeometry(scene_graph, scenario.subject, human.joints_at(0.0), human.clip.stature),
    )
    builder.Connect(human.GetOutputPort("joints_W"), mannequin.GetInputPort("joints_W"))
    builder.Connect(
        mannequin.GetOutputPort("geometry_pose"), scene_graph.get_source_pose_port(mannequin.source_id)
    )
    return scene_graph, human


def _ConnectSubjectToVehicle(builder, pipe, vehicle) -> None:
    """The vehicle keeps its distance to the localized subject (safety limits): pelvis position."""
    from pydrake.systems.primitives import Demultiplexer

    demux = builder.AddNamedSystem("localization_position", Demultiplexer([3, LOC_SIZE - 3]))
    builder.Connect(pipe.subject, demux.get_input_port())
    builder.Connect(demux.get_output_port(0), vehicle.GetInputPort("subject_position_W"))


def MakeSimDiagram(
    scenario: Scenario, *, video_filename=None, meshcat=None, recording_folder=None, user_commands=None
) -> SimDiagram:
    """The full simulated filming diagram for ``scenario``.

    Args:
        video_filename: where to write the camera video (None: render and time frames only).
        meshcat: a pydrake Meshcat to visualize the scene in, or None.
        recording_folder: also write a recording for `ttl-drake localize` there.
        user_commands: a LeafSystem with an output port ``user_command`` (UserCommand) to use
            instead of the scenario's scripted commands (the browser UI); any of its input ports
            named in USER_SOURCE_INPUTS is connected to that signal.
    """
    builder = DiagramBuilder()
    scene_graph, human = _AddWorld(builder, scenario)
    joints0 = human.joints_at(0.0)
    budgets = ResolveBudgets(scenario.budget, scenario.camera.fps)
    times = StageTimes(budgets)
    info = camera_info(scenario.camera)
    K = intrinsic_matrix(info)

    scripted = isinstance(scenario.flight, ScriptedOrbit)
    orbit = None
    if scripted:
        # Ground-truth flight: orbit the subject's start position, facing the way the subject faces.
        orbit = orbit_trajectory(
            sk.mid_hip(joints0), sk.facing_heading(joints0), scenario.flight, scenario.duration
        )
        x0 = initial_vehicle_state(orbit)
    else:
        x0 = _launch_state(scenario, joints0)
    gimbal0 = look_angles(x0[0:3], joints0.mean(axis=0))

    vehicle = builder.AddNamedSystem("vehicle", MakeSimVehicle(scenario, scene_graph, gimbal0, x0))
    vehicle_geometry = vehicle.GetSubsystemByName("vehicle_geometry")
    builder.Connect(
        vehicle.GetOutputPort("geometry_pose"), scene_graph.get_source_pose_port(vehicle_geometry.source_id)
    )
    builder.Connect(scene_graph.get_query_output_port(), vehicle.GetInputPort("query_object"))

    pipe = _AddPipeline(builder, scenario, budgets, times, vehicle, gimbal0, human, orbit, user_commands)
    _ConnectSubjectToVehicle(builder, pipe, vehicle)
    joints_2d, pose_3d, scale_out, localization = pipe.joints_2d, pipe.pose_3d, pipe.scale, pipe.localization
    setpoint, aim, abstract_loggers, shortcuts = (
        pipe.setpoint,
        pipe.aim,
        pipe.abstract_loggers,
        pipe.shortcuts,
    )

    # The video at its own size and rate, from its own camera; a recording needs camera frames.
    recording = recording_folder is not None
    video_size, video_fps = video_format(scenario.output, scenario.camera, recording)
    video_port = "color_image" if recording else "video_image"
    writer = builder.AddNamedSystem(
        "video_writer",
        CameraVideoWriter(
            video_filename,
            video_fps,
            K,
            (info.width(), info.height()),
            scenario.output.overlay_ground_truth,
            scenario.output.video_codec,
            recording_folder,
            video_size,
        ),
    )
    builder.Connect(vehicle.GetOutputPort(video_port), writer.GetInputPort("color_image"))
    builder.Connect(vehicle.GetOutputPort("X_WC"), writer.GetInputPort("X_WC"))
    builder.Connect(human.GetOutputPort("joints_W"), writer.GetInputPort("joints_W"))
    builder.Connect(joints_2d, writer.GetInputPort("joints_2d"))
    builder.Connect(pipe.subject, writer.GetInputPort("localization"))

    period = 1.0 / scenario.output.log_rate
    loggers = {
        "vehicle_state": LogVectorOutput(vehicle.GetOutputPort("vehicle_state"), builder, period),
        "setpoint": LogVectorOutput(setpoint.GetOutputPort("setpoint"), builder, period),
        "target": LogVectorOutput(vehicle.GetOutputPort("target"), builder, period),
        "gimbal_command": LogVectorOutput(aim.GetOutputPort("attitude_command"), builder, period),
        "gimbal_angles": LogVectorOutput(vehicle.GetOutputPort("gimbal_angles"), builder, period),
        "subject_position_W": LogVectorOutput(human.GetOutputPort("subject_position_W"), builder, period),
        "skeleton_centre_W": LogVectorOutput(human.GetOutputPort("skeleton_centre_W"), builder, period),
        "joints_W": LogVectorOutput(human.GetOutputPort("joints_W"), builder, period),
        "scale": LogVectorOutput(scale_out, builder, period),
        "localization": LogVectorOutput(localization, builder, period),
    }
    if pipe.subject_state is not None:
        loggers["subject_state"] = LogVectorOutput(pipe.subject_state, builder, period)
    for name, logger in loggers.items():
        logger.set_name(f"log_{name}")
    # The perception results, once per frame, just after their release.
    for name, port, model, stage in [
        ("joints_2d", joints_2d, Skeleton2d(), "detector"),
        ("pose_3d_normalized", pose_3d, Skeleton3d(), "lifter"),
    ]:
        abstract_loggers[name] = _log_abstract(
            builder, name, port, model, budgets.stage(stage).period, times[stage][1] + 0.5 * _EPSILON
        )

    if meshcat is not None:
        from pydrake.geometry import MeshcatVisualizer

        MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat)

    diagram = builder.Build()
    diagram.set_name("ttl_drake_sim")
    return SimDiagram(
        diagram, scenario, x0, writer, loggers, abstract_loggers, shortcuts, budgets, times, orbit
    )


@dataclass
class HardwareDiagram:
    """The pipeline around a MAVLink vehicle block (``vehicle`` in the diagram)."""

    diagram: Diagram
    scenario: Scenario
    loggers: dict[str, VectorLogSink]
    abstract_loggers: dict[str, AbstractLogger]
    video_writer: CameraVideoWriter
    budgets: Budgets

    @property
    def mavlink_vehicle(self):
        return self.diagram.GetSubsystemByName("vehicle").GetSubsystemByName("mavlink_vehicle")

    def Close(self) -> None:
        from ttl_drake.hardware.diagram import CloseHardwareVehicle

        CloseHardwareVehicle(self.diagram.GetSubsystemByName("vehicle"))


def MakeHardwareDiagram(
    scenario: Scenario, *, video_filename=None, user_commands=None, link=None, recording_folder=None
) -> HardwareDiagram:
    """The same pipeline as MakeSimDiagram with the vehicle block swapped for a MAVLink vehicle
    (``scenario.vehicle: !MavlinkVehicle``) and a real video source. Building it connects; nothing
    is commanded until the diagram runs. ``recording_folder``: also write the clean camera frames
    with the camera pose of each (``ttl-drake localize``'s format). Call ``Close()`` when done."""

    from ttl_drake.hardware.config import MavlinkVehicle
    from ttl_drake.hardware.diagram import RENDERED_VIDEO, MakeHardwareVehicle
    from ttl_drake.hardware.mavlink_vehicle import LinkStatus

    if not isinstance(scenario.vehicle, MavlinkVehicle):
        raise ValueError("MakeHardwareDiagram needs scenario.vehicle: !MavlinkVehicle")
    builder = DiagramBuilder()
    budgets = ResolveBudgets(scenario.budget, scenario.camera.fps)
    times = StageTimes(budgets)
    info = camera_info(scenario.camera)
    rendered = scenario.vehicle.video == RENDERED_VIDEO
    scene_graph, human = None, None
    if rendered:
        # Software in the loop: the scenario's world (subject on its clip, ground, props), seen
        # from where the autopilot says its camera is.
        scene_graph, human = _AddWorld(builder, scenario)
    vehicle = builder.AddNamedSystem(
        "vehicle",
        MakeHardwareVehicle(
            scenario.vehicle, scenario.gimbal, scenario.camera, link=link, scene_graph=scene_graph
        ),
    )
    if rendered:
        geometry = vehicle.GetSubsystemByName("vehicle_geometry")
        builder.Connect(
            vehicle.GetOutputPort("geometry_pose"), scene_graph.get_source_pose_port(geometry.source_id)
        )
        builder.Connect(scene_graph.get_query_output_port(), vehicle.GetInputPort("query_object"))
    # The gimbal starts level, looking ahead; GimbalAim takes over at the first detection.
    pipe = _AddPipeline(builder, scenario, budgets, times, vehicle, (0.0, -0.2), user_commands=user_commands)
    _ConnectSubjectToVehicle(builder, pipe, vehicle)
    # The camera's full frames, resized by the writer to the video's size, at the video's rate.
    video_size, video_fps = video_format(scenario.output, scenario.camera, recording_folder is not None)
    writer = builder.AddNamedSystem(
        "video_writer",
        CameraVideoWriter(
            video_filename,
            video_fps,
            intrinsic_matrix(info),
            (info.width(), info.height()),
            rendered and scenario.output.overlay_ground_truth,  # the truth exists only in SITL
            scenario.output.video_codec,
            recording_folder,
            video_size,
        ),
    )
    no_truth = builder.AddNamedSystem(
        "no_ground_truth", ConstantVectorSource(np.full(3 * sk.NUM_JOINTS, np.nan))
    )
    builder.Connect(vehicle.GetOutputPort("color_image"), writer.GetInputPort("color_image"))
    builder.Connect(vehicle.GetOutputPort("X_WC"), writer.GetInputPort("X_WC"))
    # Software in the loop knows the truth (the rendered subject); a real flight does not.
    truth = human.GetOutputPort("joints_W") if rendered else no_truth.get_output_port()
    builder.Connect(truth, writer.GetInputPort("joints_W"))
    builder.Connect(pipe.joints_2d, writer.GetInputPort("joints_2d"))
    builder.Connect(pipe.subject, writer.GetInputPort("localization"))
    period = 1.0 / scenario.output.log_rate
    loggers = {
        "vehicle_state": LogVectorOutput(vehicle.GetOutputPort("vehicle_state"), builder, period),
        "setpoint": LogVectorOutput(pipe.setpoint.GetOutputPort("setpoint"), builder, period),
        "gimbal_command": LogVectorOutput(pipe.aim.GetOutputPort("attitude_command"), builder, period),
        "gimbal_angles": LogVectorOutput(vehicle.GetOutputPort("gimbal_angles"), builder, period),
        "engagement": LogVectorOutput(vehicle.GetOutputPort("engagement"), builder, period),
        "scale": LogVectorOutput(pipe.scale, builder, period),
        "localization": LogVectorOutput(pipe.localization, builder, period),
    }
    if pipe.subject_state is not None:
        loggers["subject_state"] = LogVectorOutput(pipe.subject_state, builder, period)
    if rendered:
        loggers["subject_position_W"] = LogVectorOutput(
            human.GetOutputPort("subject_position_W"), builder, period
        )
        loggers["joints_W"] = LogVectorOutput(human.GetOutputPort("joints_W"), builder, period)
    for name, logger in loggers.items():
        logger.set_name(f"log_{name}")
    abstract_loggers = dict(pipe.abstract_loggers)
    abstract_loggers["link_status"] = _log_abstract(
        builder, "link_status", vehicle.GetOutputPort("link_status"), LinkStatus(), 0.1, 0.0
    )
    diagram = builder.Build()
    diagram.set_name("ttl_drake_hardware")
    if hasattr(user_commands, "attach_vehicle"):
        # The browser's Stop / Engage / Land go straight to the supervisor (thread-safe requests).
        user_commands.attach_vehicle(vehicle.GetSubsystemByName("mavlink_vehicle"))
    return HardwareDiagram(diagram, scenario, loggers, abstract_loggers, writer, budgets)
