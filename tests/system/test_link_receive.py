"""The arbiter's MAVLink link reads its connected socket without the source address (issue 17),
and that never lets a stranger's datagram pass for the vehicle's (issue 14).

Once the link has its vehicle, its socket is connected to it (``StrangerFilter``), so the kernel
queues there only the vehicle's datagrams and ``MavlinkLink.receive`` reads them with ``recv``.
But Linux keeps what the socket had queued before ``connect()``: those datagrams, anyone's, must
still be judged by their sender. Real loopback sockets, a real link, in process. Loopback does
not always queue a datagram by the time ``sendto`` returns (a loaded host defers the delivery to
ksoftirqd), so each send waits until the kernel has the datagram on its receiver's queue
(``sendto_queued``): the link then reads exactly what the test sent.
"""

from __future__ import annotations

import socket

import pytest

from arbiter.core.arbitration import MavlinkRefused, Telemetry
from arbiter.io.mavlink import LOCAL_POSITION_NED
from arbiter.io.mavlink_link import MavlinkLink
from arbiter.tools.processes import free_port
from tests.support.harness import sendto_queued


def _sample(altitude: float, ms: int) -> bytes:
    """A valid LOCAL_POSITION_NED of the vehicle's system and component (1, 1)."""
    return LOCAL_POSITION_NED.frame(0, 1, 1, ms, 0.0, 0.0, -altitude, 0.0, 0.0, 0.0)


@pytest.fixture()
def wire():
    port = free_port()
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", 1)
    vehicle, stranger = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2))
    for s in (vehicle, stranger):
        s.bind(("127.0.0.1", 0))
    yield link, vehicle, stranger, ("127.0.0.1", port)
    for s in (vehicle, stranger):
        s.close()
    link.close()


def _receive(link) -> list:
    events = []
    while batch := link.receive(1):  # as the service's loop reads: one datagram per call
        events += batch
    return events


def _foreign(events) -> int:
    return sum(e.count for e in events if isinstance(e, MavlinkRefused) and e.reason == "foreign-source")


def test_a_stranger_s_datagram_queued_before_the_link_connected_is_the_stranger_s(wire):
    """The vehicle's first sample, then a stranger's well-formed sample of the vehicle's system,
    then the vehicle's second, all queued before the link reads: the link takes the vehicle at
    the first and connects to it; the stranger's, still queued, is one foreign-source refusal,
    not a sample; the vehicle's second is its sample."""
    link, vehicle, stranger, addr = wire
    sendto_queued(vehicle, _sample(10.0, 0), addr, link.sock)  # each on the link's queue, in order
    sendto_queued(stranger, _sample(99.0, 20), addr, link.sock)
    sendto_queued(vehicle, _sample(11.0, 20), addr, link.sock)
    events = _receive(link)
    assert link.filter.attached  # the socket is connected to the vehicle
    assert [e.altitude for e in events if isinstance(e, Telemetry)] == [10.0, 11.0]
    assert _foreign(events) == 1


def test_once_connected_only_the_vehicle_s_datagrams_are_read_and_the_stranger_s_counted(wire):
    """After the link connected, a stranger's sample never reaches the socket the link reads
    without addresses; it is counted at the 1 Hz drain of the strangers' socket."""
    link, vehicle, stranger, addr = wire
    sendto_queued(vehicle, _sample(10.0, 0), addr, link.sock)
    assert [e.altitude for e in _receive(link) if isinstance(e, Telemetry)] == [10.0]
    assert link.filter.attached
    sendto_queued(stranger, _sample(99.0, 20), addr, link.filter.others)  # the kernel sets it aside
    sendto_queued(vehicle, _sample(11.0, 20), addr, link.sock)
    events = _receive(link)
    assert [e.altitude for e in events if isinstance(e, Telemetry)] == [11.0]
    assert _foreign(events) == 0
    assert _foreign(link.strangers()) == 1
