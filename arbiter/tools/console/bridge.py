"""The console's two sides: Zenoh (the arbiter's keys of one vehicle, and the operator's answers)
and the browser (one WebSocket per page), and the rules between them.

Zenoh side. One session; subscribers on the vehicle's ``state``, ``decision``, ``alert``,
``diagnostics`` and ``episode`` keys, each sample validated by a
:class:`arbiter.core.protocol.Inbox` (refusals counted) and pushed to every page. While a page
flies the vehicle (the *pilot*), an :class:`operator_sim.operator.OperatorNode` answering with
the person's inputs (:class:`.pilot.Person`) is attached to the session: it holds the operator's
liveliness token and answers every decision on the Zenoh thread that delivers it, whatever the
browser is doing. The token exists only while a pilot page is connected and alive: when the page
closes, its WebSocket is lost or it stops reporting for ``page_timeout`` (frozen), the node is
detached, the token goes, and the arbiter's operator-lost rule gives autonomy the authority at
once (a failsafe if the person held it).

Browser side. The first page is the pilot, if no other operator holds the vehicle's token; every
other page is read-only and is told so. Every page message is parsed by :func:`.pilot.parse`;
what is refused (malformed, unknown vehicle, out of range, from a read-only page, a WebSocket
from another origin) is counted in :attr:`Console.refused` and never reaches Zenoh.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
from collections import deque
from typing import Any

import msgspec
import zenoh

from arbiter.core import protocol as P
from arbiter.io.zenoh_session import ZenohOptions, close_session, on_zenoh_thread, open_session
from operator_sim.operator import OperatorNode

from .pilot import REFUSALS, Input, Person, Select, parse

SHOWN = (P.State, P.Decision, P.Alert, P.Diagnostics, P.Episode)
QUEUE = 512  # messages waiting for one page; the oldest are dropped beyond (a page that lags)


class Page:
    """One WebSocket: its role and its queue of outgoing messages."""

    def __init__(self, ws, role: str):
        self.ws, self.role = ws, role  # pilot | viewer | lapsed
        self.queue: deque[str] = deque(maxlen=QUEUE)
        self.ready = asyncio.Event()


class _Answerer:
    """What the OperatorNode calls for each decision: the person's answer, shown to the pages."""

    def __init__(self, console: "Console"):
        self.console = console

    def respond_to(self, decision):
        r = self.console.person.respond_to(decision)
        self.console.answered(decision, r)
        return r


class Console:
    def __init__(self, vehicle: str, zopts: ZenohOptions, *, model, target: float, u_limit: float,
                 page_timeout: float = 0.25, log=None):
        self.vehicle = P.validate_vehicle(vehicle)
        self.keys = P.VehicleKeys(vehicle)
        self.zopts = zopts
        self.model, self.target = model, float(target)
        self.u_limit, self.page_timeout = float(u_limit), float(page_timeout)
        self.log = log
        self.person = Person(u_limit)
        self.inbox = P.Inbox(vehicle, kinds=SHOWN)
        self.refused: dict[str, int] = {r: 0 for r in REFUSALS}
        self.counters = {"pages": 0, "samples": 0, "answers": 0, "dropped": 0, "pilot_lapses": 0}
        self.pages: set[Page] = set()
        self.pilot: Page | None = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self.session: zenoh.Session | None = None
        self.node: OperatorNode | None = None
        self._lock = threading.Lock()  # pilot/node changes: the event loop and the watchdog
        self._subs: list = []
        self._answers: dict[tuple[int, int], float] = {}  # (episode, k) -> the person's u_k
        self._decisions: dict[tuple[int, int], P.Decision] = {}  # (episode, k): the last few

    # ------------------------------------------------------------------ Zenoh

    def open(self) -> None:
        self.session = s = open_session(self.zopts)
        for k in (self.keys.state, self.keys.decision, self.keys.alert, self.keys.diagnostics, self.keys.episode):
            self._subs.append(s.declare_subscriber(k, on_zenoh_thread(self._on_sample)))

    def close(self) -> None:
        with self._lock:
            self._detach()
        for sub in self._subs:
            sub.undeclare()
        if self.session is not None:
            close_session(self.session)

    def other_operator(self) -> bool:
        """Another operator holds the vehicle's liveliness token (a second console, operator_sim)."""
        replies = self.session.liveliness().get(self.keys.operator_alive, timeout=1.0)
        return any(r.ok is not None for r in replies)

    def _attach(self) -> None:
        node = OperatorNode(_Answerer(self), self.vehicle, self.zopts, log=self.log)
        node.attach(self.session)
        self.node = node

    def _detach(self) -> None:
        if self.node is not None:
            self.node.detach()
            self.counters["answers"] += self.node.stats.decisions
            self.node = None
        self.person.let_go()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        msg = self.inbox.receive(sample.payload.to_bytes(), str(sample.key_expr), time.time())
        if isinstance(msg, P.Refusal):
            return  # counted by the inbox
        self.counters["samples"] += 1
        kind = msg.__struct_config__.tag
        out = [{"type": kind, "data": msgspec.to_builtins(msg)}]
        if isinstance(msg, P.Decision):
            # Step k's decision comes before step k's state, which says who applied u_{k-1}.
            self._decisions[(msg.episode, msg.k)] = msg
            while len(self._decisions) > 4:
                self._decisions.pop(next(iter(self._decisions)))
        elif isinstance(msg, P.State) and msg.k > 1:
            out.append(self._applied(msg))
        self.push(*out)

    def _applied(self, state: P.State) -> dict[str, Any]:
        """Who applied u_{k-1} and what it was: alpha_k is who held authority for step k - 1; the
        person's u is what the console answered, autonomy's is W_{k-1} x_hat_{k-1} (eq. 2's
        internal gain; with external autonomy it is the gain's, not the process's)."""
        k, e = state.k - 1, state.episode
        u = None
        if state.authority == "H":
            u = self._answers.get((e, k))
        else:
            d = self._decisions.get((e, k))
            if d is not None and 1 <= k <= self.model.L:
                u = float((self.model.W[k - 1] @ d.x_hat)[0])
        return {"type": "applied", "episode": e, "k": k, "by": state.authority, "u": u}

    def answered(self, decision: P.Decision, r) -> None:
        """The OperatorNode answered ``decision`` with the person's ``r``: keep u_k, tell the pages."""
        if r.u is not None:
            self._answers[(decision.episode, decision.k)] = r.u[0]
            while len(self._answers) > 1024:
                self._answers.pop(next(iter(self._answers)))
        self.push({"type": "answer", "episode": decision.episode, "k": decision.k, "intent": r.intent,
                   "holds": r.holds_authority, "u": None if r.u is None else r.u[0]})

    # ------------------------------------------------------------------ pages

    def push(self, *messages: dict[str, Any]) -> None:
        """Queue messages to every page (from any thread)."""
        loop = self.loop
        if loop is None or not self.pages:
            return
        texts = [json.dumps(m, separators=(",", ":")) for m in messages]
        try:
            loop.call_soon_threadsafe(self._fanout, texts)
        except RuntimeError:
            pass  # the loop is closing

    def _fanout(self, texts: list[str]) -> None:
        for page in list(self.pages):
            for t in texts:
                if len(page.queue) == page.queue.maxlen:
                    self.counters["dropped"] += 1
                page.queue.append(t)
            page.ready.set()

    def refuse(self, reason: str) -> None:
        self.refused[reason] += 1

    def hello(self, page: Page, why: str = "") -> dict[str, Any]:
        return {"type": "hello", "vehicle": self.vehicle, "vehicles": [self.vehicle], "role": page.role,
                "why": why, "u_limit": self.u_limit, "target": self.target, "L": self.model.L,
                "page_timeout": self.page_timeout}

    def join(self, page_ws, other_operator: bool) -> Page:
        """A page connected: the pilot if the vehicle has no operator yet (``other_operator``: the
        answer of :meth:`other_operator`, asked off the event loop), else read-only."""
        self.counters["pages"] += 1
        with self._lock:
            why = ""
            if self.pilot is not None:
                role, why = "viewer", "read-only: another tab flies this vehicle"
            elif other_operator:
                role, why = "viewer", "read-only: another operator flies this vehicle"
            else:
                role = "pilot"
            page = Page(page_ws, role)
            if role == "pilot":
                self.person.let_go()
                self.person.t_heard = time.monotonic()  # the page has the page_timeout to report
                self.pilot = page
                self._attach()
            self.pages.add(page)
        page.queue.append(json.dumps(self.hello(page, why)))
        page.ready.set()
        return page

    def leave(self, page: Page) -> None:
        with self._lock:
            self.pages.discard(page)
            if self.pilot is page:
                self.pilot = None
                self._detach()

    def receive(self, page: Page, raw: str | bytes) -> None:
        msg = parse(raw, self.u_limit)
        if isinstance(msg, str):
            self.refuse(msg)
        elif isinstance(msg, Select):
            if msg.vehicle != self.vehicle:
                self.refuse("unknown-vehicle")
        elif isinstance(msg, Input):
            if page is not self.pilot:
                self.refuse("read-only")
            else:
                # Three attribute stores, read by the Zenoh thread: at worst one answer pairs
                # the new key state with the old u, both of them the person's.
                self.person.update(msg, time.monotonic())

    def watch(self, stop: threading.Event, period: float = 0.02) -> None:
        """The watchdog: a pilot page silent for ``page_timeout`` (frozen) loses the vehicle."""
        while not stop.wait(period):
            with self._lock:
                page = self.pilot
                if page is None or self.person.fresh(time.monotonic(), self.page_timeout):
                    continue
                self.pilot = None
                page.role = "lapsed"
                self._detach()
                self.counters["pilot_lapses"] += 1
            if self.log is not None:
                self.log(f"console {self.vehicle}: the page stopped reporting for {self.page_timeout:g} s: "
                         f"authority ended")
            msg = self.hello(page, "the page stopped answering: authority ended; reload to fly")
            loop = self.loop
            if loop is not None:
                loop.call_soon_threadsafe(self._to_page, page, json.dumps(msg))

    def _to_page(self, page: Page, text: str) -> None:
        page.queue.append(text)
        page.ready.set()

    def status(self) -> dict[str, Any]:
        node = self.node
        return {"vehicle": self.vehicle, "pilot": self.pilot is not None, "refused": dict(self.refused),
                "zenoh_refused": {r: n for r, n in self.inbox.refusals.items() if n},
                "counters": dict(self.counters), "answering": node is not None,
                "intents": dict(node.stats.intents) if node is not None else {}}
