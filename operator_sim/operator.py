"""The Zenoh shell around :class:`operator_sim.human.HumanModel`, and around the one person of a
fleet (:class:`operator_sim.person.Person`, :class:`FleetOperator`).

Subscribes to ``flipteam/<vehicle>/decision`` and ``.../state``; validates every sample with an
:class:`arbiter.wire.protocol.Inbox` (refusals are counted, never acted on); answers EVERY accepted
decision with an Intent for that step (``idle`` too, so a lockstep arbiter never waits for a
timeout) and, when the human holds authority for the step, a Setpoint u = K_k x_hat on
``.../operator/setpoint``. The setpoint is put before the intent, but Zenoh does not order samples
across keys at the receiver: match them by (episode, k).
Declares the liveliness token ``flipteam/<vehicle>/operator/alive`` after its subscribers, so a
peer that sees the token can start sending decisions. Without a response delay a decision is
answered on the Zenoh thread that delivers it (one thread switch less per control step); with
one, samples are queued to the thread that called :meth:`OperatorNode.run`, which answers when
the delay is up. ``run`` returns when ``stop`` is set or ``duration`` has passed and always
closes the session.

A fleet (:class:`FleetOperator`): one session, one :class:`OperatorNode` per vehicle, one
:class:`Desk` (one lock, one delay queue). With a person, every node's answer is the person's
(:class:`Seat`), and after every answer, and at least once a second, the person's state goes out as
a :class:`arbiter.wire.protocol.Person` on every vehicle's ``flipteam/<v>/person`` (when it
changed: :meth:`operator_sim.person.View.shape`).
"""

from __future__ import annotations

import heapq
import queue
import sys
import threading
import time
from dataclasses import dataclass, field

import zenoh

from arbiter.wire import protocol as P
from arbiter.io.zenoh_session import ZenohOptions, close_session, on_zenoh_thread, open_session

from .human import HumanModel
from .person import Person

REFRESH = 1.0  # [s] the person's state is published at least this often (docs/wire.md)


@dataclass
class Stats:
    decisions: int = 0
    intents: dict = field(default_factory=lambda: {"override": 0, "request-handoff": 0, "idle": 0})
    spontaneous: int = 0
    setpoints: int = 0
    errors: int = 0  # accepted decisions the model could not answer (k outside 1..L, wrong n)


class Desk:
    """The decisions of one or more nodes waiting out the response delay, and the loop that answers
    them (:meth:`serve`, on the thread that runs it). ``lock``: the nodes' Inboxes, stats, the heap
    and a person's state, shared by Zenoh's threads and the loop. ``tick``: called under the lock at
    every turn of the loop (at most 50 ms apart), with the unix time."""

    def __init__(self, response_delay: float = 0.0, tick=None, clock=time.time):
        self.response_delay = float(response_delay)
        self.tick = tick
        self.clock = clock
        self.lock = threading.Lock()
        self.queue: queue.SimpleQueue = queue.SimpleQueue()  # (node, raw, key, t_recv)
        self.heap: list = []  # (due monotonic, order, node, decision) with a response delay
        self.order = 0

    def defer(self, node: "OperatorNode", d: P.Decision) -> None:
        self.order += 1
        heapq.heappush(self.heap, (time.monotonic() + self.response_delay, self.order, node, d))

    def serve(self, stop: threading.Event, duration: float | None) -> None:
        t_end = None if duration is None else time.monotonic() + duration
        while not stop.is_set():
            now_m = time.monotonic()
            if t_end is not None and now_m >= t_end:
                break
            with self.lock:
                while self.heap and self.heap[0][0] <= now_m:
                    _, _, node, d = heapq.heappop(self.heap)
                    node._answer(d)
                if self.tick is not None:
                    self.tick(self.clock())
                timeout = 0.05
                if self.heap:
                    timeout = min(timeout, max(0.0, self.heap[0][0] - now_m))
            if t_end is not None:
                timeout = min(timeout, max(0.0, t_end - now_m))
            try:
                node, *item = self.queue.get(timeout=timeout)
            except queue.Empty:
                continue
            with self.lock:
                node._receive(*item)


class Seat:
    """The person's place at one vehicle: what an :class:`OperatorNode` asks for an answer."""

    def __init__(self, person: Person):
        self.person = person

    def respond_to(self, decision: P.Decision, now: float):
        return self.person.respond_to(decision, now)


class BoardSeat:
    """The lockstep person's place at one vehicle (:class:`operator_sim.person.LockstepPerson`):
    ``nodes`` the fleet's nodes by vehicle, which answer together once the step's board is whole."""

    def __init__(self, person, nodes: dict):
        self.person, self.nodes = person, nodes

    @property
    def seed(self) -> str:
        return "the fleet's"


class OperatorNode:
    """One simulated operator for one vehicle. ``response_delay``: seconds between receiving a
    decision and answering it (the human's reaction time), unless a shared ``desk`` is given
    (a fleet's: its delay). ``human``: a HumanModel, or the :class:`Seat` of a fleet's person.
    ``role``: the sender id's prefix. ``on_answer``: called under the desk's lock after every
    answer, with the unix time. ``clock``: unix time source."""

    def __init__(self, human: HumanModel | Seat, vehicle: str, zenoh_options: ZenohOptions, *,
                 response_delay: float = 0.0, max_age: float = 2.0, future_tolerance: float = 0.5,
                 log=None, clock=time.time, desk: Desk | None = None, role: str = "operator", on_answer=None):
        self.human = human
        self.keys = P.VehicleKeys(vehicle)
        self.options = zenoh_options
        self.desk = Desk(response_delay, clock=clock) if desk is None else desk
        self.response_delay = self.desk.response_delay
        self.inbox = P.Inbox(vehicle, max_age=max_age, future_tolerance=future_tolerance,
                             kinds=(P.Decision, P.State))
        self.outbox = P.Outbox(vehicle, P.new_sender_id(role))
        self.stats = Stats()
        self.log = log  # callable(str) or None
        self.clock = clock
        self.on_answer = on_answer
        self._pubs = None
        self._decls: list = []

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        item = (sample.payload.to_bytes(), str(sample.key_expr), self.clock())
        if self.response_delay > 0:
            self.desk.queue.put((self, *item))  # answered later by the desk's thread
            return
        # No reaction time: answer on Zenoh's receiving thread (on_zenoh_thread); a hand-off to
        # ours would add a thread switch to every control step of a lockstep loop.
        with self.desk.lock:
            self._receive(*item)

    def _say(self, text: str) -> None:
        if self.log is not None:
            self.log(text)

    def attach(self, s: zenoh.Session) -> None:
        """Declare the publishers, then the subscriptions, then the liveliness token on ``s``
        (a session of its own, or one shared by the operators of a fleet)."""
        self._pubs = (s.declare_publisher(self.keys.operator_intent,
                                          congestion_control=zenoh.CongestionControl.BLOCK, express=True),
                      s.declare_publisher(self.keys.operator_setpoint,
                                          congestion_control=zenoh.CongestionControl.BLOCK, express=True))
        # Decisions only: a decision carries x_hat, and State (every step) is for displays; taking
        # it too would cost this process a second sample per step.
        self._decls = [s.declare_subscriber(self.keys.decision, on_zenoh_thread(self._on_sample)),
                       s.liveliness().declare_token(self.keys.operator_alive)]

    def detach(self) -> None:
        for d in reversed(self._decls):
            d.undeclare()
        self._decls = []

    def run(self, stop: threading.Event, duration: float | None = None,
            ready: threading.Event | None = None) -> Stats:
        """Open the session, serve until ``stop`` or ``duration`` s, close. Raises
        :class:`arbiter.io.zenoh_session.ZenohSetupError` if the session cannot be opened."""
        s = open_session(self.options)
        try:
            self.attach(s)
            self._say(f"operator {self.keys.vehicle}: alive as {self.outbox.sender} "
                      f"({where(self.options)}; seed {self.human.seed})")
            if ready is not None:
                ready.set()
            self.desk.serve(stop, duration)
            self.detach()
        finally:
            close_session(s)
        return self.stats

    def _receive(self, raw: bytes, key_expr: str, t_recv: float) -> None:
        """Validate one sample; answer a decision now, or after the response delay."""
        msg = self.inbox.receive(raw, key_expr, t_recv)
        if isinstance(msg, P.Refusal):
            self._say(f"refused ({msg}): {self.inbox.last_detail}")
            return
        if not isinstance(msg, P.Decision):
            return
        self.stats.decisions += 1
        if self.response_delay > 0:
            self.desk.defer(self, msg)
        else:
            self._answer(msg)

    def _answer(self, d: P.Decision) -> None:
        now = self.clock()  # the person's time of the answer is its messages' stamp
        try:
            if isinstance(self.human, BoardSeat):  # the lockstep person: every vehicle's answer at once
                for dd, r in self.human.person.hear(d):
                    self.human.nodes[dd.vehicle]._send(dd, r, now)
                return
            r = self.human.respond_to(d, now) if isinstance(self.human, Seat) else self.human.respond_to(d)
        except ValueError as exc:
            # Cannot model this step (scenario mismatch): still answer, idle, so nobody waits.
            self.stats.errors += 1
            self._say(f"decision k={d.k}: {exc}; answering idle")
            r = None
        self._send(d, r, now)

    def _send(self, d: P.Decision, r, now: float) -> None:
        """The answer ``r`` (None: idle) to decision ``d``: the setpoint if the human holds, the intent."""
        pub_intent, pub_setpoint = self._pubs
        if r is not None and r.holds_authority:
            pub_setpoint.put(P.encode(self.outbox.make(
                P.Setpoint, k=d.k, episode=d.episode, stamp=now, u=list(r.u), source="operator")))
            self.stats.setpoints += 1
        intent, pi_H, spont = ("idle", 0, False) if r is None else (r.intent, r.pi_H, r.spontaneous)
        pub_intent.put(P.encode(self.outbox.make(
            P.Intent, k=d.k, episode=d.episode, stamp=now, intent=intent, pi_H=pi_H, spontaneous=spont)))
        self.stats.intents[intent] = self.stats.intents.get(intent, 0) + 1  # also the console's "release"
        self.stats.spontaneous += int(spont)
        if self.on_answer is not None:
            self.on_answer(now)

    def summary(self) -> str:
        st = self.stats
        refused = {k: v for k, v in self.inbox.refusals.items() if v}
        return (f"operator {self.keys.vehicle}: {st.decisions} decisions, intents {st.intents}"
                f" ({st.spontaneous} spontaneous), {st.setpoints} setpoints,"
                f" {st.errors} unanswerable, refused {refused or 0}")


class FleetOperator:
    """The operators of a fleet in one Zenoh session: one node per vehicle, one :class:`Desk`.
    ``person``: None for one independent HumanModel per vehicle (the nodes' own); else the one
    person answering every node (their humans are its :class:`Seat`), whose state this publishes
    on each vehicle's ``flipteam/<v>/person`` (:meth:`publish`)."""

    def __init__(self, nodes: list[OperatorNode], zenoh_options: ZenohOptions, desk: Desk, *,
                 person: Person | None = None, log=None):
        self.nodes, self.options, self.desk, self.person, self.log = nodes, zenoh_options, desk, person, log
        self.lockstep = None  # the lockstep person (build_lockstep), else None
        self.published = 0
        self._shape = None
        self._t_published = float("-inf")
        self._person_pubs: list = []
        if person is not None:
            desk.tick = self.publish
            for node in nodes:
                node.on_answer = self.publish

    @classmethod
    def build(cls, humans: dict[str, HumanModel], zenoh_options: ZenohOptions, *, person: Person | None = None,
              response_delay: float = 0.0, max_age: float = 2.0, log=None, clock=time.time) -> "FleetOperator":
        """The fleet of ``humans`` (vehicle -> HumanModel), answered by ``person`` if given."""
        desk = Desk(response_delay, clock=clock)
        role = "operator" if person is None else f"person-{person.person_id}"
        nodes = [OperatorNode(humans[v] if person is None else Seat(person), v, zenoh_options,
                              max_age=max_age, log=log, clock=clock, desk=desk, role=role) for v in humans]
        return cls(nodes, zenoh_options, desk, person=person, log=log)

    @classmethod
    def build_lockstep(cls, person, zenoh_options: ZenohOptions, *, max_age: float = 2.0, log=None,
                       clock=time.time) -> "FleetOperator":
        """The fleet answered by the lockstep person (:class:`operator_sim.person.LockstepPerson`):
        no response delay (each step's answers go out as its board is whole), no person's state
        published (the arbiters compute it from their board)."""
        desk, by_vehicle = Desk(0.0, clock=clock), {}
        seat = BoardSeat(person, by_vehicle)
        nodes = [OperatorNode(seat, v, zenoh_options, max_age=max_age, log=log, clock=clock, desk=desk,
                              role=f"person-{person.person_id}") for v in person.fleet]
        by_vehicle.update({n.keys.vehicle: n for n in nodes})
        fleet = cls(nodes, zenoh_options, desk, log=log)
        fleet.lockstep = person
        return fleet

    def publish(self, now: float, force: bool = False) -> None:
        """The person's state on every vehicle's key, if it changed or :data:`REFRESH` has passed
        (under the desk's lock: Zenoh's threads answer too)."""
        view = self.person.view(now)
        shape = view.shape()
        if not force and shape == self._shape and now - self._t_published < REFRESH:
            return
        self._shape, self._t_published = shape, now
        pe = self.person
        pending = [P.Request(vehicle=v, since=since, value=value) for v, since, value in view.pending]
        for node, pub in zip(self.nodes, self._person_pubs):
            episode, k = pe.heard[node.keys.vehicle]
            pub.put(P.encode(node.outbox.make(
                P.Person, k=k, episode=episode, stamp=now, person=pe.person_id, fleet=pe.fleet,
                activity=view.activity, holding=view.holding, attending=view.attending, switch_to=view.switch_to,
                switch_until=view.switch_until, switch_time=pe.switch_time, pending=pending)))
            self.published += 1

    def run(self, stop: threading.Event, duration: float | None = None,
            ready: threading.Event | None = None) -> None:
        """Open the session, attach every node (the person's publishers first), serve until
        ``stop`` or ``duration`` s, close."""
        s = open_session(self.options)
        try:
            if self.person is not None:
                self._person_pubs = [s.declare_publisher(n.keys.person, congestion_control=zenoh.CongestionControl.BLOCK)
                                     for n in self.nodes]
            for node in self.nodes:
                node.attach(s)
            if self.person is not None:
                with self.desk.lock:
                    self.publish(self.desk.clock(), force=True)
            vehicles = [n.keys.vehicle for n in self.nodes]
            who = (f"one person {self.lockstep.person_id} on the lockstep board, switch {self.lockstep.switch} steps"
                   if self.lockstep is not None else "one human per vehicle" if self.person is None else
                   f"one person {self.person.person_id}, switch time {self.person.switch_time:g} s")
            if self.log is not None:
                self.log(f"operator fleet {vehicles[0]}..{vehicles[-1]} ({len(vehicles)} vehicles, {who}): "
                         f"alive ({where(self.options)})")
            if ready is not None:
                ready.set()
            self.desk.serve(stop, duration)
            for node in self.nodes:
                node.detach()
        finally:
            close_session(s)

    def summary(self) -> str:
        lines = [n.summary() for n in self.nodes]
        if self.lockstep is not None:
            st = self.lockstep.stats
            lines.append(f"person {self.lockstep.person_id} (lockstep board): {st.takes} takes, {st.switches} switches, "
                         f"{st.contention} calls unanswered")
        if self.person is not None:
            st = self.person.stats
            lines.append(f"person {self.person.person_id}: {st.takes} takes, {st.switches} switches, "
                         f"{st.releases} releases, {st.contention} calls found busy, {st.disowned} disowned, "
                         f"{self.published} states published")
        return "\n".join(lines)


def where(options: ZenohOptions) -> str:
    """The startup line's account of the session: mode and endpoints."""
    return f"{options.mode}; connect {list(options.connect)}, listen {list(options.listen)}"


def stderr_log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)
