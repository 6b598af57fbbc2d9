"""A UDP datagram with a source address of our choosing, on loopback (a raw IPv4 socket: needs
CAP_NET_RAW, i.e. root, as the tests run in CI's container).

Why: since issue 14 an endpoint parses only what comes from its peer's address, so a test of the
checks behind that filter (signing, field validation) must send *as* the peer, which an attacker
on the path can do too. UDP's checksum is optional in IPv4 (0: none) and the kernel fills in the
IP header's checksum and id."""

from __future__ import annotations

import socket
import struct


def spoofed(payload: bytes, src: tuple[str, int], dst: tuple[str, int]) -> None:
    """Send ``payload`` to ``dst`` as if from ``src`` (both (ip, port))."""
    udp = struct.pack("!HHHH", src[1], dst[1], 8 + len(payload), 0) + payload
    ip = struct.pack("!BBHHHBBH4s4s", 0x45, 0, 20 + len(udp), 0, 0, 64, socket.IPPROTO_UDP, 0,
                     socket.inet_aton(src[0]), socket.inet_aton(dst[0]))
    with socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW) as s:
        s.sendto(ip + udp, (dst[0], 0))
