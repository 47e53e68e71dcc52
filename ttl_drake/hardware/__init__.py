"""The real vehicle behind the vehicle block's ports: a MAVLink drone, its gimbal and a video source.

Modules (import them directly; this package imports nothing heavy so that ``scenario.py`` can
import ``ttl_drake.hardware.config`` cheaply):

* ``frames``: NED/FRD (MAVLink) <-> world ENU/FLU (ours), the one place for that conversion.
* ``mavlink_link``: the MAVLink 2 connection (pymavlink) with its I/O thread.
* ``mavlink_vehicle``: the ``MavlinkVehicle`` LeafSystem, the safety limits and ``DryRun``.
* ``video_source``: the ``VideoSource`` LeafSystem (OpenCV capture, newest frame only).
* ``config``: the ``!MavlinkVehicle`` scenario spec.
* ``diagram``: ``MakeHardwareVehicle``, the block ``MakeHardwareDiagram`` puts in place of the
  simulated vehicle.
"""
