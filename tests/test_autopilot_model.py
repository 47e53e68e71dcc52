"""The simulated autopilots against the real ones, and their pieces by hand.

The fixtures (tests/fixtures/autopilot/, SOURCE.md) are streams of our own targets replayed on
ArduCopter and PX4 SITL with the autopilot's own LOCAL_POSITION_NED (scripts/replay_targets_sitl.py):
the model, flown on the same targets, must reach the top speed SITL reached within 20 %.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from ttl_drake.control.autopilot_model import (
    ArduCopterGuided,
    AutopilotPositionControl,
    Px4Offboard,
    _constrain_xy,
    simulate_targets,
    sqrt_controller,
    state_position,
    state_velocity,
)
from ttl_drake.control.tracking_controller import make_setpoint

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO / "tests" / "fixtures" / "autopilot"
sys.path.insert(0, str(REPO / "scripts"))


@pytest.mark.parametrize(
    "name",
    [
        # ArduCopter: a plan's raw acceleration (jerk up to 29 m/s^3) flown 37 % faster than its
        # targets; the jerk-limited stream 8 %; the same raw plan without acceleration 14 %.
        "ardupilot_plan_jerk_29",
        "ardupilot_carrot_jerk_3",
        "ardupilot_velocity_only",
        # PX4 SIH: the raw plan, 1.32 against 1.34 m/s targets.
        "px4_plan_jerk_29",
    ],
)
def test_the_model_reaches_the_top_speed_sitl_reached_within_20_percent(name):
    import fit_autopilot_model as fit

    recording = fit.load(FIXTURES / f"{name}.npz")
    params = ArduCopterGuided() if name.startswith("ardupilot") else Px4Offboard()
    result = fit.evaluate(params, recording, v_max=1.5, a_max=2.5)
    assert result["model"] == pytest.approx(result["measured"], rel=fit.AGREEMENT), result
    if name.startswith("ardupilot"):
        # ArduCopter's response itself, not just its peak: 0.05-0.07 m/s rms over 20 s.
        assert result["velocity_rms"] < 0.1, result


def test_px4_sih_flies_a_smooth_stream_slower_than_the_model_says():
    # What the model does not capture (left for the next round): PX4 SIH flew the jerk-limited
    # stream at 1.04 m/s against 1.32 m/s targets, with 0.2-0.35 m/s of noise at a hover, where the
    # model says 1.55. This test holds that gap known rather than hidden: it fails once it closes.
    import fit_autopilot_model as fit

    recording = fit.load(FIXTURES / "px4_carrot_jerk_3.npz")
    result = fit.evaluate(Px4Offboard(), recording, v_max=1.5, a_max=2.5)
    assert result["measured"] < 0.85 * result["targets"] and result["model"] > 1.2 * result["measured"]


def test_sqrt_controller_by_hand():
    # Linear (p e) up to L / p^2 = 2 / 4 = 0.5; beyond, sqrt(2 L (e - L / 2p^2)).
    assert sqrt_controller(0.4, 2.0, 2.0, 0.01) == pytest.approx(0.8)
    assert sqrt_controller(2.0, 2.0, 2.0, 0.01) == pytest.approx(math.sqrt(2 * 2.0 * (2.0 - 0.25)))
    assert sqrt_controller(-2.0, 2.0, 2.0, 0.01) == pytest.approx(-math.sqrt(7.0))
    # Never more than the error in one step: 0.01 m at dt 0.1 s is at most 0.1 m/s.
    assert sqrt_controller(0.01, 50.0, 100.0, 0.1) == pytest.approx(0.1)


def test_px4_constrain_xy_gives_the_correction_priority():
    # The correction alone is beyond the limit: it is what is left, scaled.
    np.testing.assert_allclose(_constrain_xy((3.0, 0.0), (0.0, 1.0), 2.0), (2.0, 0.0))
    # Correction (1, 0) and feed-forward (0, 2) under a 1.5 limit: 1 + s^2 4 = 2.25, s = 0.559.
    np.testing.assert_allclose(_constrain_xy((1.0, 0.0), (0.0, 2.0), 1.5), (1.0, 2.0 * math.sqrt(1.25) / 2))
    # Within the limit: the sum.
    np.testing.assert_allclose(_constrain_xy((0.3, 0.0), (0.0, 0.4), 1.5), (0.3, 0.4))


@pytest.mark.parametrize("params", [ArduCopterGuided(), Px4Offboard()], ids=["ardupilot", "px4"])
def test_a_hover_target_is_held_and_a_move_arrives(params):
    times = np.arange(0.0, 8.0, 0.05)
    here = make_setpoint([1.0, 2.0, 3.0])
    t, x = simulate_targets(
        params, times[:20], np.tile(here, (20, 1)), (np.array([1.0, 2.0, 3.0]), 0.0), 1.5, 2.5
    )
    np.testing.assert_allclose(state_position(x)[-1], [1.0, 2.0, 3.0], atol=1e-9)
    # A step of 1 m: the vehicle arrives within 5 cm in 8 s and never runs away.
    there = make_setpoint([2.0, 2.0, 3.0])
    t, x = simulate_targets(
        params, times, np.tile(there, (len(times), 1)), (np.array([1.0, 2.0, 3.0]), 0.0), 1.5, 2.5
    )
    assert np.linalg.norm(state_position(x)[-1] - [2.0, 2.0, 3.0]) < 0.05
    assert np.linalg.norm(state_velocity(x), axis=1).max() < 2.0


def test_ardupilot_extrapolates_the_last_target_until_its_timeout():
    # One message moving at 1 m/s east, then none: ArduCopter follows the target on along its
    # velocity (2 m after 2 s), and after GUID_TIMEOUT (3 s) keeps only the position: it stops.
    params = ArduCopterGuided(timeout=3.0)
    target = make_setpoint([0.0, 0.0, 3.0], [1.0, 0.0, 0.0])
    t, x = simulate_targets(
        params, [0.0, 6.0], [target, target * np.nan], (np.zeros(3) + [0, 0, 3], 0.0), 1.5, 2.5
    )
    p = state_position(x)[:, 0]
    assert p[np.searchsorted(t, 2.0)] == pytest.approx(2.0, abs=0.25)
    assert p[-1] == pytest.approx(3.0, abs=0.4)
    assert abs(state_velocity(x)[-1, 0]) < 0.05


def test_the_block_receives_the_stream_at_its_rate_and_flies_it():
    builder = DiagramBuilder()
    target = builder.AddSystem(ConstantVectorSource(make_setpoint([1.0, 0.0, 3.0])))
    dut = builder.AddSystem(
        AutopilotPositionControl(
            ArduCopterGuided(), [0.0, 0.0, 3.0], 0.0, max_speed=1.5, max_acceleration=2.5
        )
    )
    builder.Connect(target.get_output_port(), dut.GetInputPort("target"))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    simulator.AdvanceTo(6.0)
    setpoint = dut.GetOutputPort("setpoint").Eval(dut.GetMyContextFromRoot(simulator.get_context()))
    np.testing.assert_allclose(setpoint[0:3], [1.0, 0.0, 3.0], atol=0.02)
    assert np.linalg.norm(setpoint[3:6]) < 0.05
