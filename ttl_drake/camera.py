"""Pinhole camera math, in one place: projecting world points into an image.

Camera frame C follows Drake: +z along the optical axis, +x right, +y down; pixel (u, v) with u
to the right and v down, (0, 0) the centre of the top-left pixel.
"""

from __future__ import annotations

import numpy as np
from pydrake.math import RigidTransform
from pydrake.systems.sensors import CameraInfo


def intrinsic_matrix(info: CameraInfo) -> np.ndarray:
    """K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]."""
    return np.array(
        [[info.focal_x(), 0.0, info.center_x()], [0.0, info.focal_y(), info.center_y()], [0, 0, 1.0]]
    )


def project_points(K: np.ndarray, X_WC: RigidTransform, p_W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Projects (N, 3) world points; returns pixels (N, 2) and depths z_C (N,).

    Points behind the camera (z_C <= 0) get NaN pixels.
    """
    p_C = X_WC.inverse().multiply(np.asarray(p_W, float).T).T
    z = p_C[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (K[:2, :2] @ (p_C[:, :2] / z[:, None]).T).T + K[:2, 2]
    uv[z <= 1e-6] = np.nan
    return uv, z


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K of the same camera after resizing the image by (sx, sy), pixel centres kept consistent."""
    S = np.array([[sx, 0, 0.5 * (sx - 1)], [0, sy, 0.5 * (sy - 1)], [0, 0, 1.0]])
    return S @ K
