"""The arbiter's MAVLink link refuses and counts strangers itself where the kernel does not set
them aside (docs/security.md, "UDP endpoints"; issue 14): a ``udpout`` link, and a ``udpin`` link
whose strangers' socket cannot bind. Also the strangers' socket's buffer, where it can.

``MavlinkLink.receive`` reads a datagram from any address other than the vehicle's unparsed and
returns, per call, one ``foreign-source`` refusal carrying their number (``count``); they do not
count against the call's ``limit`` (the service loop reads with ``limit=1``), so a flood costs one
call, at most ``_DRAIN_LIMIT`` of them. Real links on real loopback sockets, in process, the
link's clock in the test's hands; every datagram is on the link's queue before the link reads
(``sendto_queued``), so each call's refusals are exact.
"""

from __future__ import annotations

import socket

import pytest

from arbiter.core.arbitration import MavlinkRefused, Telemetry, VehicleHeartbeat
from arbiter.io.mavlink import LOCAL_POSITION_NED, mavlink
from arbiter.io.mavlink_link import _DRAIN_LIMIT, MavlinkLink
from arbiter.tools.processes import free_port
from tests.support.harness import drain, receive_queue, sendto_queued

LOOPBACK = "127.0.0.1"


def _socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((LOOPBACK, 0))
    s.setblocking(False)
    return s


def _sample(altitude: float, ms: int = 0) -> bytes:
    """A valid LOCAL_POSITION_NED of the vehicle's system and component (1, 1)."""
    return LOCAL_POSITION_NED.frame(0, 1, 1, ms, 0.0, 0.0, -altitude, 0.0, 0.0, 0.0)


def _vehicle_heartbeat() -> bytes:
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    return enc.heartbeat_encode(2, 0, 0, 0, 4).pack(enc)


def _strangers_datagrams(n: int) -> list[bytes]:
    """What a stranger sends: garbage, and frames a vehicle would send (valid from the vehicle)."""
    kinds = (b"\x00garbage", _sample(99.0, 20), _vehicle_heartbeat())
    return [kinds[i % len(kinds)] for i in range(n)]


def _foreign(events) -> list[int]:
    """The counts of the foreign-source refusals among ``events``, in order."""
    return [e.count for e in events if isinstance(e, MavlinkRefused) and e.reason == "foreign-source"]


@pytest.fixture()
def udpout():
    """A udpout link to a vehicle's socket (its destination, fixed), its clock ours, and a stranger.
    The link has sent one heartbeat, so its socket has a port; the vehicle has read it."""
    vehicle, stranger, t = _socket(), _socket(), [1000.0]
    link = MavlinkLink(f"udpout:{LOOPBACK}:{vehicle.getsockname()[1]}", 1, clock=lambda: t[0], silence=1.5)
    link.heartbeat()
    assert drain(vehicle, 30) == 1
    at = (LOOPBACK, link.sock.getsockname()[1])
    yield link, vehicle, stranger, at, t
    for s in (vehicle, stranger):
        s.close()
    link.close()


def test_a_udpout_link_answers_its_destination_only_and_never_adopts_a_stranger(udpout):
    """docs/security.md's udpout row: the peer is HOST:PORT, fixed. The vehicle has never spoken
    and the link's clock is far past the telemetry timeout (a udpin link would take the first
    valid sender now), yet a stranger's valid samples and heartbeats are not parsed: no
    Telemetry, no heartbeat, only foreign-source refusals, one per datagram; the link's frames
    go to HOST:PORT and none to the stranger."""
    link, vehicle, stranger, at, t = udpout
    t[0] += 3600.0
    n = 30
    for data in _strangers_datagrams(n):
        sendto_queued(stranger, data, at, link.sock)
    events = []
    while batch := link.receive(1):
        events += batch
    assert not [e for e in events if isinstance(e, (Telemetry, VehicleHeartbeat))]
    assert {(type(e).__name__, getattr(e, "reason", None)) for e in events} == {("MavlinkRefused", "foreign-source")}
    assert sum(_foreign(events)) == n and link.frames_foreign == n and link.frames_in == 0
    assert link.peer.address == (LOOPBACK, vehicle.getsockname()[1])  # not moved
    link.heartbeat()
    assert drain(vehicle, 30) == 1
    assert drain(stranger, 0.5) == 0


def test_a_udpout_link_counts_its_strangers_in_one_refusal_per_call(udpout):
    """Strangers' datagrams, then the vehicle's sample, all queued: one ``receive(1)`` (as the
    service loop reads) returns the vehicle's Telemetry and exactly one refusal whose count is
    the number of strangers' datagrams; the link's own counter agrees; none was parsed."""
    link, vehicle, stranger, at, t = udpout
    n = 100
    for data in _strangers_datagrams(n):
        sendto_queued(stranger, data, at, link.sock)
    sendto_queued(vehicle, _sample(10.0), at, link.sock)
    events = link.receive(1)
    assert [e.altitude for e in events if isinstance(e, Telemetry)] == [10.0]
    assert _foreign(events) == [n], events
    assert len(events) == 2  # the sample and the one refusal: nothing of the strangers' was parsed
    assert link.frames_foreign == n and link.frames_in == 1
    assert link.receive(1) == []


def test_a_flood_of_strangers_is_drained_at_most_drain_limit_a_call_and_each_counted(udpout):
    """More strangers' datagrams than ``_DRAIN_LIMIT``: a call stops at ``_DRAIN_LIMIT`` of them
    (the loop is not held by a flood), each call's refusal carries what it read, and the calls
    together count every one, exactly."""
    link, vehicle, stranger, at, t = udpout
    link.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)  # room for the flood (capped by rmem_max)
    n = _DRAIN_LIMIT + 44
    for data in _strangers_datagrams(n):
        sendto_queued(stranger, data, at, link.sock)
    first, second = link.receive(1), link.receive(1)
    assert _foreign(first) == [_DRAIN_LIMIT] and _foreign(second) == [n - _DRAIN_LIMIT]
    assert link.frames_foreign == n and link.receive(1) == []


@pytest.fixture()
def unfiltered():
    """A udpin link whose strangers' socket cannot bind, its clock ours: the link's socket no
    longer allows a second socket on its address (SO_REUSEADDR cleared after its bind), as a
    socket bound without it would be. The vehicle's first sample has made it the peer."""
    port, t = free_port(), [1000.0]
    link = MavlinkLink(f"udpin:{LOOPBACK}:{port}", 1, clock=lambda: t[0], silence=1.5)
    link.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 0)
    vehicle, stranger = _socket(), _socket()
    at = (LOOPBACK, port)
    sendto_queued(vehicle, _sample(10.0), at, link.sock)
    assert [e.altitude for e in link.receive(1) if isinstance(e, Telemetry)] == [10.0]
    assert link.peer.address == vehicle.getsockname()
    yield link, vehicle, stranger, at, t
    for s in (vehicle, stranger):
        s.close()
    link.close()


def test_without_the_strangers_socket_the_link_refuses_and_counts_strangers_itself(unfiltered):
    """The fallback of ``StrangerFilter.attach``: the bind fails, the link says so once
    (``unavailable``: no retry at every vehicle datagram), its socket stays unconnected, and it
    judges each datagram's address in Python: the strangers' valid frames are not parsed, one
    refusal per call carries their number, the 1 Hz drain has nothing more to count (no double
    count), and the vehicle is still the only one heard and answered."""
    link, vehicle, stranger, at, t = unfiltered
    assert link.filter.unavailable and not link.filter.attached
    n = 60
    for data in _strangers_datagrams(n):
        sendto_queued(stranger, data, at, link.sock)
    sendto_queued(vehicle, _sample(11.0, 20), at, link.sock)
    events = link.receive(1)
    assert [e.altitude for e in events if isinstance(e, Telemetry)] == [11.0]
    assert _foreign(events) == [n] and len(events) == 2, events
    assert link.frames_foreign == n
    t[0] += 1.0
    link.peer.heard = t[0]
    assert link.strangers() == [] and link.frames_foreign == n
    assert link.filter.others is None and link.filter.unavailable
    link.heartbeat()
    assert drain(vehicle, 30) == 1
    assert drain(stranger, 0.5) == 0
    # no new bind at the vehicle's next datagrams, even one that would now succeed
    link.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sendto_queued(vehicle, _sample(12.0, 40), at, link.sock)
    assert [e.altitude for e in link.receive(1) if isinstance(e, Telemetry)] == [12.0]
    assert not link.filter.attached and link.filter.others is None


def test_the_strangers_socket_has_the_kernels_minimum_buffer_two_small_datagrams():
    """docs/security.md: once the vehicle is known, the strangers land on a second socket of the
    kernel's minimum buffer (2,304 bytes on Linux x86-64: two small datagrams), so a flood costs
    the arbiter no memory; what does not fit is dropped by the kernel and counted all the same.
    The minimum is the kernel's: what a fresh socket asking for 1 byte gets."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1)
    minimum = probe.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    probe.close()
    port, t = free_port(), [1000.0]
    link = MavlinkLink(f"udpin:{LOOPBACK}:{port}", 1, clock=lambda: t[0], silence=1.5)
    vehicle, stranger = _socket(), _socket()
    at = (LOOPBACK, port)
    try:
        sendto_queued(vehicle, _sample(10.0), at, link.sock)
        link.receive(1)
        others = link.filter.others
        assert others is not None and others.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) == minimum
        n, kept = 10, 0
        for _ in range(n):
            kept += sendto_queued(stranger, b"\x00garbage", at, others, may_drop=True)
        assert 1 <= kept <= 2 and receive_queue(others)[0] <= minimum  # two small datagrams, no more
        t[0] += 1.0
        link.peer.heard = t[0]
        assert _foreign(link.strangers()) == [n]  # the kept and the dropped
    finally:
        for s in (vehicle, stranger):
            s.close()
        link.close()


def _strangers_socket(port: int) -> tuple[int, int]:
    """The arbiter's strangers' socket on ``port`` as /proc/net/udp shows it (the link's own
    socket is the connected one): the bytes it holds and the datagrams the kernel dropped for it."""
    with open("/proc/net/udp") as f:
        rows = [ln.split() for ln in f.readlines()[1:]]
    local = f"0100007F:{port:04X}"
    (row,) = [r for r in rows if r[1] == local and r[2] == "00000000:0000"]
    return int(row[4].split(":")[1], 16), int(row[-1])


def test_the_strangers_of_the_last_second_are_counted_at_exit(tmp_path):
    """docs/security.md: the strangers' socket is read at 1 Hz *and once at exit*. The arbiter
    (a real process) has its vehicle (the test's socket) and is stopped (SIGSTOP) while a
    stranger's datagrams land on its strangers' socket: the kernel keeps what fits and drops the
    rest, each seen in /proc/net/udp before the arbiter runs again; then SIGTERM and SIGCONT: the
    loop ends at once, and the arbiter's stats count every one of them."""
    import signal

    from arbiter.tools.processes import Child
    from tests.support.stack import stats_line, wait_until

    port = free_port()
    endpoint = f"tcp/{LOOPBACK}:{free_port(socket.SOCK_STREAM)}"
    arbiter = Child("arbiter", ["arbiter", "--mavlink", f"udpin:{LOOPBACK}:{port}", "--listen", endpoint,
                                "--telemetry-timeout", "600"])  # its vehicle never silent meanwhile
    vehicle, stranger = _socket(), _socket()
    at = (LOOPBACK, port)
    stopped = False
    try:
        wait_until(lambda: vehicle.sendto(_sample(10.0), at) and any("vehicle at" in ln for ln in arbiter.lines),
                   60, "the arbiter's vehicle")
        wait_until(lambda: drain(vehicle, 0.5), 60, "the arbiter answering its vehicle")
        arbiter.proc.send_signal(signal.SIGSTOP)
        stopped = True
        stranger.sendto(b"\x00garbage", at)
        held, drops0 = wait_until(lambda: (q := _strangers_socket(port))[0] and q, 30, "the first datagram set aside")
        n = 10
        for _ in range(n - 1):
            stranger.sendto(b"\x00garbage", at)
        # each of them held (of one size: the first's) or dropped, before the arbiter reads one
        wait_until(lambda: (q := _strangers_socket(port))[0] // held + q[1] - drops0 == n, 30,
                   f"{n} datagrams set aside or dropped")
        arbiter.proc.send_signal(signal.SIGTERM)
        arbiter.proc.send_signal(signal.SIGCONT)
        stopped = False
        assert arbiter.proc.wait(60) == 0, arbiter.tail(5)
    finally:
        if stopped:
            arbiter.proc.send_signal(signal.SIGCONT)
        arbiter.stop()
        vehicle.close()
        stranger.close()
    assert stats_line(arbiter, "arbiter")["refused"] == {"mavlink/foreign-source": n}
