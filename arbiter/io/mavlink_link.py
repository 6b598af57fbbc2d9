"""The arbiter's MAVLink shell (pymavlink, MAVLink 2 over UDP): frames in -> core events, core
actions -> frames out. It validates the wire (frame, sender, field values) and the core validates
the meaning; every refusal becomes a :class:`MavlinkRefused` event, so it is counted in the
diagnostics and recorded.

Identity: the companion computer, the vehicle's system id, component 191
(MAV_COMP_ID_ONBOARD_COMPUTER), HEARTBEAT at 1 Hz as MAV_TYPE_ONBOARD_CONTROLLER. It reads
LOCAL_POSITION_NED (the last of each telemetry triple, see docs/wire.md), HEARTBEAT and COMMAND_ACK
of the vehicle (component 1), and sends SET_POSITION_TARGET_LOCAL_NED (acceleration only,
type_mask 3135, afz = -u: NED z is down) and the simulator's reset (COMMAND_LONG 31010).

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

from ..core.events import Forward, MavlinkRefused, ResetAck, ResetVehicle, Telemetry, VehicleHeartbeat
from .mavlink import (LOCAL_POSITION_NED, MAV_CMD_SIM_RESET, MAX_ABS_ALTITUDE, MAX_ABS_VELOCITY, PARSE_ERRORS,
                      SET_POSITION_TARGET_LOCAL_NED, TYPE_MASK_ACCELERATION, ConfigError, guard_stream_timestamps,
                      frame_spans, mavlink, mavutil, parse_datagram, parse_udp_url, peer_for, probe_bind,
                      StrangerFilter, udp_sender)
from .tlog import TlogWriter

COMPONENT_ID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
VEHICLE_COMPONENT = 1
_DRAIN_LIMIT = 256  # datagrams per call, so the loop is never starved by a flood
#: the messages the arbiter acts on (LOCAL_POSITION_NED, HEARTBEAT, COMMAND_ACK, STATUSTEXT); the
#: others are recorded as received and not decoded
LPN = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
DECODED = frozenset((LPN, mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_COMMAND_ACK,
                     mavlink.MAVLINK_MSG_ID_STATUSTEXT))
#: where a sample's fields are in LOCAL_POSITION_NED's values as read from its frame
_MS, _Z, _VZ = (LOCAL_POSITION_NED.wire_index(f) for f in ("time_boot_ms", "z", "vz"))


class MavlinkLink:
    """One vehicle's MAVLink link. ``receive()`` drains the socket into events; ``execute()``
    carries out Forward and ResetVehicle actions; ``heartbeat()`` is due at 1 Hz."""

    def __init__(self, url: str, system_id: int = 1, signing_key: bytes | None = None,
                 tlog_path: str | None = None, clock=time.time, log=None, silence: float = 1.5):
        server, host, port = parse_udp_url(url)
        if not 1 <= system_id <= 255:
            raise ConfigError(f"--system-id: must be 1..255, got {system_id}")
        self.url, self.system_id, self.clock, self.log = url, system_id, clock, log
        self.signing_key = signing_key
        if server:
            probe_bind(host, port, url)
        self.tlog = TlogWriter(tlog_path) if tlog_path else None
        try:
            conn = mavutil.mavlink_connection(url, source_system=system_id, source_component=COMPONENT_ID)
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
        self.frames_in = 0
        self.frames_out = 0
        self.frames_passed = 0  # not decoded: messages the arbiter does not use
        self.frames_foreign = 0  # datagrams refused unread: not from the vehicle's address
        # A listening link has the kernel set strangers aside once it has a vehicle (issue 14):
        # its socket connect()-ed to the vehicle, the others' datagrams on a second socket.
        self.filter = StrangerFilter(self.sock) if server else None
        self._valid = False  # the datagram being read held a valid frame of the vehicle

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
        sock, peer, f = self.sock, self.peer, self.filter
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
                events.append(MavlinkRefused(now=self.clock(), reason="socket-error"))
                break
            now = self.clock()
            if self._judge(data, addr, now, events):
                limit -= 1
            else:  # a stranger: not parsed, nothing kept but the count
                foreign += 1
                if foreign >= _DRAIN_LIMIT:
                    break
        if foreign:  # one refusal of their number, as the kernel filter's drain gives
            self.frames_foreign += foreign
            events.append(MavlinkRefused(now=self.clock(), reason="foreign-source", count=foreign))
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
            events.append(MavlinkRefused(now=now, reason="foreign-source", count=n))

    def _judge(self, data: bytes, addr: tuple, now: float, events: list) -> bool:
        """The events of a datagram from ``addr`` onto ``events``; False, and nothing parsed, if
        it is a stranger's."""
        peer = self.peer
        known = addr == peer.address
        if not known and not peer.candidate(now):  # a vehicle talks, or spoke within the silence
            return False
        self._valid = False
        self._datagram(data, now, events)
        if not self._valid:
            return True
        if known:
            peer.heard = now
            attach = self.filter is not None and not self.filter.attached  # heard again after a silence
        else:  # no vehicle yet, or it has been silent: this valid sender is the vehicle now
            old = peer.heard_from(addr, now)
            if self.log is not None:
                self.log(f"MAVLink {self.url}: vehicle at {addr[0]}:{addr[1]}"
                         + ("" if old is None else f" (was {old[0]}:{old[1]}, silent)"))
            attach = self.filter is not None
        if attach:
            self._set_aside(self.filter.attach(addr), 0, now, events)
        return True

    def _datagram(self, data: bytes, now: float, events: list) -> None:
        """The events of one datagram's frames onto ``events``; ``self._valid`` set if one of
        them was a valid frame of the vehicle (a Telemetry, VehicleHeartbeat or ResetAck)."""
        spans = frame_spans(data)
        if spans is None:  # not whole frames: pymavlink sorts the bytes out
            events += self._decode(data, now)
            spans = ()
        tlog, unsigned = self.tlog, self.signing_key is None
        for msgid, start, end in spans:  # in order: a reset's ACK comes before the next sample
            if msgid not in DECODED:  # ALTITUDE and GLOBAL_POSITION_INT repeat the sample, echoes ...:
                self.frames_passed += 1  # into the .tlog as received, not decoded
                if tlog is not None:
                    tlog.write(data[start:end], now, flush=False)
            elif msgid == LPN and unsigned and (lpn := LOCAL_POSITION_NED.read_at(data, start, end)):
                self.frames_in += 1
                if tlog is not None:
                    tlog.write(data[start:end], now, flush=False)
                system, component, values = lpn
                ev = self._telemetry(now, system, component, values[_MS], values[_Z], values[_VZ])
                if ev is not None:
                    events.append(ev)
            else:
                events += self._decode(data[start:end], now)
        if tlog is not None:
            tlog.flush()  # the datagram's frames in one write

    def _decode(self, data: bytes, now: float) -> list:
        """Events of the frames in ``data``, decoded by pymavlink."""
        events = []
        messages, errors, truncated = parse_datagram(self.conn.mav, data)
        events += [MavlinkRefused(now=now, reason="parse-error")] * errors
        events += [MavlinkRefused(now=now, reason="truncated")] * truncated
        for m in messages:
            try:
                ev = self._event(m, now)
            except PARSE_ERRORS + (AttributeError,):
                ev = MavlinkRefused(now=now, reason="parse-error")
            if ev is not None:
                events.append(ev)
        return events

    def _event(self, m, now: float):
        mtype = m.get_type()
        if mtype == "BAD_DATA":
            return MavlinkRefused(now=now, reason="bad-frame")
        self.frames_in += 1
        if self.tlog is not None:
            self.tlog.write(m.get_msgbuf(), now, flush=False)
        if mtype == "LOCAL_POSITION_NED" and not (self.signing_key is not None and not m.get_signed()):
            return self._telemetry(now, m.get_srcSystem(), m.get_srcComponent(), m.time_boot_ms, m.z, m.vz)
        if m.get_srcSystem() != self.system_id:
            return MavlinkRefused(now=now, reason="foreign-system")
        if m.get_srcComponent() != VEHICLE_COMPONENT:
            return None  # another component of our system (a camera, a GCS relay ...): not ours to judge
        if self.signing_key is not None and not m.get_signed():
            signed = m.get_header().incompat_flags & mavlink.MAVLINK_IFLAG_SIGNED
            return MavlinkRefused(now=now, reason="bad-signature" if signed else "unsigned")
        if mtype == "HEARTBEAT":
            self._valid = True
            return VehicleHeartbeat(now=now, mode=int(m.custom_mode))
        if mtype == "COMMAND_ACK" and m.command == MAV_CMD_SIM_RESET:
            self._valid = True
            return ResetAck(now=now, accepted=m.result == mavlink.MAV_RESULT_ACCEPTED)
        if mtype == "STATUSTEXT" and self.log is not None and m.severity <= mavlink.MAV_SEVERITY_WARNING:
            self.log(f"vehicle: {m.text}")
        return None  # ALTITUDE and GLOBAL_POSITION_INT repeat the sample; echoes are in the tlog

    def _telemetry(self, now: float, system: int, component: int, time_boot_ms, z, vz):
        """The Telemetry event of one LOCAL_POSITION_NED (decoded by pymavlink or by
        ``LOCAL_POSITION_NED.read``), or the refusal; None for another component's."""
        if system != self.system_id:
            return MavlinkRefused(now=now, reason="foreign-system")
        if component != VEHICLE_COMPONENT:
            return None
        z, vz = float(z), float(vz)
        if not (math.isfinite(z) and math.isfinite(vz)):
            return MavlinkRefused(now=now, reason="non-finite")
        if abs(z) > MAX_ABS_ALTITUDE or abs(vz) > MAX_ABS_VELOCITY:
            return MavlinkRefused(now=now, reason="absurd")
        self._valid = True
        return Telemetry(now=now, time_boot_ms=int(time_boot_ms), altitude=-z, velocity=-vz)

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
        else:
            raise TypeError(f"not a MAVLink action: {type(action).__name__}")
        self.frames_out += 1

    def heartbeat(self) -> None:
        self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                     0, 0, mavlink.MAV_STATE_ACTIVE)
        self.frames_out += 1
