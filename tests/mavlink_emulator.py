"""A small MAVLink 2 vehicle emulator for the hardware-block tests (127.0.0.1 only: it sends UDP to
the link's port, or, with ``tcp=True``, listens on ``port`` for the link's TCP connection).

It is our own stand-in, written from the documentation: it agrees with our reading of MAVLink by
construction. The real-autopilot suite (tests/test_sitl.py) checks the same behaviour against
ArduCopter and PX4.

It models the autopilot behaviour the block relies on, as documented for ArduPilot (and PX4's
offboard rules), not a flight stack:

* HEARTBEAT with MAV_TYPE_QUADROTOR and MAV_AUTOPILOT_ARDUPILOTMEGA (or MAV_AUTOPILOT_PX4), the
  custom_mode (ArduCopter numbers: GUIDED 4, BRAKE 17, ...; PX4: main_mode << 16 | sub_mode << 24)
  and MAV_MODE_FLAG_SAFETY_ARMED; nothing else is streamed until MAV_CMD_SET_MESSAGE_INTERVAL asks
  (LOCAL_POSITION_NED, ATTITUDE_QUATERNION, GIMBAL_DEVICE_ATTITUDE_STATUS, HEARTBEAT's own rate).
* A COMMAND_ACK for every COMMAND_LONG (UNSUPPORTED for what it does not know), addressed to the
  sender; optionally the first ``drop_commands`` COMMAND_LONGs are ignored, and a stray ack for
  another command precedes each real one (``stray_acks``).
* Arming is refused (MAV_RESULT_FAILED after a "PreArm: ..." STATUSTEXT) for the first
  ``arm_refusals`` attempts; arming needs an armable mode.
* ArduPilot: SET_POSITION_TARGET_LOCAL_NED is used only in GUIDED, armed and airborne, with
  MAV_FRAME_LOCAL_NED and a type_mask it supports (position / velocity / acceleration each all-or-
  nothing, not position+acceleration without velocity, FORCE_SET clear); anything else is counted
  in ``rejected_targets``. MAV_CMD_NAV_TAKEOFF in GUIDED, armed, on the ground climbs first
  (targets ignored until the takeoff height). BRAKE / LOITER hold the position.
* PX4: OFFBOARD is accepted only while targets arrive (one within 0.5 s); losing them for 0.5 s
  in OFFBOARD falls back to AUTO.LOITER; targets are followed only in OFFBOARD, also from the ground.
* Gimbal v2: MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW (pitch up, yaw clockwise; earth frame with
  YAW_LOCK, else relative to the heading) and GIMBAL_DEVICE_ATTITUDE_STATUS (earth-frame q, or
  vehicle-frame q with GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME). MAV_CMD_DO_MOUNT_CONTROL (yaw
  relative to the heading) as the fallback; either can be switched off.
* MAVLink 2 signing (``signing_key``): outgoing signed, unsigned incoming rejected (counted).
* EXTENDED_SYS_STATE (landed state: on the ground below 0.2 m, else in air), SYS_STATUS (a
  battery draining 1 % a minute from 90 %) and GPS_RAW_INT (3D fix, 14 satellites) when asked for.
* LAND / AUTO.LAND: straight down at 0.5 m/s, disarmed on touchdown.
* The pilot: ``pilot_mode(name)`` (an RC mode switch) and ``pilot_disarm()`` take effect at once
  and show in an immediate HEARTBEAT. With ``px4_mode_reports`` (PX4 SIH as measured on
  2026-12-22) they show only in the next HEARTBEAT, which stays at 1 Hz (a faster one is DENIED),
  and in CURRENT_MODE, streamed when asked for (ArduPilot has no CURRENT_MODE: UNSUPPORTED).
* ``gimbal_needs_configure``: PITCHYAW is DENIED until MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE gave
  control to the sender (PX4's gimbal manager).

Dynamics: first-order position tracking with velocity feedforward (time constant ``tau``), a
first-order velocity lag and a speed limit; attitude from the acceleration; a first-order gimbal.
"""

from __future__ import annotations

import os
import threading
import time
from collections import Counter

import numpy as np

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

from ttl_drake.hardware import frames  # noqa: E402
from ttl_drake.hardware.mavlink_protocol import mavlink  # noqa: E402  (the link's dialect, set there)

ARDUPILOT_MODES = {"STABILIZE": 0, "ALT_HOLD": 2, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9, "BRAKE": 17}
ARDUPILOT_ARMABLE = {"STABILIZE", "ALT_HOLD", "GUIDED", "LOITER"}


def px4_mode(main: int, sub: int = 0) -> int:
    return main << 16 | sub << 24


PX4_MODES = {
    "POSCTL": px4_mode(3),
    "OFFBOARD": px4_mode(6),
    "AUTO.LOITER": px4_mode(4, 3),
    "AUTO.LAND": px4_mode(4, 6),
}
_G = 9.81


def _supported_type_mask(mask: int) -> bool:
    """ArduCopter's accepted combinations of SET_POSITION_TARGET_LOCAL_NED ignore bits."""
    if mask & mavlink.POSITION_TARGET_TYPEMASK_FORCE_SET:
        return False
    groups = [(mask >> shift) & 7 for shift in (0, 3, 6)]
    if any(g not in (0, 7) for g in groups):
        return False
    use_pos, use_vel, use_acc = (g == 0 for g in groups)
    if not (use_pos or use_vel or use_acc):
        return False
    return not (use_pos and use_acc and not use_vel)


class VehicleEmulator:
    """A vehicle on ``udpout:127.0.0.1:<port>``: it sends to the link's port, the link replies.

    Args:
        port: the link's UDP port on 127.0.0.1.
        autopilot: "ardupilot" or "px4".
        position_ned: the start position (NED, m); z < -0.2 is airborne.
        armed, mode: the start state (mode: None = STABILIZE / POSCTL).
        arm_refusals: how many arming attempts fail first.
    """

    def __init__(
        self,
        port: int,
        *,
        autopilot: str = "ardupilot",
        position_ned=(0.0, 0.0, 0.0),
        yaw_ned: float = 0.0,
        armed: bool = False,
        mode: str | None = None,
        arm_refusals: int = 0,
        gimbal_v2: bool = True,
        gimbal_mount: bool = True,
        gimbal_reports: bool = True,
        gimbal_yaw_in_vehicle_frame: bool = False,
        signing_key: bytes | None = None,
        tau: float = 0.5,
        max_speed: float = 4.0,
        drop_commands: int = 0,
        stray_acks: bool = False,
        sysid: int = 1,
        compid: int = 1,
        physics_period: float = 0.01,
        tcp: bool = False,
        gimbal_needs_configure: bool = False,
        text_after_ack: bool = False,
        px4_mode_reports: bool = False,
        params: dict | None = None,
        param_refusals: frozenset = frozenset(),
    ):
        self.autopilot = autopilot
        self.px4_mode_reports = px4_mode_reports
        self.last_heartbeat = -np.inf  # time.monotonic() of the last HEARTBEAT sent
        self._modes = ARDUPILOT_MODES if autopilot == "ardupilot" else PX4_MODES
        self.p = np.array(position_ned, float)
        self.v = np.zeros(3)
        self.a = np.zeros(3)
        self.yaw = float(yaw_ned)
        self.rpy = np.array([0.0, 0.0, yaw_ned])
        self.armed = armed
        self.mode = mode or ("STABILIZE" if autopilot == "ardupilot" else "POSCTL")
        self.arm_refusals = arm_refusals
        self.gimbal_v2, self.gimbal_mount, self.gimbal_reports = gimbal_v2, gimbal_mount, gimbal_reports
        self.gimbal_yaw_in_vehicle_frame = gimbal_yaw_in_vehicle_frame
        self.gimbal = np.array([0.0, 0.0])  # [yaw NED (earth), pitch] rad
        self.gimbal_target = np.array([0.0, 0.0])
        self.tau, self.max_speed = tau, max_speed
        self.drop_commands = drop_commands
        self.stray_acks = stray_acks
        self._sysid, self._compid = sysid, compid
        self._dt = physics_period
        self.hold_point = self.p.copy()
        self.target: dict | None = None
        self.target_time = -np.inf
        self.takeoff_altitude: float | None = None
        # Streams: message id -> period [s]; HEARTBEAT at 1 Hz by default, nothing else.
        self.intervals = {mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0}
        self._next_send: dict[int, float] = {}
        self.paused: set[str] = set()  # message types to stop sending (stale-telemetry tests)
        self.nan_position = False
        # What it saw.
        self.received: Counter[str] = Counter()
        self.commands: list[tuple[int, tuple]] = []
        self.command_times: list[float] = []
        self.targets: list[dict] = []
        self.rejected_targets = 0
        self.bad_data = 0
        self.errors: list[str] = []  # exceptions inside the emulator (a test fails on any)
        self.mode_history: list[str] = [self.mode]
        self.mode_times: list[tuple[float, str]] = [(time.monotonic(), self.mode)]
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._t0 = time.monotonic()
        self.gimbal_needs_configure = gimbal_needs_configure
        self.text_after_ack = text_after_ack  # ArduPilot: the refusal's reason after its ack
        self.gimbal_controller: tuple[int, int] | None = None
        # Parameters as each autopilot keeps them (its defaults for the ones we set), and the
        # names whose PARAM_SET it ignores (ArduPilot: echoes the old value; PX4: no echo).
        defaults = {
            "ardupilot": {"WPNAV_SPEED": 1000.0, "WPNAV_SPEED_UP": 250.0, "WPNAV_SPEED_DN": 150.0,
                          "WPNAV_ACCEL": 250.0, "GUID_TIMEOUT": 3.0},
            "px4": {"MPC_XY_VEL_MAX": 12.0, "MPC_Z_VEL_MAX_UP": 3.0, "MPC_Z_VEL_MAX_DN": 1.5,
                    "MPC_ACC_HOR": 3.0},
        }[autopilot]  # fmt: skip
        self.params: dict[str, float] = {**defaults, **(params or {})}
        self.param_refusals = set(param_refusals)
        self.param_sets: list[tuple[str, float]] = []
        url = f"tcpin:127.0.0.1:{port}" if tcp else f"udpout:127.0.0.1:{port}"
        self._conn = mavutil.mavlink_connection(url, source_system=sysid, source_component=compid)
        if signing_key is not None:
            self._conn.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=None)
        self._thread = threading.Thread(target=self._run, name="vehicle emulator", daemon=True)

    # --- control --------------------------------------------------------------------------------
    def start(self) -> VehicleEmulator:
        self._thread.start()
        return self

    def stop(self) -> None:
        """Kills the vehicle's link: no more messages, socket closed."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._conn.close()

    def pilot_mode(self, name: str) -> None:
        """The pilot flips the mode switch: the mode changes now and the next HEARTBEAT shows it."""
        with self._lock:
            self._set_mode(name)
            if not self.px4_mode_reports:
                self._send_stream(mavlink.MAVLINK_MSG_ID_HEARTBEAT)

    def pilot_disarm(self) -> None:
        with self._lock:
            self.armed = False
            self._send_stream(mavlink.MAVLINK_MSG_ID_HEARTBEAT)

    def commands_after(self, t: float) -> list[tuple[int, tuple]]:
        """COMMAND_LONGs received after time.monotonic() ``t``."""
        with self._lock:
            return [c for c, when in zip(self.commands, self.command_times, strict=True) if when > t]

    def mode_changes_after(self, t: float) -> list[str]:
        """Modes entered after time.monotonic() ``t``."""
        with self._lock:
            return [m for when, m in self.mode_times if when > t]

    @property
    def airborne(self) -> bool:
        return self.p[2] < -0.2

    @property
    def custom_mode(self) -> int:
        return self._modes[self.mode]

    def state(self) -> dict:
        with self._lock:
            return dict(p=self.p.copy(), v=self.v.copy(), yaw=self.yaw, armed=self.armed, mode=self.mode)

    def truth(self) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(time_boot [s], position NED, velocity NED, roll-pitch-yaw NED, gimbal [yaw NED, pitch]) now."""
        with self._lock:
            t = time.monotonic() - self._t0
            return t, self.p.copy(), self.v.copy(), self.rpy.copy(), self.gimbal.copy()

    def send_raw(self, data: bytes) -> None:
        """Sends bytes as they are (garbage, truncated frames) in one datagram."""
        self._conn.write(data)

    def send(self, msg) -> None:
        with self._lock:
            self._conn.mav.send(msg)

    @property
    def mav(self):
        return self._conn.mav

    def time_boot_ms(self) -> int:
        return int((time.monotonic() - self._t0) * 1000)

    # --- loop -----------------------------------------------------------------------------------
    def _run(self) -> None:
        last = time.monotonic()
        while not self._stop.is_set():
            self._conn.select(self._dt / 2)
            for _ in range(500):
                try:
                    msg = self._conn.recv_msg()
                except Exception:
                    self.bad_data += 1
                    continue
                if msg is None:
                    break
                try:
                    with self._lock:
                        self._handle(msg)
                except Exception as e:  # an emulator bug: recorded for the test to fail on
                    self.errors.append(f"handling {msg.get_type()}: {type(e).__name__}: {e}")
            now = time.monotonic()
            if now - last >= self._dt:
                try:
                    with self._lock:
                        self._step(min(now - last, 0.05), now)
                        self._stream(now)
                except Exception as e:
                    self.errors.append(f"step: {type(e).__name__}: {e}")
                last = now

    def _ack(self, msg, command: int, result: int) -> None:
        if self.stray_acks:
            self._conn.mav.command_ack_send(
                mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_RESULT_FAILED, 0, 0, msg.get_srcSystem(), 0
            )
        self._conn.mav.command_ack_send(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def _text(self, text: str, severity: int = mavlink.MAV_SEVERITY_CRITICAL) -> None:
        self._conn.mav.statustext_send(severity, text.encode())

    def _set_mode(self, name: str) -> None:
        if name != self.mode:
            self.mode = name
            self.mode_history.append(name)
            self.mode_times.append((time.monotonic(), name))
            self.hold_point = self.p.copy()

    def _handle(self, msg) -> None:
        kind = msg.get_type()
        self.received[kind] += 1
        if kind == "BAD_DATA":
            self.bad_data += 1
            return
        if kind == "COMMAND_LONG":
            if msg.target_system not in (0, self._sysid):
                return
            if self.drop_commands > 0:
                self.drop_commands -= 1
                return
            params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
            self.commands.append((msg.command, params))
            self.command_times.append(time.monotonic())
            self._pending_texts: list[str] = []
            self._ack(msg, msg.command, self._command(msg.command, params))
            for text in self._pending_texts:
                self._text(text)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._position_target(msg)
        elif kind in ("PARAM_SET", "PARAM_REQUEST_READ") and msg.target_system in (0, self._sysid):
            self._param(msg, kind)

    def _param(self, msg, kind: str) -> None:
        name = msg.param_id
        if name not in self.params:
            return  # an unknown name: no answer (ArduPilot's older behaviour)
        if kind == "PARAM_SET":
            self.param_sets.append((name, float(msg.param_value)))
            if name in self.param_refusals:
                if self.autopilot == "px4":
                    return  # a refusal PX4 answers with PARAM_ERROR (not modelled): no PARAM_VALUE
            else:
                self.params[name] = float(msg.param_value)
        names = sorted(self.params)
        # ArduPilot echoes with param_index -1 (65535 on the wire); PX4 with the real index.
        index = 65535 if self.autopilot == "ardupilot" else names.index(name)
        self.send(
            self.mav.param_value_encode(
                name.encode(), self.params[name], mavlink.MAV_PARAM_TYPE_REAL32, len(names), index
            )
        )

    def _command(self, command: int, p: tuple) -> int:
        R = mavlink
        if command == R.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, us = int(p[0]), p[1]
            known = {
                R.MAVLINK_MSG_ID_HEARTBEAT,
                R.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                R.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                R.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS,
                R.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
                R.MAVLINK_MSG_ID_SYS_STATUS,
                R.MAVLINK_MSG_ID_GPS_RAW_INT,
            }
            if self.autopilot == "px4":
                known.add(R.MAVLINK_MSG_ID_CURRENT_MODE)
            if msg_id not in known:
                return R.MAV_RESULT_UNSUPPORTED
            if self.px4_mode_reports and msg_id == R.MAVLINK_MSG_ID_HEARTBEAT:
                return R.MAV_RESULT_DENIED  # PX4: HEARTBEAT at 1 Hz, whatever is asked
            self._next_send.pop(msg_id, None)  # the new rate applies from now
            if us < 0:
                self.intervals.pop(msg_id, None)
            elif us == 0:
                if msg_id == R.MAVLINK_MSG_ID_HEARTBEAT:
                    self.intervals[msg_id] = 1.0
                else:
                    self.intervals.pop(msg_id, None)
            else:
                self.intervals[msg_id] = us * 1e-6
            return R.MAV_RESULT_ACCEPTED
        if command == R.MAV_CMD_DO_SET_MODE:
            if not int(p[0]) & R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return R.MAV_RESULT_DENIED
            if self.autopilot == "ardupilot":
                names = {v: k for k, v in ARDUPILOT_MODES.items()}
                name = names.get(int(p[1]))
            else:
                names = {v: k for k, v in PX4_MODES.items()}
                name = names.get(px4_mode(int(p[1]), int(p[2])))
                if name == "OFFBOARD" and time.monotonic() - self.target_time > 0.5:
                    self._text("Switching to Offboard is currently not available", R.MAV_SEVERITY_WARNING)
                    return R.MAV_RESULT_TEMPORARILY_REJECTED
            if name is None:
                return R.MAV_RESULT_FAILED
            self._set_mode(name)
            return R.MAV_RESULT_ACCEPTED
        if command == R.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1:
                if self.armed:
                    return R.MAV_RESULT_ACCEPTED
                if self.arm_refusals > 0:
                    self.arm_refusals -= 1
                    reason = "PreArm: EKF3 waiting for GPS config data"
                    if self.text_after_ack:
                        self._pending_texts.append(reason)
                    else:
                        self._text(reason)
                    return R.MAV_RESULT_FAILED
                if self.autopilot == "ardupilot" and self.mode not in ARDUPILOT_ARMABLE:
                    self._text("Arm: Mode not armable")
                    return R.MAV_RESULT_FAILED
                self.armed = True
                return R.MAV_RESULT_ACCEPTED
            if self.airborne:
                return R.MAV_RESULT_FAILED
            self.armed = False
            return R.MAV_RESULT_ACCEPTED
        if command == R.MAV_CMD_NAV_TAKEOFF and self.autopilot == "ardupilot":
            if self.mode != "GUIDED" or not self.armed or self.airborne:
                return R.MAV_RESULT_FAILED
            self.takeoff_altitude = float(p[6])
            self.hold_point = self.p.copy()
            return R.MAV_RESULT_ACCEPTED
        if command == R.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE and self.gimbal_v2:
            self.gimbal_controller = (int(p[0]), int(p[1]))
            return R.MAV_RESULT_ACCEPTED
        if command == R.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW and self.gimbal_v2:
            if self.gimbal_needs_configure and self.gimbal_controller is None:
                self._text("GIMBAL_MANAGER_PITCHYAW denied, in control: 0/0")
                return R.MAV_RESULT_DENIED
            pitch, yaw, flags = p[0], p[1], int(p[4])
            if np.isfinite(pitch):
                self.gimbal_target[1] = np.radians(pitch)
            if np.isfinite(yaw):
                earth = bool(
                    flags & (R.GIMBAL_MANAGER_FLAGS_YAW_LOCK | R.GIMBAL_MANAGER_FLAGS_YAW_IN_EARTH_FRAME)
                )
                earth = earth and not flags & R.GIMBAL_MANAGER_FLAGS_YAW_IN_VEHICLE_FRAME
                self.gimbal_target[0] = np.radians(yaw) + (0.0 if earth else self.yaw)
            return R.MAV_RESULT_ACCEPTED
        if command == R.MAV_CMD_DO_MOUNT_CONTROL and self.gimbal_mount:
            if int(p[6]) != R.MAV_MOUNT_MODE_MAVLINK_TARGETING:
                return R.MAV_RESULT_DENIED
            self.gimbal_target = np.array([np.radians(p[2]) + self.yaw, np.radians(p[0])])
            return R.MAV_RESULT_ACCEPTED
        return R.MAV_RESULT_UNSUPPORTED

    def _position_target(self, msg) -> None:
        fields = {
            k: getattr(msg, k) for k in ("type_mask", "x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz")
        }
        fields.update(yaw=msg.yaw, yaw_rate=msg.yaw_rate, frame=msg.coordinate_frame, time=time.monotonic())
        self.targets.append(fields)
        mask = msg.type_mask
        values = [msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz]
        used = [not mask & (1 << i) for i in range(9)]
        ok = (
            msg.target_system == self._sysid
            and msg.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED
            and _supported_type_mask(mask)
            and all(np.isfinite(v) for v, u in zip(values, used, strict=True) if u)
        )
        if self.autopilot == "ardupilot":
            ok = ok and self.mode == "GUIDED"
        if not ok:
            self.rejected_targets += 1
            return
        self.target = fields
        self.target_time = time.monotonic()

    def _step(self, dt: float, now: float) -> None:
        if self.autopilot == "px4" and self.mode == "OFFBOARD" and now - self.target_time > 0.5:
            self._text("Offboard control lost: switching to Hold", mavlink.MAV_SEVERITY_WARNING)
            self._set_mode("AUTO.LOITER")
        p_t, v_ff, yaw_t = None, np.zeros(3), None
        if self.armed:
            if self.takeoff_altitude is not None:
                p_t = np.array([self.hold_point[0], self.hold_point[1], -self.takeoff_altitude])
                if abs(self.p[2] - p_t[2]) < 0.1:
                    self.takeoff_altitude = None
                    self.hold_point = p_t
            elif self.mode in ("GUIDED", "OFFBOARD") and self.target is not None:
                flying = self.airborne or self.autopilot == "px4"
                if flying and now - self.target_time < 3.0:  # ArduPilot's guided target timeout
                    t, m = self.target, self.target["type_mask"]
                    p_t = np.array([t["x"], t["y"], t["z"]]) if not m & 7 else self.p.copy()
                    v_ff = np.array([t["vx"], t["vy"], t["vz"]]) if not m & 56 else np.zeros(3)
                    yaw_t = t["yaw"] if not m & mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE else None
                elif flying:
                    p_t = self.p.copy()
            elif self.mode in ("LAND", "AUTO.LAND"):
                # Straight down at 0.5 m/s; disarmed on touchdown, as both autopilots do.
                p_t = np.array([self.p[0], self.p[1], min(0.0, self.p[2] + 0.5 * self.tau)])
                if not self.airborne:
                    self.armed = False
            elif self.airborne:
                p_t = self.hold_point  # BRAKE, LOITER, AUTO.LOITER, or GUIDED without a target
        v_old = self.v.copy()
        if p_t is None:
            self.v = np.zeros(3)
        else:
            v_cmd = v_ff + (p_t - self.p) / self.tau
            n = np.linalg.norm(v_cmd)
            if n > self.max_speed:
                v_cmd *= self.max_speed / n
            self.v += (v_cmd - self.v) * min(1.0, dt / 0.1)
            self.p += self.v * dt
            if self.p[2] > 0:
                self.p[2], self.v[2] = 0.0, 0.0
        if yaw_t is not None:
            self.yaw = float(
                frames.wrap_angle(self.yaw + frames.wrap_angle(yaw_t - self.yaw) * min(1.0, dt / 0.3))
            )
        self.a = (self.v - v_old) / dt
        # Tilt from the horizontal acceleration, in the heading frame.
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        fwd, right = c * self.a[0] + s * self.a[1], -s * self.a[0] + c * self.a[1]
        rpy_new = np.array([np.arctan2(right, _G), -np.arctan2(fwd, _G), self.yaw])
        self.rates = frames.wrap_angle(rpy_new - self.rpy) / dt
        self.rpy = rpy_new
        # Gimbal: first order toward its target, yaw the short way round.
        err = self.gimbal_target - self.gimbal
        err[0] = frames.wrap_angle(err[0])
        self.gimbal = self.gimbal + err * min(1.0, dt / 0.1)

    def _stream(self, now: float) -> None:
        for msg_id, period in list(self.intervals.items()):
            if now < self._next_send.get(msg_id, 0.0):
                continue
            self._next_send[msg_id] = now + period
            self._send_stream(msg_id)

    def _send_stream(self, msg_id: int) -> None:
        R, mav = mavlink, self._conn.mav
        t = self.time_boot_ms()
        if msg_id == R.MAVLINK_MSG_ID_HEARTBEAT and "HEARTBEAT" not in self.paused:
            self.last_heartbeat = time.monotonic()
            base = R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (R.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
            ap = R.MAV_AUTOPILOT_ARDUPILOTMEGA if self.autopilot == "ardupilot" else R.MAV_AUTOPILOT_PX4
            status = R.MAV_STATE_ACTIVE if self.armed else R.MAV_STATE_STANDBY
            mav.heartbeat_send(R.MAV_TYPE_QUADROTOR, ap, base, self.custom_mode, status)
        elif msg_id == R.MAVLINK_MSG_ID_CURRENT_MODE:
            mav.current_mode_send(0, self.custom_mode, self.custom_mode)
        elif msg_id == R.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            landed = R.MAV_LANDED_STATE_IN_AIR if self.airborne else R.MAV_LANDED_STATE_ON_GROUND
            mav.extended_sys_state_send(R.MAV_VTOL_STATE_UNDEFINED, landed)
        elif msg_id == R.MAVLINK_MSG_ID_SYS_STATUS:
            # A 4S battery draining 1 % a minute from 90 %.
            remaining = max(0, int(90 - (time.monotonic() - self._t0) / 60.0))
            mav.sys_status_send(0, 0, 0, 500, int(14000 + 25 * remaining), 1200, remaining, 0, 0, 0, 0, 0, 0)
        elif msg_id == R.MAVLINK_MSG_ID_GPS_RAW_INT:
            mav.gps_raw_int_send(t * 1000, 3, -353632620, 1491652370, 584000, 80, 120, 0, 0, 14)
        elif msg_id == R.MAVLINK_MSG_ID_LOCAL_POSITION_NED and "LOCAL_POSITION_NED" not in self.paused:
            p = np.full(3, np.nan) if self.nan_position else self.p
            mav.local_position_ned_send(t, *map(float, p), *map(float, self.v))
        elif msg_id == R.MAVLINK_MSG_ID_ATTITUDE_QUATERNION and "ATTITUDE_QUATERNION" not in self.paused:
            q = frames.ned_quaternion_from_euler(*self.rpy)
            w = self._body_rates()
            mav.attitude_quaternion_send(t, *map(float, q), *map(float, w))
        elif (
            msg_id == R.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS
            and self.gimbal_reports
            and "GIMBAL_DEVICE_ATTITUDE_STATUS" not in self.paused
        ):
            yaw, pitch = self.gimbal
            locks = R.GIMBAL_DEVICE_FLAGS_ROLL_LOCK | R.GIMBAL_DEVICE_FLAGS_PITCH_LOCK
            if self.gimbal_yaw_in_vehicle_frame:
                yaw, flags = yaw - self.yaw, locks | R.GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME
            else:
                flags = locks | R.GIMBAL_DEVICE_FLAGS_YAW_LOCK | R.GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME
            q = frames.ned_quaternion_from_euler(0.0, pitch, yaw)
            mav.gimbal_device_attitude_status_send(0, 0, t, flags, [float(x) for x in q], 0.0, 0.0, 0.0, 0)

    def _body_rates(self) -> np.ndarray:
        """FRD body rates from the Euler angle rates (ZYX kinematics)."""
        roll, pitch, _ = self.rpy
        dr, dp, dy = getattr(self, "rates", np.zeros(3))
        return np.array(
            [
                dr - np.sin(pitch) * dy,
                np.cos(roll) * dp + np.sin(roll) * np.cos(pitch) * dy,
                -np.sin(roll) * dp + np.cos(roll) * np.cos(pitch) * dy,
            ]
        )
