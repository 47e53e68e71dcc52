"""Compute budgets: how often each onboard stage runs and how late its result appears.

Preset ``paper`` is Table I of the paper: 2D detection on a Jetson TX2 (218.47 ms), everything else
on a DJI Manifold (Jetson TK1). The detector runs back to back, so its period is its run time; the
Manifold stages run once per detected frame, one after the other, so each has the detector's
period and a latency of its own run time (a result computed from inputs sampled at t is visible at
t + latency). Preset ``measured`` holds this machine's per-frame run times, as printed by
``scripts/bench_runtime.py`` (update them from its output). ``custom`` takes the scenario's fields.
"""

from __future__ import annotations

from dataclasses import dataclass

from ttl_drake.scenario import ComputeBudget, StageBudget

STAGES = ("detector", "lifter", "scale", "localization", "viewpoint", "planning")

# Paper Table I, milliseconds per frame.
PAPER_RUNTIME_MS = {
    "detector": 218.47,
    "lifter": 37.44,
    "scale": 28.16,
    "localization": 9.40,
    "viewpoint": 12.09,
    "planning": 33.87,
}
# This machine (2-core CPU), milliseconds per frame: scripts/bench_runtime.py. Detector (BlazePose
# in torch, crop mode, region tracking) and lifter re-measured 2026-12-18 (third session; the
# window MLP that replaced the traced LSTM that evening takes 1.2 ms, kept at 2.3 here until
# bench_runtime.py is rerun); scale and planning
# earlier that day; localization and viewpoint from before.
MEASURED_RUNTIME_MS = {
    "detector": 19.1,
    "lifter": 2.3,
    "scale": 4.2,
    "localization": 0.04,
    "viewpoint": 0.01,
    "planning": 2.05,
}


@dataclass(frozen=True)
class Budgets:
    detector: StageBudget
    lifter: StageBudget
    scale: StageBudget
    localization: StageBudget
    viewpoint: StageBudget
    planning: StageBudget

    def stage(self, name: str) -> StageBudget:
        return getattr(self, name)


def _from_runtimes(runtime_ms: dict[str, float], camera_fps: float) -> Budgets:
    # The detector cannot run faster than the camera delivers frames.
    frame = max(runtime_ms["detector"] / 1e3, 1.0 / camera_fps)
    stages = {"detector": StageBudget(period=frame, latency=runtime_ms["detector"] / 1e3)}
    for name in STAGES[1:]:
        stages[name] = StageBudget(period=frame, latency=runtime_ms[name] / 1e3)
    return Budgets(**stages)


def ResolveBudgets(budget: ComputeBudget, camera_fps: float) -> Budgets:
    """The per-stage periods and latencies for a scenario's budget section.

    Raises:
        ValueError: a stage whose latency exceeds its period (a processor cannot start a frame
            before it has finished the last one), or an unknown preset.
    """
    if budget.preset == "paper":
        result = _from_runtimes(PAPER_RUNTIME_MS, camera_fps)
    elif budget.preset == "measured":
        result = _from_runtimes(MEASURED_RUNTIME_MS, camera_fps)
    elif budget.preset == "custom":
        result = Budgets(**{name: getattr(budget, name) for name in STAGES})
    else:
        raise ValueError(f"budget.preset = {budget.preset!r} is not 'paper', 'measured' or 'custom'")
    for name in STAGES:
        stage = result.stage(name)
        if stage.latency > stage.period + 1e-12:
            raise ValueError(f"budget.{name}: latency {stage.latency} s exceeds its period {stage.period} s")
    return result


def pipeline_latency(b: Budgets) -> float:
    """Time from a camera frame to the trajectory it causes, if every stage waits for the last:
    each stage samples on its period, so a result waits up to a period for the next stage."""
    return sum(b.stage(name).latency for name in STAGES)
