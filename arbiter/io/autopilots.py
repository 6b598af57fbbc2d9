"""The autopilots' encodings, shared by the arbiter and the plant (issue 25 §1): pure, no socket, no clock.

What a companion computer reads from and writes to a PX4 or ArduPilot Copter vehicle: the HEARTBEAT
``autopilot`` and ``type`` ids, the armed bit of ``base_mode``, each autopilot's ``custom_mode``
encoding (name <-> number, both ways), and the parameters of MAV_CMD_DO_SET_MODE and of the SET_MODE
message that request a mode. The names are pymavlink's own (``mavutil.mode_string_v10``,
``interpret_px4_mode``, ``mode_mapping_acm``), so that a tlog read by pymavlink or MAVProxy says the
same thing as the arbiter's log (tests/unit/test_autopilot_modes.py holds the agreement). The records
at the end are the fields of the messages both emulated autopilots send (plant_sim/px4.py,
plant_sim/ardupilot.py); the shell packs them.

Sources: PX4-Autopilot src/modules/commander/px4_custom_mode.h (main mode bits 16-23, sub mode bits
24-31) and Commander.cpp (DO_SET_MODE casts param1..3 to uint8: main and sub mode travel as small
integers); ArduPilot ArduCopter/mode.h (Mode::Number) and libraries/GCS_MAVLink/GCS_Common.cpp
(DO_SET_MODE param2 / SET_MODE custom_mode is the mode number).
"""

from __future__ import annotations

from typing import NamedTuple

from .mavlink import mavlink as _mav  # the dialect's constants, from the one dialect loaded (a second, common,
# was a second copy of every message class: 4 MiB and 28 ms of import)

__all__ = [
    "PX4", "ARDUPILOT", "GENERIC", "AUTOPILOT_IDS", "MAV_TYPE_QUADROTOR", "ARMED_FLAG", "CUSTOM_MODE_FLAG",
    "PX4_MODES", "ARDUPILOT_MODES", "PX4_ALIASES", "px4_custom_mode", "px4_main_sub", "custom_mode",
    "mode_name", "autopilot_of", "is_armed", "set_mode_command", "set_mode_message", "Heartbeat",
    "CommandAck", "StatusText", "ExtendedSysState", "SysStatus", "RcChannels",
]

PX4, ARDUPILOT, GENERIC = "px4", "ardupilot", "generic"
#: HEARTBEAT.autopilot of each profile: MAV_AUTOPILOT_PX4 = 12, MAV_AUTOPILOT_ARDUPILOTMEGA = 3
AUTOPILOT_IDS = {PX4: _mav.MAV_AUTOPILOT_PX4, ARDUPILOT: _mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
                 GENERIC: _mav.MAV_AUTOPILOT_GENERIC}
MAV_TYPE_QUADROTOR = _mav.MAV_TYPE_QUADROTOR  # 2: pymavlink names Copter modes only for a copter type
ARMED_FLAG = _mav.MAV_MODE_FLAG_SAFETY_ARMED  # 128
CUSTOM_MODE_FLAG = _mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED  # 1

# PX4 main modes (px4_custom_mode.h, PX4_CUSTOM_MAIN_MODE) and the AUTO sub modes used here
PX4_MAIN_MANUAL, PX4_MAIN_ALTCTL, PX4_MAIN_POSCTL, PX4_MAIN_AUTO = 1, 2, 3, 4
PX4_MAIN_ACRO, PX4_MAIN_OFFBOARD, PX4_MAIN_STABILIZED = 5, 6, 7
PX4_SUB_TAKEOFF, PX4_SUB_LOITER, PX4_SUB_MISSION, PX4_SUB_RTL, PX4_SUB_LAND = 2, 3, 4, 5, 6


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """HEARTBEAT.custom_mode of a PX4 (main, sub) mode: main in bits 16-23, sub in bits 24-31."""
    return ((main & 0xFF) << 16) | ((sub & 0xFF) << 24)


def px4_main_sub(custom: int) -> tuple[int, int]:
    """(main, sub) of a PX4 custom_mode."""
    return (custom >> 16) & 0xFF, (custom >> 24) & 0xFF


#: PX4 modes by pymavlink's names; "LOITER" is AUTO.LOITER, which MAVSDK and QGroundControl call Hold
PX4_MODES = {
    "MANUAL": px4_custom_mode(PX4_MAIN_MANUAL),
    "ALTCTL": px4_custom_mode(PX4_MAIN_ALTCTL),
    "POSCTL": px4_custom_mode(PX4_MAIN_POSCTL),
    "TAKEOFF": px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_TAKEOFF),
    "LOITER": px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_LOITER),
    "MISSION": px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_MISSION),
    "RTL": px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_RTL),
    "LAND": px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_LAND),
    "ACRO": px4_custom_mode(PX4_MAIN_ACRO),
    "OFFBOARD": px4_custom_mode(PX4_MAIN_OFFBOARD),
    "STABILIZED": px4_custom_mode(PX4_MAIN_STABILIZED),
}
PX4_ALIASES = {"HOLD": "LOITER"}  # MAVSDK's FlightMode.HOLD
#: ArduPilot Copter mode numbers (ArduCopter/mode.h, Mode::Number), by pymavlink's names
ARDUPILOT_MODES = {
    "STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "CIRCLE": 7,
    "LAND": 9, "POSHOLD": 16, "BRAKE": 17, "GUIDED_NOGPS": 20, "SMART_RTL": 21,
}
_TABLES = {PX4: PX4_MODES, ARDUPILOT: ARDUPILOT_MODES}
_NAMES = {ap: {v: k for k, v in table.items()} for ap, table in _TABLES.items()}


def _table(autopilot: str) -> dict:
    try:
        return _TABLES[autopilot]
    except KeyError:
        raise ValueError(f"autopilot must be {PX4} or {ARDUPILOT}, got {autopilot!r}") from None


def custom_mode(autopilot: str, name: str) -> int:
    """HEARTBEAT.custom_mode of a mode name (case-insensitive; PX4 also takes HOLD for LOITER)."""
    table = _table(autopilot)
    key = name.upper()
    if autopilot == PX4:
        key = PX4_ALIASES.get(key, key)
    if key not in table:
        raise ValueError(f"unknown {autopilot} mode {name!r} (known: {', '.join(table)})")
    return table[key]


def mode_name(autopilot: str, custom: int) -> str | None:
    """The name of a custom_mode, or None for a mode not in the table. PX4's decoding looks only at
    the main mode, and at the sub mode of AUTO (as PX4's Commander and pymavlink do)."""
    _table(autopilot)
    if autopilot == PX4:
        main, sub = px4_main_sub(custom)
        custom = px4_custom_mode(main, sub if main == PX4_MAIN_AUTO else 0)
    return _NAMES[autopilot].get(custom)


def autopilot_of(heartbeat_autopilot: int) -> str:
    """The profile of a HEARTBEAT.autopilot id: px4, ardupilot or generic (anything else)."""
    for name in (PX4, ARDUPILOT):
        if heartbeat_autopilot == AUTOPILOT_IDS[name]:
            return name
    return GENERIC


def is_armed(base_mode: int) -> bool:
    return bool(base_mode & ARMED_FLAG)


def set_mode_command(autopilot: str, name: str) -> tuple[float, ...]:
    """param1..param7 of COMMAND_LONG MAV_CMD_DO_SET_MODE (176) requesting ``name``.

    PX4 casts param1..3 to uint8 (Commander.cpp): param2 is the main mode, param3 the sub mode, never
    the packed word (that truncates to 0, matches no mode and is still ACKed ACCEPTED). ArduPilot
    takes the Copter mode number in param2."""
    mode = custom_mode(autopilot, name)
    if autopilot == PX4:
        main, sub = px4_main_sub(mode)
        return (float(CUSTOM_MODE_FLAG), float(main), float(sub), 0.0, 0.0, 0.0, 0.0)
    return (float(CUSTOM_MODE_FLAG), float(mode), 0.0, 0.0, 0.0, 0.0, 0.0)


def set_mode_message(autopilot: str, name: str) -> tuple[int, int]:
    """(base_mode, custom_mode) of the SET_MODE message (11): both autopilots take the HEARTBEAT
    encoding here (PX4's mavlink_receiver unpacks main and sub mode from it)."""
    return CUSTOM_MODE_FLAG, custom_mode(autopilot, name)


# ---------------------------------------------------------------------- records the autopilots send


class Heartbeat(NamedTuple):
    autopilot: int
    type: int
    base_mode: int
    custom_mode: int
    system_status: int


class CommandAck(NamedTuple):
    command: int
    result: int
    target_system: int
    target_component: int


class StatusText(NamedTuple):
    severity: int
    text: str


class ExtendedSysState(NamedTuple):
    landed_state: int  # MAV_LANDED_STATE: 1 on ground, 2 in air, 3 takeoff, 4 landing


class SysStatus(NamedTuple):
    sensors_present: int
    sensors_enabled: int
    sensors_health: int


class RcChannels(NamedTuple):
    """RC_CHANNELS (65): the PWM of channels 1..8 (1 roll, 2 pitch, 3 throttle, 4 yaw, 5 the mode switch)."""
    chancount: int
    pwm: tuple[int, ...]
