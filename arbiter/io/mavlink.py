"""MAVLink plumbing shared by the vehicle (plant_sim) and the arbiter: UDP URLs, a port probe,
robust datagram parsing, frame splitting, direct frame packing and reading for the messages of
every control step (:class:`FrameCodec`) and a fix for pymavlink's signing timestamps.
pymavlink 2.4.x, MAVLink 2."""

from __future__ import annotations

import collections
import errno
import math
import operator
import os
import socket
import struct

os.environ["MAVLINK20"] = "1"  # MAVLink 2 from the first frame (signing needs it)
from pymavlink import mavutil  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # imported earlier by someone else, as v1
    mavutil.set_dialect(mavutil.current_dialect)
mavlink = mavutil.mavlink

from .cli import ConfigError  # noqa: E402  (a bad URL is a configuration error; not re-exported)

PARSE_ERRORS = (mavlink.MAVError, struct.error, ValueError, IndexError, KeyError, TypeError)

# The wire contract's facts (docs/wire.md), defined here once for the vehicle, the arbiter and
# the test harness.
#: SET_POSITION_TARGET_LOCAL_NED as an acceleration setpoint: ignore x, y, z, vx, vy, vz
#: (bits 0-5), yaw (bit 10), yaw rate (bit 11); use afx, afy, afz as acceleration (bits 6-8
#: clear, FORCE_SET bit 9 clear). 1+2+4+8+16+32+1024+2048 = 3135.
TYPE_MASK_ACCELERATION = 3135
#: plant_sim's reset (COMMAND_LONG): param1 altitude [m, up], param2 velocity [m/s, up],
#: param3 seed (NaN: keep the noise streams), param4 hold altitude (NaN: keep it)
MAV_CMD_SIM_RESET = mavlink.MAV_CMD_USER_1  # 31010
#: plausibility bounds of a state on the wire: a sample, a reset or a configured state beyond
#: them is absurd (refused), whoever sends it
MAX_ABS_ALTITUDE = 1.0e5  # m
MAX_ABS_VELOCITY = 1.0e3  # m/s



def parse_udp_url(url: str) -> tuple[bool, str, int]:
    """(is_server, host, port) of a pymavlink UDP URL: udpin:HOST:PORT, udp:HOST:PORT, udpout:HOST:PORT."""
    scheme, sep, rest = url.partition(":")
    if not sep or scheme not in ("udpin", "udp", "udpout"):
        raise ConfigError(f"--mavlink {url!r}: expected udpin:HOST:PORT or udpout:HOST:PORT")
    host, sep, port_text = rest.rpartition(":")
    if not sep or not host:
        raise ConfigError(f"--mavlink {url!r}: expected {scheme}:HOST:PORT")
    try:
        port = int(port_text)
    except ValueError:
        port = -1
    if not 0 < port < 65536 and not (scheme != "udpout" and port == 0):
        raise ConfigError(f"--mavlink {url!r}: port must be 1..65535, got {port_text!r}")
    try:
        socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    except socket.gaierror as e:
        raise ConfigError(f"--mavlink {url!r}: cannot resolve host {host!r}: {e.strerror}") from None
    return scheme != "udpout", host, port


class Peer:
    """The one UDP address an endpoint answers to (issue 14; docs/security.md, "UDP endpoints").

    A listening endpoint (udpin) starts with no peer and adopts the source of the first datagram
    holding a *valid* frame (the shell judges: decoded, from the expected system, authentic with
    signing); a sending endpoint (udpout) has its destination as a fixed peer. A datagram from any
    other address is foreign: refused before parsing, O(1), and no state is kept of it. The peer
    moves only when it has been silent (no valid frame) for ``silence`` seconds and a valid frame
    comes from a new address: a vehicle restarted on a new port is found again, a stranger
    replaying captured frames while the vehicle talks takes nothing over.

    pymavlink's udpin instead adds every source to a client list that never expires and sends
    every frame to all of it: one stray datagram leaked the vehicle's setpoints to its sender.
    """

    __slots__ = ("address", "fixed", "heard", "silence")

    def __init__(self, silence: float, fixed: tuple | None = None):
        self.address = fixed  # (host, port), or None before the first valid frame
        self.fixed = fixed is not None
        self.heard = -math.inf  # when the peer's last valid frame came
        self.silence = silence

    def candidate(self, now: float) -> bool:
        """May a datagram from an address other than the peer's be parsed (and its address
        adopted if it holds a valid frame)? Only while there is no peer or it is silent."""
        return not self.fixed and now - self.heard >= self.silence

    def heard_from(self, addr: tuple, now: float) -> tuple | None:
        """A valid frame came from ``addr`` (the peer or an admitted candidate): the previous
        address if the peer moved (None for the first peer), else ``addr`` itself."""
        old, self.address, self.heard = self.address, addr, now
        return old


def peer_for(url: str, silence: float) -> Peer:
    """The :class:`Peer` of a pymavlink UDP URL: udpout's destination is fixed; udpin learns it."""
    server, host, port = parse_udp_url(url)
    return Peer(silence, None if server else (socket.gethostbyname(host), port))


def udp_sender(sock: socket.socket, peer: Peer):
    """A ``write(buf)`` for a pymavlink connection that sends to the peer only (nothing before
    there is one); a send error (an ICMP error reported late) loses that frame, as pymavlink's
    own write does."""
    sendto = sock.sendto

    def write(buf) -> None:
        addr = peer.address
        if addr is not None:
            try:
                sendto(buf, addr)
            except OSError:
                pass

    return write


#: <linux/sock_diag.h>: getsockopt(SOL_SOCKET, SO_MEMINFO) is a u32 array; SK_MEMINFO_DROPS is
#: the socket's sk_drops, every datagram the kernel dropped for it (a full buffer), cumulative
SO_MEMINFO, SK_MEMINFO_DROPS = 55, 8
_MEMINFO = struct.Struct("9I")


def _disconnect(sock: socket.socket) -> None:
    """Dissolve a UDP socket's association: connect() to an AF_UNSPEC address (Linux, POSIX).
    Python's connect() takes only its family's addresses, hence libc; the bound address stays."""
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    unspec = struct.pack("H14x", socket.AF_UNSPEC)
    if libc.connect(sock.fileno(), unspec, len(unspec)) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))


class StrangerFilter:
    """The kernel sets strangers aside for a listening link (issue 14; docs/measurements.md, "A
    flood of strangers"): a flood then costs the arbiter one read a second, not one per datagram.

    Once the link has a :class:`Peer`, its socket is ``connect()``-ed to it -- Linux delivers to a
    connected UDP socket only its peer's datagrams -- and a second socket is bound to the same
    address (SO_REUSEADDR, as pymavlink binds the first): the kernel's lookup prefers the
    connected socket for the peer's datagrams and gives everyone else's to the second. The
    second is not polled; its buffer is the kernel's minimum (two small datagrams), and
    :meth:`take` (1 Hz) reads what is queued and the kernel's drops for it since the last call
    (SO_MEMINFO's sk_drops): every stranger's datagram is counted, read or dropped, none parsed.
    SO_RXQ_OVFL would not do: it stamps a queued datagram with the drops *before* it, so the tail
    of a burst stays uncounted until another datagram comes (seen on Linux 6.18 loopback; the
    delivery and the count are held by tests/system/test_foreign_source.py).

    :meth:`release` (the peer's silence) closes the second socket and disconnects the first, so
    a restarted vehicle's datagrams from a new address reach the link again. In the microseconds
    of :meth:`attach` both sockets are unconnected and the second may get the peer's datagram,
    and the first still holds what came before it was connected: :meth:`attach` returns both,
    for the link to judge like any other. From then on, while attached, every datagram of the
    first socket is the peer's."""

    def __init__(self, sock: socket.socket):
        self.sock = sock
        self.others: socket.socket | None = None  # the strangers' socket, while attached
        self.unavailable = False  # its bind failed once: the link filters in Python from then on
        self._drops = 0  # sk_drops of ``others`` when last read

    @property
    def attached(self) -> bool:
        return self.others is not None

    def attach(self, addr: tuple) -> list:
        """Connect the link's socket to ``addr`` (again, if the peer moved); the datagrams the
        strangers' socket got meanwhile, as (data, address). [] and no filter if it cannot bind."""
        if self.unavailable:
            return []
        if self.others is None:
            others = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                others.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                others.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1)  # the kernel's minimum
                others.bind(self.sock.getsockname())
            except OSError:  # the link's socket was bound without SO_REUSEADDR: filter in Python
                others.close()  # (and do not try again at every datagram of the vehicle)
                self.unavailable = True
                return []
            others.setblocking(False)
            self.others, self._drops = others, 0
        self.sock.connect(addr)
        # Linux keeps in the link's socket what it had queued before connect(), anyone's: read
        # it now, for the link to judge, so that from here on that socket holds the peer's
        # datagrams only (MavlinkLink.receive then reads them without their source address).
        return _queued(self.sock) + self.take()[0]

    def take(self) -> tuple[list, int]:
        """The strangers' datagrams queued, as (data, address), and the number dropped since the
        last call (read after the queue: a drop meanwhile is in the next call's)."""
        queued = _queued(self.others)
        drops = _MEMINFO.unpack(self.others.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, _MEMINFO.size))[SK_MEMINFO_DROPS]
        dropped, self._drops = (drops - self._drops) & 0xFFFFFFFF, drops
        return queued, dropped

    def release(self) -> tuple[list, int]:
        """:meth:`take` for the last time, close the strangers' socket, disconnect the link's."""
        queued, dropped = self.take()
        self.others.close()
        self.others = None
        _disconnect(self.sock)
        return queued, dropped


def _queued(sock: socket.socket) -> list:
    """Every datagram waiting on a non-blocking UDP socket, as (data, address)."""
    queued, recvfrom = [], sock.recvfrom
    while True:
        try:
            queued.append(recvfrom(65536))
        except (BlockingIOError, InterruptedError):
            return queued
        except ConnectionRefusedError:  # an ICMP error of an earlier send (connected): not a datagram
            continue
        except OSError:  # nothing else to read
            return queued


def probe_bind(host: str, port: int, url: str) -> None:
    # pymavlink binds udpin with SO_REUSEADDR, and on Linux two such sockets share a port
    # silently (the newer one steals the traffic). Binding once without it detects a holder.
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.bind((host, port))
    except OSError as e:
        what = "address already in use" if e.errno == errno.EADDRINUSE else (e.strerror or str(e))
        raise ConfigError(f"--mavlink {url!r}: cannot listen on {host}:{port}: {what}") from None
    finally:
        probe.close()


def guard_stream_timestamps(mav) -> None:
    """Keep a frame that fails its signature check from moving its stream's replay timestamp.

    pymavlink 2.4.x stores the timestamp of an incoming signed frame *before* it compares the
    signature, so one forged frame carrying a timestamp far in the future would make every later
    genuine frame of that (link id, system, component) look like a replay. Restore on failure.
    """
    check = mav.check_signature
    streams = mav.signing.stream_timestamps

    def check_signature(msgbuf, src_system, src_component):
        key = (msgbuf[-13], src_system, src_component)
        before = streams.get(key)
        ok = check(msgbuf, src_system, src_component)
        if not ok:
            if before is None:
                streams.pop(key, None)
            else:
                streams[key] = before
        return ok

    mav.check_signature = check_signature


def parse_datagram(mav, data: bytes) -> tuple[list, int, int]:
    """Every frame of one UDP datagram: ``(messages, parse errors, truncated)``.

    Nothing received can raise out of here: undecodable bytes become BAD_DATA messages (pymavlink's
    robust parser), parser exceptions are caught narrowly and counted, and the datagram's unparsed
    tail is discarded (on UDP a datagram holds whole frames, so a tail is a truncated frame, never
    the start of the next one)."""
    messages, errors = [], 0
    try:
        m = mav.parse_char(data)
        while m is not None:
            messages.append(m)
            m = mav.parse_char(b"")
    except PARSE_ERRORS:
        errors += 1
    truncated = int(mav.buf_len() > 0)
    if mav.buf_len() > 0 or mav.buf_index:
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink.HEADER_LEN_V1 + 2
    return messages, errors, truncated


def frame_spans(data: bytes) -> list[tuple[int, int, int]] | None:
    """``(msgid, start, end)`` of every frame of a datagram, from the headers alone (no decoding,
    no CRC check, no copy), or None if the bytes do not split cleanly into MAVLink 1/2 frames
    (then let :func:`parse_datagram` sort them out). Lets a receiver decode only the messages it
    uses, straight from the datagram (:meth:`FrameCodec.read`): pymavlink's decoding is most of
    a telemetry sample's cost, and a copy of each frame a third of what is left."""
    spans, i, n = [], 0, len(data)
    append = spans.append
    while i < n:  # every telemetry datagram's frames (3 in a fleet's): few bytecodes a frame
        if data[i] == 0xFD and i + 10 <= n:
            end = i + 12 + data[i + 1]
            if data[i + 2] & 0x01:  # signed: the signature's 13 bytes
                end += 13
            if end > n:
                return None
            append((data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16, i, end))
        elif data[i] == 0xFE and i + 6 <= n:
            end = i + 8 + data[i + 1]
            if end > n:
                return None
            append((data[i + 5], i, end))
        else:
            return None
        i = end
    return spans


def split_frames(data: bytes) -> list[tuple[int, bytes]] | None:
    """``(msgid, frame)`` of every frame of a datagram (:func:`frame_spans`, each frame copied
    out), or None if the bytes do not split cleanly into frames."""
    spans = frame_spans(data)
    return None if spans is None else [(msgid, data[start:end]) for msgid, start, end in spans]


_HEADER = struct.Struct("<BBBBBBBHB")  # MAVLink 2: magic, len, incompat, compat, seq, system, component, msgid
_CRC = struct.Struct("<H")
_mcrf4xx = getattr(mavlink, "mcrf4xx", None)  # fastcrc's, as pymavlink's own x25crc uses when it can


_x25crc_python = getattr(mavlink, "_x25crc_slow", mavlink.x25crc)  # pymavlink's own, without fastcrc


def x25crc(data: bytes) -> int:
    """MAVLink's CRC-16/MCRF4XX of ``data`` computed by pymavlink in Python: the fallback of
    :data:`checksum` where fastcrc is missing (tests/unit/test_frame_codec.py holds them equal)."""
    return _x25crc_python(data).crc


#: MAVLink's CRC-16/MCRF4XX of ``data`` (a frame's header after the magic, its payload and the
#: message's CRC_EXTRA), initial value 0xFFFF: fastcrc's C function itself where pymavlink has
#: it (a Python wrapper around it cost a tenth of reading a frame), else :func:`x25crc`
checksum = _mcrf4xx if _mcrf4xx is not None else x25crc


class FrameCodec:
    """One MAVLink 2 message type packed into, and read from, its frame directly.

    For the few messages sent or read at every control step (the setpoint, the telemetry
    triple, the echo): pymavlink builds a message object and a header object for every frame,
    ~8 us to pack one and 10-13 us to parse one; this takes 2-3 us. Unsigned frames only, and
    messages of scalar fields only: everything else goes to pymavlink. tests/system/test_fuzz.py holds
    both directions to pymavlink, byte for byte and field for field.
    """

    def __init__(self, msg_class):
        if any(msg_class.array_lengths):
            raise ValueError(f"{msg_class.msgname}: array fields are not supported")
        self.msg_class = msg_class
        self.id = msg_class.id
        self.name = msg_class.msgname
        self._extra = bytes((msg_class.crc_extra,))
        self._id3 = self.id.to_bytes(3, "little")  # the msgid's three bytes in a MAVLink 2 header
        self._struct = struct.Struct(msg_class.native_format.decode())
        self.size = self._struct.size
        declared, wire = msg_class.fieldnames, msg_class.ordered_fieldnames
        self._to_wire = operator.itemgetter(*[declared.index(f) for f in wire])
        self._to_declared = operator.itemgetter(*[wire.index(f) for f in declared])
        self.fields = collections.namedtuple(msg_class.msgname.title().replace("_", ""), declared)
        self._send = f"{msg_class.msgname.lower()}_send"

    def frame(self, seq: int, system: int, component: int, *fields) -> bytes:
        """The unsigned frame of ``fields`` (pymavlink's argument order), with trailing zero bytes
        of the payload cut as MAVLink 2 does (one byte kept)."""
        payload = self._struct.pack(*self._to_wire(fields)).rstrip(b"\0") or b"\0"
        head = _HEADER.pack(0xFD, len(payload), 0, 0, seq, system, component, self.id & 0xFFFF, self.id >> 16)
        return head + payload + _CRC.pack(checksum(head[1:] + payload + self._extra))

    def send(self, mav, *fields) -> None:
        """What ``mav.<message>_send(*fields)`` does: one frame with mav's next seq, written to
        ``mav.file``, mav's counters advanced; a signing ``mav`` sends through pymavlink."""
        if mav.signing.sign_outgoing:
            getattr(mav, self._send)(*fields)
            return
        buf = self.frame(mav.seq, mav.srcSystem, mav.srcComponent, *fields)
        mav.file.write(buf)
        mav.seq = (mav.seq + 1) % 256
        mav.total_packets_sent += 1
        mav.total_bytes_sent += len(buf)

    def read(self, frame: bytes) -> tuple | None:
        """``(system, component, fields)`` of an unsigned MAVLink 2 frame of this message whose
        CRC checks, ``fields`` a namedtuple; else None (then pymavlink decodes it, and judges it)."""
        got = self.read_at(frame, 0, len(frame))
        return None if got is None else (got[0], got[1], self.named(got[2]))

    def named(self, values: tuple):
        """The ``fields`` namedtuple of values in the wire's order (:meth:`read_at`'s)."""
        return self.fields._make(self._to_declared(values))

    def read_at(self, data: bytes, start: int, end: int) -> tuple | None:
        """``(system, component, values)`` of the frame ``data[start:end]`` (``end <= len(data)``:
        a span of :func:`frame_spans`) if it is an unsigned MAVLink 2 frame of this message whose
        CRC checks, ``values`` in the wire's order (:meth:`wire_index`), read in place; else None.
        Same checks as pymavlink's (magic, no signature, length, CRC with the message's
        CRC_EXTRA), and the payload's cut trailing zeros restored."""
        length = end - start - 12
        if (length < 0 or data[start] != 0xFD or data[start + 2] != 0  # incompat_flags: signed goes to pymavlink
                or data[start + 1] != length or length > self.size or data[start + 7:start + 10] != self._id3):
            return None
        if checksum(data[start + 1:start + 10 + length] + self._extra) != data[end - 2] | data[end - 1] << 8:
            return None
        if length == self.size:
            values = self._struct.unpack_from(data, start + 10)
        else:
            values = self._struct.unpack(data[start + 10:start + 10 + length] + bytes(self.size - length))
        return data[start + 5], data[start + 6], values

    def read_span(self, data: bytes, start: int, end: int) -> tuple | None:
        """:meth:`read_at` of a span of :func:`frame_spans` whose message id is this message's (what
        :class:`~.mavlink_reader.FrameReader` reads): what the span already holds (the id, and the
        end given by the length byte of an unsigned MAVLink 2 frame) is not checked again."""
        length = end - start - 12
        if data[start] != 0xFD or data[start + 2] != 0 or length > self.size:  # MAVLink 1, signed, too long
            return None
        if checksum(data[start + 1:end - 2] + self._extra) != data[end - 2] | data[end - 1] << 8:
            return None
        if length == self.size:
            values = self._struct.unpack_from(data, start + 10)
        else:
            values = self._struct.unpack(data[start + 10:end - 2] + bytes(self.size - length))
        return data[start + 5], data[start + 6], values

    def values_of(self, m) -> tuple:
        """The values of a message of this type decoded by pymavlink, as :meth:`read_at` gives
        them (the wire's order)."""
        return tuple(getattr(m, f) for f in self.msg_class.ordered_fieldnames)

    def wire_index(self, field: str) -> int:
        """Where ``field`` is in the values of :meth:`read_at` (the wire's order: largest types first)."""
        return self.msg_class.ordered_fieldnames.index(field)


#: The messages of every control step (docs/wire.md).
LOCAL_POSITION_NED = FrameCodec(mavlink.MAVLink_local_position_ned_message)
ALTITUDE = FrameCodec(mavlink.MAVLink_altitude_message)
GLOBAL_POSITION_INT = FrameCodec(mavlink.MAVLink_global_position_int_message)
SET_POSITION_TARGET_LOCAL_NED = FrameCodec(mavlink.MAVLink_set_position_target_local_ned_message)
POSITION_TARGET_LOCAL_NED = FrameCodec(mavlink.MAVLink_position_target_local_ned_message)
#: The arbiter's 1 Hz HEARTBEAT to each vehicle: pymavlink's packing of it was 3 % of a 200-vehicle
#: fleet's loop thread (py-spy, issue 27); the same frame (tests/system/test_fuzz.py).
HEARTBEAT = FrameCodec(mavlink.MAVLink_heartbeat_message)
