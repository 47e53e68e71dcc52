"""The safety limits' pieces and the telemetry decoding, one by one, against hand calculations and
Drake (the mutation run of scripts/mutation_score.py showed which of their branches no test read)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydrake.common.eigen_geometry import Quaternion
from pydrake.math import RollPitchYaw, RotationMatrix

from ttl_drake.control.tracking_controller import hover_setpoint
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
    SafetyLimits,
    _fraction_outside,
    _remove_outward,
    limit_setpoint,
    project_position,
)

LIMITS = SafetyLimits(center_xy=(10.0, 0.0), geofence_radius=5.0, max_altitude=8.0, min_subject_distance=2.0)
ORIGIN = np.zeros(3)

# The autopilot has confirmed our limits (a link that set them at engagement: see test_autopilot_promises).
LIMITS_CONFIRMED = {
    name: "confirmed" for ap in ("ardupilot", "px4") for name in autopilot_limit_params(ap, MavlinkVehicle())
}


# --- Keep-out, fence and altitude band, by hand ----------------------------------------------------
def test_fraction_of_a_step_that_stays_outside_the_keep_out():
    # From 3 m out, 2 m straight in: the sphere of 2 m is reached halfway.
    assert _fraction_outside(np.array([3.0, 0, 0]), np.array([-2.0, 0, 0]), ORIGIN, 2.0) == pytest.approx(0.5)
    # 3-4-5: from (4, 3) toward (0, 3): |(x, 3)| = 2 never (3 > 2): the whole step.
    assert _fraction_outside(np.array([4.0, 3, 0]), np.array([-4.0, 0, 0]), ORIGIN, 2.0) == 1.0
    assert _fraction_outside(np.array([3.0, 0, 0]), np.array([1.0, 0, 0]), ORIGIN, 2.0) == 1.0  # moving away
    assert _fraction_outside(np.array([3.0, 0, 0]), np.array([-0.5, 0, 0]), ORIGIN, 2.0) == 1.0  # stops short
    assert _fraction_outside(np.array([1.0, 0, 0]), np.array([-0.5, 0, 0]), ORIGIN, 2.0) == 1.0  # already in
    assert _fraction_outside(np.array([3.0, 0, 0]), np.zeros(3), ORIGIN, 2.0) == 1.0
    # Offset subject: (5, 5, 1); from 4 m above it, 4 m down: reached after 2 m.
    f = _fraction_outside(np.array([5.0, 5, 5]), np.array([0, 0, -4.0]), np.array([5.0, 5, 1]), 2.0)
    assert f == pytest.approx(0.5) and f < 0.5


def test_velocity_through_an_active_limit_is_removed_and_nothing_else():
    v = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(_remove_outward(v, np.array([10.0, 0, 4]), LIMITS, None), v)  # inside
    np.testing.assert_allclose(
        _remove_outward(v, np.array([10.0, 0, 8.0]), LIMITS, None), [1, 2, 0]
    )  # ceiling
    np.testing.assert_allclose(
        _remove_outward(-v, np.array([10.0, 0, 1.0]), LIMITS, None), [-1, -2, 0]
    )  # floor
    # On the fence 5 m east of its centre (10, 0): the eastward part goes, the rest stays.
    np.testing.assert_allclose(_remove_outward(v, np.array([15.0, 0, 4]), LIMITS, None), [0, 2, 3])
    np.testing.assert_allclose(_remove_outward(-v, np.array([15.0, 0, 4]), LIMITS, None), -v)  # inward: kept
    # On the keep-out sphere 2 m north of the subject at (10, 0, 1): the southward part goes.
    p, s = np.array([10.0, 2.0, 1.0]), np.array([10.0, 0.0, 1.0])
    np.testing.assert_allclose(_remove_outward(np.array([0.5, -1.0, 0.2]), p, LIMITS, s), [0.5, 0, 0.2])
    np.testing.assert_allclose(_remove_outward(np.array([0.5, 1.0, 0.2]), p, LIMITS, s), [0.5, 1.0, 0.2])


def test_projection_pushes_straight_out_of_a_subject_directly_below():
    limits = SafetyLimits(geofence_radius=50.0, min_subject_distance=2.0)
    # Exactly above the subject's head, 1 m up: 2 m needs sqrt(4 - 1) = 1.732 m horizontally,
    # toward where the vehicle comes from, or +x without that.
    p, why = project_position([3, 4, 2.5], limits, subject=[3, 4, 1.5], away_from=[3, 10, 2.5])
    np.testing.assert_allclose(p, [3, 4 + math.sqrt(3), 2.5], atol=1e-8)
    assert why == ["subject distance"]
    p, _ = project_position([3, 4, 2.5], limits, subject=[3, 4, 1.5])
    np.testing.assert_allclose(p, [3 + math.sqrt(3), 4, 2.5], atol=1e-8)
    # 2 m above the subject is already far enough: unchanged.
    p, why = project_position([3, 4, 3.5], limits, subject=[3, 4, 1.5])
    np.testing.assert_allclose(p, [3, 4, 3.5])
    assert why == []
    # The fence's centre is (10, 0): 20 m east is 5 m beyond; on the fence exactly is inside.
    p, why = project_position([30, 0, 4], LIMITS)
    np.testing.assert_allclose(p, [15, 0, 4])
    assert why == ["geofence"]
    assert project_position([15, 0, 4], LIMITS)[1] == []
    assert project_position([10, 0, 9], LIMITS) == (pytest.approx(np.array([10, 0, 8.0])), ["altitude"])


def test_a_feedforward_beyond_the_limits_and_the_acceleration_limit_are_reported():
    sp = hover_setpoint([10, 0, 4])
    sp[3:6] = [100.0, 0, 0]  # 100 m/s feed-forward: not a feasible request
    t = limit_setpoint(sp, None, [10, 0, 4], 0.0, LIMITS, 0.05)
    # The feed-forward is clipped to the speed limit; from rest its acceleration is the jerk limit's.
    assert np.linalg.norm(t.velocity) <= LIMITS.max_speed + 1e-9 and "jerk" in t.limited
    # Exactly at the speed and acceleration limits: not "limited".
    calm = limit_setpoint(hover_setpoint([10, 0, 4]), None, [10, 0, 4], 0.0, LIMITS, 0.05)
    assert calm.limited == () and np.allclose(calm.position, [10, 0, 4])


# --- Telemetry from a snapshot ----------------------------------------------------------------------
def _messages(t_pos, t_att, z=-3.0, gimbal_time=None, yaw_ned=0.0, nan=False):
    pos = mavlink.MAVLink_local_position_ned_message(0, 1.0, 2.0, np.nan if nan else z, 0.5, 0.0, 0.0)
    q = frames.ned_quaternion_from_euler(0.0, 0.0, yaw_ned)
    att = mavlink.MAVLink_attitude_quaternion_message(0, *q, 0.0, 0.0, 0.0, [0, 0, 0, 0])
    messages = {"LOCAL_POSITION_NED": Received(pos, t_pos), "ATTITUDE_QUATERNION": Received(att, t_att)}
    if gimbal_time is not None:
        flags = mavlink.GIMBAL_DEVICE_FLAGS_YAW_LOCK | mavlink.GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME
        gq = frames.ned_quaternion_from_euler(0.0, math.radians(-30), math.radians(45))
        g = mavlink.MAVLink_gimbal_device_attitude_status_message(0, 0, 0, flags, list(gq), 0, 0, 0, 0)
        messages["GIMBAL_DEVICE_ATTITUDE_STATUS"] = Received(g, gimbal_time)
    return messages


def test_telemetry_names_what_is_missing_or_stale_and_decodes_the_gimbal():
    only_position = dict(_messages(10.0, 10.0))
    del only_position["ATTITUDE_QUATERNION"]
    tele = telemetry_from_snapshot(LinkSnapshot(time=10.0, messages=only_position), 0.5)
    assert not tele.good and tele.reason == "no ATTITUDE_QUATERNION yet"
    assert telemetry_from_snapshot(LinkSnapshot(time=10.0), 0.5).reason == (
        "no LOCAL_POSITION_NED / ATTITUDE_QUATERNION yet"
    )
    # Position 0.2 s old, attitude 0.7 s old: stale, and the attitude is named with its age.
    tele = telemetry_from_snapshot(LinkSnapshot(time=10.0, messages=_messages(9.8, 9.3)), 0.5)
    assert not tele.good and tele.reason == "stale telemetry: ATTITUDE_QUATERNION is 0.70 s old"
    assert tele.age == pytest.approx(0.7)
    # Fresh: NED (1, 2, -3) is x 2 east, y 1 north, z 3 up; moving north at 0.5 m/s is +y.
    tele = telemetry_from_snapshot(
        LinkSnapshot(time=10.0, messages=_messages(9.9, 9.95, gimbal_time=9.9)), 0.5
    )
    assert tele.good and tele.age == pytest.approx(0.1)
    np.testing.assert_allclose(tele.state[0:3], [2, 1, 3])
    np.testing.assert_allclose(tele.state[6:9], [0, 0.5, 0])
    # The gimbal at 45 deg clockwise from north (NE) and 30 deg down: W yaw 45 deg, pitch -30 deg.
    np.testing.assert_allclose(tele.gimbal_angles, np.radians([45, -30]), atol=1e-9)
    stale_gimbal = _messages(9.9, 9.95, gimbal_time=9.0)
    assert telemetry_from_snapshot(LinkSnapshot(time=10.0, messages=stale_gimbal), 0.5).gimbal_angles is None
    bad = telemetry_from_snapshot(LinkSnapshot(time=10.0, messages=_messages(9.9, 9.9, nan=True)), 0.5)
    assert not bad.good and bad.reason == "non-finite telemetry"


# --- The supervisor's other paths ------------------------------------------------------------------
def _snap(t, *, mode="GUIDED", armed=True, connected=True, z=-3.0, x=1.0, autopilot="ardupilot", **kw):
    messages = _messages(t, t, z=z)
    pos = messages["LOCAL_POSITION_NED"].msg
    pos.x = x
    kw = {"params": LIMITS_CONFIRMED, "engagement": 0, **kw}
    return LinkSnapshot(time=t, connected=connected, autopilot=autopilot, mode=mode, armed=armed,
                        messages=messages, **kw)  # fmt: skip


def _step(sup, snap, spec=None, setpoint=None, requests=0):
    spec = spec or MavlinkVehicle()
    setpoint = hover_setpoint([2.0, 1.0, 3.0]) if setpoint is None else setpoint
    return supervise(
        sup, snap, telemetry_from_snapshot(snap, spec.stale_timeout), setpoint, None, spec, requests
    )


def test_link_loss_while_engaged_holds_and_asks_for_the_hold_mode_when_back_in_ours():
    sup = _step(Supervision(), _snap(0.0))
    assert sup.phase == "engaged" and sup.control and sup.engagement == 1
    assert sup.origin_xy == (2.0, 1.0)  # the first good position (x east, y north) is the fence's centre
    lost = _step(sup, _snap(0.05, connected=False, last_error="link lost: no message for 0.81 s"))
    assert lost.phase == "hold" and lost.target is None and lost.command_hold and not lost.control
    assert lost.failsafe_reason == "link lost (link lost: no message for 0.81 s)" and lost.failsafe_count == 1
    back = _step(lost, _snap(1.0, engagement=1))
    assert back.mode_wanted == "BRAKE" and back.control and back.reason.startswith("link back")
    assert _step(back, _snap(1.05, mode="BRAKE", engagement=1)).hold_mode_reached


def test_an_engage_request_while_the_link_is_down_does_not_engage_when_it_comes_back():
    """The operator pressed engage during the outage, not knowing the vehicle's state when the
    link returns: it must hold until a request made with the link up."""
    sup = _step(Supervision(), _snap(0.0))
    lost = _step(sup, _snap(0.05, connected=False), requests=0)
    down = _step(lost, _snap(0.1, connected=False), requests=1)  # pressed while the link is down
    assert down.phase == "hold" and not down.control
    back = _step(down, _snap(1.0, engagement=1), requests=1)
    back = _step(back, _snap(1.05, mode="BRAKE", engagement=1), requests=1)
    assert back.phase == "hold" and back.reason.startswith("link back")
    again = _step(back, _snap(1.1, mode="BRAKE", engagement=1), requests=2)  # asked with the link up
    assert again.phase in ("engaging", "engaged") and again.engagement == 2


def test_without_engage_on_start_it_waits_and_engages_only_when_asked():
    spec = MavlinkVehicle(engage_on_start=False)
    sup = _step(Supervision(), _snap(0.0), spec)
    assert sup.phase == "hold" and sup.reason == "waiting for RequestEngage()" and not sup.command_hold
    sup = _step(sup, _snap(0.05), spec)
    assert sup.phase == "hold" and sup.mode_wanted is None and not sup.control
    sup = _step(sup, _snap(0.1), spec, requests=1)
    assert sup.phase == "engaged" and sup.engagement == 1


def test_the_step_is_the_wall_time_between_updates_capped_at_two_periods():
    spec = MavlinkVehicle(stream_rate_hz=20.0, max_speed=1.0, max_acceleration=100.0)
    far = hover_setpoint([50.0, 1.0, 3.0])
    sup = _step(Supervision(), _snap(0.0), spec, far)
    x0 = sup.target.position[0]
    # 0.05 s later at most 1 m/s * 0.05 s; 5 s later (a stall) at most 2 periods' worth: 0.1 m.
    sup1 = _step(sup, _snap(0.05), spec, far)
    assert sup1.target.position[0] - x0 <= 0.05 + 1e-9 and sup1.target.position[0] > x0
    sup2 = _step(sup1, _snap(5.05), spec, far)
    assert sup2.target.position[0] - sup1.target.position[0] <= 0.1 + 1e-9


def test_px4_streams_a_hover_for_a_second_before_asking_for_offboard_and_climbs_to_takeoff():
    spec = MavlinkVehicle(allow_arming=True, takeoff_altitude=2.5)
    ground = dict(mode="AUTO.LOITER", armed=False, z=-0.3, autopilot="px4")
    sup = _step(Supervision(), _snap(0.0, **ground), spec)
    assert sup.phase == "engaging" and sup.takeoff_needed and sup.target is not None
    assert (
        sup.mode_wanted is None and sup.arm_wanted is True and sup.takeoff_altitude is None
    )  # PX4: no NAV_TAKEOFF
    assert sup.target.velocity[2] > 0  # toward 2.5 m: climbing
    assert _step(sup, _snap(0.5, **ground), spec).mode_wanted is None
    later = _step(sup, _snap(1.0, **ground), spec)
    assert later.mode_wanted == "OFFBOARD"


def test_an_autopilot_we_cannot_fly_is_a_failsafe():
    sup = _step(Supervision(), _snap(0.0))
    odd = _step(sup, _snap(0.05, autopilot="unknown", mode="MODE_3"))
    assert odd.phase == "hold" and "unsupported autopilot" in odd.failsafe_reason


# --- Quaternions: every branch of Shepperd's method against Drake -----------------------------------
@pytest.mark.parametrize(
    "axis, angle",
    [
        ([0, 0, 1], 0.3),
        ([1, 0, 0], 3.1),
        ([0, 1, 0], 3.1),
        ([0, 0, 1], 3.1),
        ([1, 1, 0], 2.9),
        ([1, 2, 3], 1.0),
        ([0, 1, 1], 3.14159),
        ([1, 0, 1], 2.5),
        # Near half turns about each axis with the others mixed in: each non-trace branch with
        # non-zero off-diagonal terms.
        ([1, 0.3, 0.2], 3.0),
        ([0.2, 1, 0.3], 3.0),
        ([0.3, 0.2, 1], 3.0),
    ],
)
def test_quaternion_from_rotation_matches_drake_in_every_branch(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    R = RotationMatrix(Quaternion(np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])))
    q = frames.quaternion_from_rotation(R.matrix())
    expected = R.ToQuaternion().wxyz()
    expected = expected if expected[0] >= 0 else -expected
    np.testing.assert_allclose(q, expected, atol=1e-12)
    assert q[0] >= 0
    np.testing.assert_allclose(frames.rotation_from_quaternion(q), R.matrix(), atol=1e-12)
    np.testing.assert_allclose(frames.rpy_from_rotation(R.matrix()), RollPitchYaw(R).vector(), atol=1e-9)


def test_every_limit_that_changed_a_request_is_named():
    # Beyond the fence (centre (10, 0), 5 m) and above the ceiling (8 m), far from where the
    # carrot is, at 100 m/s: each limit says so, once, in the order they act.
    sp = hover_setpoint([40.0, 0.0, 30.0])
    sp[3:6] = [100.0, 0, 0]
    t = limit_setpoint(sp, None, [10.0, 0, 4.0], 0.0, LIMITS, 0.05)
    assert t.limited[:2] == ("altitude", "geofence") and "speed" in t.limited and "jerk" in t.limited
    assert len(set(t.limited)) == len(t.limited)
    # An infinite feed-forward is no feed-forward (not a huge one, clipped).
    sp = hover_setpoint([10.0, 0.0, 4.0])
    sp[3:9] = [np.inf, 0, 0, 0, -np.inf, 0]
    t = limit_setpoint(sp, None, [10.0, 0, 4.0], 0.0, LIMITS, 0.05)
    np.testing.assert_allclose(t.position, [10, 0, 4])
    np.testing.assert_allclose(t.velocity, 0, atol=1e-12)


def test_engaged_only_in_our_mode_armed_and_up_at_the_takeoff_height():
    spec = MavlinkVehicle(allow_arming=True, takeoff_altitude=2.5)
    sup = _step(Supervision(), _snap(0.0, mode="STABILIZE", armed=False, z=0.0), spec)
    assert sup.phase == "engaging" and sup.takeoff_needed and sup.takeoff_altitude == 2.5
    climbing = _step(sup, _snap(0.05, z=-1.0, landed_state=mavlink.MAV_LANDED_STATE_IN_AIR), spec)
    assert climbing.phase == "engaging" and climbing.target is None  # ArduPilot flies its own takeoff
    assert "taking off to 2.5 m (at 1.00 m)" in climbing.reason
    high_but_disarmed = _step(sup, _snap(0.05, armed=False, z=-2.4), spec)
    assert high_but_disarmed.phase == "engaging" and high_but_disarmed.arm_wanted
    up = _step(climbing, _snap(0.1, z=-2.3, landed_state=mavlink.MAV_LANDED_STATE_IN_AIR), spec)
    assert up.phase == "engaged" and up.reason == "" and up.target is not None  # 2.3 >= 0.9 * 2.5


def test_a_disarm_seen_only_by_the_supervisor_is_the_pilots_too():
    sup = _step(Supervision(), _snap(0.0))
    disarmed = _step(sup, _snap(0.05, armed=False))
    assert disarmed.phase == "hold" and not disarmed.command_hold
    assert disarmed.failsafe_reason == "pilot took over: the vehicle was disarmed"
    assert disarmed.takeover == disarmed.failsafe_reason


def test_a_late_update_is_taken_on_to_real_time_a_stale_one_brakes_and_a_stall_restarts():
    spec = MavlinkVehicle(stream_rate_hz=20.0, max_speed=1.0, max_acceleration=2.5, max_jerk=50.0)
    far = hover_setpoint([50.0, 1.0, 3.0])
    sup = _step(Supervision(), _snap(0.0), spec, far)
    for k in range(1, 41):  # on time, up to the 1 m/s cruise
        sup = _step(sup, _snap(0.05 * k), spec, far)
    v = sup.target.velocity[0]
    assert v == pytest.approx(1.0, abs=0.01)
    # 0.15 s since the last update, the diagram one period on: 0.1 s behind real time. The carrot
    # steps as far as the link extrapolated the last target (v x 0.15 s), no jump back, and the
    # plan's sample counts as caught up (within CATCH_UP_TIME).
    late = _step(sup, _snap(2.0 + 0.15), spec, far)
    assert late.target.position[0] - sup.target.position[0] == pytest.approx(0.15 * v, abs=2e-3)
    assert late.loop_lag == pytest.approx(0.1) and late.caught_up_updates == 1 and not late.behind
    # Another 0.28 s for one period: 0.33 s behind, beyond CATCH_UP_TIME (the 0.3 s the link
    # extrapolates a target), the plan is stale: the carrot brakes, at most v x 0.28 s on and no
    # less than braking at 2.5 m/s^2 all the way allows (0.28 - 2.5 x 0.28^2 / 2 = 0.182 m).
    stale = _step(late, _snap(2.15 + 0.28), spec, far)
    step = stale.target.position[0] - late.target.position[0]
    assert 0.28 * v - 0.5 * 2.5 * 0.28**2 - 2e-3 <= step <= 0.28 * v + 1e-9
    assert stale.loop_lag == pytest.approx(0.33)
    assert stale.behind and stale.behind_updates == 1 and "behind real time: braking" in stale.last_note
    assert stale.target.velocity[0] < v - 0.1
    assert late.stalls == 0
    # 0.5 s (beyond the link's 0.3 s, after which it told the vehicle to stop): the targets restart
    # from the vehicle's measured state (the snapshot's W (2, 1, 3), moving at 0.5 m/s), one step on.
    stalled = _step(sup, _snap(2.0 + 0.5), spec, far)
    assert stalled.stalls == 1 and "loop stalled for 0.50 s" in stalled.last_note
    assert np.linalg.norm(stalled.target.position - [2.0, 1.0, 3.0]) < 0.1


def test_px4_engaging_targets_are_one_motion_and_engaged_ones_keep_out_of_the_subject():
    spec = MavlinkVehicle(allow_arming=True, takeoff_altitude=2.5)
    ground = dict(mode="AUTO.LOITER", armed=False, z=-0.3, autopilot="px4")
    sup = _step(Supervision(), _snap(0.0, **ground), spec)
    heights = []
    for k in range(1, 6):  # the vehicle has not moved yet; the carrot climbs on its own
        sup = _step(sup, _snap(0.05 * k, **ground), spec)
        heights.append(sup.target.position[2])
    assert np.all(np.diff(heights) > 0)
    # Engaged 3 m from a subject, asked to fly onto it: the targets stay 2 m away from it.
    sup = _step(Supervision(), _snap(0.0))
    subject = np.array([2.0, 4.0, 3.0])
    for k in range(1, 60):
        snap = _snap(0.05 * k)
        sup = supervise(sup, snap, telemetry_from_snapshot(snap, 0.5), hover_setpoint(subject), subject,
                        MavlinkVehicle(), 0)  # fmt: skip
        assert np.linalg.norm(sup.target.position - subject) >= 2.0 - 1e-6
    assert "subject distance" in sup.target.limited
