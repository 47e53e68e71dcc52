"""The hardware vehicle block: frames, safety limits, the MAVLink link and the Drake block, flown
against a MAVLink 2 vehicle emulator on 127.0.0.1 (tests/mavlink_emulator.py), and the video source.

Expected values are worked by hand (frames, limits), come from Drake (RollPitchYaw), or are the
emulator's own vehicle state; none is the code's own output fed back.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import socket
import threading
import time
from dataclasses import field, make_dataclass

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mavlink_emulator import VehicleEmulator, _supported_type_mask
from pydrake.common.yaml import yaml_load_typed
from pydrake.math import RollPitchYaw, RotationMatrix
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from ttl_drake.control.tracking_controller import body_rates_from_rpy_rates, hover_setpoint, make_setpoint
from ttl_drake.hardware import frames
from ttl_drake.hardware.config import CheckMavlinkVehicle, MavlinkVehicle
from ttl_drake.hardware.diagram import CloseHardwareVehicle, MakeHardwareVehicle
from ttl_drake.hardware.mavlink_link import LinkSnapshot, MavlinkLink, Received
from ttl_drake.hardware.mavlink_protocol import (
    TYPE_MASK_FULL,
    TYPE_MASK_POSITION_YAW,
    autopilot_limit_params,
    load_signing_key,
    mavlink,
    mode_name,
    px4_custom_mode,
    set_mode_params,
)
from ttl_drake.hardware.mavlink_vehicle import (
    DryRun,
    Supervision,
    supervise,
    telemetry_from_snapshot,
)
from ttl_drake.hardware.video_source import VideoSource
from ttl_drake.safety.limits import (
    SafetyLimits,
    limit_setpoint,
    project_position,
)
from ttl_drake.scenario import CameraSpec, GimbalSpec, SimVehicle, _check_fields
from ttl_drake.world.gimbal import camera_pose

# ---------------------------------------------------------------------------------------------
# Frames
# ---------------------------------------------------------------------------------------------

# The autopilot has confirmed our limits (a link that set them at engagement: see test_autopilot_promises).
LIMITS_CONFIRMED = {
    name: "confirmed" for ap in ("ardupilot", "px4") for name in autopilot_limit_params(ap, MavlinkVehicle())
}


def test_positions_and_velocities_by_hand():
    # 1 m north, 2 m east, 3 m up (z = -3 down) is x = 2 (east), y = 1 (north), z = 3 in W.
    np.testing.assert_allclose(frames.ned_to_world([1, 2, -3]), [2, 1, 3])
    np.testing.assert_allclose(frames.world_to_ned([2, 1, 3]), [1, 2, -3])
    v = np.random.default_rng(0).normal(size=(20, 3))
    np.testing.assert_allclose(frames.world_to_ned(frames.ned_to_world(v)), v)
    assert np.isclose(np.linalg.det(frames.R_NED_W), 1.0) and np.isclose(np.linalg.det(frames.R_FRD_B), 1.0)


def test_yaw_by_hand():
    # North is +y (90 deg counter-clockwise from east); east is 0; west is 180.
    assert np.isclose(frames.yaw_ned_to_world(0.0), np.pi / 2)
    assert np.isclose(frames.yaw_ned_to_world(np.pi / 2), 0.0)
    assert np.isclose(abs(frames.yaw_ned_to_world(-np.pi / 2)), np.pi)
    for yaw in np.linspace(-3, 3, 13):
        assert np.isclose(frames.yaw_world_to_ned(frames.yaw_ned_to_world(yaw)), yaw)
    assert frames.yaw_rate_ned_to_world(0.2) == -0.2  # clockwise -> counter-clockwise


def test_attitude_by_hand():
    # Level, nose north: R_WB is a 90 deg turn about z (body x along world +y).
    R = frames.R_WB_from_ned_quaternion([1, 0, 0, 0])
    np.testing.assert_allclose(R, RotationMatrix.MakeZRotation(np.pi / 2).matrix(), atol=1e-12)
    # Nose up 10 deg (FRD pitch +10): the body x axis climbs; QuadrotorPlant's pitch is -10 deg.
    q = frames.ned_quaternion_from_euler(0.0, np.radians(10), np.pi / 2)  # heading east
    rpy = frames.rpy_world_from_ned_quaternion(q)
    np.testing.assert_allclose(rpy, [0.0, np.radians(-10), 0.0], atol=1e-12)
    assert frames.R_WB_from_ned_quaternion(q)[2, 0] > 0
    # Right wing down 20 deg: same roll sign in both (the left wing, body +y, goes up).
    q = frames.ned_quaternion_from_euler(np.radians(20), 0.0, 0.0)
    rpy = frames.rpy_world_from_ned_quaternion(q)
    np.testing.assert_allclose(rpy, [np.radians(20), 0.0, np.pi / 2], atol=1e-12)
    assert frames.R_WB_from_ned_quaternion(q)[2, 1] > 0


def test_attitude_round_trips_and_drake_rpy():
    rng = np.random.default_rng(1)
    for _ in range(50):
        rpy = rng.uniform([-1.2, -1.4, -np.pi], [1.2, 1.4, np.pi])
        R_WB = RollPitchYaw(rpy).ToRotationMatrix().matrix()
        q = frames.ned_quaternion_from_R_WB(R_WB)
        np.testing.assert_allclose(frames.R_WB_from_ned_quaternion(q), R_WB, atol=1e-12)
        np.testing.assert_allclose(frames.rpy_world_from_ned_quaternion(q), rpy, atol=1e-9)
        R_any = frames.rotation_from_quaternion(rng.normal(size=4))
        drake = RollPitchYaw(RotationMatrix(R_any)).vector()
        np.testing.assert_allclose(frames.rpy_from_rotation(R_any), drake, atol=1e-9)
    assert np.all(np.isnan(frames.rpy_world_from_ned_quaternion([0, 0, 0, 0])))


def test_body_rates_by_hand_and_round_trip():
    # A clockwise (seen from above) yaw rate of 0.1 rad/s while level: our yaw rate is -0.1.
    x = frames.vehicle_state_from_ned([0, 0, -2], [1, 0, 0], [1, 0, 0, 0], [0, 0, 0.1])
    np.testing.assert_allclose(x[9:12], [0, 0, -0.1], atol=1e-12)
    np.testing.assert_allclose(x[0:3], [0, 0, 2])
    np.testing.assert_allclose(x[6:9], [0, 1, 0])  # flying north is +y
    rng = np.random.default_rng(2)
    for _ in range(20):
        rpy, rates = rng.uniform(-1, 1, 3), rng.normal(size=3)
        w = body_rates_from_rpy_rates(rpy, rates)
        np.testing.assert_allclose(frames.rpy_rates_from_body_rates(rpy, w), rates, atol=1e-9)


def test_gimbal_attitude_by_hand():
    # Looking east, 30 deg down, yaw in the earth frame: our [yaw 0, pitch -30 deg].
    q = frames.ned_quaternion_from_euler(0.0, np.radians(-30), np.pi / 2)
    earth = mavlink.GIMBAL_DEVICE_FLAGS_YAW_LOCK
    np.testing.assert_allclose(
        frames.gimbal_angles_from_device_quaternion(q, earth, 0.0), [0, np.radians(-30)]
    )
    # The same q relative to a vehicle heading east: 90 + 90 = 180 deg (south) is -90 deg in W.
    vehicle = mavlink.GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME | mavlink.GIMBAL_DEVICE_FLAGS_YAW_LOCK
    angles = frames.gimbal_angles_from_device_quaternion(q, vehicle, np.pi / 2)
    assert np.isclose(angles[0], -np.pi / 2) and np.isclose(angles[1], np.radians(-30))
    assert not frames.gimbal_yaw_is_earth_frame(0)  # follow mode: vehicle frame
    q2 = frames.gimbal_device_quaternion(1.0, -0.4)
    np.testing.assert_allclose(frames.gimbal_angles_from_device_quaternion(q2, earth, 0.0), [1.0, -0.4])


def test_mode_encodings_and_type_masks():
    assert set_mode_params("ardupilot", "GUIDED") == (1.0, 4.0, 0.0)
    assert set_mode_params("px4", "OFFBOARD") == (1.0, 6.0, 0.0)
    assert set_mode_params("px4", "AUTO.LOITER") == (1.0, 4.0, 3.0)
    assert px4_custom_mode(6) == 6 << 16 == 393216
    assert mode_name("px4", px4_custom_mode(4, 3)) == "AUTO.LOITER"
    assert mode_name("ardupilot", 17) == "BRAKE"
    with pytest.raises(ValueError):
        set_mode_params("ardupilot", "OFFBOARD")
    # Bits from common.xml: X 1 ... AZ 256, FORCE_SET 512, YAW 1024, YAW_RATE 2048.
    assert TYPE_MASK_FULL == 0
    assert TYPE_MASK_POSITION_YAW == 8 | 16 | 32 | 64 | 128 | 256 | 2048 == 2552
    assert _supported_type_mask(TYPE_MASK_FULL) and _supported_type_mask(TYPE_MASK_POSITION_YAW)
    assert not _supported_type_mask(512) and not _supported_type_mask(0b110)  # force; half a group


def test_spec_loads_with_its_yaml_tag_and_is_checked():
    # How scenario.Scenario will hold it (made at run time: this module's annotations are strings).
    Schema = make_dataclass(
        "Schema", [("vehicle", SimVehicle | MavlinkVehicle, field(default_factory=SimVehicle))], kw_only=True
    )
    data = "vehicle: !MavlinkVehicle {url: 'udpin:0.0.0.0:14550', allow_arming: true, max_speed: 50}"
    loaded = yaml_load_typed(schema=Schema, data=data)
    assert isinstance(loaded.vehicle, MavlinkVehicle) and loaded.vehicle.allow_arming
    assert list(_check_fields(loaded, "")) == ["vehicle.max_speed = 50.0 is outside [0.1, 20.0]"]
    assert list(CheckMavlinkVehicle(MavlinkVehicle())) == []
    bad = list(CheckMavlinkVehicle(MavlinkVehicle(autopilot="inav", gimbal="x", takeoff_altitude=50.0)))
    assert len(bad) == 3 and "vehicle.autopilot" in bad[0]


def test_signing_key_files(tmp_path):
    (tmp_path / "raw").write_bytes(bytes(range(32)))
    (tmp_path / "hex").write_text(bytes(range(32)).hex() + "\n")
    (tmp_path / "pass").write_text("correct horse\n")
    assert load_signing_key(tmp_path / "raw") == load_signing_key(tmp_path / "hex") == bytes(range(32))
    assert load_signing_key(tmp_path / "pass") == hashlib.sha256(b"correct horse").digest()


# ---------------------------------------------------------------------------------------------
# Safety limits
# ---------------------------------------------------------------------------------------------
LIMITS = SafetyLimits(center_xy=(0.0, 0.0), geofence_radius=30.0, max_altitude=20.0, max_speed=1.5)


def test_projection_by_hand():
    p, why = project_position([1, 2, -3], LIMITS)
    np.testing.assert_allclose(p, [1, 2, 1])
    assert why == ["altitude"]
    p, why = project_position([100, 0, 5], LIMITS)
    np.testing.assert_allclose(p, [30, 0, 5])
    assert why == ["geofence"]
    # 0.5 m from a subject at the same height: pushed out horizontally to 2 m.
    p, why = project_position([0.5, 0, 1.5], LIMITS, subject=[0, 0, 1.5])
    np.testing.assert_allclose(p, [2, 0, 1.5], atol=1e-8)
    # 1.2 m above the subject: 2 m needs sqrt(4 - 1.44) = 1.6 m horizontally.
    p, _ = project_position([0.1, 0, 2.7], LIMITS, subject=[0, 0, 1.5])
    np.testing.assert_allclose(p, [1.6, 0, 2.7], atol=1e-8)


def test_carrot_accelerates_cruises_and_stops_on_the_goal():
    dt, target = 0.05, None
    sp = hover_setpoint([10.0, 0.0, 2.0], yaw=0.3)
    positions, velocities, accelerations = [], [], []
    for _ in range(400):
        target = limit_setpoint(sp, target, [0, 0, 2], 0.0, LIMITS, dt)
        positions.append(target.position)
        velocities.append(target.velocity)
        accelerations.append(target.acceleration)
    x, v, a = np.array(positions)[:, 0], np.array(velocities), np.array(accelerations)
    speed = np.diff(np.concatenate([[0.0], x])) / dt
    # Never faster than 1.5 m/s nor changing speed faster than 2.5 m/s^2; cruises at the limit (the
    # shaper approaches it smoothly: within 0.5 %);
    # never past the goal; on it (1 mm) within 20 s. The sent velocity is the step it takes and the
    # sent acceleration the change of that velocity: one consistent motion, not two.
    assert speed.max() <= 1.5 + 1e-9 and speed.max() >= 1.5 * 0.995
    assert np.all(np.abs(np.diff(speed)) <= 2.5 * dt + 1e-9)
    np.testing.assert_allclose(0.5 * (v[:, 0] + np.concatenate([[0.0], v[:-1, 0]])), speed, atol=1e-9)
    np.testing.assert_allclose(a[1:, 0], np.diff(v[:, 0]) / dt, atol=1e-6)
    assert x.max() <= 10 + 1e-3 and abs(x[-1] - 10.0) < 1e-3
    assert np.isclose(target.yaw, 0.3)


def test_on_a_feasible_trajectory_the_feedforward_is_the_trajectory_itself():
    # A smooth path well inside the limits, with its derivatives by hand: x = A sin(w t).
    A, w, dt = 2.0, 0.5, 0.05  # peak speed 1.0 m/s, peak acceleration 0.5 m/s^2
    target, sent = None, []
    for k in range(200):
        t = k * dt
        sp = make_setpoint(
            [A * np.sin(w * t), 0.0, 3.0], [A * w * np.cos(w * t), 0, 0], [-A * w * w * np.sin(w * t), 0, 0]
        )
        # Engaged on the path: the vehicle is at its start, moving with it.
        target = limit_setpoint(sp, target, [0, 0, 3], 0.0, LIMITS, dt, None, [A * w, 0, 0])
        sent.append((t, target.position[0], target.velocity[0], target.acceleration[0]))
    # After 3 s (the start is one step off the path: the first target leads the vehicle by dt).
    t, p, v, a = np.array(sent[60:]).T
    # The sent state is the path's at the setpoint's time (the acceleration is the mean over the
    # step just taken, so at its midpoint), to 2 mm: the step's constant acceleration against the
    # path's changing one leaves ~1.5 mm that the jerk-limited correction takes back slowly.
    np.testing.assert_allclose(p, A * np.sin(w * t), atol=2e-3)
    np.testing.assert_allclose(v, A * w * np.cos(w * t), atol=1e-3)
    np.testing.assert_allclose(a, -A * w * w * np.sin(w * (t - dt / 2)), atol=2e-3)
    # No alternating feed-forward: the acceleration changes sign only where the path's does.
    assert np.sum(np.diff(np.sign(a)) != 0) <= np.sum(np.diff(np.sign(np.sin(w * t))) != 0) + 1


def test_engaging_from_a_climb_starts_at_the_vehicle_and_never_descends_below_the_floor():
    # Engaging 2.3 m up while still climbing at 0.5 m/s, with a request 1.3 m lower at the floor.
    dt, target, zs, vz = 0.05, None, [], []
    for _ in range(200):
        target = limit_setpoint(
            hover_setpoint([0, 0, 0.2]), target, [0, 0, 2.3], 0.0, LIMITS, dt, None, [0, 0, 0.5]
        )
        zs.append(target.position[2])
        vz.append(target.velocity[2])
    assert abs(zs[0] - (2.3 + 0.5 * (0.5 + vz[0]) * dt)) < 1e-12 and vz[0] > 0  # from the vehicle, climbing
    assert min(zs) >= 1.0 - 1e-9 and abs(zs[-1] - 1.0) < 0.01  # the floor, approached, never crossed
    # The descent slows near the ground: at most sqrt(2 * 0.25 * h) above the floor (and 1 m/s).
    h = np.array(zs[:-1]) - 1.0
    assert np.all(-np.array(vz[1:]) <= np.minimum(1.0, np.sqrt(0.5 * np.maximum(h, 0))) + 1e-9)


def test_a_vehicle_measured_below_the_floor_is_only_ever_asked_to_climb():
    dt, previous = 0.05, None
    for k in range(60):
        measured = [0, 0, 0.6 + 0.002 * k]
        sp = hover_setpoint([0, 0, 0.3] if k % 2 else [3, 0, 0.0])
        t = limit_setpoint(sp, previous, measured, 0.0, LIMITS, dt)
        assert t.velocity[2] >= 0 and "below the floor: climbing" in t.limited
        if previous is not None:
            assert t.position[2] >= previous.position[2]
        previous = t


def test_non_finite_setpoint_holds_previous_target():
    first = limit_setpoint(hover_setpoint([0, 0, 3]), None, [0, 0, 3], 0.2, LIMITS, 0.05)
    held = limit_setpoint(np.full(14, np.nan), first, [0, 0, 3], 0.2, LIMITS, 0.05)
    np.testing.assert_allclose(held.position, first.position)
    assert "non-finite setpoint: hold" in held.limited and np.isclose(held.yaw, first.yaw)


finite = st.floats(-1e4, 1e4, allow_nan=False)
maybe_bad = st.one_of(finite, finite, finite, st.just(np.nan), st.just(np.inf), st.floats(-1e9, 1e9))
setpoints = st.lists(maybe_bad, min_size=14, max_size=14)


def _distance_to_safe_set(p, limits) -> float:
    """By hand: how far outside the altitude band and the fence cylinder ``p`` is."""
    dz = max(limits.min_altitude - p[2], p[2] - limits.max_altitude, 0.0)
    dr = max(np.linalg.norm(p[:2] - np.array(limits.center_xy)) - limits.geofence_radius, 0.0)
    return math.hypot(dz, dr)


@settings(max_examples=150, deadline=None)
@given(
    radius=st.floats(2.0, 100.0),
    max_alt=st.floats(2.0, 50.0),
    vmax=st.floats(0.2, 8.0),
    amax=st.floats(0.2, 8.0),
    dt=st.floats(0.01, 0.1),
    center=st.tuples(st.floats(-50, 50), st.floats(-50, 50)),
    start=st.tuples(st.floats(-200, 200), st.floats(-200, 200), st.floats(-10, 80)),
    sequence=st.lists(setpoints, min_size=1, max_size=12),
)
def test_every_target_respects_the_speed_and_acceleration_limits_and_never_jumps(
    radius, max_alt, vmax, amax, dt, center, start, sequence
):
    """Whatever is requested, also the first target after engaging and from outside the safe set:
    each target is at most vmax * dt from the last (the first from the vehicle), |v| <= vmax,
    |a| <= amax; inside the altitude band and fence it stays inside; outside, it moves to it."""
    limits = SafetyLimits(
        center_xy=center, geofence_radius=radius, max_altitude=max_alt, max_speed=vmax, max_acceleration=amax
    )
    previous, origin = None, np.array(start)
    for sp in sequence:
        t = limit_setpoint(np.array(sp), previous, origin, 0.0, limits, dt)
        last = origin if previous is None else previous.position
        assert np.linalg.norm(t.position - last) <= vmax * dt * (1 + 1e-9) + 1e-12
        assert np.linalg.norm(t.velocity) <= vmax * (1 + 1e-9)
        assert np.linalg.norm(t.acceleration) <= amax * (1 + 1e-9)
        assert abs(t.yaw_rate) <= limits.max_yaw_rate + 1e-12 and np.isfinite(t.yaw)
        if _distance_to_safe_set(last, limits) == 0:
            assert _distance_to_safe_set(t.position, limits) <= 1e-9
        previous = t


@settings(max_examples=100, deadline=None)
@given(
    subject=st.tuples(st.floats(-10, 10), st.floats(-10, 10), st.floats(0, 3)),
    sequence=st.lists(
        st.tuples(st.floats(-12, 12), st.floats(-12, 12), st.floats(-2, 6)), min_size=1, max_size=8
    ),
)
def test_targets_keep_their_distance_from_the_subject(subject, sequence):
    limits = SafetyLimits(
        geofence_radius=40.0, min_subject_distance=2.0, max_speed=100.0, max_acceleration=1e4
    )
    previous = None
    for p in sequence:
        t = limit_setpoint(
            hover_setpoint(p), previous, [15, 0, 2], 0.0, limits, 0.05, subject=np.array(subject)
        )
        assert np.linalg.norm(t.position - np.array(subject)) >= 2.0 - 1e-6
        previous = t


def test_a_subject_walking_into_the_drone_never_pushes_it_faster_than_the_speed_limit():
    limits = SafetyLimits(min_subject_distance=2.0, max_speed=1.5, max_acceleration=2.5)
    dt, previous = 0.05, None
    for k in range(120):
        # 3 m/s toward a drone hovering at x = 0, then a localization jump of 0.5 m under it.
        subject = np.array([min(-3.0 + 3.0 * k * dt, -0.5) + (0.5 if k >= 20 else 0.0), 0.0, 1.0])
        t = limit_setpoint(hover_setpoint([0, 0, 2]), previous, [0, 0, 2], 0.0, limits, dt, subject)
        if previous is not None:
            assert np.linalg.norm(t.position - previous.position) <= 1.5 * dt * (1 + 1e-9)
        assert np.linalg.norm(t.acceleration) <= 2.5 * (1 + 1e-9)
        previous = t
    # Pushed out at the speed limit, finally outside the 2 m (1 m below: 1.73 m horizontally).
    assert "subject distance" in previous.limited
    assert np.linalg.norm(previous.position - subject) >= 2.0 - 1e-3


def _snapshot(t, *, mode="GUIDED", armed=True, connected=True, z=3.0, msg_time=None) -> LinkSnapshot:
    """A hand-made link snapshot: ArduPilot hovering at height ``z``, heading north."""
    received = t if msg_time is None else msg_time
    pos = mavlink.MAVLink_local_position_ned_message(0, 0.0, 0.0, -z, 0.0, 0.0, 0.0)
    att = mavlink.MAVLink_attitude_quaternion_message(0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, [0, 0, 0, 0])
    messages = {"LOCAL_POSITION_NED": Received(pos, received), "ATTITUDE_QUATERNION": Received(att, received)}
    return LinkSnapshot(
        time=t,
        connected=connected,
        autopilot="ardupilot",
        mode=mode,
        armed=armed,
        messages=messages,
        params=LIMITS_CONFIRMED,
    )


def test_supervisor_holds_without_fighting_the_pilot():
    spec = MavlinkVehicle()
    setpoint = hover_setpoint([1.0, 0.0, 3.0])

    def step(sup, snap, engage_requests=0):
        return supervise(sup, snap, telemetry_from_snapshot(snap, 0.5), setpoint, None, spec, engage_requests)

    sup = step(Supervision(), _snapshot(0.0))  # airborne in GUIDED, armed: engaged at once
    assert sup.phase == "engaged" and sup.mode_wanted == "GUIDED" and sup.target is not None
    sup = step(sup, _snapshot(0.05, mode="LOITER"))  # the pilot takes over
    assert sup.phase == "hold" and sup.target is None and sup.mode_wanted is None
    assert "LOITER" in sup.failsafe_reason
    sup = step(sup, _snapshot(0.1), engage_requests=1)
    assert sup.phase == "engaged"
    # Stale telemetry: ask for BRAKE until the vehicle is in it, then leave the mode alone.
    sup = step(sup, _snapshot(1.0, msg_time=0.1))
    assert sup.phase == "hold" and sup.mode_wanted == "BRAKE" and sup.failsafe_count == 2
    sup = step(sup, _snapshot(1.05, mode="BRAKE", msg_time=0.1))
    assert sup.mode_wanted is None
    sup = step(sup, _snapshot(1.1, mode="LOITER", msg_time=0.1))
    assert sup.mode_wanted is None and sup.phase == "hold"
    # No link: no request can be made. Back in a mode that is not ours (the autopilot's own RTL
    # failsafe, or the pilot's): left alone. Back still in GUIDED (ours): BRAKE is asked for.
    sup = step(sup, _snapshot(1.2, connected=False, mode="LOITER"))
    assert sup.reason.startswith("link lost")
    back = step(sup, _snapshot(1.3, mode="RTL"))
    assert back.phase == "hold" and back.mode_wanted is None and not back.control
    assert "RTL (not ours): left to it" in back.reason
    back = step(sup, _snapshot(1.3, mode="GUIDED"))
    assert back.phase == "hold" and back.mode_wanted == "BRAKE" and back.control


def test_supervisor_ends_control_on_the_links_takeover_in_every_phase():
    spec = MavlinkVehicle(allow_arming=True)
    setpoint = hover_setpoint([1.0, 0.0, 3.0])

    def step(sup, snap, engage_requests=0):
        return supervise(sup, snap, telemetry_from_snapshot(snap, 0.5), setpoint, None, spec, engage_requests)

    # On the ground, disarmed in STABILIZE: engaging (GUIDED, arm, takeoff) ...
    sup = step(Supervision(), _snapshot(0.0, mode="STABILIZE", armed=False, z=0.3))
    assert sup.phase == "engaging" and sup.takeoff_needed and sup.engagement == 1 and sup.control
    assert sup.mode_wanted == "GUIDED" and sup.arm_wanted and sup.takeoff_altitude == spec.takeoff_altitude
    # ... the pilot switches to LOITER while it arms: the link reports it, control ends, no hold.
    took = dataclasses.replace(_snapshot(0.05, mode="LOITER", armed=False, z=0.3), engagement=1,
                               takeover="mode changed from GUIDED to LOITER")  # fmt: skip
    sup = step(sup, took)
    assert sup.phase == "hold" and not sup.control and sup.mode_wanted is None and not sup.arm_wanted
    assert sup.takeover.startswith("pilot took over") and not sup.command_hold
    # A takeover from an earlier engagement does not end a new one.
    again = dataclasses.replace(_snapshot(0.1), engagement=1, takeover=took.takeover)
    sup = step(sup, again, engage_requests=1)
    assert sup.engagement == 2 and sup.phase == "engaged"
    # Arming that the autopilot kept refusing ends the engagement (and says why).
    sup = step(Supervision(), _snapshot(0.0, mode="GUIDED", armed=False, z=0.0))
    failed = dataclasses.replace(
        _snapshot(0.05, mode="GUIDED", armed=False, z=0.0),
        engagement=1,
        arming_failed=True,
        arming="failed after 3 attempts: PreArm: Battery",
    )
    sup = step(sup, failed)
    assert sup.phase == "hold" and "PreArm: Battery" in sup.arming_failed and not sup.control


def test_landed_state_decides_the_takeoff_not_the_altitude_reading():
    spec = MavlinkVehicle(allow_arming=True)
    nan = np.full(14, np.nan)
    for landed, armed, z, needed in [
        (mavlink.MAV_LANDED_STATE_ON_GROUND, True, 0.45, True),  # PX4 SIH reads 0.2-0.5 m on the ground
        (mavlink.MAV_LANDED_STATE_ON_GROUND, True, 0.2, True),
        (mavlink.MAV_LANDED_STATE_IN_AIR, True, 0.4, False),  # hovering low: no takeoff
        (0, False, 3.0, True),  # disarmed is on the ground whatever the altitude says
        (0, True, 0.3, True),  # nothing reported: the altitude decides
        (0, True, 2.0, False),
    ]:
        snap = dataclasses.replace(_snapshot(0.0, mode="GUIDED", armed=armed, z=z), landed_state=landed)
        sup = supervise(Supervision(), snap, telemetry_from_snapshot(snap, 0.5), nan, None, spec, 0)
        assert sup.takeoff_needed == needed, (landed, armed, z)


# ---------------------------------------------------------------------------------------------
# The link against the emulator
# ---------------------------------------------------------------------------------------------
@pytest.fixture
def cleanup():
    """Things to close or stop at the end of a test, whatever happens."""
    items = []
    yield items
    for item in reversed(items):
        (item.stop if isinstance(item, VehicleEmulator) else item.close)()
    errors = [e for item in items if isinstance(item, VehicleEmulator) for e in item.errors]
    assert not errors, errors


def _link(cleanup, **kwargs) -> MavlinkLink:
    kwargs.setdefault("arming_retry_interval", 0.1)
    link = MavlinkLink("udpin:127.0.0.1:0", **kwargs).start()
    cleanup.append(link)
    return link


def _emulator(cleanup, port, **kwargs) -> VehicleEmulator:
    emu = VehicleEmulator(port, **kwargs).start()
    cleanup.append(emu)
    return emu


def _telemetry(s) -> bool:
    return s.connected and "LOCAL_POSITION_NED" in s.messages and "ATTITUDE_QUATERNION" in s.messages


def test_emulator_streams_only_heartbeat_until_asked_then_the_link_gets_telemetry(cleanup):
    # A bare listener that never asks: HEARTBEAT only (at 1 Hz), like a fresh autopilot.
    from pymavlink import mavutil

    bare = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=250)
    cleanup.append(bare)
    emu = _emulator(cleanup, bare.port.getsockname()[1])
    seen, deadline = set(), time.monotonic() + 1.1
    while time.monotonic() < deadline:
        m = bare.recv_match(blocking=True, timeout=0.05)
        if m is not None:
            seen.add(m.get_type())
    assert seen == {"HEARTBEAT"}
    emu.stop()

    link = _link(cleanup)
    _emulator(cleanup, link.local_port)
    s = link.wait_for(_telemetry, 2.0)
    assert s is not None and s.autopilot == "ardupilot" and s.mode == "STABILIZE" and not s.armed
    assert link.wait_for(lambda s: "GIMBAL_DEVICE_ATTITUDE_STATUS" in s.messages, 1.0) is not None
    assert s.heartbeat_age < 0.5 and s.counters.get("bad_data", 0) == 0


def test_arming_only_when_allowed_then_retried_until_accepted(cleanup):
    link = _link(cleanup, allow_arming=False)
    emu = _emulator(cleanup, link.local_port, mode="GUIDED")
    assert link.wait_for(_telemetry, 2.0)
    link.set_intents(mode="GUIDED", arm=True)
    time.sleep(0.6)
    arm = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    assert not any(c == arm for c, _ in emu.commands) and not emu.armed
    assert "not allowed" in link.snapshot().arming

    link2 = _link(cleanup, allow_arming=True)
    emu2 = _emulator(cleanup, link2.local_port, mode="GUIDED", arm_refusals=3)
    assert link2.wait_for(_telemetry, 2.0)
    link2.set_intents(mode="GUIDED", arm=True)
    statuses = set()
    s = link2.wait_for(lambda s: statuses.add(s.arming) or s.armed, 5.0)
    assert s is not None and emu2.armed
    assert sum(c == arm for c, _ in emu2.commands) == 4  # three refusals, then accepted, no more
    assert any("refused" in a and "PreArm: EKF3" in a for a in statuses)
    assert s.counters["arming_refused"] == 3 and "accepted on attempt 4" in s.arming


def test_commands_are_retried_and_only_their_own_ack_counts(cleanup):
    link = _link(cleanup, ack_timeout=0.15)
    # The first two COMMAND_LONGs vanish; every real ack is preceded by a stray FAILED ack for
    # another command.
    _emulator(cleanup, link.local_port, drop_commands=2, stray_acks=True)
    assert link.wait_for(_telemetry, 3.0), "the first SET_MESSAGE_INTERVAL was never retried"
    result = link.command(mavlink.MAV_CMD_DO_SET_MODE, set_mode_params("ardupilot", "GUIDED"))
    assert result.accepted and result.attempts == 1
    assert link.command(31000, ()).result == mavlink.MAV_RESULT_UNSUPPORTED
    s = link.wait_for(lambda s: s.mode == "GUIDED", 1.0)
    assert s.counters["command_retries"] >= 2 and s.counters["unmatched_acks"] >= 3


def test_malformed_duplicate_and_out_of_order_messages_are_survived(cleanup):
    link = _link(cleanup)
    emu = _emulator(cleanup, link.local_port)
    assert link.wait_for(_telemetry, 2.0)
    emu.paused.add("LOCAL_POSITION_NED")
    time.sleep(0.05)
    rng = np.random.default_rng(3)
    good = emu.mav.local_position_ned_encode(emu.time_boot_ms(), 1, 2, -3, 0, 0, 0).pack(emu.mav)
    for i in range(100):
        emu.send_raw(bytes(rng.integers(0, 256, rng.integers(1, 300), dtype=np.uint8)))
        emu.send_raw(b"\xfd" + bytes(rng.integers(0, 256, rng.integers(0, 40), dtype=np.uint8)))
        if i % 10 == 9:
            time.sleep(0.005)  # a burst must not overflow the socket's receive buffer (a drop, not a bug)
    emu.send_raw(good[:15])  # truncated
    emu.send_raw(good[:-1] + bytes([good[-1] ^ 0xFF]))  # bad CRC
    # pymavlink parses the datagrams as one byte stream: a garbage header may swallow up to 280
    # bytes after it (newer telemetry then replaces what it hid). Bound that before the checks.
    emu.send_raw(bytes(300))
    t = emu.time_boot_ms() + 1000
    newest = emu.mav.local_position_ned_encode(t, 5, 6, -7, 0, 0, 0).pack(emu.mav)
    emu.send_raw(newest)
    emu.send_raw(newest)  # duplicate
    emu.send(emu.mav.local_position_ned_encode(t - 500, 99, 99, -99, 0, 0, 0))  # older: reordered
    other = mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
    emu.send_raw(other.local_position_ned_encode(t + 10, 42, 42, -42, 0, 0, 0).pack(other))
    emu.send(emu.mav.command_ack_encode(mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 255, 190))  # nobody asked
    # Every kind counted (the link's thread may not have read the last datagrams when the first
    # counters appear: wait for all of them, not for two).
    counted = ("out_of_order", "duplicates", "bad_data", "other_system", "unmatched_acks")
    s = link.wait_for(lambda s: all(s.counters.get(name, 0) >= 1 for name in counted), 2)
    assert s is not None, link.snapshot().counters
    p = s.messages["LOCAL_POSITION_NED"].msg
    assert (p.x, p.y, p.z) == (5, 6, -7)  # the newest, not the last to arrive
    emu.paused.clear()
    assert link.wait_for(lambda s: s.connected and s.age("HEARTBEAT") < 0.3, 1.0)
    assert link._thread.is_alive()


def test_signing(cleanup, tmp_path):
    (tmp_path / "key").write_text("ttl drake test key")
    key = hashlib.sha256(b"ttl drake test key").digest()
    spec = MavlinkVehicle(url="udpin:127.0.0.1:0", signing_key_file=str(tmp_path / "key"))
    link = MavlinkLink.FromSpec(spec).start()
    cleanup.append(link)
    _emulator(cleanup, link.local_port, signing_key=key)
    s = link.wait_for(_telemetry, 2.0)
    assert s is not None and s.messages["LOCAL_POSITION_NED"].msg.get_signed()
    # Without the key our requests are rejected by the signing vehicle: no telemetry ever.
    unsigned = _link(cleanup)
    emu = _emulator(cleanup, unsigned.local_port, signing_key=key)
    assert unsigned.wait_for(lambda s: s.connected, 2.0)
    time.sleep(0.5)
    assert "LOCAL_POSITION_NED" not in unsigned.snapshot().messages and emu.bad_data > 0


def test_dry_run_reads_telemetry_and_sends_no_command(cleanup):
    probe = MavlinkLink("udpin:127.0.0.1:0", dry_run=True, allow_arming=True)
    probe.start()
    cleanup.append(probe)
    emu = _emulator(cleanup, probe.local_port, position_ned=(4, 3, 0))
    spec = MavlinkVehicle(url="unused", allow_arming=True)
    report = DryRun(spec, GimbalSpec(), gimbal_command=(0.5, -0.2), timeout=3.0, link=probe)
    assert report.connected and report.telemetry == "ok"
    np.testing.assert_allclose(report.vehicle_state[0:3], [3, 4, 0], atol=1e-6)  # NED (4, 3, 0)
    # Every first command, in order: GUIDED, arm, takeoff (on the ground), the first target, gimbal.
    what = [w for w, _, _ in report.first_commands]
    assert what == ["mode", "arm", "takeoff", "first target", "gimbal", "gimbal"], what
    fields = {w: f for w, f, _ in report.first_commands}
    assert fields["mode"]["command"] == mavlink.MAV_CMD_DO_SET_MODE and fields["mode"]["param2"] == 4
    assert fields["arm"]["command"] == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and fields["arm"]["param1"] == 1
    assert fields["takeoff"]["command"] == mavlink.MAV_CMD_NAV_TAKEOFF and fields["takeoff"]["param7"] == 2.5
    target = fields["first target"]
    assert target["type_mask"] == 0 and target["coordinate_frame"] == mavlink.MAV_FRAME_LOCAL_NED
    # From where the vehicle is (NED x 4, y 3), one step up toward the takeoff height, slowly.
    assert np.isclose(target["x"], 4) and np.isclose(target["y"], 3) and -0.05 < target["z"] < 0
    gimbal = [f["command"] for w, f, _ in report.first_commands if w == "gimbal"]
    assert gimbal == [mavlink.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, mavlink.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW]
    text = report.summary()
    assert "would send first" in text and "MAV_CMD_NAV_TAKEOFF" in text and "landed state: on ground" in text
    time.sleep(0.1)
    assert set(emu.received) <= {"HEARTBEAT", "COMMAND_LONG"}
    assert {c for c, _ in emu.commands} == {mavlink.MAV_CMD_SET_MESSAGE_INTERVAL}
    assert not emu.targets and not emu.armed and emu.mode == "STABILIZE"


# ---------------------------------------------------------------------------------------------
# The Drake block against the emulator (real time)
# ---------------------------------------------------------------------------------------------
class Rig:
    """The hardware block with constant setpoint and gimbal command sources, in a Simulator."""

    def __init__(self, cleanup, spec: MavlinkVehicle, setpoint, gimbal_command=(0.2, -0.3), subject=None):
        builder = DiagramBuilder()
        self.block = builder.AddNamedSystem(
            "vehicle", MakeHardwareVehicle(spec, GimbalSpec(), CameraSpec(width=64, height=48, fps=10))
        )
        cleanup.append(self)
        self.vehicle = self.block.GetSubsystemByName("mavlink_vehicle")
        self.setpoint = builder.AddSystem(ConstantVectorSource(np.asarray(setpoint, float)))
        self.gimbal = builder.AddSystem(ConstantVectorSource(np.asarray(gimbal_command, float)))
        builder.Connect(self.setpoint.get_output_port(), self.block.GetInputPort("setpoint"))
        if subject is not None:
            source = builder.AddSystem(ConstantVectorSource(np.asarray(subject, float)))
            builder.Connect(source.get_output_port(), self.block.GetInputPort("subject_position_W"))
        builder.Connect(self.gimbal.get_output_port(), self.block.GetInputPort("gimbal_command"))
        self.diagram = builder.Build()
        self.simulator = Simulator(self.diagram)
        self.simulator.set_target_realtime_rate(1.0)
        self.context = self.simulator.get_mutable_context()

    @property
    def port(self) -> int:
        return self.vehicle.link.local_port

    def run(self, duration: float) -> None:
        self.simulator.AdvanceTo(self.context.get_time() + duration)

    def out(self, name: str):
        return self.block.GetOutputPort(name).Eval(self.block.GetMyContextFromRoot(self.context))

    def close(self) -> None:
        CloseHardwareVehicle(self.block)


def _spec(**kwargs) -> MavlinkVehicle:
    defaults = dict(url="udpin:127.0.0.1:0", arming_retry_interval=0.1, takeoff_altitude=2.0, max_speed=2.0)
    return MavlinkVehicle(**{**defaults, **kwargs})


def test_closed_loop_from_the_ground_to_a_waypoint(cleanup):
    rig = Rig(cleanup, _spec(allow_arming=True), hover_setpoint([3.0, 2.0, 2.5], yaw=0.5))
    emu = _emulator(cleanup, rig.port, arm_refusals=2)
    rig.run(6.0)
    status = rig.out("link_status")
    assert status.phase == "engaged" and status.mode == "GUIDED" and status.armed, status
    # The emulator's own vehicle (NED) is at the waypoint: east 3, north 2, up 2.5, heading 0.5.
    s = emu.state()
    np.testing.assert_allclose(s["p"], [2.0, 3.0, -2.5], atol=0.1)
    assert abs(frames.yaw_ned_to_world(s["yaw"]) - 0.5) < 0.05
    np.testing.assert_allclose(rig.out("vehicle_state")[0:3], [3.0, 2.0, 2.5], atol=0.1)
    assert emu.rejected_targets == 0 and len(emu.targets) > 40
    # Full targets in LOCAL_NED; a loop hiccup longer than LINK_TARGET_HOLD_TIME (a loaded machine)
    # makes the link send position-only stop points meanwhile, by design: a few at most.
    assert all(t["frame"] == mavlink.MAV_FRAME_LOCAL_NED for t in emu.targets)
    stops = [t for t in emu.targets if t["type_mask"] != TYPE_MASK_FULL]
    assert all(t["type_mask"] == TYPE_MASK_POSITION_YAW for t in stops)
    assert len(stops) <= 0.1 * len(emu.targets), len(stops)
    # Streamed at >= 20 Hz, never faster than max_speed, never below 1 m (z <= -1 in NED).
    times = np.array([t["time"] for t in emu.targets])
    assert np.median(np.diff(times)) < 0.06
    assert all(math.dist((0, 0, 0), (t["vx"], t["vy"], t["vz"])) <= 2.0 + 1e-6 for t in emu.targets)
    assert all(t["z"] <= -1.0 + 1e-6 for t in emu.targets)
    # Three arming attempts (two refused); the takeoff; the gimbal over protocol v2, reporting.
    assert sum(c == mavlink.MAV_CMD_COMPONENT_ARM_DISARM for c, _ in emu.commands) == 3
    assert any(c == mavlink.MAV_CMD_NAV_TAKEOFF for c, _ in emu.commands)
    assert status.gimbal_protocol == "v2"
    np.testing.assert_allclose(rig.out("gimbal_angles"), [0.2, -0.3], atol=1e-3)
    X_WC = rig.out("X_WC")
    expected = camera_pose(rig.out("vehicle_state"), rig.out("gimbal_angles"), GimbalSpec().mount_offset)
    assert X_WC.IsNearlyEqualTo(expected, 1e-9)
    assert rig.out("color_image").width() == 64


def test_killing_the_vehicle_link_gives_a_clean_failsafe_and_reconnect_holds(cleanup):
    rig = Rig(cleanup, _spec(), hover_setpoint([1.0, 1.0, 3.0]))
    emu = _emulator(cleanup, rig.port, position_ned=(0, 0, -3), armed=True, mode="GUIDED")
    rig.run(1.5)
    assert rig.out("link_status").phase == "engaged"
    emu.stop()
    killed = time.monotonic()
    rig.run(1.2)
    status = rig.out("link_status")
    assert not status.connected and status.phase == "hold" and status.failsafe_count >= 1
    assert status.lost_at is not None and status.lost_at - killed < 1.0
    assert status.link_lost_count == 1 and status.reason.startswith("link lost")

    # The vehicle comes back (a new link from the same vehicle): hold, not the setpoints.
    s = emu.state()
    emu2 = _emulator(cleanup, rig.port, position_ned=s["p"], yaw_ned=s["yaw"], armed=True, mode="GUIDED")
    rig.run(1.5)
    status = rig.out("link_status")
    assert status.connected and status.phase == "hold" and emu2.mode == "BRAKE", status
    assert not emu2.targets and emu2.rejected_targets == 0
    rig.vehicle.RequestEngage()
    rig.run(1.0)
    assert rig.out("link_status").phase == "engaged" and emu2.mode == "GUIDED" and emu2.targets
    assert rig.vehicle.ReleaseToHold(timeout=1.0) and emu2.mode == "BRAKE"  # the end of a run


def test_stale_or_non_finite_telemetry_holds_until_re_engaged(cleanup):
    rig = Rig(cleanup, _spec(), hover_setpoint([2.0, 0.0, 3.0]))
    emu = _emulator(cleanup, rig.port, position_ned=(0, 0, -3), armed=True, mode="GUIDED")
    rig.run(1.0)
    assert rig.out("link_status").phase == "engaged"
    emu.paused.add("LOCAL_POSITION_NED")
    rig.run(1.0)
    status = rig.out("link_status")
    assert (
        status.connected and status.phase == "hold" and status.failsafe_reason.startswith("stale telemetry")
    )
    assert emu.mode == "BRAKE" and emu.targets[-1]["time"] < time.monotonic() - 0.3
    emu.paused.clear()
    rig.run(0.5)
    assert rig.out("link_status").phase == "hold"  # good telemetry again is not a re-engage
    rig.vehicle.RequestEngage()
    rig.run(0.8)
    assert rig.out("link_status").phase == "engaged" and emu.mode == "GUIDED"
    emu.nan_position = True
    rig.run(0.4)
    status = rig.out("link_status")
    assert status.phase == "hold" and status.failsafe_reason == "non-finite telemetry"
    assert np.all(np.isfinite(rig.out("vehicle_state")))  # the last good state stays on the port


def test_px4_offboard_needs_streaming_first_and_then_flies(cleanup):
    link = _link(cleanup)
    emu = _emulator(cleanup, link.local_port, autopilot="px4", position_ned=(0, 0, -3), armed=True)
    assert link.wait_for(_telemetry, 2.0)
    early = link.command(mavlink.MAV_CMD_DO_SET_MODE, set_mode_params("px4", "OFFBOARD"))
    assert early.result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED and "Offboard" in early.reasons[0]
    link.close()
    emu.stop()

    rig = Rig(cleanup, _spec(), hover_setpoint([1.0, 2.0, 3.0], yaw=1.0), gimbal_command=(1.2, -0.5))
    emu = _emulator(
        cleanup, rig.port, autopilot="px4", position_ned=(0, 0, -3), yaw_ned=0.3, armed=True,
        gimbal_yaw_in_vehicle_frame=True,
    )  # fmt: skip
    rig.run(5.0)
    status = rig.out("link_status")
    assert status.autopilot == "px4" and status.mode == "OFFBOARD" and status.phase == "engaged", status
    np.testing.assert_allclose(emu.state()["p"], [2.0, 1.0, -3.0], atol=0.15)
    # The gimbal reports its yaw relative to the heading; the block makes it absolute again.
    np.testing.assert_allclose(rig.out("gimbal_angles"), [1.2, -0.5], atol=2e-3)


# ---------------------------------------------------------------------------------------------
# Pilot authority and link loss on the real I/O thread (the emulator is our stand-in; the same
# flights against ArduCopter / PX4 SITL are in test_sitl.py)
# ---------------------------------------------------------------------------------------------
def _targets_after(emu, t: float) -> list[float]:
    return [x["time"] for x in emu.targets if x["time"] > t]


def test_a_pilot_mode_change_ends_control_at_once_and_is_never_reverted(cleanup):
    rig = Rig(cleanup, _spec(), hover_setpoint([1.0, 1.0, 3.0]))
    emu = _emulator(cleanup, rig.port, position_ned=(0, 0, -3), armed=True, mode="GUIDED")
    rig.run(1.5)
    assert rig.out("link_status").phase == "engaged" and emu.targets
    emu.pilot_mode("LOITER")
    switched = time.monotonic()
    rig.run(2.0)
    status = rig.out("link_status")
    # Nobody asked for another mode; the last target left within 0.1 s of the switch (the time to
    # the next HEARTBEAT and one poll); the vehicle is still in the pilot's mode.
    assert emu.mode_changes_after(switched + 1e-3) == [] and emu.mode == "LOITER"
    assert not [c for c, _ in emu.commands_after(switched) if c == mavlink.MAV_CMD_DO_SET_MODE]
    late = _targets_after(emu, switched)
    assert not late or late[-1] - switched < 0.1, late
    assert (
        status.phase == "hold" and "pilot took over" in status.failsafe_reason and "LOITER" in status.takeover
    )
    assert not status.in_control
    # The user engages again: that, and only that, gives control back.
    rig.vehicle.RequestEngage()
    rig.run(1.0)
    assert rig.out("link_status").phase == "engaged" and emu.mode == "GUIDED"
    assert _targets_after(emu, time.monotonic() - 0.3)


def test_on_px4_a_pilot_mode_change_ends_control_before_the_next_heartbeat(cleanup):
    # PX4 as measured in SIH: HEARTBEAT at 1 Hz whatever is asked, a mode change shown at once only
    # in CURRENT_MODE (when asked for). The pilot switches to POSCTL just after a HEARTBEAT, so the
    # next one is a second away: the link must see it in CURRENT_MODE, asked at 20 Hz (<= 50 ms,
    # plus a poll and a diagram step).
    rig = Rig(cleanup, _spec(), hover_setpoint([1.0, 1.0, 3.0]))
    emu = _emulator(
        cleanup, rig.port, autopilot="px4", position_ned=(0, 0, -3), armed=True, px4_mode_reports=True
    )
    rig.run(3.0)
    assert rig.out("link_status").phase == "engaged" and emu.mode == "OFFBOARD"
    assert emu.intervals[mavlink.MAVLINK_MSG_ID_HEARTBEAT] == 1.0
    assert emu.intervals[mavlink.MAVLINK_MSG_ID_CURRENT_MODE] == pytest.approx(0.05)
    # Just after a HEARTBEAT, so the next one is a second away (the margin a loaded machine needs).
    previous = emu.last_heartbeat
    deadline = time.monotonic() + 2.0
    while emu.last_heartbeat == previous and time.monotonic() < deadline:
        rig.run(0.01)  # the diagram keeps streaming while it waits
    heartbeat_before = emu.last_heartbeat
    assert heartbeat_before != previous, "no HEARTBEAT within 2 s"
    emu.pilot_mode("POSCTL")
    switched = time.monotonic()
    status = rig.out("link_status")
    while status.phase != "hold" and time.monotonic() - switched < 0.3:
        rig.run(0.02)
        status = rig.out("link_status")
    # In hold before any HEARTBEAT showed the pilot's mode: only CURRENT_MODE can have told it.
    assert emu.last_heartbeat == heartbeat_before
    assert status.phase == "hold" and "POSCTL" in status.takeover, status
    late = _targets_after(emu, switched)
    assert not late or late[-1] - switched < 0.1, late
    assert emu.mode == "POSCTL" and emu.mode_changes_after(switched + 1e-3) == []


def test_a_pilot_mode_change_or_disarm_during_takeoff_is_not_overridden(cleanup):
    rig = Rig(cleanup, _spec(allow_arming=True, takeoff_altitude=3.0), hover_setpoint([0, 0, 3]))
    emu = _emulator(cleanup, rig.port)  # on the ground, disarmed, STABILIZE
    deadline = time.monotonic() + 5.0
    while not (emu.armed and emu.takeoff_altitude is not None) and time.monotonic() < deadline:
        rig.run(0.1)
    assert emu.armed and emu.mode == "GUIDED", emu.mode_history
    emu.pilot_mode("LAND")  # mid-climb
    switched = time.monotonic()
    rig.run(1.5)
    after = [c for c, _ in emu.commands_after(switched)]
    assert mavlink.MAV_CMD_DO_SET_MODE not in after and mavlink.MAV_CMD_NAV_TAKEOFF not in after
    assert emu.mode == "LAND" and rig.out("link_status").phase == "hold"
    assert not _targets_after(emu, switched)

    rig2 = Rig(cleanup, _spec(allow_arming=True, takeoff_altitude=3.0), hover_setpoint([0, 0, 3]))
    emu2 = _emulator(cleanup, rig2.port)
    deadline = time.monotonic() + 5.0
    while not emu2.armed and time.monotonic() < deadline:
        rig2.run(0.1)
    emu2.pilot_disarm()
    disarmed = time.monotonic()
    rig2.run(1.5)
    after = [c for c, _ in emu2.commands_after(disarmed)]
    assert mavlink.MAV_CMD_COMPONENT_ARM_DISARM not in after and not emu2.armed
    assert "disarmed" in rig2.out("link_status").takeover


def test_arming_refusal_reasons_that_follow_the_ack_are_kept(cleanup):
    link = _link(cleanup, allow_arming=True, arming_timeout=1.0)
    # Like ArduPilot: the FAILED ack first, the PreArm text right after it.
    _emulator(cleanup, link.local_port, mode="GUIDED", arm_refusals=100, text_after_ack=True)
    assert link.wait_for(_telemetry, 2.0)
    link.set_intents(mode="GUIDED", arm=True)
    s = link.wait_for(lambda s: s.arming_failed, 5.0)
    assert s is not None and "PreArm: EKF3 waiting for GPS" in s.arming and "failed after" in s.arming


def _free_tcp_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_tcp_link_loss_is_detected_without_blocking_the_diagram_and_reconnects(cleanup):
    port = _free_tcp_port()
    emu = _emulator(cleanup, port, tcp=True, position_ned=(0, 0, -3), armed=True, mode="GUIDED")
    rig = Rig(cleanup, _spec(url=f"tcp:127.0.0.1:{port}"), hover_setpoint([1.0, 0.0, 3.0]))
    rig.run(1.5)
    assert rig.out("link_status").phase == "engaged" and emu.targets
    emu.stop()  # the autopilot process dies: its socket closes
    killed = time.monotonic()
    steps = []
    for _ in range(15):  # 1.5 s of diagram time, each 0.1 s step timed on the wall clock
        t0 = time.monotonic()
        rig.run(0.1)
        steps.append(time.monotonic() - t0)
    status = rig.out("link_status")
    assert not status.connected and status.lost_at is not None and status.lost_at - killed <= 1.0
    assert status.phase == "hold" and status.reason.startswith("link lost")
    assert max(steps) < 0.3, steps  # real time: the diagram never waited on the network
    # The autopilot comes back on the same port: the thread reconnects by itself; hold (BRAKE).
    emu2 = _emulator(cleanup, port, tcp=True, position_ned=(1, 0, -3), armed=True, mode="GUIDED")
    rig.run(3.0)
    status = rig.out("link_status")
    assert status.connected and status.phase == "hold" and emu2.mode == "BRAKE", status
    assert not emu2.targets


def test_targets_stream_at_a_steady_rate_while_the_diagram_is_busy(cleanup):
    rig = Rig(cleanup, _spec(), hover_setpoint([1.0, 1.0, 3.0]))
    emu = _emulator(cleanup, rig.port, position_ned=(0, 0, -3), armed=True, mode="GUIDED")
    rig.run(1.0)
    # A stage that holds the diagram's thread for 150 ms every 0.5 s (BlazePose on a slow frame).
    start = time.monotonic()
    while time.monotonic() - start < 3.0:
        rig.run(0.35)
        time.sleep(0.15)  # the simulator thread stalls; the link's thread keeps streaming
    times = np.array([t["time"] for t in emu.targets if t["time"] > start + 0.1])
    gaps = np.diff(times)
    assert len(gaps) > 40 and np.percentile(gaps, 99) <= 0.075, np.percentile(gaps, [50, 99, 100])


def test_mount_fallback_and_last_command_when_the_gimbal_reports_nothing(cleanup):
    rig = Rig(cleanup, _spec(engage_on_start=False), hover_setpoint([0, 0, 3]), gimbal_command=(0.3, -2.0))
    emu = _emulator(
        cleanup, rig.port, position_ned=(0, 0, -3), yaw_ned=0.7, gimbal_v2=False, gimbal_reports=False
    )
    rig.run(1.0)
    status = rig.out("link_status")
    assert status.gimbal_protocol == "mount" and status.phase == "hold" and not emu.targets
    assert emu.mode == "STABILIZE"  # never engaged: the mode is left alone
    commands = [c for c, _ in emu.commands]
    assert (
        mavlink.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW in commands
        and mavlink.MAV_CMD_DO_MOUNT_CONTROL in commands
    )
    # The pitch command is clamped to the gimbal's -90 deg; the angles are the last command.
    np.testing.assert_allclose(rig.out("gimbal_angles"), [0.3, -np.pi / 2])
    # DO_MOUNT_CONTROL's yaw is relative to the heading: the emulator's absolute yaw is ours.
    assert np.isclose(frames.yaw_ned_to_world(emu.gimbal_target[0]), 0.3, atol=1e-4)


# ---------------------------------------------------------------------------------------------
# Video source
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    """12 frames at 10 fps, frame k a uniform grey of 20 k."""
    path = tmp_path_factory.mktemp("video") / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    for k in range(12):
        writer.write(np.full((48, 64, 3), 20 * k, np.uint8))
    writer.release()
    return str(path)


def _grey(image) -> float:
    return float(np.asarray(image.data)[:, :, :3].mean())


def test_video_file_paced_by_simulated_time_loops(clip):
    source = VideoSource(clip, fps=10, size=(32, 24), pace="sim", loop=True)
    simulator = Simulator(source)
    context = simulator.get_mutable_context()
    simulator.AdvanceTo(0.55)  # latched at 0.5 s: frame 5
    image = source.GetOutputPort("color_image").Eval(context)
    assert (image.width(), image.height()) == (32, 24) and abs(_grey(image) - 100) < 4
    assert np.isclose(source.GetOutputPort("frame_time").Eval(context)[0], 0.5)
    simulator.AdvanceTo(1.35)  # frame 13 = frame 1 of the second pass
    assert abs(_grey(source.GetOutputPort("color_image").Eval(context)) - 20) < 4
    source.close()


def test_video_file_on_the_wall_clock_keeps_only_the_newest_frame(clip):
    source = VideoSource(clip, fps=4, size=(64, 48), pace="wall")
    simulator = Simulator(source)
    simulator.set_target_realtime_rate(1.0)
    simulator.AdvanceTo(1.6)
    context = simulator.get_context()
    # 12 frames arrived at 10 fps; latching at 4 Hz dropped the ones in between; the last stays.
    assert source.frames_read == 12 and source.frames_dropped >= 5
    assert abs(_grey(source.GetOutputPort("color_image").Eval(context)) - 220) < 4
    assert 1.0 < source.GetOutputPort("frame_time").Eval(context)[0] < 1.6
    source.close()
    blank = VideoSource("", fps=10, size=(8, 6))
    image = blank.GetOutputPort("color_image").Eval(blank.CreateDefaultContext())
    assert _grey(image) == 0 and np.isnan(
        blank.GetOutputPort("frame_time").Eval(blank.CreateDefaultContext())[0]
    )


def test_thread_count_returns_to_normal(cleanup):
    """Closing the block ends its threads (a long session must not leak links)."""
    before = threading.active_count()
    rig = Rig(cleanup, _spec(video=""), hover_setpoint([0, 0, 2]))
    rig.run(0.1)
    rig.close()
    cleanup.remove(rig)
    time.sleep(0.05)
    assert threading.active_count() <= before


# ---------------------------------------------------------------------------------------------
# Frames against independent references: pymavlink's quaternion (the MAVLink convention), the
# matrices between ENU/FLU and NED/FRD written out by hand here, Drake's RollPitchYaw, and the
# bytes on the wire decoded by pymavlink.
# ---------------------------------------------------------------------------------------------
R_ENU_NED = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])  # x east = y north-east-down's y, ...
R_FRD_FLU = np.diag([1.0, -1, -1])


def test_attitude_matches_pymavlink_quaternions_and_drake():
    from pymavlink.quaternion import Quaternion

    rng = np.random.default_rng(7)
    cases = [(0.0, 0.0, np.pi / 2)] + [
        tuple(rng.uniform([-1, -1.3, -np.pi], [1, 1.3, np.pi])) for _ in range(30)
    ]
    for roll, pitch, yaw_ned in cases:
        q = Quaternion([roll, pitch, yaw_ned])  # MAVLink: w, x, y, z of body FRD in NED
        d = q.dcm  # rows a, b, c of R_NED_FRD
        R_NED_FRD = np.array([[r.x, r.y, r.z] for r in (d.a, d.b, d.c)])
        R_WB = R_ENU_NED @ R_NED_FRD @ R_FRD_FLU
        np.testing.assert_allclose(frames.R_WB_from_ned_quaternion(q.q), R_WB, atol=1e-9)
        rpy = RollPitchYaw(RotationMatrix(R_WB)).vector()
        np.testing.assert_allclose(frames.rpy_world_from_ned_quaternion(q.q), rpy, atol=1e-9)
    # Heading 90 deg (east), level: body x along world +x, yaw 0 in W.
    q = Quaternion([0.0, 0.0, np.pi / 2]).q
    np.testing.assert_allclose(frames.R_WB_from_ned_quaternion(q)[:, 0], [1, 0, 0], atol=1e-12)
    assert abs(frames.rpy_world_from_ned_quaternion(q)[2]) < 1e-12


def test_position_target_on_the_wire_by_hand():
    link = MavlinkLink("udpin:127.0.0.1:0", target_system=1, target_component=1)
    # 2 m east, 1 m north, 3 m up, moving north at 0.5 m/s, facing east (0 in W = 90 deg in NED),
    # turning counter-clockwise (seen from above) at 0.1 rad/s = clockwise -0.1 in NED.
    msg = link.position_target_message([2, 1, 3], [0, 0.5, 0], [0, 0, 0.2], 0.0, 0.1)
    wire = msg.pack(mavlink.MAVLink(None, srcSystem=255, srcComponent=190))
    decoded = mavlink.MAVLink(None).decode(bytearray(wire))
    assert (decoded.x, decoded.y, decoded.z) == (1.0, 2.0, -3.0)
    assert (decoded.vx, decoded.vy, decoded.vz) == (0.5, 0.0, 0.0)
    assert np.isclose(decoded.afz, -0.2) and decoded.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED
    assert np.isclose(decoded.yaw, np.pi / 2) and np.isclose(decoded.yaw_rate, -0.1)


def test_the_autopilot_rebooting_mid_flight_ends_control(cleanup):
    rig = Rig(cleanup, _spec(), hover_setpoint([1.0, 0.0, 3.0]))
    emu = _emulator(cleanup, rig.port, position_ned=(0, 0, -3), armed=True, mode="GUIDED")
    with emu._lock:
        emu._t0 -= 100.0  # up for 100 s
    rig.run(1.5)
    assert rig.out("link_status").phase == "engaged"
    with emu._lock:
        emu._t0 = time.monotonic()  # time_boot_ms restarts from 0
    rebooted = time.monotonic()
    rig.run(1.0)
    status = rig.out("link_status")
    assert status.phase == "hold" and "rebooted" in status.takeover, status
    assert not _targets_after(emu, rebooted + 0.15)


def test_acks_for_another_ground_station_and_in_progress_acks(cleanup):
    link = _link(cleanup, ack_timeout=0.2)
    emu = _emulator(cleanup, link.local_port)
    assert link.wait_for(_telemetry, 2.0)
    handle = link.command_long(mavlink.MAV_CMD_DO_SET_MODE, set_mode_params("ardupilot", "GUIDED"))
    # Before the real ack: one for system 42 (another ground station) and an IN_PROGRESS for us.
    emu.send(
        emu.mav.command_ack_encode(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_RESULT_DENIED, 0, 0, 42, 190)
    )
    result = handle.wait(2.0)
    assert result is not None and result.accepted and link.snapshot().counters["acks_for_others"] >= 1
    slow = link.command_long(31010, ())  # unknown to the emulator: UNSUPPORTED, unless in progress
    emu.send(emu.mav.command_ack_encode(31010, mavlink.MAV_RESULT_IN_PROGRESS, 50, 0, 255, 190))
    assert slow.wait(2.0).result == mavlink.MAV_RESULT_UNSUPPORTED


def test_a_long_statustext_in_chunks_is_reassembled(cleanup):
    link = _link(cleanup)
    emu = _emulator(cleanup, link.local_port)
    assert link.wait_for(_telemetry, 2.0)
    text = "Arming denied: Resolve system health failures first, then arm again"
    for i in range(0, len(text), 50):
        emu.send(
            emu.mav.statustext_encode(mavlink.MAV_SEVERITY_WARNING, text[i : i + 50].encode(), 9, i // 50)
        )
    s = link.wait_for(lambda s: any(t == text for _, _, t in s.statustexts), 2.0)
    assert s is not None, link.snapshot().statustexts


def test_the_block_keeps_its_distance_from_the_subject_within_the_speed_limit(cleanup):
    # The plan says hover right next to the subject; the block's targets stay 2 m away, and the
    # push out is no faster than max_speed (2 m/s in _spec).
    subject = [2.0, 0.0, 3.0]
    rig = Rig(cleanup, _spec(), hover_setpoint([1.5, 0.0, 3.0]), subject=subject)
    emu = _emulator(cleanup, rig.port, position_ned=(0, 0, -3), armed=True, mode="GUIDED")
    rig.run(4.0)
    targets = np.array([[t["y"], t["x"], -t["z"]] for t in emu.targets])  # NED -> W by hand
    assert len(targets) > 40
    assert np.linalg.norm(targets[-1] - subject) >= 2.0 - 1e-3
    assert all(np.linalg.norm(p - subject) >= 2.0 - 1e-3 for p in targets)
    speeds = [math.dist((0, 0, 0), (t["vx"], t["vy"], t["vz"])) for t in emu.targets]
    assert max(speeds) <= 2.0 + 1e-6


def test_safety_limits_from_the_spec_by_hand():
    spec = MavlinkVehicle(
        min_subject_distance=3.5, max_yaw_rate_deg=45.0, min_altitude=0.5 + 1.0, max_speed=1.2
    )
    limits = SafetyLimits.FromSpec(spec, (4.0, -2.0))
    assert limits.min_subject_distance == 3.5 and math.isclose(limits.max_yaw_rate, math.pi / 4)
    assert limits.min_altitude == 1.5 and limits.max_speed == 1.2 and limits.center_xy == (4.0, -2.0)
    # The project's 1 m floor holds whatever the file says (the spec's own range starts at 1 m).
    assert SafetyLimits.FromSpec(MavlinkVehicle(), (0, 0)).min_altitude == 1.0
    # A 170 deg yaw request turns at 45 deg/s: 2.25 deg per 50 ms step.
    t = limit_setpoint(hover_setpoint([0, 0, 3], yaw=math.radians(170)), None, [0, 0, 3], 0.0, limits, 0.05)
    assert math.isclose(t.yaw, math.radians(2.25)) and "yaw rate" in t.limited


def test_gimbal_v2_takes_control_of_the_gimbal_manager_first(cleanup):
    # PX4's gimbal manager denies PITCHYAW from a ground station that has not taken control.
    rig = Rig(cleanup, _spec(engage_on_start=False), hover_setpoint([0, 0, 3]), gimbal_command=(0.4, -0.3))
    emu = _emulator(
        cleanup, rig.port, position_ned=(0, 0, -3), gimbal_needs_configure=True, gimbal_mount=False
    )
    rig.run(1.5)
    assert rig.out("link_status").gimbal_protocol == "v2" and emu.gimbal_controller == (255, 190)
    commands = [c for c, _ in emu.commands]
    first = commands.index(mavlink.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE)
    assert first < commands.index(mavlink.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW)
    np.testing.assert_allclose(rig.out("gimbal_angles"), [0.4, -0.3], atol=2e-3)


def test_the_link_alone_ends_control_on_the_pilots_mode_change(cleanup):
    # No supervisor behind it: the I/O thread's own rule, on the HEARTBEAT that shows the change.
    link = _link(cleanup)
    emu = _emulator(cleanup, link.local_port, position_ned=(0, 0, -3), armed=True, mode="STABILIZE")
    assert link.wait_for(_telemetry, 2.0)
    link.set_intents(mode="GUIDED", engagement=1)
    assert link.wait_for(lambda s: s.mode == "GUIDED", 2.0)
    link.set_position_target([0, 0, 3], [0, 0, 0], [0, 0, 0], 0.0, 0.0)
    time.sleep(0.3)
    assert emu.targets
    emu.pilot_mode("LOITER")
    switched = time.monotonic()
    s = link.wait_for(lambda s: bool(s.takeover), 1.0)
    assert s is not None and "LOITER" in s.takeover and not s.in_control
    assert s.takeover_at - switched < 0.05  # on that HEARTBEAT, not at a later update
    # A caller that still says "GUIDED, control" (a stale diagram) changes nothing any more.
    for _ in range(10):
        link.set_intents(mode="GUIDED", engagement=1)
        link.set_position_target([0, 0, 3], [0, 0, 0], [0, 0, 0], 0.0, 0.0)
        time.sleep(0.05)
    late = _targets_after(emu, switched + 0.05)
    assert not late, late
    assert not [c for c, _ in emu.commands_after(switched) if c == mavlink.MAV_CMD_DO_SET_MODE]
    assert emu.mode == "LOITER"
    # Only a new engagement gives control back.
    link.set_intents(mode="GUIDED", engagement=2)
    assert link.wait_for(lambda s: s.mode == "GUIDED" and s.in_control, 2.0)


def test_a_stalled_link_thread_reads_as_a_lost_link(cleanup):
    link = _link(cleanup)
    _emulator(cleanup, link.local_port)
    assert link.wait_for(_telemetry, 2.0)
    link._stop.set()  # the I/O thread stops (as if stuck): nobody updates the liveness any more
    link._thread.join(timeout=2.0)
    time.sleep(1.0)
    assert not link.snapshot().connected
