"""MAVLink vocabulary shared by the link and the vehicle block: flight modes of both autopilots,
SET_POSITION_TARGET type masks, gimbal flags, command results, signing keys.

Pure definitions and conversions, no I/O. MAVLink 2 is forced: importing this module sets
``MAVLINK20=1`` for the process (pymavlink's switch) and selects pymavlink's ``all`` dialect:
``ardupilotmega`` (a superset of ``common``) with the same ids and fields, plus ``development``,
which holds CURRENT_MODE (PX4's mode on change; its HEARTBEAT comes at 1 Hz whatever is asked).
"""

from __future__ import annotations

import hashlib
import os
import struct
from pathlib import Path

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402  (after MAVLINK20: pymavlink reads it on dialect load)

DIALECT = "all"
mavutil.set_dialect(DIALECT)
from pymavlink.dialects.v20 import all as mavlink  # noqa: E402

# --- Flight modes -------------------------------------------------------------------------------
# ArduCopter's custom_mode numbers (ArduCopter/mode.h).
ARDUCOPTER_MODES = {
    "STABILIZE": 0,
    "ACRO": 1,
    "ALT_HOLD": 2,
    "AUTO": 3,
    "GUIDED": 4,
    "LOITER": 5,
    "RTL": 6,
    "CIRCLE": 7,
    "LAND": 9,
    "DRIFT": 11,
    "SPORT": 13,
    "FLIP": 14,
    "AUTOTUNE": 15,
    "POSHOLD": 16,
    "BRAKE": 17,
    "THROW": 18,
    "GUIDED_NOGPS": 20,
    "SMART_RTL": 21,
}
# PX4's custom_mode packs main_mode in bits 16-23 and sub_mode in bits 24-31 (px4_custom_mode.h).
PX4_MAIN_MODES = {
    "MANUAL": 1,
    "ALTCTL": 2,
    "POSCTL": 3,
    "AUTO": 4,
    "ACRO": 5,
    "OFFBOARD": 6,
    "STABILIZED": 7,
}
PX4_AUTO_SUB_MODES = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6}

# The mode we fly in and the one we hold in, per autopilot (PX4's "HOLD" is AUTO.LOITER).
OFFBOARD_MODE = {"ardupilot": "GUIDED", "px4": "OFFBOARD"}
HOLD_MODE = {"ardupilot": "BRAKE", "px4": "AUTO.LOITER"}
# The operator's "Land" (only with allow_arming): the autopilot's own landing mode.
LAND_MODE = {"ardupilot": "LAND", "px4": "AUTO.LAND"}

# --- SET_POSITION_TARGET_LOCAL_NED type_mask (POSITION_TARGET_TYPEMASK in common.xml) -------------
# A set bit means "ignore this field": X/Y/Z 1, 2, 4; VX/VY/VZ 8, 16, 32; AX/AY/AZ 64, 128, 256;
# FORCE_SET 512 (afx..afz are forces: never used); YAW 1024; YAW_RATE 2048.
TYPE_MASK_POSITION_IGNORE = (
    mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
)
TYPE_MASK_VELOCITY_IGNORE = (
    mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
)
TYPE_MASK_ACCELERATION_IGNORE = (
    mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
)
TYPE_MASK_FORCE_SET = mavlink.POSITION_TARGET_TYPEMASK_FORCE_SET
TYPE_MASK_YAW_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
TYPE_MASK_YAW_RATE_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
# Position + velocity + acceleration (as accelerations, FORCE_SET clear) + yaw + yaw rate: no bit set.
TYPE_MASK_FULL = 0
# Position + yaw only (a hold): velocity, acceleration and yaw rate ignored, 8|16|...|256|2048 = 2552.
TYPE_MASK_POSITION_YAW = TYPE_MASK_VELOCITY_IGNORE | TYPE_MASK_ACCELERATION_IGNORE | TYPE_MASK_YAW_RATE_IGNORE

# --- The autopilot's own limits, set at engagement (PARAM_SET, confirmed by PARAM_VALUE) ----------
# A PARAM_SET is retried this often [s], this many times, before engagement is refused.
PARAM_RETRY_INTERVAL = 0.5
PARAM_TRIES = 6
# PX4 parameters that are INT32: their PARAM_SET / PARAM_VALUE carry the integer's bytes in the
# float field (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE); a REAL32 set of one is refused.
PX4_INT32_PARAMS = frozenset({"GF_ACTION", "COM_OBL_RC_ACT", "MPC_ACC_DECOUPLE", "COM_ARM_MIS_REQ"})


def autopilot_limit_params(autopilot: str, spec) -> dict[str, float]:
    """The autopilot's own limits set to ours for an engagement (restored after): so that the
    autopilot's corrections and its own failsafe behaviour stay within what the scenario promises.

    ArduCopter (units cm/s, cm/s^2): WPNAV_SPEED, WPNAV_SPEED_UP, WPNAV_SPEED_DN, WPNAV_ACCEL cap
    GUIDED's position corrections (not our feed-forward); GUID_TIMEOUT [s]: how long it flies on
    the last target's velocity when our stream stops (3 s by default: 4.5 m at 1.5 m/s after a
    stalled loop; 0.5 s: 0.75 m). PX4 (m/s, m/s^2): MPC_XY_VEL_MAX caps the total horizontal
    velocity setpoint in OFFBOARD, MPC_Z_VEL_MAX_UP / _DN the vertical one; MPC_ACC_HOR the
    horizontal acceleration of its own modes (a hold, a return)."""
    speed, accel = float(spec.max_speed), float(spec.max_acceleration)
    climb, descent = min(speed, 1.5), 1.0
    if autopilot == "ardupilot":
        return {
            "WPNAV_SPEED": round(100.0 * speed, 1),
            "WPNAV_SPEED_UP": round(100.0 * climb, 1),
            "WPNAV_SPEED_DN": round(100.0 * descent, 1),
            "WPNAV_ACCEL": round(100.0 * min(max(accel, 0.5), 5.0), 1),
            "GUID_TIMEOUT": 0.5,
        }
    if autopilot == "px4":
        return {
            "MPC_XY_VEL_MAX": speed,
            "MPC_Z_VEL_MAX_UP": climb,
            "MPC_Z_VEL_MAX_DN": descent,
            "MPC_ACC_HOR": max(accel, 2.0),  # its range starts at 2 m/s^2
        }
    return {}


def param_value_to_wire(value: float, name: str, autopilot: str) -> tuple[float, int]:
    """(param_value, param_type) of a PARAM_SET: PX4's INT32 parameters bytewise, else REAL32
    (ArduPilot takes the float whatever the type says)."""
    if autopilot == "px4" and name in PX4_INT32_PARAMS:
        return struct.unpack("<f", struct.pack("<i", int(round(value))))[0], mavlink.MAV_PARAM_TYPE_INT32
    return float(value), mavlink.MAV_PARAM_TYPE_REAL32


def param_value_from_wire(raw: float, param_type: int, autopilot: str) -> float:
    """A PARAM_VALUE's value: PX4's integers are bytewise in the float field; ArduPilot sends the
    value itself as a float whatever its type."""
    if autopilot == "px4" and param_type in (mavlink.MAV_PARAM_TYPE_INT32, mavlink.MAV_PARAM_TYPE_UINT32):
        return float(struct.unpack("<i", struct.pack("<f", raw))[0])
    return float(raw)


def params_equal(reported: float, wanted: float) -> bool:
    """A parameter reads back as set: equal to float32 precision (0.1 comes back 0.10000000149)."""
    return abs(reported - wanted) <= 1e-6 * max(1.0, abs(wanted))


# GIMBAL_MANAGER_FLAGS for our commands: roll and pitch horizon-stabilized, yaw locked to north
# (earth frame), which is how our gimbal angles are defined (see world/gimbal.py).
GIMBAL_MANAGER_FLAGS_EARTH_LOCKED = (
    mavlink.GIMBAL_MANAGER_FLAGS_ROLL_LOCK
    | mavlink.GIMBAL_MANAGER_FLAGS_PITCH_LOCK
    | mavlink.GIMBAL_MANAGER_FLAGS_YAW_LOCK
)

# HEARTBEAT types that are not the vehicle itself.
NON_VEHICLE_TYPES = {
    mavlink.MAV_TYPE_GCS,
    mavlink.MAV_TYPE_GIMBAL,
    mavlink.MAV_TYPE_CAMERA,
    mavlink.MAV_TYPE_ADSB,
    mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
    mavlink.MAV_TYPE_ANTENNA_TRACKER,
    mavlink.MAV_TYPE_CHARGING_STATION,
    mavlink.MAV_TYPE_FLARM,
    mavlink.MAV_TYPE_SERVO,
}
# An older time_boot_ms is a reordered packet, unless it is this much older: the autopilot rebooted.
REBOOT_JUMP_MS = 10_000
# Commands sent even in dry-run mode (they only configure telemetry).
DRY_RUN_ALLOWED_COMMANDS = {mavlink.MAV_CMD_SET_MESSAGE_INTERVAL}
RESULT_NAMES = {
    mavlink.MAV_RESULT_ACCEPTED: "ACCEPTED",
    mavlink.MAV_RESULT_TEMPORARILY_REJECTED: "TEMPORARILY_REJECTED",
    mavlink.MAV_RESULT_DENIED: "DENIED",
    mavlink.MAV_RESULT_UNSUPPORTED: "UNSUPPORTED",
    mavlink.MAV_RESULT_FAILED: "FAILED",
    mavlink.MAV_RESULT_IN_PROGRESS: "IN_PROGRESS",
}


def result_name(result: int | None) -> str:
    return "no ack" if result is None else RESULT_NAMES.get(result, f"MAV_RESULT {result}")


def autopilot_name(autopilot: int) -> str:
    """'ardupilot' / 'px4' / 'unknown' from HEARTBEAT.autopilot."""
    if autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return "ardupilot"
    if autopilot == mavlink.MAV_AUTOPILOT_PX4:
        return "px4"
    return "unknown"


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """PX4's HEARTBEAT.custom_mode for (main_mode, sub_mode)."""
    return (main_mode & 0xFF) << 16 | (sub_mode & 0xFF) << 24


def px4_modes_from_custom(custom_mode: int) -> tuple[int, int]:
    """(main_mode, sub_mode) of a PX4 custom_mode."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def mode_name(autopilot: str, custom_mode: int) -> str:
    """A readable flight mode ('GUIDED', 'OFFBOARD', 'AUTO.LOITER', ...) from HEARTBEAT.custom_mode."""
    if autopilot == "ardupilot":
        names = {v: k for k, v in ARDUCOPTER_MODES.items()}
        return names.get(custom_mode, f"MODE_{custom_mode}")
    if autopilot == "px4":
        main, sub = px4_modes_from_custom(custom_mode)
        mains = {v: k for k, v in PX4_MAIN_MODES.items()}
        name = mains.get(main, f"MAIN_{main}")
        if main == PX4_MAIN_MODES["AUTO"]:
            subs = {v: k for k, v in PX4_AUTO_SUB_MODES.items()}
            name += "." + subs.get(sub, f"SUB_{sub}")
        return name
    return f"MODE_{custom_mode}"


def set_mode_params(autopilot: str, name: str) -> tuple[float, float, float]:
    """MAV_CMD_DO_SET_MODE's (param1, param2, param3) for mode ``name``.

    param1 is MAV_MODE_FLAG_CUSTOM_MODE_ENABLED; ArduPilot takes its mode number in param2; PX4 its
    main mode in param2 and sub mode in param3 (OFFBOARD: 6, 0; AUTO.LOITER: 4, 3).

    Raises:
        ValueError: an unknown mode or autopilot.
    """
    flag = float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    if autopilot == "ardupilot":
        if name not in ARDUCOPTER_MODES:
            raise ValueError(f"unknown ArduCopter mode {name!r}")
        return flag, float(ARDUCOPTER_MODES[name]), 0.0
    if autopilot == "px4":
        main, _, sub = name.partition(".")
        if main not in PX4_MAIN_MODES or (sub and sub not in PX4_AUTO_SUB_MODES):
            raise ValueError(f"unknown PX4 mode {name!r}")
        return flag, float(PX4_MAIN_MODES[main]), float(PX4_AUTO_SUB_MODES[sub] if sub else 0)
    raise ValueError(f"cannot set a mode on autopilot {autopilot!r}")


def load_signing_key(path: str | Path) -> bytes:
    """A 32-byte MAVLink 2 signing key from a file: raw 32 bytes, 64 hex digits, or a passphrase
    (its SHA-256, MAVProxy's convention)."""
    data = Path(path).read_bytes()
    if len(data) == 32:
        return data
    text = data.decode("utf-8", errors="replace").strip()
    try:
        key = bytes.fromhex(text)
        if len(key) == 32:
            return key
    except ValueError:
        pass
    if not text:
        raise ValueError(f"signing key file {path} is empty")
    return hashlib.sha256(text.encode()).digest()


# EXTENDED_SYS_STATE.landed_state (MAV_LANDED_STATE): the autopilot's own word on being airborne.
LANDED_STATE_NAMES = {
    mavlink.MAV_LANDED_STATE_UNDEFINED: "undefined",
    mavlink.MAV_LANDED_STATE_ON_GROUND: "on ground",
    mavlink.MAV_LANDED_STATE_IN_AIR: "in air",
    mavlink.MAV_LANDED_STATE_TAKEOFF: "taking off",
    mavlink.MAV_LANDED_STATE_LANDING: "landing",
}


def command_name(command: int) -> str:
    """'MAV_CMD_NAV_TAKEOFF' for 22 (the dialect's enum name), else the number."""
    entry = mavlink.enums["MAV_CMD"].get(int(command))
    return entry.name if entry is not None else str(command)


def message_fields(msg, with_type: bool = True) -> dict:
    """A message's fields as a dict (for reports and the dry run), its type first if asked."""
    d = msg.to_dict()
    kind = d.pop("mavpackettype", msg.get_type())
    return {"mavpackettype": kind, **d} if with_type else d
