"""The operator's Stop and Land in the supervisor (``supervise``'s hold and land requests).

Expected phases and modes are the rules of the issue, worked out by hand: Stop holds from every
phase (also before we ever engaged, and never re-engages on its own); the hold mode is asked for
only while the vehicle is in our mode; Land only with allow_arming and only from our flying or hold
mode; the pilot's mode is never commanded."""

from __future__ import annotations

import contextlib
import math
import threading

import numpy as np
from test_safety_edges import _snap

from ttl_drake.control.tracking_controller import hover_setpoint
from ttl_drake.hardware.config import MavlinkVehicle
from ttl_drake.hardware.mavlink_link import LinkSnapshot, Received
from ttl_drake.hardware.mavlink_protocol import mavlink
from ttl_drake.hardware.mavlink_vehicle import (
    Supervision,
    battery_and_gps,
    supervise,
    telemetry_from_snapshot,
)


def _step(sup, snap, spec=None, engage=0, hold=0, land=0):
    spec = spec or MavlinkVehicle()
    setpoint = hover_setpoint([2.0, 1.0, 3.0], yaw=math.pi / 2)
    tele = telemetry_from_snapshot(snap, spec.stale_timeout)
    return supervise(sup, snap, tele, setpoint, None, spec, engage, hold, land)


def _engaged(spec=None):
    sup = _step(Supervision(), _snap(0.0), spec)
    assert sup.phase == "engaged"
    return sup


def test_stop_while_engaged_holds_and_asks_for_brake_not_as_a_failsafe():
    sup = _step(_engaged(), _snap(0.05), hold=1)
    assert sup.phase == "hold" and sup.target is None
    assert sup.mode_wanted == "BRAKE" and sup.control
    assert sup.failsafe_count == 0 and sup.reason.startswith("operator: stop")
    # BRAKE reached: released; the same request is not acted upon twice.
    sup = _step(sup, _snap(0.1, mode="BRAKE"), hold=1)
    assert sup.hold_mode_reached and not sup.control and sup.mode_wanted is None
    # A new Engage leaves the hold.
    again = _step(sup, _snap(0.15, mode="BRAKE"), engage=1, hold=1)
    assert again.phase == "engaging" and again.mode_wanted == "GUIDED"


def test_the_stops_own_brake_seen_before_the_request_is_not_the_pilot():
    # The link asked for BRAKE at once; the HEARTBEAT showing it beat the diagram's next update.
    sup = _step(_engaged(), _snap(0.05, mode="BRAKE"), hold=1)
    assert sup.phase == "hold" and sup.reason.startswith("operator: stop")
    assert not sup.takeover and sup.failsafe_count == 0
    # Without a Stop, BRAKE is the pilot's.
    assert _step(_engaged(), _snap(0.05, mode="BRAKE")).takeover == "pilot took over: mode changed to BRAKE"


def test_stop_on_px4_asks_for_auto_loiter():
    spec = MavlinkVehicle(autopilot="px4")
    sup = _step(Supervision(), _snap(0.0, autopilot="px4", mode="OFFBOARD"), spec)
    sup = _step(sup, _snap(0.05, autopilot="px4", mode="OFFBOARD"), spec, hold=1)
    assert sup.phase == "hold" and sup.mode_wanted == "AUTO.LOITER"


def test_stop_before_engaging_means_never_engage_on_start():
    # Pressed while still connecting (no telemetry yet): hold, and the vehicle is asked nothing.
    sup = _step(Supervision(), _snap(0.0, connected=False), hold=1)
    assert sup.phase == "hold" and not sup.took_control
    sup = _step(sup, _snap(0.05, mode="LOITER"), hold=1)
    assert sup.phase == "hold" and sup.mode_wanted is None and not sup.control
    # Only the operator's Engage flies it.
    assert _step(sup, _snap(0.1, mode="LOITER"), engage=1, hold=1).phase == "engaging"


def test_stop_during_the_takeoff_holds():
    spec = MavlinkVehicle(allow_arming=True, takeoff_altitude=2.5)
    ground = dict(mode="GUIDED", armed=False, ned=(1.0, 2.0, 0.0))
    sup = _step(Supervision(), _snap(0.0, **ground), spec)
    assert sup.phase == "engaging" and sup.takeoff_altitude == 2.5
    sup = _step(sup, _snap(0.05, **ground), spec, hold=1)
    assert sup.phase == "hold" and sup.takeoff_altitude is None and sup.mode_wanted == "BRAKE"


def test_stop_after_the_pilot_took_over_changes_nothing():
    sup = _step(_engaged(), _snap(0.05, mode="LOITER"))
    assert sup.phase == "hold" and sup.takeover
    after = _step(sup, _snap(0.1, mode="LOITER"), hold=1)
    assert after.mode_wanted is None and not after.control and after.takeover == sup.takeover


def test_land_needs_allow_arming():
    sup = _step(_engaged(), _snap(0.05), land=1)
    assert sup.phase == "engaged" and sup.mode_wanted == "GUIDED"


def test_land_from_guided_and_from_brake_asks_for_land():
    spec = MavlinkVehicle(allow_arming=True)
    sup = _step(_engaged(spec), _snap(0.05), spec, land=1)
    assert sup.phase == "hold" and sup.landing and sup.mode_wanted == "LAND" and sup.control
    assert sup.failsafe_count == 0
    sup = _step(sup, _snap(0.1, mode="LAND"), spec, land=1)
    assert sup.hold_mode_reached and not sup.control
    # After a Stop (in BRAKE, released), Land takes the vehicle from our hold mode to LAND.
    held = _step(_step(_engaged(spec), _snap(0.05), spec, hold=1), _snap(0.1, mode="BRAKE"), spec, hold=1)
    assert held.hold_mode_reached
    landing = _step(held, _snap(0.15, mode="BRAKE"), spec, hold=1, land=1)
    assert landing.landing and landing.mode_wanted == "LAND" and landing.control
    # Landed and disarmed by the autopilot: not a takeover, nothing asked.
    down = _step(landing, _snap(0.2, mode="LAND", armed=False, ned=(1.0, 2.0, 0.0)), spec, hold=1, land=1)
    assert down.phase == "hold" and not down.takeover and down.mode_wanted is None
    # A new Engage is a new take-off, not a landing.
    up = _step(
        down, _snap(0.25, mode="LAND", armed=False, ned=(1.0, 2.0, 0.0)), spec, engage=1, hold=1, land=1
    )
    assert up.phase == "engaging" and not up.landing and up.takeoff_altitude == spec.takeoff_altitude


def test_land_never_commands_the_pilots_mode():
    spec = MavlinkVehicle(allow_arming=True)
    sup = _step(_engaged(spec), _snap(0.05, mode="LOITER"), spec)
    assert sup.takeover
    after = _step(sup, _snap(0.1, mode="LOITER"), spec, land=1)
    assert not after.landing and after.mode_wanted is None and not after.control
    # Nor before we ever engaged (the vehicle was never ours).
    never = _step(Supervision(), _snap(0.0, connected=False), spec, hold=1)
    never = _step(never, _snap(0.05, mode="GUIDED"), spec, hold=1, land=1)
    assert not never.landing and never.mode_wanted is None


def test_battery_and_gps_from_their_messages():
    sys_status = mavlink.MAVLink_sys_status_message(0, 0, 0, 500, 15610, 1200, 64, 0, 0, 0, 0, 0, 0)
    gps = mavlink.MAVLink_gps_raw_int_message(0, 3, 0, 0, 0, 80, 120, 0, 0, 14)
    snap = LinkSnapshot(messages={"SYS_STATUS": Received(sys_status, 0.0), "GPS_RAW_INT": Received(gps, 0.0)})
    assert battery_and_gps(snap) == {
        "battery_voltage": 15.61,
        "battery_remaining": 64.0,
        "gps_fix": 3,
        "gps_satellites": 14,
    }
    # MAVLink's "unknown": UINT16_MAX mV, -1 %, 255 satellites.
    unknown = mavlink.MAVLink_sys_status_message(0, 0, 0, 0, 0xFFFF, -1, -1, 0, 0, 0, 0, 0, 0)
    no_fix = mavlink.MAVLink_gps_raw_int_message(0, 0, 0, 0, 0, 0, 0, 0, 0, 255)
    out = battery_and_gps(
        LinkSnapshot(messages={"SYS_STATUS": Received(unknown, 0.0), "GPS_RAW_INT": Received(no_fix, 0.0)})
    )
    assert np.isnan(out["battery_voltage"]) and np.isnan(out["battery_remaining"])
    assert out["gps_fix"] == 0 and out["gps_satellites"] == -1
    assert battery_and_gps(LinkSnapshot()) == {}


# --- The link's immediate Stop, against the emulator ------------------------------------------------
def test_the_links_stop_holds_at_once_and_a_stale_publish_cannot_undo_it():
    import time

    from mavlink_emulator import VehicleEmulator

    from ttl_drake.hardware.mavlink_link import MavlinkLink

    link = MavlinkLink("udpin:127.0.0.1:0").start()
    emu = VehicleEmulator(link.local_port, position_ned=(0, 0, -3), armed=True, mode="GUIDED").start()
    try:
        assert link.wait_for(lambda s: s.connected and s.mode == "GUIDED", 5)
        assert not link.operator_hold(), "never engaged: not ours to stop"
        link.set_intents(mode="GUIDED", engagement=1)
        link.set_position_target([0, 0, 3], [0, 0, 0], [0, 0, 0], 0.0, 0.0)
        assert link.wait_for(lambda s: s.in_control, 2)
        time.sleep(0.3)
        assert emu.targets, "the stream had started"
        # Ours: BRAKE asked for within the link's poll period (10 ms), whatever the diagram does.
        clicked = time.monotonic()
        assert link.operator_hold()
        deadline = time.monotonic() + 2
        while emu.mode != "BRAKE" and time.monotonic() < deadline:
            time.sleep(0.002)
        with emu._lock:
            braked_at = next(t for t, m in emu.mode_times if m == "BRAKE")
        assert braked_at - clicked <= 0.1, braked_at - clicked
        # What the diagram computed before the Stop (GUIDED, a target) changes nothing now.
        link.set_intents(mode="GUIDED", engagement=1)
        assert not link.set_position_target([5, 0, 3], [0, 0, 0], [0, 0, 0], 0.0, 0.0)
        n = len(emu.targets)
        time.sleep(0.5)
        assert emu.mode == "BRAKE" and len(emu.targets) == n
        assert "GUIDED" not in [m for t, m in emu.mode_times if t > braked_at]
        # A new engagement flies again.
        link.set_intents(mode="GUIDED", engagement=2)
        assert link.wait_for(lambda s: s.mode == "GUIDED", 3)
    finally:
        emu.stop()
        link.close()


@contextlib.contextmanager
def _link_thread_blocked(link):
    """The link's own thread held in its receive path (as on a slow disk under the telemetry log)
    while the block runs: only the caller's thread can send."""
    stuck, release = threading.Event(), threading.Event()
    drain = link._drain

    def blocked_drain(*args):
        stuck.set()
        release.wait(5)
        return drain(*args)

    link._drain = blocked_drain
    assert stuck.wait(2)
    try:
        yield
    finally:
        release.set()
        link._drain = drain


def test_the_links_stop_is_retried_at_once_when_lost_and_sent_while_the_link_thread_is_stuck():
    # CI once measured 0.55 s from Stop to BRAKE: one command lost or the link thread held up, then
    # the usual 0.5 s ack timeout. A Stop must not depend on either.
    import time

    from mavlink_emulator import VehicleEmulator

    from ttl_drake.hardware.mavlink_link import MavlinkLink
    from ttl_drake.hardware.mavlink_protocol import mavlink as m

    link = MavlinkLink("udpin:127.0.0.1:0", ack_timeout=0.5).start()
    emu = VehicleEmulator(link.local_port, position_ned=(0, 0, -3), armed=True, mode="GUIDED").start()

    def stop_to_brake() -> float:
        before = len(emu.mode_times)
        clicked = time.monotonic()
        assert link.operator_hold()
        deadline = clicked + 2
        while emu.mode != "BRAKE" and time.monotonic() < deadline:
            time.sleep(0.002)
        with emu._lock:
            braked_at = next((t for t, m in emu.mode_times[before:] if m == "BRAKE"), float("inf"))
        return braked_at - clicked

    def engage(engagement: int) -> None:
        # After the link heard the last Stop's BRAKE (else that BRAKE would be the pilot's).
        assert link.wait_for(lambda s: s.mode == "BRAKE", 2)
        link.set_intents(mode="GUIDED", engagement=engagement)
        assert link.wait_for(lambda s: s.mode == "GUIDED" and s.in_control, 3)
        time.sleep(0.2)

    try:
        assert link.wait_for(lambda s: s.connected and s.mode == "GUIDED", 5)
        time.sleep(0.5)  # the telemetry requests are answered
        # 1. The Stop's first command is lost: the retry comes 0.1 s later, not after 0.5 s.
        link.set_intents(mode="GUIDED", engagement=1)
        assert link.wait_for(lambda s: s.in_control, 2)
        emu.drop_commands = 1
        lost = stop_to_brake()
        assert 0.09 <= lost <= 0.3, lost
        # 1b. Lost, and an "accepted" DO_SET_MODE ack arrives (a late one for a command the Stop
        #     cancelled: acks carry only the command's id). The Stop asks again after a HEARTBEAT
        #     period (0.3 s), not after the second an accepted mode change waits.
        engage(2)
        emu.drop_commands = 1
        before = len(emu.mode_times)
        clicked = time.monotonic()
        assert link.operator_hold()
        emu.send(emu.mav.command_ack_encode(m.MAV_CMD_DO_SET_MODE, m.MAV_RESULT_ACCEPTED, 0, 0, 0, 0))
        deadline = clicked + 3
        while emu.mode != "BRAKE" and time.monotonic() < deadline:
            time.sleep(0.002)
        with emu._lock:
            braked_at = next((t for t, mode in emu.mode_times[before:] if mode == "BRAKE"), float("inf"))
        assert 0.25 <= braked_at - clicked <= 0.6, braked_at - clicked
        # 2. The link thread is stuck (here in its receive path, as on a slow disk under the
        #    telemetry log): the Stop goes out from the caller's thread all the same.
        engage(3)
        snap = link.snapshot()
        assert snap.in_control and not snap.takeover, snap.takeover
        with _link_thread_blocked(link):
            assert stop_to_brake() <= 0.05
    finally:
        emu.stop()
        link.close()


def test_a_stop_while_already_holding_sends_nothing_asked_before_it():
    # In BRAKE, Engage asks for GUIDED and Stop follows before the link thread sent it: the Stop,
    # sent from the caller's thread, must not send that GUIDED itself (the vehicle holds already).
    import time

    from mavlink_emulator import VehicleEmulator

    from ttl_drake.hardware.mavlink_link import MavlinkLink
    from ttl_drake.hardware.mavlink_protocol import mavlink as m

    link = MavlinkLink("udpin:127.0.0.1:0").start()
    emu = VehicleEmulator(link.local_port, position_ned=(0, 0, -3), armed=True, mode="BRAKE").start()
    try:
        assert link.wait_for(lambda s: s.connected and s.mode == "BRAKE", 5)
        time.sleep(0.5)  # the telemetry requests are answered
        with _link_thread_blocked(link):
            n = len(emu.commands)
            link.set_intents(mode="GUIDED", engagement=1)
            assert link.operator_hold()
            time.sleep(0.3)
            assert [c for c, _ in emu.commands[n:] if c == m.MAV_CMD_DO_SET_MODE] == []
        time.sleep(0.5)
        assert emu.mode_history == ["BRAKE"], emu.mode_history
    finally:
        emu.stop()
        link.close()


def test_a_stop_with_an_engage_is_never_an_engage():
    # In hold (after a Stop), Engage and Stop arrive before the same update: it stays in hold.
    held = _step(_step(_engaged(), _snap(0.05), hold=1), _snap(0.1, mode="BRAKE"), hold=1)
    both = _step(held, _snap(0.15, mode="BRAKE"), engage=1, hold=2)
    assert both.phase == "hold" and both.mode_wanted is None and both.engagement == held.engagement
    # ... and the Engage is consumed: the next update does not engage either.
    assert _step(both, _snap(0.2, mode="BRAKE"), engage=1, hold=2).phase == "hold"
    # Engage pressed while still connecting, then Stop: never engaged.
    spec = MavlinkVehicle(engage_on_start=False)
    sup = _step(Supervision(), _snap(0.0, connected=False), spec, engage=1)
    sup = _step(sup, _snap(0.05, connected=False), spec, engage=1, hold=1)
    for k in range(3):
        sup = _step(sup, _snap(0.1 + 0.05 * k, mode="LOITER"), spec, engage=1, hold=1)
        assert sup.phase == "hold" and sup.mode_wanted is None


def test_stop_during_a_landing_holds_the_vehicle_where_it_is():
    spec = MavlinkVehicle(allow_arming=True)
    landing = _step(_step(_engaged(spec), _snap(0.05), spec, land=1), _snap(0.1, mode="LAND"), spec, land=1)
    assert landing.landing and landing.hold_mode_reached
    stopped = _step(landing, _snap(0.15, mode="LAND"), spec, land=1, hold=1)
    assert not stopped.landing and stopped.mode_wanted == "BRAKE" and stopped.control


def test_land_is_refused_once_the_vehicle_left_our_hold():
    spec = MavlinkVehicle(allow_arming=True)
    held = _step(_step(_engaged(spec), _snap(0.05), spec, hold=1), _snap(0.1, mode="BRAKE"), spec, hold=1)
    # Released in BRAKE; another ground station puts it in GUIDED (ours by name, not by act).
    moved = _step(held, _snap(0.15, mode="GUIDED"), spec, hold=1)
    assert moved.left_hold
    after = _step(moved, _snap(0.2, mode="GUIDED"), spec, hold=1, land=1)
    assert not after.landing and after.mode_wanted is None and not after.control
    # Back in BRAKE by someone else's doing: still not ours.
    back = _step(after, _snap(0.25, mode="BRAKE"), spec, hold=1, land=2)
    assert not back.landing and back.mode_wanted is None


def test_the_links_stop_cancels_a_mode_change_still_waiting_for_its_ack_and_allows_a_landing():
    import time

    from mavlink_emulator import VehicleEmulator

    from ttl_drake.hardware.mavlink_link import MavlinkLink

    link = MavlinkLink("udpin:127.0.0.1:0", ack_timeout=0.5).start()
    emu = VehicleEmulator(link.local_port, position_ned=(0, 0, -3), armed=True, mode="LOITER").start()
    try:
        assert link.wait_for(lambda s: s.connected and s.mode == "LOITER", 5)
        time.sleep(0.5)  # the telemetry requests are answered
        # The emulator drops the next command (our GUIDED): it waits for its ack, to be retried.
        emu.drop_commands = 1
        link.set_intents(mode="GUIDED", engagement=1)
        deadline = time.monotonic() + 2
        while (
            "asking for mode GUIDED" not in [e for _, e in link.snapshot().events]
            and time.monotonic() < deadline
        ):
            time.sleep(0.002)
        time.sleep(0.05)  # sent (and dropped): awaiting its ack
        assert link.operator_hold()
        assert link.wait_for(lambda s: s.mode == "BRAKE", 2), emu.mode_history
        time.sleep(0.8)  # past the GUIDED's ack timeout: no retry of it may arrive
        assert emu.mode_history == ["LOITER", "BRAKE"] and not link.snapshot().takeover
        # Land is still possible in the stopped engagement (never GUIDED again).
        link.set_intents(mode="LAND", engagement=1)
        assert link.wait_for(lambda s: s.mode == "LAND", 2), emu.mode_history
        link.set_intents(mode="GUIDED", engagement=1)
        time.sleep(0.5)
        assert emu.mode_history == ["LOITER", "BRAKE", "LAND"]
    finally:
        emu.stop()
        link.close()
