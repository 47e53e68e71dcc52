"""The filming world: renderer, lights, ground, a few props, and the gimbal camera sensor."""

from __future__ import annotations

import numpy as np
from pydrake.geometry import (
    Box,
    ClippingRange,
    ColorRenderCamera,
    DepthRange,
    DepthRenderCamera,
    GeometryInstance,
    LightParameter,
    MakePhongIllustrationProperties,
    MakeRenderEngineVtk,
    PerceptionProperties,
    RenderCameraCore,
    RenderEngineVtkParams,
    RenderLabel,
    Rgba,
    SceneGraph,
)
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.sensors import CameraInfo, RgbdSensor

from ttl_drake.scenario import CameraSpec, SceneSpec

RENDERER_NAME = "vtk"
# Render labels: 0 is reserved by Drake for "don't care"; the mannequin's segments start at
# MANNEQUIN_LABEL_BASE (see ttl_drake.world.mannequin).
GROUND_LABEL = 1
PROP_LABEL = 2


def perception_properties(rgb, label: int) -> PerceptionProperties:
    props = PerceptionProperties()
    props.AddProperty("phong", "diffuse", Rgba(*rgb, 1.0))
    props.AddProperty("label", "id", RenderLabel(label))
    return props


def AddRenderer(scene_graph: SceneGraph, camera: CameraSpec, scene: SceneSpec) -> None:
    """A VTK renderer with sun-and-sky lighting (EGL renders headless)."""
    params = RenderEngineVtkParams(
        backend=camera.render_backend,
        default_clear_color=list(scene.sky_rgb),
        lights=[
            LightParameter(type="directional", direction=[-0.4, -0.3, -1.0], intensity=0.9, frame="world"),
            # A soft fill from the camera so faces in shade still show their features.
            LightParameter(type="directional", direction=[0, 0, 1], intensity=0.45, frame="camera"),
        ],
    )
    scene_graph.AddRenderer(RENDERER_NAME, MakeRenderEngineVtk(params))


def AddGroundAndProps(scene_graph: SceneGraph, scene: SceneSpec, seed: int) -> None:
    """A ground plane at z = 0 and boxes scattered 12-30 m away (parallax for the viewer)."""
    source = scene_graph.RegisterSource("scene")

    def add(name, X, shape, rgb, label):
        gid = scene_graph.RegisterAnchoredGeometry(source, GeometryInstance(X, shape, name))
        scene_graph.AssignRole(source, gid, perception_properties(rgb, label))
        scene_graph.AssignRole(source, gid, MakePhongIllustrationProperties([*rgb, 1.0]))

    add("ground", RigidTransform([0, 0, -0.05]), Box(200, 200, 0.1), scene.ground_rgb, GROUND_LABEL)
    rng = np.random.default_rng(seed)
    for i in range(scene.num_props):
        r, a = rng.uniform(12, 30), rng.uniform(0, 2 * np.pi)
        size = rng.uniform([0.5, 0.5, 0.5], [2.5, 2.5, 3.0])
        rgb = rng.uniform(0.25, 0.85, 3)
        X = RigidTransform(
            RollPitchYaw(0, 0, rng.uniform(0, np.pi)), [r * np.cos(a), r * np.sin(a), size[2] / 2]
        )
        add(f"prop{i}", X, Box(*size), rgb, PROP_LABEL)


def camera_info(
    camera: CameraSpec, processing: bool = False, size: tuple[int, int] | None = None
) -> CameraInfo:
    """Pinhole intrinsics at full or processing resolution, or at ``size`` = (width, height)
    (same vertical field of view)."""
    if size is None:
        size = (
            (camera.processing_width, camera.processing_height)
            if processing
            else (camera.width, camera.height)
        )
    return CameraInfo(int(size[0]), int(size[1]), np.radians(camera.fov_y_deg))


def AddCameraSensor(
    builder: DiagramBuilder,
    camera_frame_id,
    camera: CameraSpec,
    processing=False,
    size: tuple[int, int] | None = None,
    name: str = "camera",
) -> RgbdSensor:
    """An RgbdSensor on the gimbal's camera frame (body frame = camera frame, X_PB = I), at the
    camera's resolution, the processing one, or ``size``.

    The caller connects its ``query_object_input_port`` to SceneGraph (possibly via an export).

    Images are rendered on demand when a consumer evaluates a port, so only periodic consumers
    (video writer, detector) cost render time, each at its own rate.
    """
    info = camera_info(camera, processing, size)
    core = RenderCameraCore(RENDERER_NAME, info, ClippingRange(camera.near, camera.far), RigidTransform())
    sensor = RgbdSensor(
        camera_frame_id,
        RigidTransform(),
        ColorRenderCamera(core, False),
        DepthRenderCamera(core, DepthRange(camera.near, min(camera.far, 60.0))),
    )
    builder.AddNamedSystem(name, sensor)
    return sensor
