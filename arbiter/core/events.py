"""The core's interface: the events the shells feed in and the actions the core asks of them.

msgspec structs, tagged by ``type``: a recording (:mod:`arbiter.io.recording`) stores each event
with the actions it caused, and replay compares them byte for byte.
"""

from __future__ import annotations

from typing import Any, Literal, Union

import msgspec


class _Event(msgspec.Struct, kw_only=True, frozen=True, tag_field="type"):
    now: float  # unix time [s] at which the shell received it


class Telemetry(_Event, kw_only=True, frozen=True, tag="telemetry"):
    """One vehicle sample (LOCAL_POSITION_NED, converted to up): its boot time and (h, v)."""

    time_boot_ms: int
    altitude: float
    velocity: float


class VehicleHeartbeat(_Event, kw_only=True, frozen=True, tag="heartbeat", omit_defaults=True):
    """HEARTBEAT of the vehicle. ``mode``: its custom_mode (plant_sim generic: 0 hold, 1 offboard,
    2 failsafe). A PX4 or ArduPilot vehicle's also carries its ``autopilot``, the armed bit and the
    mode's name as pymavlink names it (``OFFBOARD``, ``POSCTL``, ``GUIDED`` ...); the generic
    defaults are not written, so a generic vehicle's event is encoded as before them."""

    mode: int
    autopilot: str = "generic"  # generic | px4 | ardupilot
    armed: bool = False
    mode_name: str = ""


class LandedState(_Event, kw_only=True, frozen=True, tag="landed-state"):
    """EXTENDED_SYS_STATE of a PX4 or ArduPilot vehicle: MAV_LANDED_STATE (1 on ground, 2 in air ...)."""

    state: int


class StatusText(_Event, kw_only=True, frozen=True, tag="statustext"):
    """STATUSTEXT of a PX4 or ArduPilot vehicle (PX4's "Pilot took over using sticks")."""

    text: str


class CommandAck(_Event, kw_only=True, frozen=True, tag="command-ack"):
    """COMMAND_ACK of a PX4 or ArduPilot vehicle: the command and its MAV_RESULT."""

    command: int
    result: int


class ResetAck(_Event, kw_only=True, frozen=True, tag="reset-ack"):
    accepted: bool


class MavlinkRefused(_Event, kw_only=True, frozen=True, tag="mavlink-refused"):
    """A MAVLink input the shell refused (bad CRC, foreign system, non-finite field ...);
    ``count`` of them at once (the strangers' datagrams the kernel set aside, counted at 1 Hz)."""

    reason: str
    count: int = 1


class Sample(_Event, kw_only=True, frozen=True, tag="sample"):
    """A Zenoh data sample, raw: validation is the core's (so replay reproduces refusals)."""

    key: str
    payload: bytes


class Liveliness(_Event, kw_only=True, frozen=True, tag="liveliness"):
    key: str
    alive: bool


class Tick(_Event, kw_only=True, frozen=True, tag="tick"):
    """Time passes; ``stats``: the shell's own figures (loop time ...) for the diagnostics."""

    stats: dict[str, Any] = {}


Event = Union[Telemetry, VehicleHeartbeat, ResetAck, MavlinkRefused, Sample, Liveliness, Tick, LandedState,
              StatusText, CommandAck]


# ---------------------------------------------------------------------------------------------
# Actions


class _Action(msgspec.Struct, kw_only=True, frozen=True, tag_field="type"):
    pass


class Forward(_Action, kw_only=True, frozen=True, tag="forward"):
    """Send u as the setpoint of the vehicle's step ``time_boot_ms`` (step k of ``episode``)."""

    episode: int
    k: int
    time_boot_ms: int
    u: list[float]
    source: Literal["operator", "autonomy", "hold"]
    resend: bool = False


class Publish(_Action, kw_only=True, frozen=True, tag="publish"):
    key: str
    payload: bytes


class ResetVehicle(_Action, kw_only=True, frozen=True, tag="reset"):
    altitude: float
    velocity: float


class Note(_Action, kw_only=True, frozen=True, tag="note"):
    """A line for the log: something an operator of the service wants to know."""

    text: str


class ModeRequest(_Action, kw_only=True, frozen=True, tag="mode-request"):
    """MAV_CMD_DO_SET_MODE to the mode ``name`` (OFFBOARD, GUIDED), in ``autopilot``'s encoding."""

    autopilot: str
    name: str


class ArmRequest(_Action, kw_only=True, frozen=True, tag="arm-request"):
    """COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM (400), param1 = 1."""


class TakeoffRequest(_Action, kw_only=True, frozen=True, tag="takeoff-request"):
    """MAV_CMD_NAV_TAKEOFF (22) to ``altitude`` m (ArduPilot, in GUIDED)."""

    altitude: float


Action = Union[Forward, Publish, ResetVehicle, Note, ModeRequest, ArmRequest, TakeoffRequest]

