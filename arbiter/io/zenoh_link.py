"""The arbiter's Zenoh shell: samples and liveliness changes in -> core events; Publish actions
out. A callback stamps each sample with its arrival time, queues it and wakes the service loop
(a byte on ``wake_fd``, unless a wake-up is already on its way); decoding and validation are the
core's, so refusals are counted and recorded.

Embedded by default: the arbiter's own peer session listens on a loopback endpoint and the
operator connects to it, no router needed; ``--connect`` joins a router instead (fleets, docker).
"""

from __future__ import annotations

import functools
import os
import queue
import threading
import time

import zenoh

from ..wire import protocol as P
from ..core.events import Liveliness, Sample
from .zenoh_session import ZenohOptions, close_session, on_zenoh_thread, open_session

#: how long a primary waits for Zenoh to say whether the lease is held before its first event
#: (immediate with no peer; a round trip through a router)
LEASE_PROBE_S = 1.0
#: how long after the lease went a client looks whether its router went with it
CUT_OFF_S = 0.05
#: how long a standby cut off from its router waits once it is back before it asks for the lease
#: again: the active arbiter, cut off too, may still be reconnecting (zenoh's retry: about a second)
REJOIN_S = 3.0
#: how long the cores of a fleet's lockstep board wait at the start for every board vehicle's arbiter
#: (its token, declared after its subscriptions): a request put before a subscription is known is lost
#: for it, and its board would wait for that request for ever (seen through a router: 2 runs in 4)
BOARD_S = 60.0
#: how long a primary that connects to peers waits for one of them first (a loaded host took over
#: a second): a lone primary whose peers are all down starts this much later
PEERS_S = 5.0


class ZenohLink:
    """One Zenoh session for the arbiter of one or many vehicles: per vehicle, subscriptions to
    ``operator/*`` and ``autonomy/*`` data and to the operator's liveliness token (with history,
    so a token declared before us is seen), and the arbiter's own token. Events are queued as
    ``(vehicle, event)`` for :meth:`receive`.

    ``roles``: the vehicles with a lease (issue 27, :mod:`arbiter.core.standby`), ``primary`` or
    ``standby``: their active arbiter's stream (state, decision, episode: another session's only)
    is subscribed to, and :meth:`set_role` holds the lease's token while the core is active, or
    watches the lease (and holds ``arbiter/standby`` while ready) while it follows. A primary asks
    Zenoh whether the lease is held before its first event: if it is, that is its first event."""

    def __init__(self, options: ZenohOptions, vehicles, wake_fd: int | None = None, clock=time.time,
                 roles: dict[str, str] | None = None, persons=(), board=()):
        vehicles = [vehicles] if isinstance(vehicles, str) else list(vehicles)
        self.keys = {v: P.VehicleKeys(v) for v in vehicles}
        # the vehicles whose core reads the fleet's person (issue 26, `--person`): its state subscribed to
        persons = set(persons)
        self.persons = [v for v in vehicles if v in persons]
        # the fleet's lockstep board (issue 26, `--board`): every vehicle's request, to each of our
        # cores but the one of that vehicle (its own entry is filed by the core itself)
        self.board = list(board)
        self.roles = dict(roles or {})
        self._held: dict[str, list] = {}  # vehicle -> [role, its declarations, ready]: "active" | "standby" | "held"
        self._cut_off: set[str] = set()  # following vehicles whose lease went with the router (_on_lease)
        self._back: float | None = None  # since when the router is back (monotonic), for recheck
        self.options = options
        self.clock = clock
        self.wake_fd = wake_fd
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        # A byte is on its way to wake the loop, which has not drained the queue since: a
        # callback need not write another (one write, and one wake-up, for a burst of samples).
        self._wake_pending = False
        self.session = None
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._decls: list = []
        self._keyexprs: list = []  # zenoh.KeyExpr, undeclared by the session
        self.published = 0

    def open(self) -> None:
        s = self.session = open_session(self.options)
        if "primary" in self.roles.values():
            self._connected(s)
        for vehicle, role in self.roles.items():  # first: the answer is the core's first event
            self._held[vehicle] = ["none", [], False]
            keys = self.keys[vehicle]
            if role == "primary" and any(
                    r.ok is not None for r in s.liveliness().get(keys.arbiter_active, timeout=LEASE_PROBE_S)):
                self._held[vehicle][0] = "held"  # the core yields on this
                self._deliver(vehicle, Liveliness(now=self.clock(), key=keys.arbiter_active, alive=True))
        for vehicle, keys in self.keys.items():
            # The keys the subscriptions below are for, declared in this session: Zenoh keeps the
            # route of a sample on a declared key; on any other key it matches the sample against
            # every subscription of the session, each time (O(vehicles) per sample: at 200
            # vehicles 74 us of CPU per sample against 17.6 us, bench/zenoh_routes.py). The
            # subscriptions stay wildcards, so a sample on another key is still refused and
            # counted by the core.
            self._keyexprs += [s.declare_keyexpr(k) for k in keys.inputs]
            on_sample = functools.partial(self._on_sample, vehicle)
            self._decls += [s.declare_subscriber(k, on_zenoh_thread(on_sample)) for k in keys.input_subscriptions]
            if vehicle in self.persons:
                self._keyexprs.append(s.declare_keyexpr(keys.person))
                self._decls.append(s.declare_subscriber(keys.person, on_zenoh_thread(on_sample)))
            self._decls.append(s.liveliness().declare_subscriber(
                keys.operator_alive, on_zenoh_thread(functools.partial(self._on_alive, vehicle)), history=True))
        for w in self.board:
            self._keyexprs.append(s.declare_keyexpr(P.key(w, "request")))
            self._decls.append(s.declare_subscriber(P.key(w, "request"),
                                                    on_zenoh_thread(functools.partial(self._on_board, w))))
        for keys in self.keys.values():
            self._decls.append(s.liveliness().declare_token(keys.arbiter_alive))
        for vehicle, role in self.roles.items():
            keys, on_sample = self.keys[vehicle], functools.partial(self._on_sample, vehicle)
            # the active arbiter's stream; not our own puts (a core that is active ignores the rest)
            self._decls += [s.declare_subscriber(k, on_zenoh_thread(on_sample), allowed_origin=zenoh.Locality.REMOTE)
                            for k in (keys.state, keys.decision, keys.episode)]
            # the standby's token: an active core that was stopped steps back if one is there (Silence)
            self._decls.append(s.liveliness().declare_subscriber(
                keys.arbiter_standby, on_zenoh_thread(functools.partial(self._on_alive, vehicle)), history=True))
            if role == "primary":
                self.set_role(vehicle, True)  # the lease was free (held: the core's answer first)
        if self.board:
            self._await_board(s)

    def _await_board(self, s) -> None:
        """Until the arbiter of every vehicle of the board is alive, up to BOARD_S (then on: its
        requests are waited for by the cores, as a late arbiter's would be)."""
        want, end = [P.key(w, "arbiter/alive") for w in self.board], time.monotonic() + BOARD_S
        while want and time.monotonic() < end:  # one key at a time: an ACL admits the fleet's keys, no wildcard
            want = [k for k in want if not any(r.ok is not None for r in s.liveliness().get(k, timeout=1.0))]
            if want:
                time.sleep(0.05)

    def _connected(self, s) -> None:
        """A peer that connects to others: until one of them is connected (up to PEERS_S), or
        the lease's answer would be the answer of nobody. (A peer's ``open`` returns before its
        connections are made; a client's once its router is connected; a peer that only listens
        has no one to ask.)"""
        if self.options.mode != "peer" or not self.options.connect:
            return
        end = time.monotonic() + PEERS_S
        while not list(s.info.peers_zid()) and time.monotonic() < end:
            time.sleep(0.005)

    def set_role(self, vehicle: str, active: bool, ready: bool = False) -> None:
        """The lease's token while the core is ``active``; else the lease watched (with its history:
        a token held already is seen) and, while ``ready``, the standby's token."""
        held, want = self._held.get(vehicle), "active" if active else "standby"
        if held is None or held[0] == want and (active or held[2] == ready):
            return
        if held[0] == "held" and active:
            return  # the core has not yet had the lease's answer
        keys, lv = self.keys[vehicle], self.session.liveliness()
        if held[0] != want:
            for d in held[1]:
                d.undeclare()
            held[1] = [lv.declare_token(keys.arbiter_active)] if active else [
                lv.declare_subscriber(keys.arbiter_active, on_zenoh_thread(functools.partial(self._on_lease, vehicle)),
                                      history=True)]
            held[0], held[2] = want, False
        if not active and ready != held[2]:
            if ready:
                held[1].append(lv.declare_token(keys.arbiter_standby))
            else:
                held[1].pop().undeclare()
            held[2] = ready

    def _wake(self) -> None:
        if self.wake_fd is not None and not self._wake_pending:
            self._wake_pending = True
            try:
                os.write(self.wake_fd, b"z")
            except (BlockingIOError, OSError):  # the pipe is full: the loop is awake anyway
                pass

    def _on_sample(self, vehicle: str, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        self._deliver(vehicle, Sample(now=self.clock(), key=str(sample.key_expr), payload=sample.payload.to_bytes()))

    def _on_board(self, sender: str, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        ev = Sample(now=self.clock(), key=str(sample.key_expr), payload=sample.payload.to_bytes())
        for vehicle in self.keys:
            if vehicle != sender:
                self.queue.put((vehicle, ev))
        self._wake()

    def _on_lease(self, vehicle: str, sample: zenoh.Sample) -> None:
        """The lease, watched by a following core. A client whose router is gone sees every token go
        at once, the lease's too, while the active arbiter may fly on: that is not the lease's loss,
        and the core is not told (:meth:`recheck` asks again once the router is back). Which it is
        shows a moment later (measured: the router is still listed when the callback runs, and gone
        a few ms after): the loss is told after CUT_OFF_S unless the router went."""
        if sample.kind == zenoh.SampleKind.PUT or self.options.mode != "client":
            self._cut_off.discard(vehicle)
            self._on_alive(vehicle, sample)
            return
        key = str(sample.key_expr)

        def told() -> None:
            if self.session is None:
                return
            if not list(self.session.info.routers_zid()):
                self._cut_off.add(vehicle)  # and the core judges no silence: the active's stream is cut off too
                self._deliver(vehicle, Liveliness(now=self.clock(), key=self.keys[vehicle].arbiter_alive, alive=False))
            else:
                self._deliver(vehicle, Liveliness(now=self.clock(), key=key, alive=False))

        timer = threading.Timer(CUT_OFF_S, told)
        timer.daemon = True
        timer.start()

    def recheck(self) -> None:
        """Due at 1 Hz (the loop's HEARTBEAT turns): a following core cut off from its router is told
        the lease's state once the router is back: held (the history's PUT comes too), or gone."""
        if not self._cut_off:
            return
        if not list(self.session.info.routers_zid()):
            self._back = None
            return
        now = time.monotonic()
        self._back = now if self._back is None else self._back
        if now - self._back < REJOIN_S:
            return  # the active arbiter's session reconnects too, at its own pace
        for vehicle in list(self._cut_off):
            self._cut_off.discard(vehicle)
            self._deliver(vehicle, Liveliness(now=self.clock(), key=self.keys[vehicle].arbiter_alive, alive=True))
            key = self.keys[vehicle].arbiter_active
            held = any(r.ok is not None for r in self.session.liveliness().get(key, timeout=LEASE_PROBE_S))
            self._deliver(vehicle, Liveliness(now=self.clock(), key=key, alive=held))

    def _on_alive(self, vehicle: str, sample: zenoh.Sample) -> None:
        self._deliver(vehicle, Liveliness(now=self.clock(), key=str(sample.key_expr),
                                          alive=sample.kind == zenoh.SampleKind.PUT))

    def _deliver(self, vehicle: str, ev) -> None:
        self.queue.put((vehicle, ev))
        self._wake()

    def receive(self) -> list:
        """``(vehicle, event)`` pairs queued so far."""
        # Cleared before the queue is drained: a sample queued after this point either is
        # drained below or writes its own wake-up byte.
        self._wake_pending = False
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
            cc = zenoh.CongestionControl.DROP if key_expr.endswith("/diagnostics") else zenoh.CongestionControl.BLOCK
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
        for ke in self._keyexprs:
            try:
                self.session.undeclare(ke)
            except Exception:  # noqa: BLE001 - closing anyway
                pass
        for held in self._held.values():
            for d in held[1]:
                try:
                    d.undeclare()
                except Exception:  # noqa: BLE001 - closing anyway
                    pass
        self._pubs.clear()
        self._held.clear()
        self._decls, self._keyexprs = [], []
        close_session(self.session)
        self.session = None
