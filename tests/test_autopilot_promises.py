"""What the real autopilot flies is what we promise: the rules behind it, on the emulator (CI).

The autopilot's own limits are set to ours at engagement and restored after; engagement is
refused if one is not confirmed; a loop behind real time brakes to a hold instead of sending a
stale plan; a loop that stalled restarts the targets at the vehicle; a vehicle measured above the
ceiling or outside the fence is only asked back; a fix that cannot be a person is refused.
The same flights against ArduCopter and PX4 SITL are in test_sitl.py.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from pydrake.systems.framework import LeafSystem
from test_mavlink import Rig, _emulator, _spec, cleanup  # noqa: F401 (the fixture)

from ttl_drake.control.tracking_controller import hover_setpoint, make_setpoint
from ttl_drake.localization.localizer import FixLimits, implausible_fix
from ttl_drake.safety.limits import SafeTarget, SafetyLimits, limit_setpoint

DT = 0.05


def test_the_autopilots_limits_are_set_confirmed_and_restored(cleanup):  # noqa: F811
    rig = Rig(cleanup, _spec(max_speed=1.5, max_acceleration=2.0), hover_setpoint([0.0, 0.0, 3.0]))
    emu = _emulator(cleanup, rig.port, position_ned=(0, 0, -3), armed=True)
    rig.run(2.5)
    assert rig.out("link_status").phase == "engaged"
    # ArduCopter's units: cm/s and cm/s^2; GUID_TIMEOUT in s.
    assert emu.params["WPNAV_SPEED"] == 150.0 and emu.params["WPNAV_ACCEL"] == 200.0
    assert emu.params["WPNAV_SPEED_UP"] == 150.0 and emu.params["WPNAV_SPEED_DN"] == 100.0
    assert emu.params["GUID_TIMEOUT"] == 0.5
    # GUIDED was asked for only after every limit was confirmed.
    first_set = min(t for t, m in emu.mode_times if m == "GUIDED")
    assert len(emu.param_sets) >= 5 and first_set > 0
    snap = rig.vehicle.link.snapshot()
    assert snap.params_confirmed and snap.params_original["WPNAV_SPEED"] == 1000.0
    # The end of the run puts them back.
    assert rig.vehicle.ReleaseToHold()
    assert emu.params == {
        "WPNAV_SPEED": 1000.0, "WPNAV_SPEED_UP": 250.0, "WPNAV_SPEED_DN": 150.0, "WPNAV_ACCEL": 250.0,
        "GUID_TIMEOUT": 3.0,
    }  # fmt: skip
    assert set(rig.vehicle.params_restored.values()) == {"restored"}


@pytest.mark.parametrize("autopilot, refused", [("ardupilot", "WPNAV_SPEED"), ("px4", "MPC_XY_VEL_MAX")])
def test_engagement_is_refused_when_a_limit_is_not_confirmed(cleanup, autopilot, refused):  # noqa: F811
    # ArduPilot echoes the old value for a write it refuses; PX4 answers with no PARAM_VALUE.
    rig = Rig(cleanup, _spec(), hover_setpoint([0.0, 0.0, 3.0]))
    emu = _emulator(
        cleanup, rig.port, autopilot=autopilot, position_ned=(0, 0, -3), armed=True, param_refusals={refused}
    )
    rig.run(5.0)  # 6 tries, 0.5 s apart
    status = rig.out("link_status")
    assert status.phase == "hold" and "engagement refused" in status.failsafe_reason, status
    assert refused in status.failsafe_reason
    # The flying mode was never asked for, no target streamed: nothing was flown.
    assert emu.mode not in ("GUIDED", "OFFBOARD") and "GUIDED" not in emu.mode_history
    assert all(t["vx"] == 0.0 for t in emu.targets)


class _Sleeper(LeafSystem):
    """Stands for a slow stage: sleeps ``seconds`` (wall) in a publish every ``period`` from
    ``start`` on (each period, or once)."""

    def __init__(self, period: float, seconds: float, start: float, once: bool):
        super().__init__()
        self._seconds, self._start, self._once, self.slept = seconds, start, once, 0
        self.DeclarePeriodicPublishEvent(period, 0.0, self._sleep)

    def _sleep(self, context):
        if context.get_time() >= self._start and not (self._once and self.slept):
            time.sleep(self._seconds)
            self.slept += 1


def _rig_with_sleeper(cleanup, setpoint, sleeper):  # noqa: F811
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import ConstantVectorSource

    from ttl_drake.hardware.diagram import MakeHardwareVehicle
    from ttl_drake.scenario import CameraSpec, GimbalSpec

    rig = Rig.__new__(Rig)
    builder = DiagramBuilder()
    rig.block = builder.AddNamedSystem(
        "vehicle", MakeHardwareVehicle(_spec(), GimbalSpec(), CameraSpec(width=64, height=48, fps=10))
    )
    cleanup.append(rig)
    rig.vehicle = rig.block.GetSubsystemByName("mavlink_vehicle")
    source = builder.AddSystem(ConstantVectorSource(np.asarray(setpoint, float)))
    builder.Connect(source.get_output_port(), rig.block.GetInputPort("setpoint"))
    gimbal = builder.AddSystem(ConstantVectorSource(np.array([0.2, -0.3])))
    builder.Connect(gimbal.get_output_port(), rig.block.GetInputPort("gimbal_command"))
    builder.AddSystem(sleeper)
    rig.diagram = builder.Build()
    rig.simulator = Simulator(rig.diagram)
    rig.simulator.set_target_realtime_rate(1.0)
    rig.context = rig.simulator.get_mutable_context()
    return rig


def test_a_loop_behind_real_time_brakes_to_a_hold_not_a_stale_plan(cleanup):  # noqa: F811
    # A plan cruising east at 1 m/s forever; from t = 1.5 s a stage takes 0.1 s of every 0.05 s:
    # the diagram falls behind real time by a period within 0.1 s and further every step.
    def moving(t):
        return make_setpoint([1.0 * t, 0.0, 3.0], [1.0, 0.0, 0.0])

    rig = _rig_with_sleeper(cleanup, moving(0.0), _Sleeper(0.05, 0.1, 1.5, once=False))
    emu = _emulator(cleanup, rig.port, position_ned=(0, 0, -3), armed=True)
    rig.run(1.5)
    assert rig.out("link_status").phase == "engaged"
    behind_from = time.monotonic()
    rig.run(1.0)  # 1 s of diagram time: ~2-3 s of wall time
    status = rig.out("link_status")
    assert "behind real time" in status.loop_note and status.behind_updates > 0, status
    # From the vehicle's side: the targets sent while behind slow to a stop (braking at most at
    # the jerk and acceleration limits), they never jump back, and the last are at rest.
    later = [t for t in emu.targets if t["time"] > behind_from + 0.5]
    speeds = [np.hypot(t["vx"], t["vy"]) for t in later]
    assert later and speeds[-1] < 0.05, speeds[-5:]
    # (NED: east is y.) The targets' positions never go back west.
    east = [t["y"] for t in emu.targets if t["time"] > behind_from]
    assert np.all(np.diff(east) >= -1e-6)


def test_a_stalled_loop_restarts_the_targets_at_the_vehicle_without_a_jump_back(cleanup):  # noqa: F811
    # A plan cruising east; at t = 2 s the whole loop stops for 2 s (as a process stopped by the
    # system would; the link thread goes on and, 0.3 s after the last target, tells the vehicle
    # to stop). The first target after the stall goes on from the link's last one, the stop point
    # the vehicle braked to: not where the old target was heading, and not behind it.
    rig = _rig_with_sleeper(cleanup, make_setpoint([30.0, 0.0, 3.0]), _Sleeper(0.05, 2.0, 2.0, once=True))
    emu = _emulator(cleanup, rig.port, position_ned=(0, 0, -3), armed=True)
    rig.run(4.0)
    status = rig.out("link_status")
    assert status.stalls == 1 and status.phase == "engaged", status
    targets = emu.targets
    gaps = np.diff([t["time"] for t in targets])
    assert gaps.max() < 0.1  # the link kept streaming through the stall
    # The stall in the stream: the last full target, the position-only stop points the link sent
    # (0.3 s on along the last target), then the restart.
    first_stop = next(i for i, t in enumerate(targets) if t["type_mask"])
    last_before, stop = targets[first_stop - 1], targets[first_stop]
    restart = next(t for t in targets[first_stop:] if not t["type_mask"])
    # (NED: east is y.) The restart is at the stop point (one step from rest: under 1 cm on):
    # neither at the old plan's position 2 s on (2.3 m further) nor behind the last target.
    assert 0.0 <= restart["y"] - stop["y"] < 0.01, (restart, stop)
    assert restart["y"] >= last_before["y"] - 0.05


def test_a_vehicle_measured_above_the_ceiling_is_only_asked_down():
    limits = SafetyLimits(max_altitude=10.0)
    # The carrot at the ceiling, the vehicle measured 0.6 m above it (its own overshoot), a plan
    # asking to climb: the target descends.
    climb = make_setpoint([0, 0, 12.0], [0, 0, 1.0])
    t = limit_setpoint(climb, SafeTarget(np.array([0, 0, 10.0])), [0, 0, 10.6], 0.0, limits, DT)
    assert t.velocity[2] < 0.0 and "above the ceiling: descending" in t.limited
    # 0.5 m under the ceiling, climbing at 1 m/s: braked to what can stop at it,
    # sqrt(2 * 0.25 * 0.5) = 0.5 m/s.
    climbing = SafeTarget(np.array([0, 0, 9.5]), np.array([0, 0, 1.0]))
    t = limit_setpoint(climb, climbing, [0, 0, 9.5], 0.0, limits, DT)
    assert t.velocity[2] == pytest.approx(0.5) and "climb near the ceiling" in t.limited


def test_a_vehicle_measured_outside_the_fence_is_only_asked_in():
    limits = SafetyLimits(center_xy=(0.0, 0.0), geofence_radius=10.0)
    # Measured 1 m outside, asked to go further out: the target comes back in at up to 1 m/s.
    t = limit_setpoint(
        make_setpoint([20.0, 0, 3]), SafeTarget(np.array([10.0, 0, 3])), [11.0, 0, 3], 0.0, limits, DT
    )
    assert t.velocity[0] < 0.0 and "outside the geofence: returning" in t.limited


@pytest.mark.parametrize(
    "fix, height, why",
    [
        ([6.0, 0.0, 8.3], 1.75, "pelvis 8.30 m above the ground"),  # a "person" in the air
        ([6.0, 0.0, -1.0], 1.75, "pelvis 1.00 m under the ground"),
        ([-3.0, 0.0, 0.9], 1.75, "behind the camera"),
        ([56.0, 0.0, 0.9], 1.75, "56.0 m away"),  # f = 1000 px: a 1.75 m person 31 px tall
    ],
)
def test_a_fix_that_cannot_be_a_person_is_refused_with_its_reason(fix, height, why):
    # The camera at the origin, 2 m up, looking along +x (its z axis), f = 1000 px.
    R_WC = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    reason = implausible_fix(fix, height, [0.0, 0.0, 2.0], R_WC, 1000.0, FixLimits())
    assert why in reason
    # A standing person 6 m ahead (pelvis 0.93 m): a fix; a jump 0.9 m higher too.
    assert implausible_fix([6.0, 0.0, 0.93], 1.75, [0.0, 0.0, 2.0], R_WC, 1000.0, FixLimits()) == ""
    assert implausible_fix([6.0, 0.0, 1.83], 1.75, [0.0, 0.0, 2.0], R_WC, 1000.0, FixLimits()) == ""
    # With the ground unknown (footage), only the camera rules apply.
    assert "ground" not in implausible_fix(
        fix, height, [0.0, 0.0, 2.0], R_WC, 1000.0, FixLimits(ground_z=np.nan)
    )
