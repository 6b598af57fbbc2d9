"""The service loop's own parts, without the processes: its deadline heap, and the wake-up byte
the Zenoh callbacks write to its pipe."""

from __future__ import annotations

import os

from arbiter.core.arbitration import Sample
from arbiter.io.zenoh_link import ZenohLink
from arbiter.io.zenoh_session import ZenohOptions
from arbiter.service.loop import Deadlines


def test_the_services_deadline_heap_gives_each_lanes_latest_deadline_in_order():
    d = Deadlines()
    d.set(0, 5.0)
    d.set(1, 3.0)
    d.set(2, None)
    d.set(1, 7.0)  # superseded: 3.0 is no longer lane 1's deadline
    d.set(0, 5.0)  # unchanged
    assert d.first() == 5.0
    assert d.pop_due(4.0) == []
    d.set(2, 1.0)
    assert d.pop_due(6.0) == [2, 0]
    assert d.first() == 7.0 and d.at[0] is None
    d.set(1, 2.0)
    d.set(1, 7.0)  # back to an earlier value: one lane, one due
    assert d.pop_due(10.0) == [1]
    assert d.first() is None


def test_zenoh_callbacks_write_one_wake_up_byte_per_drain():
    """A burst of samples queued while the service loop is busy writes one byte to its wake pipe,
    not one per sample; once the loop has drained the queue, the next sample writes again. Nothing
    queued is missed: every sample comes out of receive(), in order."""
    r, w = os.pipe()
    os.set_blocking(r, False)
    try:
        link = ZenohLink(ZenohOptions(mode="peer", listen=("tcp/127.0.0.1:7447",)), "v1", wake_fd=w)

        def deliver(i):
            link._deliver("v1", Sample(now=float(i), key="flipteam/v1/operator/intent", payload=b"{}"))

        def pending_bytes():
            try:
                return len(os.read(r, 4096))
            except BlockingIOError:
                return 0

        for i in range(5):
            deliver(i)
        assert pending_bytes() == 1
        assert [ev.now for _, ev in link.receive()] == [0.0, 1.0, 2.0, 3.0, 4.0]
        deliver(5)
        assert pending_bytes() == 1
        deliver(6)  # before the loop drains: no second byte
        assert pending_bytes() == 0
        assert [ev.now for _, ev in link.receive()] == [5.0, 6.0]
        assert link.receive() == [] and pending_bytes() == 0
    finally:
        os.close(r)
        os.close(w)
