"""A scripted orbit around a point: the ground-truth flight used until through-the-lens planning lands."""

from __future__ import annotations

import numpy as np
from pydrake.trajectories import PiecewisePolynomial

from ttl_drake.scenario import ScriptedOrbit


def _smoothstep(x: np.ndarray) -> np.ndarray:
    """C2 ramp 0 -> 1 on [0, 1] (quintic), so acceleration and jerk start from zero."""
    x = np.clip(x, 0.0, 1.0)
    return x**3 * (10 - 15 * x + 6 * x**2)


def orbit_trajectory(
    centre: np.ndarray, facing: float, spec: ScriptedOrbit, duration: float
) -> PiecewisePolynomial:
    """x, y, z, yaw of a camera circling ``centre`` at ``spec.radius`` and ``spec.altitude``.

    The angular rate ramps up from hover over ``ramp_time`` and back down to rest at ``duration``;
    yaw keeps the nose toward the centre. ``facing`` is the subject's heading, from which
    ``start_azimuth_deg`` is measured.
    """
    duration = max(duration, 2 * spec.ramp_time + 0.1)
    t = np.linspace(0.0, duration, int(np.ceil(duration / 0.05)) + 1)
    rate = (
        np.radians(spec.angular_rate_deg)
        * _smoothstep(t / spec.ramp_time)
        * _smoothstep((duration - t) / spec.ramp_time)
    )
    # Trapezoidal integration of the rate gives the azimuth on the fine grid.
    azimuth = (
        facing
        + np.radians(spec.start_azimuth_deg)
        + np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * np.diff(t))])
    )
    x = centre[0] + spec.radius * np.cos(azimuth)
    y = centre[1] + spec.radius * np.sin(azimuth)
    z = np.full_like(t, spec.altitude)
    yaw = azimuth + np.pi  # nose toward the centre; continuous (no wrapping)
    samples = np.vstack([x, y, z, yaw])
    zero = np.zeros((4, 1))
    return PiecewisePolynomial.CubicWithContinuousSecondDerivatives(t, samples, zero, zero)
