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

from pydrake.systems.framework import Diagram, DiagramBuilder

from ttl_drake.hardware import config
from ttl_drake.hardware.mavlink_link import MavlinkLink
from ttl_drake.hardware.mavlink_vehicle import MavlinkVehicle
from ttl_drake.hardware.video_source import VideoSource


def MakeHardwareVehicle(
    spec: config.MavlinkVehicle, gimbal_spec, camera_spec, *, link: MavlinkLink | None = None
) -> Diagram:
    """The hardware vehicle block; its systems are named ``mavlink_vehicle`` and ``video_source``.

    Building it opens the MAVLink connection and the video source (both read in background
    threads; nothing is commanded until the diagram runs). ``CloseHardwareVehicle`` ends them.

    Args:
        spec: the ``!MavlinkVehicle`` scenario spec.
        gimbal_spec: ``scenario.GimbalSpec`` (mount offset and pitch range).
        camera_spec: ``scenario.CameraSpec`` (frame rate and image size).
        link: an existing link to use instead of opening ``spec.url`` (tests).
    """
    builder = DiagramBuilder()
    vehicle = builder.AddNamedSystem("mavlink_vehicle", MavlinkVehicle(spec, gimbal_spec, link=link))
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
    for name in ("setpoint", "gimbal_command", "subject_position_W"):
        builder.ExportInput(vehicle.GetInputPort(name), name)
    for name in ("vehicle_state", "gimbal_angles", "X_WC", "link_status", "engagement"):
        builder.ExportOutput(vehicle.GetOutputPort(name), name)
    builder.ExportOutput(video.GetOutputPort("color_image"), "color_image")
    builder.ExportOutput(video.GetOutputPort("frame_time"), "frame_time")
    diagram = builder.Build()
    diagram.set_name("hardware_vehicle")
    return diagram


def CloseHardwareVehicle(block: Diagram) -> None:
    """Stops the block's link and video threads (call when the run ends)."""
    block.GetSubsystemByName("mavlink_vehicle").close()
    block.GetSubsystemByName("video_source").close()
