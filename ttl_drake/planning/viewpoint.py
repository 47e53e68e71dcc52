"""Through-the-lens viewpoints: from the virtual camera around the 3D model to the world (Eq. 7-9).

Frame conventions (the one place they are defined):

* o, the preview (model) frame: origin at the subject's centroid, z up (gravity), x along the
  real camera's horizontal viewing direction when the request is made. The paper's Eq. 7 uses the
  camera frame's full rotation R^w; we keep only its yaw so "orbit horizontally" means about
  gravity and "vertically" means elevation, whatever the gimbal's pitch.
* s, the subject frame (Eq. 8): origin at the subject's centroid, z up, x the way the subject faces
  (perpendicular to the shoulder line, horizontal: the paper's assumption that the shoulders are
  parallel to the ground, made exact), y to the subject's left.
* A virtual camera is (azimuth, elevation, distance, fov_y) about the origin of its frame,
  looking at it; its yaw faces the origin.

Zoom: the virtual camera zooms by changing its field of view; the drone's lens is fixed, so the
world distance is scaled to keep the subject's apparent size:
d_world = beta * d_virtual * tan(fov_virtual / 2) / tan(fov_real / 2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ttl_drake.geometry import rotation_z


@dataclass(frozen=True)
class VirtualCamera:
    """A viewpoint around the model: angles in rad, distance in metres at the model's scale."""

    azimuth: float
    elevation: float
    distance: float
    fov_y: float

    def position(self) -> np.ndarray:
        """Position in its frame (o or s): on the sphere of radius ``distance`` about the origin."""
        ce = np.cos(self.elevation)
        return self.distance * np.array(
            [ce * np.cos(self.azimuth), ce * np.sin(self.azimuth), np.sin(self.elevation)]
        )

    @staticmethod
    def from_position(p: np.ndarray, fov_y: float) -> VirtualCamera:
        p = np.asarray(p, float)
        d = float(np.linalg.norm(p))
        if d < 1e-9:
            raise ValueError("virtual camera at the model's centre has no viewing direction")
        return VirtualCamera(
            float(np.arctan2(p[1], p[0])), float(np.arcsin(np.clip(p[2] / d, -1, 1))), d, fov_y
        )


@dataclass(frozen=True)
class ViewpointLimits:
    min_altitude: float = 1.0  # m above the ground (paper: 1 m)
    min_distance: float = 2.0  # m from the subject's centroid
    max_distance: float = 30.0


@dataclass(frozen=True)
class WorldViewpoint:
    """A desired camera position and yaw in world, with what was changed to make it safe."""

    p_WC: np.ndarray
    yaw: float
    adjusted: tuple[str, ...] = ()


def world_distance(virtual: VirtualCamera, beta: float, fov_real: float) -> float:
    """The zoom mapping: the world camera distance that keeps the virtual view's subject size."""
    return beta * virtual.distance * np.tan(0.5 * virtual.fov_y) / np.tan(0.5 * fov_real)


def to_world(
    virtual: VirtualCamera,
    p_WS: np.ndarray,
    frame_heading: float,
    beta: float,
    fov_real: float,
    limits: ViewpointLimits,
) -> WorldViewpoint:
    """Eq. 7 (frame_heading = the real camera's yaw) or Eq. 9 (= the subject's facing heading).

    P_c^w = p_WS + R_z(heading) (beta-scaled, zoom-mapped P_c), yaw_c^w = heading + yaw_c. The
    result then honours the safety limits: distance within [min, max] and altitude >= minimum
    (raised along the sphere); what was adjusted is reported.
    """
    p_WS = np.asarray(p_WS, float)
    distance = world_distance(virtual, beta, fov_real)
    adjusted = []
    if distance < limits.min_distance:
        adjusted.append(f"distance {distance:.2f} m raised to the minimum {limits.min_distance} m")
        distance = limits.min_distance
    if distance > limits.max_distance:
        adjusted.append(f"distance {distance:.2f} m lowered to the maximum {limits.max_distance} m")
        distance = limits.max_distance
    elevation = virtual.elevation
    height = p_WS[2] + distance * np.sin(elevation)
    if height < limits.min_altitude:
        # Climb on the sphere to the safety floor (keeps distance and azimuth).
        s = np.clip((limits.min_altitude - p_WS[2]) / distance, -1.0, 1.0)
        elevation = float(np.arcsin(s))
        adjusted.append(f"altitude {height:.2f} m raised to the minimum {limits.min_altitude} m")
    local = VirtualCamera(virtual.azimuth, elevation, distance, virtual.fov_y).position()
    p_WC = p_WS + rotation_z(frame_heading) @ local
    yaw = frame_heading + virtual.azimuth + np.pi  # facing the subject
    return WorldViewpoint(p_WC, float(yaw), tuple(adjusted))


def record_in_frame(p_WC: np.ndarray, p_WS: np.ndarray, frame_heading: float, fov_y: float) -> VirtualCamera:
    """The inverse of ``to_world`` with beta = 1 and no zoom: a world camera position expressed as
    a viewpoint in a frame (used to record the tracking viewpoint in the subject frame, Eq. 9)."""
    local = rotation_z(-frame_heading) @ (np.asarray(p_WC, float) - np.asarray(p_WS, float))
    return VirtualCamera.from_position(local, fov_y)
