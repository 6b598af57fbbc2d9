"""The arbiter's MAVLink shell (pymavlink, MAVLink 2 over UDP): frames in -> core events, core
actions -> frames out. It validates the wire (frame, sender, field values) and the core validates
the meaning; every refusal becomes a :class:`MavlinkRefused` event, so it is counted in the
diagnostics and recorded. The datagrams are judged and read by :class:`~.mavlink_reader.FrameReader`,
the vehicle's reader too; this keeps the socket and makes the events.

Identity: the companion computer, the vehicle's system id, component 191
(MAV_COMP_ID_ONBOARD_COMPUTER; ``--component-id``, a standby's default 192, so that the vehicle's
tlog tells the two arbiters' frames apart), HEARTBEAT at 1 Hz as MAV_TYPE_ONBOARD_CONTROLLER. It reads
LOCAL_POSITION_NED (the last of each telemetry triple, see docs/wire.md), HEARTBEAT and COMMAND_ACK
of the vehicle (component 1), and sends SET_POSITION_TARGET_LOCAL_NED (acceleration only,
type_mask 3135, afz = -u: NED z is down) and the simulator's reset (COMMAND_LONG 31010). A PX4 or
ArduPilot vehicle (issue 25, told by HEARTBEAT's autopilot): its HEARTBEAT's armed bit and mode name,
EXTENDED_SYS_STATE's landed state, STATUSTEXT and COMMAND_ACK become events too, and the core's
ModeRequest, ArmRequest and TakeoffRequest go out as DO_SET_MODE (the autopilot's encoding, see
:mod:`.autopilots`), ARM_DISARM and NAV_TAKEOFF. A generic vehicle's events are today's.

Its vehicle (issue 14): one address, :class:`~.mavlink.Peer` -- the source of the first valid
frame, moved only after the telemetry timeout's silence. Everything is sent there and only there;
a datagram from any other address is one ``foreign-source`` refusal, not parsed. The socket is
read here (``recvfrom``; ``recv`` while it is connected to the vehicle) and written with ``sendto``: pymavlink's ``udpin`` client list, which
kept every source ever heard and sent every frame to all of them, is not used. Once the vehicle
is known the kernel sets strangers aside (:class:`~.mavlink.StrangerFilter`): the socket is
connected to the vehicle, the others' datagrams land on a second socket, counted at 1 Hz
(:meth:`MavlinkLink.strangers`) as one refusal carrying their number.
"""

from __future__ import annotations

import math
import time

from ..core.events import ArmRequest, Forward, MavlinkRefused, ModeRequest, ResetVehicle, TakeoffRequest
from .autopilots import set_mode_command
from .cli import ConfigError
from .mavlink import (HEARTBEAT, MAV_CMD_SIM_RESET, SET_POSITION_TARGET_LOCAL_NED, TYPE_MASK_ACCELERATION,
                      guard_stream_timestamps, mavlink, mavutil, parse_udp_url, peer_for, probe_bind, StrangerFilter,
                      udp_sender)
from .mavlink_reader import FOREIGN, FOREIGN_SOURCE, MOVED, SOCKET_ERROR, VALID, FrameReader
from .tlog import TlogWriter
from .vehicle_events import VEHICLE_COMPONENT, VehicleEvents

COMPONENT_ID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
#: a standby arbiter's default (issue 27): the vehicle's tlog tells the two arbiters' setpoints apart
STANDBY_COMPONENT_ID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER2  # 192
_DRAIN_LIMIT = 256  # datagrams per call, so the loop is never starved by a flood


class MavlinkLink:
    """One vehicle's MAVLink link. ``receive()`` drains the socket into events; ``execute()``
    carries out Forward and ResetVehicle actions; ``heartbeat()`` is due at 1 Hz."""

    def __init__(self, url: str, system_id: int = 1, signing_key: bytes | None = None,
                 tlog_path: str | None = None, clock=time.time, log=None, silence: float = 1.5,
                 component_id: int = COMPONENT_ID):
        server, host, port = parse_udp_url(url)
        if not 1 <= system_id <= 255:
            raise ConfigError(f"--system-id: must be 1..255, got {system_id}")
        if not 1 <= component_id <= 255:
            raise ConfigError(f"--component-id: must be 1..255, got {component_id}")
        self.component_id = component_id
        self.url, self.system_id, self.clock, self.log = url, system_id, clock, log
        self.signing_key = signing_key
        if server:
            probe_bind(host, port, url)
        self.tlog = TlogWriter(tlog_path) if tlog_path else None
        try:
            conn = mavutil.mavlink_connection(url, source_system=system_id, source_component=component_id)
        except (OSError, ValueError) as e:
            raise ConfigError(f"--mavlink {url!r}: {getattr(e, 'strerror', None) or e}") from None
        # The vehicle: the only address sent to and listened to (mavlink.Peer, issue 14), silent
        # for ``silence`` s (the telemetry timeout) before another may take its place. The socket
        # is read here and written to the peer only, never through pymavlink's udpin client list.
        self.peer = peer_for(url, silence)
        self.sock = conn.port
        inner_write = udp_sender(self.sock, self.peer)

        def write(buf):  # one frame per call: record it
            if self.tlog is not None:
                self.tlog.write(buf)
            return inner_write(buf)

        conn.write = write
        if signing_key is not None:
            # Decode everything, refuse unsigned or badly signed frames ourselves (counted by reason).
            conn.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=lambda mav, i: True)
            guard_stream_timestamps(conn.mav)
        self.conn = conn
        self.frames_out = 0
        self.frames_foreign = 0  # datagrams refused unread: not from the vehicle's address
        # A listening link has the kernel set strangers aside once it has a vehicle (issue 14):
        # its socket connect()-ed to the vehicle, the others' datagrams on a second socket.
        self.filter = StrangerFilter(self.sock) if server else None
        # The vehicle's frames judged (address, source, signature) and read: mavlink_reader.
        self.vehicle = VehicleEvents(log)  # its frames' events: its autopilot, from its last HEARTBEAT
        self.reader = FrameReader(conn.mav, self.peer, self.vehicle.handlers(), signed=signing_key is not None,
                                  refuse=self._refuse, source=(system_id, VEHICLE_COMPONENT), tlog=self.tlog)

    @property
    def frames_in(self) -> int:
        """Frames of the vehicle's read (decoded, or read straight from the datagram)."""
        return self.reader.frames

    @property
    def frames_passed(self) -> int:
        """Frames not decoded: messages the arbiter does not use (recorded as received)."""
        return self.reader.passed

    def fileno(self) -> int:
        return self.sock.fileno()

    def close(self) -> None:
        if self.filter is not None and self.filter.others is not None:
            self.filter.others.close()
        try:
            self.conn.close()
        except OSError:
            pass
        if self.tlog is not None:
            self.tlog.close()

    # ------------------------------------------------------------------ in

    def receive(self, limit: int = _DRAIN_LIMIT) -> list:
        """Events of the datagrams waiting on the socket, at most ``limit`` of them (non-blocking)."""
        events = []
        sock, peer, f, read = self.sock, self.peer, self.filter, self.reader.read
        foreign = 0  # strangers' datagrams do not count against ``limit``: drained in one call, not
        while limit > 0:  # one loop wake-up each (a flood's cost), at most _DRAIN_LIMIT of them
            try:
                if f is not None and f.others is not None:  # connected: the peer's datagrams only
                    data, addr = sock.recv(65536), peer.address  # (StrangerFilter.attach); no address read
                else:
                    data, addr = sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:  # an ICMP error of an earlier send: not a datagram
                continue
            except OSError:
                events.append(MavlinkRefused(now=self.clock(), reason=SOCKET_ERROR))
                break
            now = self.clock()
            verdict = read(data, addr, now, events)  # _judge inlined: the path of every sample
            if verdict == MOVED or verdict == VALID and f is not None and not f.attached:
                self._heard(verdict, addr, now, events)
            if verdict != FOREIGN:
                limit -= 1
            else:  # a stranger: not parsed, nothing kept but the count
                foreign += 1
                if foreign >= _DRAIN_LIMIT:
                    break
        if foreign:  # one refusal of their number, as the kernel filter's drain gives
            self.frames_foreign += foreign
            events.append(MavlinkRefused(now=self.clock(), reason=FOREIGN_SOURCE, count=foreign))
        return events

    def strangers(self) -> list:
        """Due at 1 Hz (the loop's heartbeat): the strangers' datagrams the kernel set aside since
        the last call (:class:`~.mavlink.StrangerFilter`) as one ``foreign-source`` refusal of
        their count; once the vehicle has been silent for the telemetry timeout, the filter is
        lifted, so that a vehicle restarted on a new port is heard again."""
        f = self.filter
        if f is None or not f.attached:
            return []
        events = []
        now = self.clock()
        self._set_aside(*f.take(), now, events)
        if self.peer.candidate(now) and f.attached:  # silent (and no new vehicle among the set-aside)
            self._set_aside(*f.release(), now, events)
        return events

    def _set_aside(self, queued: list, dropped: int, now: float, events: list) -> None:
        """The datagrams of the strangers' socket, read (``queued``) or dropped by the kernel: each
        judged as if read here (the peer's own may land there while the filter attaches), the
        strangers' as one refusal of their count."""
        n = dropped
        for data, addr in queued:
            if not self._judge(data, addr, now, events):
                n += 1
        if n:
            self.frames_foreign += n
            events.append(MavlinkRefused(now=now, reason=FOREIGN_SOURCE, count=n))

    def _judge(self, data: bytes, addr: tuple, now: float, events: list) -> bool:
        """The events of a datagram from ``addr`` onto ``events`` (the reader's); False, and
        nothing parsed, if it is a stranger's."""
        verdict = self.reader.read(data, addr, now, events)
        if verdict == MOVED or verdict == VALID and self.filter is not None and not self.filter.attached:
            self._heard(verdict, addr, now, events)
        return verdict != FOREIGN

    def _heard(self, verdict: int, addr: tuple, now: float, events: list) -> None:
        """A valid datagram from a new address (the vehicle now), or from the vehicle after its
        silence lifted the strangers' filter: (re)attach the filter to it."""
        if verdict == MOVED and self.log is not None:
            old = self.reader.previous
            self.log(f"MAVLink {self.url}: vehicle at {addr[0]}:{addr[1]}"
                     + ("" if old is None else f" (was {old[0]}:{old[1]}, silent)"))
        if self.filter is not None:
            self._set_aside(self.filter.attach(addr), 0, now, events)

    @staticmethod
    def _refuse(reason: str, now: float, events: list) -> None:
        events.append(MavlinkRefused(now=now, reason=reason))

    # ------------------------------------------------------------------ out

    def execute(self, action) -> None:
        mav = self.conn.mav
        if isinstance(action, Forward):  # directly into its frame (mavlink.FrameCodec)
            SET_POSITION_TARGET_LOCAL_NED.send(
                mav, action.time_boot_ms & 0xFFFFFFFF, self.system_id, VEHICLE_COMPONENT, mavlink.MAV_FRAME_LOCAL_NED,
                TYPE_MASK_ACCELERATION, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -action.u[0], 0.0, 0.0)
        elif isinstance(action, ResetVehicle):
            mav.command_long_send(self.system_id, VEHICLE_COMPONENT, MAV_CMD_SIM_RESET, 0,
                                  action.altitude, action.velocity, math.nan, math.nan, 0, 0, 0)
        elif isinstance(action, ModeRequest):  # in the autopilot's own encoding (autopilots.py)
            mav.command_long_send(self.system_id, VEHICLE_COMPONENT, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                  *set_mode_command(action.autopilot, action.name))
        elif isinstance(action, ArmRequest):
            mav.command_long_send(self.system_id, VEHICLE_COMPONENT, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                  1, 0, 0, 0, 0, 0, 0)
        elif isinstance(action, TakeoffRequest):
            mav.command_long_send(self.system_id, VEHICLE_COMPONENT, mavlink.MAV_CMD_NAV_TAKEOFF, 0,
                                  0, 0, 0, math.nan, math.nan, math.nan, action.altitude)
        else:
            raise TypeError(f"not a MAVLink action: {type(action).__name__}")
        self.frames_out += 1

    def heartbeat(self) -> None:
        HEARTBEAT.send(self.conn.mav, mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                       0, 0, mavlink.MAV_STATE_ACTIVE, 3)  # 3: MAVLink's version, pymavlink's default
        self.frames_out += 1
