"""``MakeHardwareVehicle``: the MAVLink vehicle + video source behind the vehicle block's ports.

The block exports the simulated block's ports (``diagrams.py``'s table) minus the sim-only ones
(``query_object``, ``geometry_pose``, ``label_image``), plus:

==================  ======  ===========================================================
port                dir     meaning
==================  ======  ===========================================================
subject_position_W  in      optional: targets keep ``min_subject_distance`` from it
link_status         out     ``mavlink_vehicle.LinkStatus`` (connected, mode, armed, ...)
engagement          out     [engaged (1/0), engaged_since] (the simulated block has it too)
frame_time          out     capture time of the latched video frame [s]
==================  ======  ===========================================================
"""

from __future__ import annotations

from pydrake.geometry import SceneGraph
from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem

from ttl_drake.hardware import config
from ttl_drake.hardware.mavlink_link import MavlinkLink
from ttl_drake.hardware.mavlink_vehicle import MavlinkVehicle
from ttl_drake.hardware.video_source import VideoSource
from ttl_drake.world.scene import AddCameraSensor
from ttl_drake.world.vehicle_geometry import VehicleGeometry

RENDERED_VIDEO = "render"


def MakeHardwareVehicle(
    spec: config.MavlinkVehicle,
    gimbal_spec,
    camera_spec,
    *,
    link: MavlinkLink | None = None,
    scene_graph: SceneGraph | None = None,
) -> Diagram:
    """The hardware vehicle block; its systems are named ``mavlink_vehicle`` and ``video_source``
    (or, with ``spec.video == "render"``, ``vehicle_geometry`` and ``camera``).

    Building it opens the MAVLink connection and the video source (both read in background
    threads; nothing is commanded until the diagram runs). ``CloseHardwareVehicle`` ends them.

    Software in the loop: with ``video: render`` the camera is Drake's renderer looking from the
    pose in the autopilot's own telemetry (LOCAL_POSITION_NED, ATTITUDE_QUATERNION and the gimbal's
    attitude), so the whole loop runs closed on a real autopilot's simulator. Then the block also
    has the simulated block's ``query_object`` input and ``geometry_pose`` output (the caller wires
    ``scene_graph``).

    Args:
        spec: the ``!MavlinkVehicle`` scenario spec.
        gimbal_spec: ``scenario.GimbalSpec`` (mount offset and pitch range).
        camera_spec: ``scenario.CameraSpec`` (frame rate and image size).
        link: an existing link to use instead of opening ``spec.url`` (tests).
        scene_graph: the scene to render (``video: render`` only).
    """
    builder = DiagramBuilder()
    vehicle = builder.AddNamedSystem("mavlink_vehicle", MavlinkVehicle(spec, gimbal_spec, link=link))
    for name in ("setpoint", "gimbal_command", "subject_position_W"):
        builder.ExportInput(vehicle.GetInputPort(name), name)
    for name in ("vehicle_state", "gimbal_angles", "X_WC", "link_status", "engagement"):
        builder.ExportOutput(vehicle.GetOutputPort(name), name)
    if spec.video == RENDERED_VIDEO:
        if scene_graph is None:
            raise ValueError("video: render needs the scene to render (scene_graph)")
        geometry = builder.AddNamedSystem("vehicle_geometry", VehicleGeometry(scene_graph))
        builder.Connect(vehicle.GetOutputPort("vehicle_state"), geometry.GetInputPort("vehicle_state"))
        builder.Connect(vehicle.GetOutputPort("X_WC"), geometry.GetInputPort("X_WC"))
        sensor = AddCameraSensor(builder, geometry.camera_frame_id, camera_spec)
        clock = builder.AddNamedSystem("frame_clock", _Clock())
        builder.ExportInput(sensor.query_object_input_port(), "query_object")
        builder.ExportOutput(geometry.GetOutputPort("geometry_pose"), "geometry_pose")
        builder.ExportOutput(sensor.color_image_output_port(), "color_image")
        builder.ExportOutput(clock.get_output_port(), "frame_time")
    else:
        video = builder.AddNamedSystem(
            "video_source",
            VideoSource(
                spec.video,
                camera_spec.fps,
                (camera_spec.width, camera_spec.height),
                pace=spec.video_pace,
                loop=spec.video_loop,
            ),
        )
        builder.ExportOutput(video.GetOutputPort("color_image"), "color_image")
        builder.ExportOutput(video.GetOutputPort("frame_time"), "frame_time")
    diagram = builder.Build()
    diagram.set_name("hardware_vehicle")
    return diagram


class _Clock(LeafSystem):
    """The rendered frame's capture time: the diagram's time (a render is instantaneous)."""

    def __init__(self):
        super().__init__()
        self.DeclareVectorOutputPort("time", 1, lambda context, out: out.SetAtIndex(0, context.get_time()))


def CloseHardwareVehicle(block: Diagram) -> None:
    """Stops the block's link and video threads (call when the run ends)."""
    block.GetSubsystemByName("mavlink_vehicle").close()
    if block.HasSubsystemNamed("video_source"):
        block.GetSubsystemByName("video_source").close()
