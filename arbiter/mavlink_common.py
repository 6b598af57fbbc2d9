"""MAVLink plumbing shared by the vehicle (plant_sim) and the arbiter: UDP URLs, a port probe,
robust datagram parsing, frame splitting, a fast decoder for the one hot message and a fix for
pymavlink's signing timestamps. pymavlink 2.4.x, MAVLink 2."""

from __future__ import annotations

import errno
import os
import socket
import struct

os.environ["MAVLINK20"] = "1"  # MAVLink 2 from the first frame (signing needs it)
from pymavlink import mavutil  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # imported earlier by someone else, as v1
    mavutil.set_dialect(mavutil.current_dialect)
mavlink = mavutil.mavlink

PARSE_ERRORS = (mavlink.MAVError, struct.error, ValueError, IndexError, KeyError, TypeError)


class ConfigError(ValueError):
    """A configuration problem; the message is one line naming it."""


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


def split_frames(data: bytes) -> list[tuple[int, bytes]] | None:
    """``(msgid, frame)`` of every frame of a datagram, from the headers alone (no decoding, no
    CRC check), or None if the bytes do not split cleanly into MAVLink 1/2 frames (then let
    :func:`parse_datagram` sort them out). Lets a receiver decode only the messages it uses:
    pymavlink's decoding is most of a telemetry sample's cost."""
    frames, i, n = [], 0, len(data)
    while i < n:
        magic = data[i]
        if magic == 0xFD and i + 10 <= n:
            length = 12 + data[i + 1] + (13 if data[i + 2] & 0x01 else 0)
            msgid = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
        elif magic == 0xFE and i + 6 <= n:
            length, msgid = 8 + data[i + 1], data[i + 5]
        else:
            return None
        if i + length > n:
            return None
        frames.append((msgid, data[i:i + length]))
        i += length
    return frames


_LPN = mavlink.MAVLink_local_position_ned_message
_LPN_STRUCT = struct.Struct(_LPN.native_format.decode())  # <Iffffff: time_boot_ms, x, y, z, vx, vy, vz
_LPN_LEN = _LPN_STRUCT.size  # 28
_LPN_EXTRA = bytes((_LPN.crc_extra,))
_x25crc = mavlink.x25crc


def fast_local_position_ned(frame: bytes) -> tuple | None:
    """``(system, component, time_boot_ms, x, y, z, vx, vy, vz)`` of an unsigned MAVLink 2
    LOCAL_POSITION_NED frame whose CRC checks, else None (then pymavlink decodes it, and judges it).

    The arbiter's one hot message, 50 times a second per vehicle: pymavlink's parser costs ~13 us
    per frame, this ~3 us. Same checks as pymavlink's (magic, no signature, length, CRC with the
    message's CRC_EXTRA), and MAVLink 2's truncated trailing zeros restored;
    tests/test_fuzz.py holds the two to the same result on every frame."""
    n = len(frame)
    if n < 12 or frame[0] != 0xFD or frame[2] != 0:  # incompat_flags: a signed frame goes to pymavlink
        return None
    length = frame[1]
    if length > _LPN_LEN or n != 12 + length or frame[7] != _LPN.id or frame[8] or frame[9]:
        return None
    crc = _x25crc(frame[1:10 + length])
    crc.accumulate(_LPN_EXTRA)
    if crc.crc != frame[10 + length] | frame[11 + length] << 8:
        return None
    payload = frame[10:10 + length] + bytes(_LPN_LEN - length)
    return (frame[5], frame[6], *_LPN_STRUCT.unpack(payload))
