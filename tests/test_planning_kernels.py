"""The same planning request gives the same trajectory on every OpenBLAS kernel and thread count.

numpy's OpenBLAS picks its kernel at run time from the CPU (``OPENBLAS_CORETYPE`` overrides it).
A singular KKT system once made the planner's answer depend on that choice (it failed on AMD's
Zen and Intel's Haswell kernels and passed on SkylakeX), so each kernel this CPU can run plans the
same requests in a fresh process and the trajectories must agree to 1e-9. Kernels whose
instructions this CPU lacks (SkylakeX needs AVX-512) are skipped with that reason: running them
kills the process with SIGILL.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

# Each kernel and the CPU flags it needs (OpenBLAS's DYNAMIC_ARCH names; Zen runs Haswell's code).
KERNELS = {
    "Haswell": ("avx2", "fma"),
    "Zen": ("avx2", "fma"),
    "SkylakeX": ("avx512f", "avx512bw"),
    "Sandybridge": ("avx",),
    "Nehalem": ("sse4_2",),
}

# Plans every path of the planner can take on requests with a known hazard: a knot velocity (the
# dependent row), a moving start, a braking segment, the feasibility loop; printed as JSON.
_PLANS = r"""
import json, sys
import numpy as np
sys.path.insert(0, sys.argv[1])
from test_min_snap import _random_problem
from ttl_drake.planning.min_snap import (
    KinematicLimits, plan_min_snap, solve_min_snap, solve_min_snap_kkt, trajectory_from_coefficients,
)


def samples(trajectory):
    times = np.linspace(trajectory.start_time(), trajectory.end_time(), 401)
    return trajectory.vector_values(times).tolist()


out = {}
for seed, segments in [(2, 5), (3, 10), (11, 5)]:
    durations, waypoints, start = _random_problem(seed, segments)
    velocities = np.full(waypoints.shape, np.nan)
    velocities[2] = [0.8, -0.4, 0.2, 0.3]
    for name, kwargs in [("free", {}), ("knot_velocity", {"knot_velocities": velocities})]:
        for solve in (solve_min_snap, solve_min_snap_kkt):
            coefficients = solve(durations, waypoints, start, **kwargs)[0]
            trajectory = trajectory_from_coefficients(coefficients, durations)
            out[f"{solve.__name__}_{seed}_{name}"] = samples(trajectory)
# A dependent row: C6 imposed and a knot given the velocity the C6 spline has there anyway.
durations, waypoints, start = _random_problem(11, 5)
c6 = solve_min_snap_kkt(durations, waypoints, start, continuity=6)[0]
velocities = np.full(waypoints.shape, np.nan)
velocities[3] = trajectory_from_coefficients(c6, durations).EvalDerivative(durations[:3].sum(), 1).ravel()
dependent = solve_min_snap_kkt(durations, waypoints, start, continuity=6, knot_velocities=velocities)[0]
out["kkt_dependent_row"] = samples(trajectory_from_coefficients(dependent, durations))
rng = np.random.default_rng(5)
for i in range(6):
    waypoints = np.cumsum(rng.normal(scale=2.0, size=(4, 4)), axis=0)
    waypoints[:, 2] = np.abs(waypoints[:, 2]) + 1.5
    start = rng.normal(scale=[[0.8], [0.5], [0.2]], size=(3, 4))
    for solver in ("program", "kkt"):
        result = plan_min_snap(waypoints, start, 0.0, KinematicLimits(), solver=solver)
        out[f"plan_{i}_{solver}"] = samples(result.trajectory) + [result.segment_times.tolist()]
json.dump(out, sys.stdout)
"""


def _cpu_flags() -> set[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    for line in text.splitlines():
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    return set()


def _plans(kernel: str | None, threads: int) -> dict:
    env = dict(os.environ, OPENBLAS_NUM_THREADS=str(threads), OPENBLAS_VERBOSE="2")
    env.pop("OPENBLAS_CORETYPE", None)
    if kernel:
        env["OPENBLAS_CORETYPE"] = kernel
    done = subprocess.run(
        [sys.executable, "-c", _PLANS, str(Path(__file__).parent)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    # OPENBLAS_VERBOSE=2 prints the kernel actually in use ("Core: Haswell"): the override took.
    core = next(
        (ln.split(":", 1)[1].strip() for ln in done.stderr.splitlines() if ln.startswith("Core:")), ""
    )
    return {"core": core, "plans": json.loads(done.stdout)}


@pytest.fixture(scope="module")
def reference():
    """The plans with OpenBLAS's own choice of kernel, one thread."""
    return _plans(None, 1)


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("kernel", list(KERNELS))
def test_plans_agree_on_every_kernel(kernel, threads, reference):
    missing = [f for f in KERNELS[kernel] if f not in _cpu_flags()]
    if missing:
        pytest.skip(f"this CPU lacks {', '.join(missing)}: OpenBLAS's {kernel} kernel would die with SIGILL")
    result = _plans(kernel, threads)
    expected_core = "Haswell" if kernel == "Zen" else kernel
    assert result["core"] == expected_core, f"asked for {kernel}, OpenBLAS ran {result['core']!r}"
    assert result["plans"].keys() == reference["plans"].keys()
    for key, ours in result["plans"].items():
        # Positions [m] and yaw [rad] sampled along the whole trajectory (and a plan's segment
        # times [s]): the coefficients themselves reach ~150, so 1e-9 of the motion is the test.
        ours, theirs = np.asarray(ours, dtype=object), np.asarray(reference["plans"][key], dtype=object)
        for a, b in zip(ours, theirs, strict=True):
            np.testing.assert_allclose(
                np.asarray(a, dtype=float),
                np.asarray(b, dtype=float),
                rtol=0,
                atol=1e-9,
                err_msg=f"{key} on {kernel}, {threads} threads",
            )
