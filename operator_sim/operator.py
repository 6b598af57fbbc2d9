"""The Zenoh shell around :class:`operator_sim.human.HumanModel`.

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


@dataclass
class Stats:
    decisions: int = 0
    intents: dict = field(default_factory=lambda: {"override": 0, "request-handoff": 0, "idle": 0})
    spontaneous: int = 0
    setpoints: int = 0
    errors: int = 0  # accepted decisions the model could not answer (k outside 1..L, wrong n)


class OperatorNode:
    """One simulated operator for one vehicle. ``response_delay``: seconds between receiving a
    decision and answering it (the human's reaction time). ``clock``: unix time source."""

    def __init__(self, human: HumanModel, vehicle: str, zenoh_options: ZenohOptions, *,
                 response_delay: float = 0.0, max_age: float = 2.0, future_tolerance: float = 0.5,
                 log=None, clock=time.time):
        self.human = human
        self.keys = P.VehicleKeys(vehicle)
        self.options = zenoh_options
        self.response_delay = float(response_delay)
        self.inbox = P.Inbox(vehicle, max_age=max_age, future_tolerance=future_tolerance,
                             kinds=(P.Decision, P.State))
        self.outbox = P.Outbox(vehicle, P.new_sender_id("operator"))
        self.stats = Stats()
        self.log = log  # callable(str) or None
        self.clock = clock
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._lock = threading.Lock()  # the Inbox, the stats and the heap: Zenoh's thread and ours
        self._pending: list = []  # heap of (due monotonic, order, decision) with a response delay
        self._order = 0
        self._pubs = None
        self._decls: list = []

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        item = (sample.payload.to_bytes(), str(sample.key_expr), self.clock())
        if self.response_delay > 0:
            self._queue.put(item)  # answered later by the thread in run()
            return
        # No reaction time: answer on Zenoh's receiving thread (on_zenoh_thread); a hand-off to
        # ours would add a thread switch to every control step of a lockstep loop.
        with self._lock:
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
                      f"({self.options.mode}; connect {list(self.options.connect)}, "
                      f"listen {list(self.options.listen)}; seed {self.human.seed})")
            if ready is not None:
                ready.set()
            self._serve(stop, duration)
            self.detach()
        finally:
            close_session(s)
        return self.stats

    def _serve(self, stop, duration) -> None:
        t_end = None if duration is None else time.monotonic() + duration
        while not stop.is_set():
            now_m = time.monotonic()
            if t_end is not None and now_m >= t_end:
                break
            with self._lock:
                while self._pending and self._pending[0][0] <= now_m:
                    self._answer(heapq.heappop(self._pending)[2])
                timeout = 0.05
                if self._pending:
                    timeout = min(timeout, max(0.0, self._pending[0][0] - now_m))
            if t_end is not None:
                timeout = min(timeout, max(0.0, t_end - now_m))
            try:
                item = self._queue.get(timeout=timeout)
            except queue.Empty:
                continue
            with self._lock:
                self._receive(*item)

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
            self._order += 1
            heapq.heappush(self._pending, (time.monotonic() + self.response_delay, self._order, msg))
        else:
            self._answer(msg)

    def _answer(self, d: P.Decision) -> None:
        pub_intent, pub_setpoint = self._pubs
        try:
            r = self.human.respond_to(d)
        except ValueError as exc:
            # Cannot model this step (scenario mismatch): still answer, idle, so nobody waits.
            self.stats.errors += 1
            self._say(f"decision k={d.k}: {exc}; answering idle")
            r = None
        now = self.clock()
        if r is not None and r.holds_authority:
            pub_setpoint.put(P.encode(self.outbox.make(
                P.Setpoint, k=d.k, episode=d.episode, stamp=now, u=list(r.u), source="operator")))
            self.stats.setpoints += 1
        intent, pi_H, spont = ("idle", 0, False) if r is None else (r.intent, r.pi_H, r.spontaneous)
        pub_intent.put(P.encode(self.outbox.make(
            P.Intent, k=d.k, episode=d.episode, stamp=now, intent=intent, pi_H=pi_H, spontaneous=spont)))
        self.stats.intents[intent] = self.stats.intents.get(intent, 0) + 1  # also the console's "release"
        self.stats.spontaneous += int(spont)

    def summary(self) -> str:
        st = self.stats
        refused = {k: v for k, v in self.inbox.refusals.items() if v}
        return (f"operator {self.keys.vehicle}: {st.decisions} decisions, intents {st.intents}"
                f" ({st.spontaneous} spontaneous), {st.setpoints} setpoints,"
                f" {st.errors} unanswerable, refused {refused or 0}")


def stderr_log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)
