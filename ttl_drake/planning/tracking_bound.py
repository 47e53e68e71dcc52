"""The best tracking any drone could do under the speed and acceleration limits (Table II's floor).

Table II's tracking error is the mean distance between the camera and the desired viewpoint. Part
of it is the system's (latency, estimation noise, plans that end at rest) and part is physics: a
desired viewpoint that swings faster than vmax, or turns harder than amax allows, cannot be
followed by anything. ``best_possible_tracking`` measures the second part: the trajectory with
perfect knowledge of the whole future path that minimizes the mean distance, subject only to
|v| <= vmax and |a| <= amax. It is a second-order cone program (sum of norms, norm bounds on the
finite differences), solved with Drake's MathematicalProgram.

The floor knows the future; no camera does. ``causal_reference_tracking`` is the other reference:
a follower that knows only the present, the desired viewpoint's position and velocity at each
instant with no delay at all, and flies a saturated PD law within the same limits
(``best_causal_reference`` takes the best of a small grid of gains). A system between the two is
limited by what it cannot know, not by how it plans; one above the causal reference loses to its
own latency and noise.
"""

from __future__ import annotations

import numpy as np
from pydrake.solvers import MathematicalProgram, Solve

from ttl_drake.planning.follower import follow_moving_point


def best_possible_tracking(
    times: np.ndarray, desired: np.ndarray, v_max: float, a_max: float, dt: float = 0.1
) -> np.ndarray:
    """Distances [m] between ``desired`` and the best follower under the limits, on a grid of
    ``dt`` over [times[0], times[-1]].

    Args:
        times: (N,) increasing sample times [s] of the desired path.
        desired: (N, 3) desired positions (linearly interpolated onto the grid).
        v_max, a_max: the limits on |velocity| [m/s] and |acceleration| [m/s^2] (finite
            differences on the grid).
        dt: grid step [s].
    Returns:
        (M,) the follower's distance to the desired path at each grid time; their mean is the
        smallest mean tracking error the limits allow.
    Raises:
        ValueError: on fewer than 3 grid points, non-finite input or non-positive limits.
        RuntimeError: if the solver fails.
    """
    times, desired = np.asarray(times, float), np.asarray(desired, float)
    if desired.shape != (len(times), 3) or not (np.all(np.isfinite(times)) and np.all(np.isfinite(desired))):
        raise ValueError(f"need finite times (N,) and desired (N, 3), got {times.shape} and {desired.shape}")
    if not (v_max > 0 and a_max > 0 and dt > 0):
        raise ValueError(f"limits and dt must be positive, got v_max={v_max} a_max={a_max} dt={dt}")
    grid = np.arange(times[0], times[-1] + 1e-9, dt)
    if len(grid) < 3:
        raise ValueError(f"the path spans {times[-1] - times[0]:.3g} s: fewer than 3 steps of {dt} s")
    d = np.column_stack([np.interp(grid, times, desired[:, i]) for i in range(3)])
    m = len(grid)
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(m, 3, "x")
    s = prog.NewContinuousVariables(m, "s")
    prog.AddLinearCost(np.ones(m), 0.0, s)
    eye = np.eye(3)
    # s_k >= |x_k - d_k|: the cone [s_k; x_k - d_k].
    A_err = np.zeros((4, 4))
    A_err[0, 0] = 1.0
    A_err[1:, 1:] = eye
    # v_max >= |x_{k+1} - x_k| / dt and a_max >= |x_{k+2} - 2 x_{k+1} + x_k| / dt^2, each as the
    # cone [limit; difference].
    A_vel = np.vstack([np.zeros((1, 6)), np.hstack([-eye, eye]) / dt])
    A_acc = np.vstack([np.zeros((1, 9)), np.hstack([eye, -2 * eye, eye]) / dt**2])
    for k in range(m):
        prog.AddLorentzConeConstraint(A_err, np.concatenate([[0.0], -d[k]]), np.concatenate([[s[k]], x[k]]))
        if k + 1 < m:
            prog.AddLorentzConeConstraint(A_vel, np.array([v_max, 0, 0, 0]), np.concatenate([x[k], x[k + 1]]))
        if k + 2 < m:
            prog.AddLorentzConeConstraint(
                A_acc, np.array([a_max, 0, 0, 0]), np.concatenate([x[k], x[k + 1], x[k + 2]])
            )
    result = Solve(prog)
    if not result.is_success():
        raise RuntimeError(f"the tracking bound's program failed: {result.get_solution_result()}")
    return np.linalg.norm(result.GetSolution(x) - d, axis=1)


def causal_reference_tracking(
    times: np.ndarray,
    desired: np.ndarray,
    v_max: float,
    a_max: float,
    kp: float,
    kd: float,
    desired_velocity: np.ndarray | None = None,
    dt: float = 0.01,
) -> np.ndarray:
    """Distances [m] between ``desired`` and a causal follower, at the sample times.

    The follower is a double integrator: acceleration ``kp (d - p) + kd (v_d - v)`` clipped to
    ``a_max`` in norm, speed clipped to ``v_max``, integrated every ``dt`` (semi-implicit Euler).
    Between samples it sees the last sample extrapolated at its velocity. It starts on the path
    with the path's velocity.

    Args:
        times, desired: (N,), (N, 3) as ``best_possible_tracking``.
        kp [1/s^2], kd [1/s]: the PD gains.
        desired_velocity: (N, 3) the path's velocity; None: backward differences (causal: the
            velocity at a sample uses no later sample).
    Raises:
        ValueError: on non-finite input, fewer than 2 samples or non-positive limits or gains.
    """
    times, desired = np.asarray(times, float), np.asarray(desired, float)
    if desired.shape != (len(times), 3) or len(times) < 2:
        raise ValueError(f"need times (N,) and desired (N, 3), N >= 2, got {times.shape} and {desired.shape}")
    if not (np.all(np.isfinite(times)) and np.all(np.isfinite(desired))):
        raise ValueError("times and desired must be finite")
    if not (v_max > 0 and a_max > 0 and kp > 0 and kd > 0 and dt > 0):
        raise ValueError(f"limits, gains and dt must be positive, got {v_max}, {a_max}, {kp}, {kd}, {dt}")
    if desired_velocity is None:
        step = np.diff(desired, axis=0) / np.diff(times)[:, None]
        velocity = np.vstack([step[:1], step])
    else:
        velocity = np.asarray(desired_velocity, float).reshape(desired.shape)
    p, v = desired[0].copy(), velocity[0].copy()
    errors = np.zeros(len(times))
    for i in range(len(times)):
        errors[i] = np.linalg.norm(p - desired[i])
        if i + 1 < len(times):
            p, v = follow_moving_point(
                p, v, desired[i], velocity[i], times[i + 1] - times[i], kp, kd, a_max, v_max, dt
            )
    return errors


def best_causal_reference(
    times: np.ndarray, desired: np.ndarray, v_max: float, a_max: float
) -> tuple[np.ndarray, tuple[float, float]]:
    """``causal_reference_tracking`` with the gains, of a grid (natural frequency 0.5 to 3 rad/s,
    damping 0.7 or 1), that give the smallest mean error; returns (errors, (kp, kd))."""
    best = None
    for omega in (0.5, 0.75, 1.0, 1.5, 2.0, 3.0):
        for zeta in (0.7, 1.0):
            kp, kd = omega**2, 2.0 * zeta * omega
            errors = causal_reference_tracking(times, desired, v_max, a_max, kp, kd)
            if best is None or errors.mean() < best[0].mean():
                best = (errors, (kp, kd))
    return best
