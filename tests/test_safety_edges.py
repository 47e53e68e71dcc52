"""The safety code's edges that the mutation run of ``mavlink_vehicle`` showed no test read: exact
limits, small keep-outs and fences, the keep-out's stop, non-finite inputs, and the supervisor's
bookkeeping and operator-visible reasons. Every expected value is worked out by hand (in the
comments) or is a property stated independently of the code (a distance, a continuity bound)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ttl_drake.control.tracking_controller import hover_setpoint, make_setpoint
from ttl_drake.hardware import frames
from ttl_drake.hardware.config import MavlinkVehicle
from ttl_drake.hardware.mavlink_link import LinkSnapshot, Received
from ttl_drake.hardware.mavlink_protocol import autopilot_limit_params, mavlink
from ttl_drake.hardware.mavlink_vehicle import (
    Supervision,
    supervise,
    telemetry_from_snapshot,
)
from ttl_drake.safety.limits import (
    SafeTarget,
    SafetyLimits,
    _fraction_outside,
    _inside_band_and_fence,
    _remove_outward,
    limit_setpoint,
    project_position,
)

DT = 0.05
LIMITS = SafetyLimits()  # centre (0, 0), 30 m fence, 1-10 m band, 2 m keep-out, 1.5 m/s, 2.5 m/s^2
# The carrot's shaper (see limit_setpoint): position gain KP = 1.25 /s (a square root beyond
# 0.5 A / KP^2 = 0.8 m), velocity gain KV = 5 /s (a square root beyond J / KV^2 = 0.2 m/s); one
# step changes the acceleration by at most J dt = 0.25 m/s^2 (J = 5 m/s^3).
J, A = LIMITS.max_jerk, LIMITS.max_acceleration
KP, KV = 1.25, 5.0
BOX = SafetyLimits(center_xy=(10.0, 0.0), geofence_radius=5.0, max_altitude=8.0)
SUBJECT = np.array([0.0, 0.0, 3.0])

# The autopilot has confirmed our limits (a link that set them at engagement: see test_autopilot_promises).
LIMITS_CONFIRMED = {
    name: "confirmed" for ap in ("ardupilot", "px4") for name in autopilot_limit_params(ap, MavlinkVehicle())
}


def _at(position, velocity=(0.0, 0.0, 0.0), a=(0.0, 0.0, 0.0)) -> SafeTarget:
    """A previous target (the carrot's state one step ago)."""
    return SafeTarget(np.array(position, float), np.array(velocity, float), np.array(a, float))


# --- The limits from the spec ----------------------------------------------------------------------
def test_every_limit_of_the_spec_reaches_the_safety_limits():
    spec = MavlinkVehicle(geofence_radius=12.0, max_altitude=9.0, max_acceleration=1.7, max_speed=1.1)
    limits = SafetyLimits.FromSpec(spec, (3.0, -4.0))
    assert limits.geofence_radius == 12.0 and limits.max_altitude == 9.0
    assert limits.max_acceleration == 1.7 and limits.max_speed == 1.1


# --- Projection onto the safe set ------------------------------------------------------------------
def test_the_keep_out_projection_by_hand_for_other_radii_and_heights():
    # 3 m keep-out, same height, 1 m away: pushed out to 3 m (not sqrt(2 * 3)).
    p, why = project_position([1.0, 0, 3], SafetyLimits(min_subject_distance=3.0), subject=SUBJECT)
    np.testing.assert_allclose(p, [3, 0, 3], atol=1e-8)
    assert why == ["subject distance"]
    # A keep-out under 1 m holds too: 0.8 m, 0.3 m away -> 0.8 m.
    p, why = project_position([0.3, 0, 3], SafetyLimits(min_subject_distance=0.8), subject=SUBJECT)
    np.testing.assert_allclose(p, [0.8, 0, 3], atol=1e-8)
    assert why == ["subject distance"]
    # 1.8 m straight above the subject: 2 m needs sqrt(4 - 3.24) = 0.872 m horizontally (< 1 m).
    p, why = project_position([0.0, 0, 4.8], LIMITS, subject=SUBJECT)
    np.testing.assert_allclose(p, [math.sqrt(0.76), 0, 4.8], atol=1e-8)
    # Already 3 m away horizontally, or exactly 2 m: safe, unchanged, not reported.
    for x in (3.0, 2.0):
        p, why = project_position([x, 0, 3], LIMITS, subject=SUBJECT)
        np.testing.assert_array_equal(p, [x, 0, 3])
        assert why == []


def test_the_keep_out_push_direction_and_landing_strictly_outside():
    # 0.5 m east of the subject: pushed east to 2 m, whatever the carrot's side (it only breaks a
    # tie straight above the subject); the result is strictly outside, never 1 ulp inside.
    p, _ = project_position([0.5, 0, 3], LIMITS, subject=SUBJECT, away_from=[0, 5, 3])
    np.testing.assert_allclose(p, [2, 0, 3], atol=1e-8)
    assert np.linalg.norm(p - SUBJECT) >= 2.0
    # Straight above it (1 m up: sqrt(3) horizontally), the carrot 0.5 m north: pushed north.
    p, _ = project_position([0, 0, 4.0], LIMITS, subject=SUBJECT, away_from=[0, 0.5, 4.0])
    np.testing.assert_allclose(p, [0, math.sqrt(3), 4.0], atol=1e-8)
    assert np.linalg.norm(p - SUBJECT) >= 2.0


def test_a_projection_of_integer_coordinates_is_not_rounded():
    # 1 m below a subject at 3 m: 2 m needs sqrt(4 - 1) = 1.732 m horizontally.
    p, _ = project_position([0, 1, 2], LIMITS, subject=[0, 0, 3])
    np.testing.assert_allclose(p, [0, math.sqrt(3), 2], atol=1e-8)


# --- Velocities through an active limit ------------------------------------------------------------
def test_only_the_active_limits_remove_velocity_and_small_ones_are_active():
    up, out = np.array([0.0, 0.0, 0.5]), np.array([0.5, 0.2, 0.0])
    # 0.5 m below the (10 m) ceiling nothing is removed; at it a slow climb is.
    np.testing.assert_array_equal(_remove_outward(up, np.array([0, 0, 9.5]), LIMITS, None), up)
    np.testing.assert_array_equal(_remove_outward(up, np.array([0, 0, 10.0]), LIMITS, None), [0, 0, 0])
    # 0.5 m inside the fence nothing is removed; on a 1 m fence (the spec's smallest) it is.
    np.testing.assert_array_equal(_remove_outward(out, np.array([29.5, 0, 3]), LIMITS, None), out)
    small_fence = SafetyLimits(geofence_radius=1.0)
    np.testing.assert_allclose(_remove_outward(out, np.array([1.0, 0, 3]), small_fence, None), [0, 0.2, 0])
    # 0.5 m outside the 2 m keep-out nothing is removed; on a 0.8 m keep-out the inward part is.
    inward = np.array([-1.0, 0.3, 0.0])
    np.testing.assert_array_equal(_remove_outward(inward, np.array([2.5, 0, 3]), LIMITS, SUBJECT), inward)
    small = SafetyLimits(min_subject_distance=0.8)
    np.testing.assert_allclose(_remove_outward(inward, np.array([0.8, 0, 3]), small, SUBJECT), [0, 0.3, 0])


# --- The fraction of a step outside the keep-out ---------------------------------------------------
def test_the_fraction_of_small_and_boundary_steps_outside_the_keep_out():
    # From 2.1 m, 0.2 m straight in: the 2 m sphere is met halfway (the real steps are this small).
    f = _fraction_outside(np.array([2.1, 0, 0]), np.array([-0.2, 0, 0]), np.zeros(3), 2.0)
    assert f == pytest.approx(0.5) and f < 0.5
    # On the sphere: a step in is stopped at once, a step along it (tangential) is not.
    assert _fraction_outside(np.array([2.0, 0, 0]), np.array([-0.5, 0, 0]), np.zeros(3), 2.0) == 0.0
    assert _fraction_outside(np.array([2.0, 0, 0]), np.array([0, 1.0, 0]), np.zeros(3), 2.0) == 1.0
    # Moving away slowly, and stopping 0.2 m short of the sphere (at 1.25 of the step): whole step.
    assert _fraction_outside(np.array([3.0, 0, 0]), np.array([0.1, 0, 0]), np.zeros(3), 2.0) == 1.0
    assert _fraction_outside(np.array([3.0, 0, 0]), np.array([-0.8, 0, 0]), np.zeros(3), 2.0) == 1.0


# --- The carrot ----------------------------------------------------------------------------------
def test_the_keep_out_stops_a_step_on_its_boundary_with_the_velocity_of_that_step():
    # 2.05 m from the subject moving in at 1.5 m/s; asked to hover there. Braking at 2.5 m/s^2 the
    # step is 0.5 (1.5 + 1.375) 0.05 = 0.0719 m: it would end 1.978 m away. It stops on the 2 m
    # sphere instead, and the sent velocity is that of the shortened step: -0.05 / 0.05 = -1 m/s.
    t = limit_setpoint(hover_setpoint([2.05, 0, 3]), _at([2.05, 0, 3], [-1.5, 0, 0]), [2.05, 0, 3], 0.0,
                       LIMITS, DT, SUBJECT)  # fmt: skip
    np.testing.assert_allclose(t.position, [2.0, 0, 3], atol=1e-8)
    assert np.linalg.norm(t.position - SUBJECT) >= 2.0
    np.testing.assert_allclose(t.velocity, [-1.0, 0, 0], atol=1e-6)
    assert "subject distance (stop)" in t.limited
    # The same with a 0.8 m keep-out, from 0.85 m: stopped at 0.8 m.
    small = SafetyLimits(min_subject_distance=0.8)
    t = limit_setpoint(hover_setpoint([0.85, 0, 3]), _at([0.85, 0, 3], [-1.5, 0, 0]), [0.85, 0, 3], 0.0,
                       small, DT, SUBJECT)  # fmt: skip
    np.testing.assert_allclose(t.position, [0.8, 0, 3], atol=1e-8)
    assert "subject distance (stop)" in t.limited
    # From exactly on the sphere, still moving in at 1 m/s: no step at all.
    t = limit_setpoint(hover_setpoint([2.0, 0, 3]), _at([2.0, 0, 3], [-1.0, 0, 0]), [2.0, 0, 3], 0.0,
                       LIMITS, DT, SUBJECT)  # fmt: skip
    np.testing.assert_array_equal(t.position, [2.0, 0, 3])
    np.testing.assert_allclose(t.velocity, 0.0, atol=1e-12)


def test_a_subject_far_away_changes_nothing():
    t = limit_setpoint(hover_setpoint([0, 0, 3]), _at([0, 0, 3]), [0, 0, 3], 0.0, LIMITS, DT, [10.0, 0, 1])
    assert t.limited == ()
    np.testing.assert_array_equal(t.position, [0, 0, 3])


def test_on_the_keep_out_the_carrot_slides_along_it_toward_its_goal():
    # On the sphere at (2, 0, 3), asked for (1, 1, 3): the goal is pushed out to 2 m along (1, 1),
    # e = goal - p0 = (sqrt(2) - 2, sqrt(2), 0) (1.53 m: the shaper's linear range). From rest the
    # carrot's acceleration along e starts at the jerk limit, J dt: v = J dt^2 e / |e|, minus its
    # part into the subject (-x): v = (0, J dt^2 sqrt(2) / |e|, 0).
    t = limit_setpoint(hover_setpoint([1, 1, 3]), _at([2, 0, 3]), [2, 0, 3], 0.0, LIMITS, DT, SUBJECT)
    e = np.array([math.sqrt(2) - 2, math.sqrt(2)])
    np.testing.assert_allclose(t.velocity, [0, J * DT**2 * math.sqrt(2) / np.linalg.norm(e), 0], atol=1e-9)
    assert t.position[1] > 0 and "subject distance (stop)" not in t.limited
    assert np.linalg.norm(t.position - SUBJECT) >= 2.0


def test_a_feedforward_into_the_subject_at_the_goal_is_dropped():
    # Asked for 1 m from the subject, moving and accelerating into it at 1 m/s, 1 m/s^2: the goal
    # is 2 m away, where both point into the keep-out, so both go. From rest 0.1 m from that goal:
    # v_des = KP 0.1 = 0.125 m/s; the acceleration toward it starts at the jerk limit: v = J dt^2.
    sp = make_setpoint([1.0, 0, 3], [-1.0, 0, 0], [-1.0, 0, 0])
    t = limit_setpoint(sp, _at([2.1, 0, 3]), [2.1, 0, 3], 0.0, LIMITS, DT, SUBJECT)
    np.testing.assert_allclose(t.velocity, [-J * DT**2, 0, 0], atol=1e-12)
    assert t.limited == ("subject distance", "jerk")


def test_a_request_straight_above_the_subject_is_pushed_toward_the_carrot():
    # Subject at 2 m height, request 1 m above it, the carrot 3 m north: the goal is sqrt(3) m north
    # of the subject, so the carrot moves straight south (no east component).
    subject = [0.0, 0.0, 2.0]
    t = limit_setpoint(hover_setpoint([0, 0, 3]), _at([0, 3, 3]), [0, 3, 3], 0.0, LIMITS, DT, subject)
    assert t.position[0] == 0.0 and t.position[1] < 3.0 and "subject distance" in t.limited


@pytest.mark.parametrize(
    "start, velocity, asked, stop, why",
    [
        # 1 cm under the ceiling (8 m) climbing at 1.5 m/s: stopped on it at 0.01 / 0.05 = 0.2 m/s.
        ([10.0, 0, 7.99], [0, 0, 1.5], [10.0, 0, 8], [10.0, 0, 8], "altitude (stop)"),
        # 1 cm inside the fence moving out at 1.5 m/s, exactly on the floor or on the ceiling.
        ([14.99, 0, 1.0], [1.5, 0, 0], [15.0, 0, 1.0], [15.0, 0, 1.0], "geofence (stop)"),
        ([14.99, 0, 8.0], [1.5, 0, 0], [15.0, 0, 8.0], [15.0, 0, 8.0], "geofence (stop)"),
        # Exactly on the fence, still moving out at 1 m/s: it stays on it.
        ([15.0, 0, 4.0], [1.0, 0, 0], [15.0, 0, 4.0], [15.0, 0, 4.0], "geofence (stop)"),
    ],
)
def test_once_inside_the_band_and_fence_the_carrot_stops_on_their_boundary(start, velocity, asked, stop, why):
    t = limit_setpoint(hover_setpoint(asked), _at(start, velocity), start, 0.0, BOX, DT)
    np.testing.assert_allclose(t.position, stop, atol=1e-12)
    np.testing.assert_allclose(t.velocity, (np.array(stop) - start) / DT, atol=1e-9)
    assert why in t.limited


def test_from_below_the_floor_the_sent_velocity_is_the_end_of_the_step():
    # Measured 0.4 m below the floor, asked to hover there: the goal is the floor, 0.4 m up; from rest
    # v_des = KP 0.4 = 0.5 m/s, a = sqrt(2 J (0.5 - 0.1)) = 2 m/s^2, above J dt: the jerk limit,
    # v = J dt^2 = 0.0125 m/s, z = 0.6 + 0.5 v dt.
    t = limit_setpoint(hover_setpoint([0, 0, 0.6]), None, [0, 0, 0.6], 0.0, LIMITS, DT)
    np.testing.assert_allclose(t.velocity, [0, 0, J * DT * DT], atol=1e-12)
    np.testing.assert_allclose(t.acceleration, [0, 0, J * DT], atol=1e-9)
    np.testing.assert_allclose(t.position, [0, 0, 0.6 + 0.5 * J * DT**3], atol=1e-12)
    assert "jerk" in t.limited and "below the floor: climbing" in t.limited


def test_the_descent_limit_uses_the_lower_of_carrot_and_vehicle():
    # The carrot at 3 m descending at 1 m/s, the vehicle measured at 1.5 m: 0.5 m above the floor it
    # may descend at sqrt(2 * 0.25 * 0.5) = 0.5 m/s only.
    t = limit_setpoint(hover_setpoint([0, 0, 1.0]), _at([0, 0, 3], [0, 0, -1]), [0, 0, 1.5], 0.0, LIMITS, DT)
    assert t.velocity[2] == pytest.approx(-0.5) and "descent near the ground" in t.limited
    # Without a measured height, the carrot's own (1.5 m) decides: the same 0.5 m/s.
    nan = [np.nan] * 3
    t = limit_setpoint(hover_setpoint([0, 0, 1.0]), _at([0, 0, 1.5], [0, 0, -1]), nan, 0.0, LIMITS, DT)
    assert t.velocity[2] == pytest.approx(-0.5) and "descent near the ground" in t.limited
    # The carrot above the floor but the vehicle measured below it: no descent at all.
    t = limit_setpoint(hover_setpoint([0, 0, 1.0]), _at([0, 0, 1.2], [0, 0, -0.3]), [0, 0, 0.9], 0.0,
                       LIMITS, DT)  # fmt: skip
    assert t.velocity[2] == 0.0 and "below the floor: climbing" in t.limited


def test_hovering_on_the_floor_is_not_a_limited_descent():
    t = limit_setpoint(hover_setpoint([0, 0, 1.0]), None, [0, 0, 1.0], 0.0, LIMITS, DT)
    assert t.limited == ()
    np.testing.assert_array_equal(t.position, [0, 0, 1.0])


def test_a_request_exactly_at_the_speed_or_acceleration_limit_is_not_reported():
    dt = 1 / 16  # exact in binary: the request below is exactly one step of its own motion
    # Cruising at exactly 1.5 m/s, on the path.
    t = limit_setpoint(make_setpoint([1.5 * dt, 0, 3], [1.5, 0, 0]), _at([0, 0, 3], [1.5, 0, 0]), [0, 0, 3],
                       0.0, LIMITS, dt)  # fmt: skip
    assert t.limited == ()
    np.testing.assert_array_equal(t.velocity, [1.5, 0, 0])
    # Accelerating at exactly 2.5 m/s^2 (the carrot already is), on the path: v = 2.5 dt, p = 0.5 v dt.
    v = 2.5 * dt
    accelerating = _at([0, 0, 3], a=[2.5, 0, 0])
    request = make_setpoint([0.5 * v * dt, 0, 3], [v, 0, 0], [2.5, 0, 0])
    t = limit_setpoint(request, accelerating, [0, 0, 3], 0.0, LIMITS, dt)
    assert t.limited == ()
    np.testing.assert_array_equal(t.acceleration, [2.5, 0, 0])
    # From rest the same request is a jump of acceleration: the jerk limit takes it in J dt steps.
    t = limit_setpoint(make_setpoint([0.5 * v * dt, 0, 3], [v, 0, 0], [2.5, 0, 0]), _at([0, 0, 3]), [0, 0, 3],
                       0.0, LIMITS, dt)  # fmt: skip
    assert "jerk" in t.limited
    np.testing.assert_allclose(t.acceleration, [J * dt, 0, 0], atol=1e-12)


def stoppable(d: float) -> float:
    """The approach speed from which the carrot can stop within d when it must first reach its
    braking (A / 2) at the jerk limit: v^2 / A + v A / J = d."""
    return 0.5 * A * (math.sqrt((A / J) ** 2 + 4.0 * d / A) - A / J)


def test_a_far_goal_from_rest_is_speed_limited_and_a_near_one_stoppable():
    # 10 m: stoppable 4.4 m/s, above 1.5 m/s. 1 m: sqrt(2 * 1.25 * (1 - 0.4)) = 1.22 m/s by the
    # square root and stoppable(1) = 1.08 m/s: under the limit, not reported.
    assert stoppable(10.0) > 1.5 > stoppable(1.0)
    t = limit_setpoint(hover_setpoint([10.0, 0, 3]), _at([0, 0, 3]), [0, 0, 3], 0.0, LIMITS, DT)
    assert "speed" in t.limited
    t = limit_setpoint(hover_setpoint([1.0, 0, 3]), _at([0, 0, 3]), [0, 0, 3], 0.0, LIMITS, DT)
    assert "speed" not in t.limited


def test_a_far_goal_is_approached_no_faster_than_half_the_acceleration_can_brake():
    # 4 m from the goal (after this step) at 2 m/s with 1 m/s^2: the square root allows
    # sqrt(2 0.5 (4 - 0.16)) = 1.96 m/s, and stopping with the braking (0.5 m/s^2) reached at the
    # jerk limit first (0.2 s): v^2 / 1 + 0.2 v = 4, v = 1.90 m/s, under the 2 m/s it could brake
    # from at 0.5 m/s^2 alone; so it slows: a = KV (1.90 - 2) = -0.49, the jerk limit's -J dt.
    limits = SafetyLimits(max_speed=10.0, max_acceleration=1.0)
    t = limit_setpoint(hover_setpoint([4.1, 0, 3]), _at([0, 0, 3], [2.0, 0, 0]), [0, 0, 3], 0.0, limits, DT)
    v_des = min(math.sqrt(2 * 0.5 * (4.0 - 0.5 / KP**2 / 2)), 0.5 * (math.sqrt(0.2**2 + 2 * 4.0 / 0.5) - 0.2))
    assert v_des < math.sqrt(2 * 0.5 * 1.0 * 4.0) and KV * (2.0 - v_des) > J * DT
    np.testing.assert_allclose(t.velocity, [2.0 - J * DT**2, 0, 0], atol=1e-9)


def test_a_small_offset_is_closed_by_the_linear_shaper():
    # dt = 0.1 (two periods at 20 Hz): 1 cm from the goal from rest, v_des = min(KP 0.01,
    # stoppable(0.01)) = 0.0125 m/s and a = KV v_des, well under the jerk limit: v = a dt.
    t = limit_setpoint(hover_setpoint([0.01, 0, 3]), _at([0, 0, 3]), [0, 0, 3], 0.0, LIMITS, 0.1)
    v_des = min(KP * 0.01, stoppable(0.01))
    np.testing.assert_allclose(t.velocity, [KV * v_des * 0.1, 0, 0], atol=1e-12)


def test_non_finite_feedforward_components_are_zero_and_the_others_stay():
    # Hovering, with a velocity feed-forward of (+-inf, 0.5, 0): the y part stays; from rest that
    # is a = KV 0.5 = 0.6 m/s^2, above J dt: v = J dt^2 north. A NaN feed-forward is none at all.
    for bad in (np.inf, -np.inf):
        t = limit_setpoint(
            make_setpoint([0, 0, 3], [bad, 0.5, 0]), _at([0, 0, 3]), [0, 0, 3], 0.0, LIMITS, DT
        )
        np.testing.assert_allclose(t.velocity, [0, J * DT**2, 0], atol=1e-12)
    t = limit_setpoint(make_setpoint([0, 0, 3], [np.nan, 0, 0]), _at([0, 0, 3]), [0, 0, 3], 0.0, LIMITS, DT)
    np.testing.assert_array_equal(t.velocity, [0, 0, 0])
    np.testing.assert_array_equal(t.position, [0, 0, 3])


def test_the_first_yaw_starts_at_the_measured_heading_or_zero():
    t = limit_setpoint(hover_setpoint([0, 0, 3], yaw=1.0), None, [0, 0, 3], 1.0, LIMITS, DT)
    assert t.yaw == pytest.approx(1.0) and t.limited == ()
    t = limit_setpoint(hover_setpoint([0, 0, 3], yaw=0.0), None, [0, 0, 3], np.nan, LIMITS, DT)
    assert t.yaw == 0.0


def test_the_yaw_rate_feedforward_is_passed_limited_or_dropped():
    def yaw_request(yaw, rate):
        sp = hover_setpoint([0, 0, 3], yaw=yaw)
        sp[13] = rate
        return limit_setpoint(sp, None, [0, 0, 3], 0.0, LIMITS, DT)

    assert yaw_request(0.0, 0.5).yaw_rate == 0.5
    exact = yaw_request(0.0, math.radians(90))  # exactly the limit: passed, not reported
    assert exact.yaw_rate == math.radians(90) and exact.limited == ()
    fast = yaw_request(0.0, 2.0)
    assert fast.yaw_rate == math.radians(90) and fast.limited == ("yaw rate",)
    assert yaw_request(0.0, np.nan).yaw_rate == 0.0
    # 30 deg away: 90 deg/s * 0.05 s = 4.5 deg this step, at the limit's rate.
    turn = yaw_request(math.radians(30), 0.0)
    assert turn.yaw == pytest.approx(math.radians(4.5)) and turn.yaw_rate == pytest.approx(math.radians(90))


def test_a_setpoint_of_the_wrong_size_holds_like_a_non_finite_one():
    t = limit_setpoint(np.zeros(3), _at([0, 0, 3]), [0, 0, 3], 0.2, LIMITS, DT)
    assert "non-finite setpoint: hold" in t.limited
    np.testing.assert_array_equal(t.position, [0, 0, 3])
    assert t.yaw == pytest.approx(0.0) and t.yaw_rate == 0.0


# --- Telemetry --------------------------------------------------------------------------------------
def _messages(t_pos, t_att, *, z=-3.0, yaw_ned=0.0, gimbal_time=None, gimbal_q=None, gimbal_flags=None):
    pos = mavlink.MAVLink_local_position_ned_message(0, 1.0, 2.0, z, 0.5, 0.0, 0.0)
    q = frames.ned_quaternion_from_euler(0.0, 0.0, yaw_ned)
    att = mavlink.MAVLink_attitude_quaternion_message(0, *q, 0.0, 0.0, 0.0, [0, 0, 0, 0])
    messages = {"LOCAL_POSITION_NED": Received(pos, t_pos), "ATTITUDE_QUATERNION": Received(att, t_att)}
    if gimbal_time is not None:
        flags = gimbal_flags
        if flags is None:
            flags = mavlink.GIMBAL_DEVICE_FLAGS_YAW_LOCK | mavlink.GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME
        gq = (
            gimbal_q
            if gimbal_q is not None
            else frames.ned_quaternion_from_euler(0, math.radians(-30), math.radians(45))
        )
        g = mavlink.MAVLink_gimbal_device_attitude_status_message(0, 0, 0, flags, list(gq), 0, 0, 0, 0)
        messages["GIMBAL_DEVICE_ATTITUDE_STATUS"] = Received(g, gimbal_time)
    return messages


def test_stale_position_is_named_and_the_gimbal_is_kept_when_the_vehicle_telemetry_is_bad():
    # Position 0.7 s old (attitude fresh): named; the gimbal (0.1 s old, 45 deg NE, 30 deg down)
    # still reports.
    tele = telemetry_from_snapshot(
        LinkSnapshot(time=10.0, messages=_messages(9.3, 9.9, gimbal_time=9.9)), 0.5
    )
    assert tele.reason == "stale telemetry: LOCAL_POSITION_NED is 0.70 s old"
    np.testing.assert_allclose(tele.gimbal_angles, np.radians([45, -30]), atol=1e-9)
    # A NaN height: not good, but the rest of the state, the age and the gimbal are kept.
    bad = telemetry_from_snapshot(
        LinkSnapshot(time=10.0, messages=_messages(9.9, 9.9, z=np.nan, gimbal_time=9.9)), 0.5
    )
    assert not bad.good and bad.reason == "non-finite telemetry" and bad.age == pytest.approx(0.1)
    # (a NaN position component spreads through the NED -> W rotation; velocity and yaw are kept)
    assert np.isnan(bad.state[2]) and bad.state[5] == pytest.approx(math.pi / 2)
    np.testing.assert_allclose(bad.state[6:9], [0, 0.5, 0], atol=1e-12)
    np.testing.assert_allclose(bad.gimbal_angles, np.radians([45, -30]), atol=1e-9)


def test_a_vehicle_frame_gimbal_yaw_is_made_absolute_with_the_vehicle_heading():
    # Vehicle heading 30 deg (NED), gimbal 45 deg right of the nose and 30 deg down: 75 deg from
    # north = 15 deg in W (counter-clockwise from east).
    gq = frames.ned_quaternion_from_euler(0.0, math.radians(-30), math.radians(45))
    messages = _messages(9.9, 9.9, yaw_ned=math.radians(30), gimbal_time=9.9, gimbal_q=gq,
                         gimbal_flags=mavlink.GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME)  # fmt: skip
    tele = telemetry_from_snapshot(LinkSnapshot(time=10.0, messages=messages), 0.5)
    np.testing.assert_allclose(tele.gimbal_angles, np.radians([15, -30]), atol=1e-9)
    # A gimbal quaternion of NaNs is no gimbal report.
    messages = _messages(9.9, 9.9, gimbal_time=9.9, gimbal_q=[np.nan] * 4)
    assert telemetry_from_snapshot(LinkSnapshot(time=10.0, messages=messages), 0.5).gimbal_angles is None


# --- The supervisor ---------------------------------------------------------------------------------
def _snap(t, *, mode="GUIDED", armed=True, connected=True, autopilot="ardupilot", ned=(1.0, 2.0, -3.0),
          vel_ned=(0.0, 0.0, 0.0), yaw_ned=0.0, fresh=True, **kw) -> LinkSnapshot:  # fmt: skip
    """ArduPilot (by default) hovering at NED ned = W (2, 1, 3), heading north (W yaw pi/2)."""
    received = t if fresh else t - 10.0
    pos = mavlink.MAVLink_local_position_ned_message(0, *ned, *vel_ned)
    q = frames.ned_quaternion_from_euler(0.0, 0.0, yaw_ned)
    att = mavlink.MAVLink_attitude_quaternion_message(0, *q, 0.0, 0.0, 0.0, [0, 0, 0, 0])
    messages = {"LOCAL_POSITION_NED": Received(pos, received), "ATTITUDE_QUATERNION": Received(att, received)}
    return LinkSnapshot(time=t, connected=connected, autopilot=autopilot, mode=mode, armed=armed,
                        messages=messages, **{"params": LIMITS_CONFIRMED, **kw})  # fmt: skip


def _step(sup, snap, spec=None, setpoint=None, requests=0, subject=None):
    spec = spec or MavlinkVehicle()
    setpoint = hover_setpoint([2.0, 1.0, 3.0], yaw=math.pi / 2) if setpoint is None else setpoint
    tele = telemetry_from_snapshot(snap, spec.stale_timeout)
    return supervise(sup, snap, tele, setpoint, subject, spec, requests)


def test_the_geofence_is_centred_on_the_first_good_position_for_the_whole_run():
    # First seen 100 m east (NED y): a request 10 m further east is inside the fence about it.
    sup = _step(Supervision(), _snap(0.0, ned=(0.0, 100.0, -3.0)), setpoint=hover_setpoint([110.0, 0, 3]))
    assert sup.phase == "engaged" and sup.origin_xy == (100.0, 0.0)
    sup = _step(sup, _snap(0.05, ned=(0.0, 105.0, -3.0)), setpoint=hover_setpoint([110.0, 0, 3]))
    assert sup.origin_xy == (100.0, 0.0)
    assert "geofence" not in sup.target.limited and sup.target.position[0] > 100.0


def test_the_takeoff_is_asked_for_only_while_engaging():
    spec = MavlinkVehicle(allow_arming=True, takeoff_altitude=2.5)
    sup = _step(Supervision(), _snap(0.0, armed=False, ned=(1.0, 2.0, 0.0)), spec)
    assert sup.phase == "engaging" and sup.takeoff_altitude == 2.5
    air = dict(ned=(1.0, 2.0, -2.4), landed_state=mavlink.MAV_LANDED_STATE_IN_AIR)
    up = _step(sup, _snap(0.05, **air), spec)
    assert up.phase == "engaged"
    up = _step(up, _snap(0.1, **air), spec)
    assert up.phase == "engaged" and up.takeoff_altitude is None
    lost = _step(up, _snap(0.15, connected=False), spec)
    assert lost.phase == "hold" and lost.takeoff_altitude is None


def test_the_engaging_reason_says_what_is_missing():
    spec = MavlinkVehicle(allow_arming=True, takeoff_altitude=2.5)
    ground = dict(mode="STABILIZE", armed=False, ned=(1.0, 2.0, 0.0))
    sup = _step(Supervision(), _snap(0.0, **ground), spec)
    assert (
        sup.reason
        == "switching to GUIDED (now STABILIZE); arming: requested; taking off to 2.5 m (at 0.00 m)"
    )
    # The link's arming progress is shown as it is.
    busy = _step(sup, _snap(0.05, **ground, arming="attempt 2: PreArm: GPS"), spec)
    assert "arming: attempt 2: PreArm: GPS" in busy.reason
    # Up at 2.4 m (>= 0.9 * 2.5) in GUIDED but not armed: only the arming is missing.
    air = dict(ned=(1.0, 2.0, -2.4), landed_state=mavlink.MAV_LANDED_STATE_IN_AIR)
    high = _step(sup, _snap(0.05, armed=False, **air), spec)
    assert high.phase == "engaging" and high.reason == "arming: requested"
    # Without allow_arming the operator is told to arm it.
    mine = _step(Supervision(), _snap(0.0, armed=False, ned=(1.0, 2.0, 0.0)), MavlinkVehicle())
    assert mine.reason.startswith("disarmed and allow_arming is false: arm it yourself")


def test_a_request_made_before_the_vehicle_is_there_stays_pending_and_is_used_once():
    spec = MavlinkVehicle(engage_on_start=False)
    sup = _step(Supervision(), _snap(0.0, connected=False), spec, requests=1)
    assert sup.phase == "connecting"
    sup = _step(sup, _snap(0.05), spec, requests=1)
    assert sup.phase == "hold" and sup.reason == "waiting for RequestEngage()"
    sup = _step(sup, _snap(0.1), spec, requests=1)  # the pending request
    assert sup.phase == "engaged"
    # The pilot takes over; the same (already used) request does not take the vehicle back.
    sup = _step(sup, _snap(0.15, mode="LOITER"), spec, requests=1)
    assert sup.phase == "hold"
    for k in range(2, 5):
        sup = _step(sup, _snap(0.05 * k + 0.1, mode="LOITER"), spec, requests=1)
        assert sup.phase == "hold" and sup.mode_wanted is None and not sup.control


def test_a_pilot_mode_change_holds_without_asking_for_the_hold_mode():
    sup = _step(Supervision(), _snap(0.0))
    sup = _step(sup, _snap(0.05, mode="LOITER"))
    assert sup.reason == "pilot took over: mode changed to LOITER; hold until RequestEngage()"
    assert not sup.command_hold and sup.mode_wanted is None


def test_the_link_reports_for_this_engagement_count_and_older_ones_do_not():
    sup = _step(Supervision(), _snap(0.0))
    # The link echoes our engagement (ours), with no takeover and no failed arming: still engaged.
    for k in range(1, 3):
        sup = _step(sup, _snap(0.05 * k, engagement=1))
        assert sup.phase == "engaged" and sup.mode_wanted == "GUIDED"
    sup = _step(sup, _snap(0.15, mode="LOITER", engagement=1, takeover="mode changed from GUIDED to LOITER"))
    assert sup.phase == "hold"
    sup = _step(sup, _snap(0.2, engagement=1), requests=1)
    assert sup.phase == "engaged" and sup.engagement == 2
    # The link still reports engagement 1's takeover and a failed arming of it: not ours any more.
    old = dict(
        engagement=1, takeover="mode changed from GUIDED to LOITER", arming_failed=True, arming="failed"
    )
    sup = _step(sup, _snap(0.25, **old))
    assert sup.phase == "engaged"


def test_link_loss_reasons_carry_the_links_error_only_when_it_is_about_the_loss():
    sup = _step(Supervision(), _snap(0.0))
    lost = _step(sup, _snap(0.05, connected=False, last_error="serial: device busy"))
    assert lost.failsafe_reason == "link lost" and lost.reason == "link lost; hold until RequestEngage()"
    assert lost.takeover == "" and lost.arming_failed == ""
    # The link's own loss message is kept in the reason while the link stays down.
    error = "link lost: no message for 0.81 s"
    lost = _step(sup, _snap(0.05, connected=False, last_error=error))
    lost = _step(lost, _snap(0.1, connected=False, last_error=error))
    assert lost.reason == f"link lost ({error}); hold until RequestEngage()"


def test_a_stale_hold_becomes_a_link_loss_and_the_link_coming_back_is_said():
    sup = _step(Supervision(), _snap(0.0))
    stale = _step(sup, _snap(1.0, fresh=False))
    assert stale.phase == "hold" and stale.reason.startswith("stale telemetry")
    lost = _step(stale, _snap(1.05, connected=False, fresh=False))
    assert lost.reason == "link lost; hold until RequestEngage()"
    back = _step(lost, _snap(1.1))
    assert back.reason == "link back after a loss; holding until RequestEngage()"
    # A second loss after that is a loss again (the hold mode is decided once it is back).
    again = _step(back, _snap(1.15, connected=False))
    assert again.reason == "link lost; hold until RequestEngage()"


def test_the_hold_mode_is_asked_for_again_after_a_second_engagement():
    sup = _step(Supervision(), _snap(0.0))
    sup = _step(sup, _snap(1.0, fresh=False))  # stale: hold, BRAKE asked for ...
    assert sup.mode_wanted == "BRAKE"
    sup = _step(sup, _snap(1.05, mode="BRAKE", fresh=False))  # ... and reached
    assert sup.hold_mode_reached and sup.mode_wanted is None
    sup = _step(sup, _snap(1.1, mode="BRAKE"), requests=1)
    sup = _step(sup, _snap(1.15), requests=1)
    assert sup.phase == "engaged" and sup.engagement == 2
    sup = _step(sup, _snap(2.0, fresh=False), requests=1)  # stale again, in GUIDED: BRAKE again
    assert sup.phase == "hold" and sup.mode_wanted == "BRAKE"


def test_engaged_the_reason_stays_empty_and_a_pilot_hold_keeps_its_reason():
    sup = _step(Supervision(), _snap(0.0))
    for k in range(1, 4):
        sup = _step(sup, _snap(0.05 * k))
        assert sup.phase == "engaged" and sup.reason == ""
    sup = _step(sup, _snap(0.2, mode="LOITER"))
    reason = sup.reason
    sup = _step(sup, _snap(0.25, mode="LOITER"))
    assert sup.reason == reason


def test_a_vehicle_left_to_its_own_mode_is_reported_once():
    sup = _step(Supervision(), _snap(0.0))
    sup = _step(sup, _snap(1.0, mode="RTL", fresh=False))
    sup = _step(sup, _snap(1.05, mode="RTL", fresh=False))
    sup = _step(sup, _snap(1.1, mode="RTL", fresh=False))
    assert sup.reason.count("the vehicle is in RTL (not ours): left to it") == 1 and sup.mode_wanted is None


def test_the_first_engaged_target_starts_from_the_measured_heading_and_motion():
    # Heading north (W yaw pi/2) and asked for it: no turn. Moving north at 0.5 m/s, asked to hover
    # where it is: it brakes, from an acceleration of zero (unknown at engagement) at the jerk
    # limit: v = 0.5 - J dt^2 = 0.4925 m/s north.
    sup = _step(Supervision(), _snap(0.0, vel_ned=(0.5, 0.0, 0.0)))
    assert sup.phase == "engaged" and sup.target.yaw == pytest.approx(math.pi / 2)
    np.testing.assert_allclose(sup.target.velocity, [0, 0.5 - J * DT**2, 0], atol=1e-9)


def test_px4_engaging_hover_starts_from_the_measured_motion_and_keeps_out_of_the_subject():
    px4 = dict(autopilot="px4", mode="AUTO.LOITER")
    sup = _step(Supervision(), _snap(0.0, vel_ned=(0.5, 0.0, 0.0), **px4))
    assert sup.phase == "engaging"
    np.testing.assert_allclose(sup.target.velocity, [0, 0.5 - J * DT**2, 0], atol=1e-9)  # as above
    # A subject 1 m below the engage point: the hover is pushed out of the 2 m keep-out.
    sup = _step(Supervision(), _snap(0.0, **px4), subject=np.array([2.0, 1.0, 2.0]))
    assert "subject distance" in sup.target.limited


def test_px4_offboard_is_asked_for_one_second_after_engaging_whatever_the_clock():
    px4 = dict(autopilot="px4", mode="AUTO.LOITER")
    sup = _step(Supervision(), _snap(100.0, **px4))
    assert sup.phase == "engaging" and sup.mode_wanted is None
    sup = _step(sup, _snap(100.5, **px4))
    assert sup.mode_wanted is None
    assert _step(sup, _snap(101.0, **px4)).mode_wanted == "OFFBOARD"


def test_px4_engaged_targets_continue_the_engaging_hover_without_a_jump():
    px4 = dict(autopilot="px4", mode="AUTO.LOITER")
    sup = _step(Supervision(), _snap(0.0, **px4))
    for k in range(1, 21):  # the vehicle drifts 1 m north (NED x) while the carrot hovers
        sup = _step(sup, _snap(0.05 * k, ned=(1.0 + 0.05 * k, 2.0, -3.0), **px4))
    hover = sup.target.position
    sup = _step(sup, _snap(1.05, ned=(2.0, 2.0, -3.0), autopilot="px4", mode="OFFBOARD"))
    assert sup.phase == "engaged"
    assert np.linalg.norm(sup.target.position - hover) <= 1.5 * 0.05 + 1e-9


def test_inside_the_band_and_fence_by_hand():
    # The 1-10 m band and the 30 m fence about (0, 0), boundaries included, nothing beyond them.
    assert _inside_band_and_fence(np.array([0.0, 0.0, 10.0]), LIMITS)
    assert _inside_band_and_fence(np.array([30.0, 0.0, 1.0]), LIMITS)
    assert not _inside_band_and_fence(np.array([0.0, 0.0, 10.5]), LIMITS)  # half a metre too high
    assert not _inside_band_and_fence(np.array([0.0, 0.0, 0.5]), LIMITS)
    assert not _inside_band_and_fence(np.array([45.0, 0.0, 5.0]), LIMITS)  # 1.5x the fence radius
    assert not _inside_band_and_fence(np.array([0.0, 31.0, 5.0]), LIMITS)
