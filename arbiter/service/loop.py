"""The arbiter service's loop, a thin I/O shell around the cores (:mod:`arbiter.core.arbitration`);
``flipteam arbiter``'s command line, wiring and exit report are :mod:`.command`'s.

One thread runs the loop: ``epoll`` on the MAVLink sockets and a wake pipe (Zenoh callbacks
enqueue and write one byte), then every event, in arrival order, goes through its vehicle's
``core.handle``; the event and its actions are recorded (``--record``, before they are carried
out: a crash never loses the record of a setpoint sent) and the actions carried out: the vehicle's
at once, the publications once every event of the wake-up has been handled, so that a setpoint
never waits behind Zenoh (:meth:`Service._execute`). A Tick is
fed when a core's next deadline passes (:class:`Deadlines`). HEARTBEAT to each vehicle at 1 Hz,
the vehicles' turns spread over the second (:class:`Rounds`).
(Handling Zenoh samples on Zenoh's own thread, under a lock, saved a thread switch per step
for one vehicle but starved that thread behind the loop's MAVLink work with many: a lock is not
fair. One thread and one queue are.)
"""

from __future__ import annotations

import heapq
import os
import select
import sys
import threading
import time

from ..core.events import Note, Publish, Tick  # not core.arbitration: `--help` must not load scipy

PROG = "flipteam arbiter"


def log(text: str) -> None:
    """The service's log line on stderr."""
    print(f"{PROG}: {text}", file=sys.stderr, flush=True)



class Deadlines:
    """The cores' next deadlines, earliest first: a heap, O(log N) per change and per look. (A scan of
    every core at every wake-up made a fleet's cost grow as N^2.) A deadline that moves later is not
    pushed again: the lane's earlier entry stays, as a reminder, and when it comes first it is
    replaced by the lane's deadline then. A fleet's telemetry deadline moves later at every sample:
    pushed each time, as before issue 27, the heap took a push and a stale pop per event."""

    def __init__(self):
        self.at: dict[int, float | None] = {}  # lane index -> its current deadline
        self._queued: dict[int, float] = {}  # lane index -> its earliest entry in the heap (<= its deadline)
        self._heap: list[tuple[float, int]] = []

    def set(self, i: int, deadline: float | None) -> None:
        if self.at.get(i) == deadline:
            return
        self.at[i] = deadline
        if deadline is not None and ((q := self._queued.get(i)) is None or deadline < q):
            self._queued[i] = deadline
            heapq.heappush(self._heap, (deadline, i))

    def first(self) -> float | None:
        heap, at, queued = self._heap, self.at, self._queued
        while heap:
            t, i = heap[0]
            if queued.get(i) != t:  # superseded by an earlier entry of the lane's
                heapq.heappop(heap)
                continue
            d = at.get(i)
            if d == t:
                return t
            if d is None:  # the lane has no deadline now
                heapq.heappop(heap)
                del queued[i]
            else:  # a reminder: the lane's deadline moved later since
                heapq.heapreplace(heap, (d, i))
                queued[i] = d
        return None

    def pop_due(self, now: float) -> list[int]:
        """The lanes whose deadline has passed, in deadline order; their deadlines are cleared."""
        due = []
        while (d := self.first()) is not None and d <= now:
            i = heapq.heappop(self._heap)[1]
            self.at[i] = None
            del self._queued[i]
            due.append(i)
        return due


class Rounds:
    """Once-a-period work for each of ``n`` lanes (the HEARTBEAT to the vehicle and the count of its
    strangers, issue 14), spread over the period: lane i's turn at ``t0 + (i + m n) period / n``.
    Done for all lanes at once, it made one long wake-up every second, and the steps that came in
    meanwhile waited behind it. A loop late by more than a period does each lane once and
    goes on from ``now`` (no burst to catch up)."""

    def __init__(self, n: int, period: float, t0: float):
        self.n, self.gap = n, period / n
        self.next_at = t0  # the next lane's turn
        self._i = 0  # the next lane

    def due(self, now: float) -> list[int]:
        """The lanes whose turn came by ``now``, in turn order."""
        lanes = []
        while self.next_at <= now and len(lanes) < self.n:
            lanes.append(self._i)
            self._i = (self._i + 1) % self.n
            self.next_at += self.gap
        if self.next_at <= now:
            self.next_at = now + self.gap
        return lanes


class Lane:
    """One vehicle of the service: its core, its MAVLink link and its recording. ``follow``: the
    core's lease and followed stream (:mod:`arbiter.core.standby`; None: a core alone)."""

    def __init__(self, core, mav, recorder=None):
        self.core, self.mav, self.recorder = core, mav, recorder
        self.index = 0  # in the service's lanes
        self.finished = core.done
        self.follow = getattr(core, "follow", None)

    @property
    def sends(self) -> bool:
        """The core is active: a standby sends the vehicle nothing, not even a HEARTBEAT."""
        return self.follow is None or self.follow.active


class Service:
    """The loop: see the module docstring. One process may serve many vehicles (``lanes``):
    one core and one MAVLink link each, one Zenoh session for all."""

    def __init__(self, lanes, zen, log=log, progress=True):
        self.lanes = list(lanes)
        self.by_vehicle = {lane.core.keys.vehicle: lane for lane in self.lanes}
        self.zen = zen
        self.log, self.progress = log, progress
        self.handle_times: list[float] = []
        self.events = 0
        self.worst_handle = 0.0
        self.outgoing: list = []  # the Publish actions of this wake-up, published at its end
        self.notes: list[str] = []  # its log lines, written after them
        # Each core's next deadline, refreshed when that core has handled an event (only its own
        # events move it): the loop must not ask every core at every wake-up of a large fleet.
        self.deadlines = Deadlines()
        for i, lane in enumerate(self.lanes):
            lane.index = i
            self.deadlines.set(i, lane.core.next_deadline())
        self.running = sum(not lane.core.done for lane in self.lanes)  # cores not done

    @property
    def done(self) -> bool:
        return self.running == 0

    def _stats(self) -> dict:
        t = sorted(self.handle_times)
        self.handle_times = []
        pct = (lambda q: round(t[min(len(t) - 1, int(q * len(t)))] * 1e6, 1)) if t else (lambda q: None)
        return {"events": self.events, "handle_p50_us": pct(0.5), "handle_p99_us": pct(0.99),
                "frames_in": sum(lane.mav.frames_in for lane in self.lanes),
                "frames_out": sum(lane.mav.frames_out for lane in self.lanes),
                "frames_passed": sum(lane.mav.frames_passed for lane in self.lanes), "published": self.zen.published,
                "vehicles": len(self.lanes)}

    def _execute(self, lane, actions) -> None:
        """The vehicle's actions at once, the publications once the wake-up's events (then its Ticks)
        are handled, and the log lines after them (:meth:`_publish`): a step's setpoint goes to its
        vehicle before the step's decision and state go on Zenoh, and before another vehicle's event
        of the same wake-up is handled. The recording keeps the core's order (replay compares it);
        only the carrying out is reordered."""
        for a in actions:
            if isinstance(a, Publish):
                self.outgoing.append(a)
            elif isinstance(a, Note):
                if self.progress:
                    self.notes.append(a.text if len(self.lanes) == 1 else f"{lane.core.keys.vehicle}: {a.text}")
            else:
                lane.mav.execute(a)

    def _publish(self) -> None:
        """The wake-up's publications, in the order the cores made them, then its log lines (the
        cores' notes, an episode's line among them): an episode's summary comes just before the
        next episode's first decision, which must not wait for the line to be written."""
        for a in self.outgoing:
            self.zen.publish(a.key, a.payload)
        self.outgoing.clear()
        for text in self.notes:
            self.log(text)
        self.notes.clear()

    def _lease(self, lane) -> None:
        """The lease's token while the core is active, the standby's while it is ready (issue 27)."""
        self.zen.set_role(lane.core.keys.vehicle, lane.follow.active, lane.follow.ready)

    def feed(self, lane, ev) -> None:
        # every event of every vehicle comes here (60 a vehicle-second in a fleet): no call that
        # is not needed (most samples cause no action), the core looked up once
        core, clock = lane.core, time.perf_counter
        t0 = clock()
        actions = core.handle(ev)
        dt = clock() - t0
        self.handle_times.append(dt)
        if dt > self.worst_handle:
            self.worst_handle = dt
        self.events += 1
        computed = core.compute.take() if core.compute.entries else ()
        if lane.recorder is not None:
            lane.recorder.write(ev, actions, computed)
        if actions:
            self._execute(lane, actions)
        if lane.follow is not None:
            self._lease(lane)
        self.deadlines.set(lane.index, core.next_deadline())
        if not lane.finished and core.done:
            lane.finished = True
            self.running -= 1

    def run(self, stop: threading.Event, duration: float | None = None) -> None:
        wake_r, wake_w = os.pipe()
        os.set_blocking(wake_r, False)
        os.set_blocking(wake_w, False)
        self.zen.wake_fd = wake_w
        try:
            self.zen.open()
            for lane in self.lanes:
                if lane.follow is not None:
                    self._lease(lane)
            self._loop(stop, duration, wake_r)
        finally:
            self.zen.close()
            for lane in self.lanes:
                lane.mav.close()
                if lane.recorder is not None:
                    lane.recorder.close()
            os.close(wake_r)
            os.close(wake_w)

    def _loop(self, stop, duration, wake_r) -> None:
        sys.setswitchinterval(0.0005)  # Zenoh's threads get the GIL soon to enqueue a sample
        by_fd = {lane.mav.fileno(): lane for lane in self.lanes}
        # epoll: the cost of a wake-up is O(ready sockets), not O(N) as with select (Linux; poll()
        # elsewhere, which takes milliseconds)
        epoll = hasattr(select, "epoll")
        poller, scale = (select.epoll(), 1.0) if epoll else (select.poll(), 1000.0)
        for fd in (*by_fd, wake_r):
            poller.register(fd, select.POLLIN)
        end = None if duration is None else time.monotonic() + duration
        beats = Rounds(len(self.lanes), 1.0, time.monotonic())
        # The loop's own figures for the Ticks (_stats: O(vehicles)), computed at most every 0.1 s:
        # a fleet's ticks are spread over the second, and one computation per tick grew as N^2.
        stats, stats_t = None, float("-inf")
        try:
            while not stop.is_set() and not self.done:
                mono = time.monotonic()
                if end is not None and mono >= end:
                    break
                events = []
                turns = beats.due(mono)
                if turns and self.zen.roles:
                    self.zen.recheck()  # a standby cut off from its router: the lease asked again
                for i in turns:
                    lane = self.lanes[i]
                    if lane.sends:
                        lane.mav.heartbeat()
                    events += [(lane, ev) for ev in lane.mav.strangers()]  # counted at 1 Hz (issue 14)
                timeout = min(0.2, beats.next_at - mono)
                first = self.deadlines.first()
                if first is not None:
                    timeout = min(timeout, first - time.time())
                if events:
                    timeout = 0.0
                woken = False  # by a Zenoh callback: its samples are queued
                for fd, _ in poller.poll(max(0.0, timeout) * scale):
                    if fd == wake_r:
                        woken = True
                        try:
                            os.read(wake_r, 4096)
                        except BlockingIOError:
                            pass
                        continue
                    lane = by_fd[fd]
                    # One datagram per readiness: epoll is level-triggered, so a socket with
                    # more waiting is reported again at once. Draining each socket would cost
                    # a recv that fails (EAGAIN) per datagram when, as in a fleet, one is waiting,
                    # and would let a flooded link hold up the others.
                    events += [(lane, ev) for ev in lane.mav.receive(1)]
                if woken:  # a sample queued without a byte is drained with the one that wrote it (ZenohLink.receive)
                    events += [(self.by_vehicle[v], ev) for v, ev in self.zen.receive()]
                if len(events) > 1:
                    events.sort(key=lambda pair: pair[1].now)  # stable: arrival order across the links
                for lane, ev in events:
                    self.feed(lane, ev)
                if self.outgoing or self.notes:
                    self._publish()  # before the Ticks: a decision does not wait for the diagnostics
                now = time.time()
                due = self.deadlines.pop_due(now)
                if due:
                    if now - stats_t >= 0.1:
                        stats, stats_t = self._stats(), now
                    for i in due:
                        self.feed(self.lanes[i], Tick(now=now, stats=stats))
                    self._publish()
            for lane in self.lanes:  # the strangers of the last second, counted (issue 14)
                for ev in lane.mav.strangers():
                    self.feed(lane, ev)
            self._publish()
        finally:
            if epoll:
                poller.close()
