"""The vehicle's frames as the core's events (the handlers of :class:`~.mavlink_reader.FrameReader`, each
frame already judged: its address, source and signature): LOCAL_POSITION_NED is a :class:`Telemetry`
(read straight from its frame on the fast path, or decoded by pymavlink), or a refusal of its values;
HEARTBEAT a :class:`VehicleHeartbeat` (on a PX4 or ArduPilot vehicle with its autopilot, armed bit and
mode name, issue 25); COMMAND_ACK the simulator reset's :class:`ResetAck`, or a PX4/ArduPilot
:class:`CommandAck`; STATUSTEXT and EXTENDED_SYS_STATE on a PX4 or ArduPilot vehicle. The generic
vehicle's events are those it had before issue 25. Pure: no socket (:mod:`.mavlink_link` has it).
"""

from __future__ import annotations

import math

from ..core.events import CommandAck, LandedState, MavlinkRefused, ResetAck, StatusText, Telemetry, VehicleHeartbeat
from .autopilots import GENERIC, autopilot_of, is_armed, mode_name
from .mavlink import LOCAL_POSITION_NED, MAV_CMD_SIM_RESET, MAX_ABS_ALTITUDE, MAX_ABS_VELOCITY, mavlink
from .mavlink_reader import Handler

VEHICLE_COMPONENT = 1
#: the messages the arbiter acts on (:meth:`VehicleEvents.handlers`); the others are recorded as
#: received and not decoded
LPN = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
#: where a sample's fields are in LOCAL_POSITION_NED's values as read from its frame
_MS, _Z, _VZ = (LOCAL_POSITION_NED.wire_index(f) for f in ("time_boot_ms", "z", "vz"))


class VehicleEvents:
    """The events of one vehicle's frames; ``autopilot`` is the vehicle's, from its last HEARTBEAT."""

    def __init__(self, log=None):
        self.log = log
        self.autopilot = GENERIC

    def handlers(self) -> dict:
        """The reader's table: message id -> :class:`~.mavlink_reader.Handler`."""
        m = mavlink
        return {LPN: Handler(self._position_message, LOCAL_POSITION_NED, self._position),
                m.MAVLINK_MSG_ID_HEARTBEAT: Handler(self._heartbeat),
                m.MAVLINK_MSG_ID_COMMAND_ACK: Handler(self._ack),
                m.MAVLINK_MSG_ID_STATUSTEXT: Handler(self._statustext),
                m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: Handler(self._landed)}

    @staticmethod
    def _position(system: int, component: int, values: tuple, now: float, events: list) -> bool:
        """The Telemetry event of one LOCAL_POSITION_NED, its values read from its frame (or
        decoded by pymavlink: :meth:`_position_message`), or its refusal."""
        z, vz = float(values[_Z]), float(values[_VZ])
        if not (math.isfinite(z) and math.isfinite(vz)):
            events.append(MavlinkRefused(now=now, reason="non-finite"))
            return False
        if abs(z) > MAX_ABS_ALTITUDE or abs(vz) > MAX_ABS_VELOCITY:
            events.append(MavlinkRefused(now=now, reason="absurd"))
            return False
        events.append(Telemetry(now=now, time_boot_ms=int(values[_MS]), altitude=-z, velocity=-vz))
        return True

    def _position_message(self, m, now: float, events: list) -> bool:
        return self._position(m.get_srcSystem(), m.get_srcComponent(), LOCAL_POSITION_NED.values_of(m), now, events)

    def _heartbeat(self, m, now: float, events: list) -> bool:
        """A generic vehicle's HEARTBEAT is its custom_mode only (as before issue 25); a PX4 or
        ArduPilot vehicle's carries its autopilot, the armed bit and the mode's pymavlink name."""
        custom = int(m.custom_mode)
        self.autopilot = kind = autopilot_of(m.autopilot)
        if kind == GENERIC:
            events.append(VehicleHeartbeat(now=now, mode=custom))
        else:
            name = mode_name(kind, custom)
            events.append(VehicleHeartbeat(now=now, mode=custom, autopilot=kind, armed=is_armed(m.base_mode),
                                           mode_name=f"custom {custom}" if name is None else name))
        return True

    def _ack(self, m, now: float, events: list) -> bool:
        if m.command == MAV_CMD_SIM_RESET:
            events.append(ResetAck(now=now, accepted=m.result == mavlink.MAV_RESULT_ACCEPTED))
            return True
        if self.autopilot == GENERIC:
            return False
        events.append(CommandAck(now=now, command=int(m.command), result=int(m.result)))
        return True

    def _statustext(self, m, now: float, events: list) -> bool:
        if self.log is not None and m.severity <= mavlink.MAV_SEVERITY_WARNING:
            self.log(f"vehicle: {m.text}")
        if self.autopilot == GENERIC:
            return False
        events.append(StatusText(now=now, text=str(m.text)))
        return True

    def _landed(self, m, now: float, events: list) -> bool:
        if self.autopilot == GENERIC:
            return False
        events.append(LandedState(now=now, state=int(m.landed_state)))
        return True
