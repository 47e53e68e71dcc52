"""Our own quadrotor and gimbal-camera geometry (pydrake's QuadrotorGeometry downloads models).

The airframe is drawn for illustration (Meshcat) only: the camera hangs under it, and giving the
airframe a perception role would only let the camera see the inside of its own housing.
"""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import (
    Box,
    Cylinder,
    FramePoseVector,
    GeometryFrame,
    GeometryInstance,
    IllustrationProperties,
    MakePhongIllustrationProperties,
    SceneGraph,
    Sphere,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import LeafSystem

from ttl_drake.world.gimbal import STATE_SIZE, body_pose


def _illustration(rgba) -> IllustrationProperties:
    return MakePhongIllustrationProperties(np.asarray(rgba, float))


class VehicleGeometry(LeafSystem):
    """Poses the airframe and the camera frame in SceneGraph.

    .. pydrake_system::

        name: VehicleGeometry
        input_ports:
        - vehicle_state
        - X_WC
        output_ports:
        - geometry_pose

    The camera frame (``camera_frame_id``) is where an RgbdSensor attaches, with X_PB = identity.
    """

    def __init__(self, scene_graph: SceneGraph, arm_length: float = 0.15):
        super().__init__()
        self._vehicle_state = self.DeclareVectorInputPort("vehicle_state", STATE_SIZE)
        self._X_WC = self.DeclareAbstractInputPort("X_WC", AbstractValue.Make(RigidTransform()))
        self.source_id = scene_graph.RegisterSource("vehicle")
        self.body_frame_id = scene_graph.RegisterFrame(self.source_id, GeometryFrame("quadrotor_body"))
        self.camera_frame_id = scene_graph.RegisterFrame(self.source_id, GeometryFrame("gimbal_camera"))
        self._register_airframe(scene_graph, arm_length)
        self.DeclareAbstractOutputPort(
            "geometry_pose",
            lambda: AbstractValue.Make(FramePoseVector()),
            self._calc_geometry_pose,
            prerequisites_of_calc={self._vehicle_state.ticket(), self._X_WC.ticket()},
        )

    def _register_airframe(self, scene_graph: SceneGraph, arm: float) -> None:
        def add(frame, name, X, shape, rgba):
            gid = scene_graph.RegisterGeometry(self.source_id, frame, GeometryInstance(X, shape, name))
            scene_graph.AssignRole(self.source_id, gid, _illustration(rgba))

        body = self.body_frame_id
        add(body, "hull", RigidTransform(), Box(0.12, 0.08, 0.05), [0.2, 0.2, 0.22, 1])
        add(body, "nose", RigidTransform([0.07, 0, 0.01]), Sphere(0.02), [0.9, 0.2, 0.1, 1])
        # Rotors on +x, +y, -x, -y, as QuadrotorPlant numbers its propellers.
        for i, (x, y) in enumerate([(arm, 0), (0, arm), (-arm, 0), (0, -arm)]):
            along = RotationMatrix.MakeFromOneVector([x, y, 0], 2)
            add(
                body,
                f"arm{i}",
                RigidTransform(along, [x / 2, y / 2, 0]),
                Cylinder(0.008, arm),
                [0.3] * 3 + [1],
            )
            add(body, f"rotor{i}", RigidTransform([x, y, 0.03]), Cylinder(0.07, 0.005), [0.1, 0.6, 0.9, 0.6])
        cam = self.camera_frame_id
        add(cam, "camera_housing", RigidTransform([0, 0, -0.02]), Box(0.05, 0.04, 0.04), [0.1] * 3 + [1])

    def _calc_geometry_pose(self, context, output):
        poses = FramePoseVector()
        poses.set_value(self.body_frame_id, body_pose(self._vehicle_state.Eval(context)))
        poses.set_value(self.camera_frame_id, self._X_WC.Eval(context))
        output.set_value(poses)
