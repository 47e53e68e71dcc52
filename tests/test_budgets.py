"""Compute budgets (paper Table I) and how latency shows up in the diagram."""

import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem

from ttl_drake.budgets import PAPER_RUNTIME_MS, ResolveBudgets, pipeline_latency
from ttl_drake.diagrams import StageTimes, _release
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


class _Capture(LeafSystem):
    """A stage that, like the detector, stores the time of each of its periodic samples."""

    def __init__(self, period, offset):
        super().__init__()
        self._index = self.DeclareDiscreteState(1)
        self.DeclarePeriodicDiscreteUpdateEvent(period, offset, self._sample)
        self.DeclareStateOutputPort("capture_time", self._index)

    def _sample(self, context, state):
        state.get_mutable_vector().SetAtIndex(0, context.get_time())


@pytest.mark.parametrize("preset", ["paper", "measured"])
def test_every_result_is_released_once_even_when_latency_equals_the_period(preset):
    # The detector runs back to back: its latency is its period, so its release falls on its next
    # capture. Both are periodic events whose times are computed apart (offset + n period): when
    # rounding put the release a hair after the capture, it released the new capture at once and
    # the one before was never released (32 s into a Table II dance, every other detection was
    # lost and the lifter's window never filled again). Expected here by hand: the capture of
    # n periods ago, at every release, for 80 s.
    budgets = ResolveBudgets(ComputeBudget(preset=preset), camera_fps=60.0)  # detector-bound
    period = budgets.detector.period
    assert budgets.detector.latency == pytest.approx(period)  # the case under test
    capture_offset, release_offset = StageTimes(budgets)["detector"]
    builder = DiagramBuilder()
    capture = builder.AddSystem(_Capture(period, capture_offset))
    released = _release(builder, "detector", capture.get_output_port(), period, release_offset, size=1)
    builder.ExportOutput(released, "released")
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    wrong = []
    for n in range(int(80.0 / period)):
        release = release_offset + n * period
        simulator.AdvanceTo(release + 1e-6)
        seen = diagram.get_output_port(0).Eval(context)[0]
        if abs(seen - (capture_offset + n * period)) > 1e-9:
            wrong.append((round(release, 4), seen))
    assert not wrong, f"{len(wrong)} releases showed another capture, first {wrong[:3]}"
