"""Compute budgets (paper Table I) and how latency shows up in the diagram."""

import pytest

from ttl_drake.budgets import PAPER_RUNTIME_MS, ResolveBudgets, pipeline_latency
from ttl_drake.diagrams import StageTimes
from ttl_drake.scenario import ComputeBudget, LoadScenario, ScenarioError


def test_paper_preset_is_table_one():
    b = ResolveBudgets(ComputeBudget(preset="paper"), camera_fps=30.0)
    # The TX2 detector runs back to back at 218.47 ms; every Manifold stage once per detected frame.
    assert b.detector.period == pytest.approx(0.21847) and b.detector.latency == pytest.approx(0.21847)
    assert b.lifter.latency == pytest.approx(0.03744)
    assert b.planning.latency == pytest.approx(0.03387)
    assert all(b.stage(n).period == pytest.approx(0.21847) for n in PAPER_RUNTIME_MS)
    # Detection plus every Manifold stage: the paper's "about 300 ms" response, by hand 339.43 ms.
    assert pipeline_latency(b) == pytest.approx(0.33943)


def test_stages_sample_after_their_input_is_released():
    times = StageTimes(ResolveBudgets(ComputeBudget(preset="paper"), camera_fps=30.0))
    order = ["detector", "lifter", "scale", "localization", "viewpoint", "planning"]
    for a, b in zip(order, order[1:], strict=False):
        assert times[b][0] > times[a][1]  # computes after the previous result is visible
    assert times["lifter"][1] - times["lifter"][0] == pytest.approx(0.03744)


def test_custom_latency_longer_than_period_is_rejected():
    with pytest.raises(ScenarioError, match=r"budget\.planning\.latency"):
        LoadScenario(data="budget: {preset: custom, planning: {period: 0.05, latency: 0.2}}")
