"""Small rigid-body helpers shared by the world, the experiments and the planner."""

import numpy as np


def rotation_z(angle: float) -> np.ndarray:
    """The 3x3 rotation by ``angle`` about +z."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
