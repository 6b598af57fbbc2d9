"""The arbiter's Zenoh shell: samples and liveliness changes in -> core events; Publish actions
out. A callback stamps each sample with its arrival time and hands it to ``on_event`` (the
service feeds the core right there) or, without one, queues it and wakes the loop; decoding and
validation are the core's, so refusals are counted and recorded.

Embedded by default: the arbiter's own peer session listens on a loopback endpoint and the
operator connects to it, no router needed; ``--connect`` joins a router instead (fleets, docker).
"""

from __future__ import annotations

import os
import queue
import time

import zenoh

from . import protocol as P
from .arbitration import Liveliness, Sample
from .zenoh_session import ZenohOptions, close_session, open_session


class ZenohLink:
    """Subscriptions of one vehicle's arbiter: ``operator/*`` and ``autonomy/*`` data, and the
    operator's liveliness token (with history, so a token declared before us is seen)."""

    def __init__(self, options: ZenohOptions, vehicle: str, wake_fd: int | None = None, clock=time.time):
        self.keys = P.VehicleKeys(vehicle)
        self.options = options
        self.clock = clock
        self.wake_fd = wake_fd
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        self.session = None
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._decls: list = []
        self.published = 0
        self.on_event = None  # callable(event): handle events on Zenoh's thread instead of queueing

    def open(self) -> None:
        s = self.session = open_session(self.options)
        root = self.keys.root
        self._decls = [s.declare_subscriber(f"{root}/operator/*", self._on_sample),
                       s.declare_subscriber(f"{root}/autonomy/*", self._on_sample),
                       s.liveliness().declare_subscriber(self.keys.operator_alive, self._on_alive, history=True)]
        self._decls.append(s.liveliness().declare_token(self.keys.arbiter_alive))

    def _wake(self) -> None:
        if self.wake_fd is not None:
            try:
                os.write(self.wake_fd, b"z")
            except (BlockingIOError, OSError):  # the pipe is full: the loop is awake anyway
                pass

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        self._deliver(Sample(now=self.clock(), key=str(sample.key_expr), payload=sample.payload.to_bytes()))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        self._deliver(Liveliness(now=self.clock(), key=str(sample.key_expr),
                                 alive=sample.kind == zenoh.SampleKind.PUT))

    def _deliver(self, ev) -> None:
        if self.on_event is not None:
            self.on_event(ev)
        else:
            self.queue.put(ev)
            self._wake()

    def receive(self) -> list:
        events = []
        while True:
            try:
                events.append(self.queue.get_nowait())
            except queue.Empty:
                return events

    def publish(self, key_expr: str, payload: bytes) -> None:
        pub = self._pubs.get(key_expr)
        if pub is None:
            # Decisions must not be dropped (a lockstep operator would never answer): block
            # rather than drop; diagnostics are periodic and may be dropped under congestion.
            cc = zenoh.CongestionControl.DROP if key_expr == self.keys.diagnostics else zenoh.CongestionControl.BLOCK
            pub = self._pubs[key_expr] = self.session.declare_publisher(key_expr, congestion_control=cc, express=True)
        pub.put(payload)
        self.published += 1

    def close(self) -> None:
        if self.session is None:
            return
        for d in list(self._pubs.values()) + self._decls:
            try:
                d.undeclare()
            except Exception:  # noqa: BLE001 - closing anyway
                pass
        self._pubs.clear()
        self._decls = []
        close_session(self.session)
        self.session = None
