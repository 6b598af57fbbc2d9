"""The console's two sides: Zenoh (the arbiter's keys of each vehicle, and the operator's answers)
and the browser (one WebSocket per page), and the rules between them.

Zenoh side. One session; per vehicle (:class:`ConsoleVehicle`) subscribers on its ``state``,
``decision``, ``alert``, ``diagnostics`` and ``episode`` keys, each sample validated by a
:class:`arbiter.wire.protocol.Inbox`, then held to the vehicle's arbiter
(:meth:`ConsoleVehicle.admit`: one sender, and an ``x_hat`` of the scenario's length; refusals
counted) and pushed to the pages that view that vehicle. While a page flies a vehicle (its *pilot*), an :class:`operator_sim.operator.OperatorNode`
answering with the person's inputs (:class:`.pilot.Person`) is attached to the session: it holds
the vehicle's operator liveliness token and answers every decision on the Zenoh thread that
delivers it, whatever the browser is doing. The token exists only while the pilot page is
connected, alive and viewing the vehicle: when the page closes, its WebSocket is lost, it turns to
another vehicle or it stops reporting for ``page_timeout`` (frozen), the node is detached, the
token goes, and the arbiter's operator-lost rule gives autonomy the authority at once (a failsafe
if the person held it).

Browser side. A page views one vehicle at a time (the fleet's selector). The first page on a
vehicle is its pilot, if no other operator holds the vehicle's token; every other page on it is
read-only and is told so. Every page message is parsed by :func:`.pilot.parse`; what is refused
(malformed, unknown vehicle, out of range, from a read-only page, a WebSocket from another
origin) is counted in :attr:`Console.refused` and never reaches Zenoh.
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

from arbiter.wire import protocol as P
from arbiter.io.zenoh_session import ZenohOptions, close_session, on_zenoh_thread, open_session
from operator_sim.operator import OperatorNode

from .pilot import REFUSALS, Input, Person, Select, parse
from .discovery import Discovery, fleet_key
from .triage import PersonInbox, Triage

SHOWN = (P.State, P.Decision, P.Alert, P.Diagnostics, P.Episode)
QUEUE = 512  # messages waiting for one page; the oldest are dropped beyond (a page that lags)
# The Zenoh side's own refusals, beyond the protocol Inbox's: a sample of another sender than the
# vehicle's arbiter, and a state or decision whose x_hat is not the scenario's length.
ZENOH_REFUSALS = ("foreign-sender", "x_hat-length")
# Seconds without a sample of the arbiter the console shows before it adopts another one: the
# arbiter publishes its state at every step (10 Hz) and diagnostics at 1 Hz, so this silence means
# it is gone, and its restart (a new sender id) is shown after at most this long.
ARBITER_SILENCE = 3.0
LAPSED = "the page stopped answering: authority ended; reload to fly"


class Queries:
    """The Zenoh queries in flight (``with queries:`` around each; each holds a thread of the
    default pool for up to 1 s) and the most there were at once, for /status."""

    def __init__(self):
        self.in_flight = self.peak = 0

    def __enter__(self):
        self.in_flight += 1  # on the event loop only: no lock
        self.peak = max(self.peak, self.in_flight)

    def __exit__(self, *exc):
        self.in_flight -= 1

    def status(self) -> dict[str, int]:
        return {"in_flight": self.in_flight, "peak": self.peak}


class Page:
    """One WebSocket: the vehicle it views, its role there, its queue of outgoing messages."""

    def __init__(self, ws, lane: "ConsoleVehicle"):
        self.ws, self.lane = ws, lane
        self.role = "viewer"  # pilot | viewer | lapsed
        self.queue: deque[str] = deque(maxlen=QUEUE)
        # Discovery: the latest "vehicles" message not yet sent, sent before the queue (app.py).
        # Not queued: a lagging page's queue drops its oldest, and the roster is sent only when it
        # changes, so a dropped one would leave the selector without a vehicle until the next change.
        self.roster: str | None = None
        self.ready = asyncio.Event()
        # The page's turn to another vehicle being answered (app.py: one at a time per page), and
        # the vehicle it asked for since, if any (the latest select wins).
        self.turning: asyncio.Task | None = None
        self.wanted: str | None = None


class _ArbiterInbox(P.Inbox):
    """The protocol's Inbox, then :meth:`ConsoleVehicle.admit`: only the vehicle's arbiter, with an x_hat of
    the scenario's length. Given to the pilot's OperatorNode too, so that a forged decision is
    neither shown nor answered. :meth:`receive` returns None for what ``admit`` refuses (counted
    here under its reason): the OperatorNode ignores what is neither a Refusal nor a Decision,
    without the log line per sample a Refusal gets (a forger's flood would fill stderr)."""

    def __init__(self, lane: "ConsoleVehicle", kinds: tuple[type, ...]):
        super().__init__(lane.vehicle, kinds=kinds)
        self.lane = lane
        self.refusals.update(dict.fromkeys(ZENOH_REFUSALS, 0))

    def receive(self, raw: bytes, key_expr: str, now: float):
        msg = super().receive(raw, key_expr, now)
        if isinstance(msg, P.Refusal):
            return msg
        why = self.lane.admit(msg, now)
        if why is None:
            return msg
        self.refusals[why] += 1
        return None


class _Answerer:
    """What the OperatorNode calls for each decision: the person's answer, shown to the pages."""

    def __init__(self, lane: "ConsoleVehicle"):
        self.lane = lane

    def respond_to(self, decision):
        r = self.lane.person.respond_to(decision)
        self.lane.answered(decision, r)
        return r


class ConsoleVehicle:
    """The console's side of one vehicle: its keys, its inbox, the person who may fly it and the node
    answering for them (held as ``lane`` and ``Console.lanes``)."""

    def __init__(self, console: "Console", vehicle: str):
        self.console = console
        self.vehicle = P.validate_vehicle(vehicle)
        self.keys = P.VehicleKeys(vehicle)
        self.person = Person(console.u_limit)
        self.inbox = _ArbiterInbox(self, SHOWN)
        self.person_inbox = PersonInbox(self.vehicle)  # the fleet's person (triage.py), its sender pinned too
        self._inbox_lock = threading.Lock()  # the five subscribers' callbacks may run on several Zenoh threads
        self.gone = False  # discovery: its arbiter's liveliness token went (discovery.py)
        self.arbiter: str | None = None  # the sender id of the arbiter shown (ConsoleVehicle.admit)
        self._t_arbiter = 0.0  # when it was last heard (unix time)
        self._pin_lock = threading.Lock()  # admit: the subscribers' threads and the pilot node's
        self._told: set[str] = set()  # the refusal reasons already logged once
        self.pilot: Page | None = None
        self.node: OperatorNode | None = None
        self.answers = 0  # decisions answered by the nodes detached so far
        self._answers: dict[tuple[int, int], float] = {}  # (episode, k) -> the person's u_k
        self._decisions: dict[tuple[int, int], P.Decision] = {}  # (episode, k): the last few
        self._subs: list = []

    def subscribe(self, s: zenoh.Session) -> None:
        for k in (self.keys.state, self.keys.decision, self.keys.alert, self.keys.diagnostics, self.keys.episode):
            self._subs.append(s.declare_subscriber(k, on_zenoh_thread(self._on_sample)))
        if self.console.triage is not None:
            self._subs.append(s.declare_subscriber(self.keys.person, on_zenoh_thread(self._on_person)))

    def unsubscribe(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._subs = []

    def other_operator(self) -> bool:
        """Another operator holds the vehicle's liveliness token (a second console, operator_sim)."""
        replies = self.console.session.liveliness().get(self.keys.operator_alive, timeout=1.0)
        return any(r.ok is not None for r in replies)

    def attach(self, page: Page) -> None:
        self.person.let_go()
        self.person.t_heard = time.monotonic()  # the page has the page_timeout to report
        self.pilot, page.role = page, "pilot"
        node = OperatorNode(_Answerer(self), self.vehicle, self.console.zopts, log=self.console.log)
        node.inbox = _ArbiterInbox(self, node.inbox.kinds)  # a forged decision is not answered either
        node.attach(self.console.session)
        self.node = node

    def detach(self) -> None:
        self.pilot = None
        if self.node is not None:
            self.node.detach()
            self.answers += self.node.stats.decisions
            self.node = None
        self.person.let_go()

    def admit(self, msg: P.Message, now: float) -> str | None:
        """None if ``msg`` (valid for the protocol) is the vehicle's arbiter's, else why not (one of
        :data:`ZENOH_REFUSALS`).

        The sender is pinned: the Inbox accepts any peer's well-formed messages, so without this
        anyone on the Zenoh network could show the person decisions and states as the arbiter's,
        and have the pilot's node answer them. The console shows the first sender with the
        arbiter's role (``arbiter-<hex>``, :func:`arbiter.wire.protocol.new_sender_id`) and refuses
        every other while it is heard; after :data:`ARBITER_SILENCE` of its silence the next one
        is adopted (an arbiter restarted draws a new id). A forger heard first is shown until it
        falls silent: the router's access control (docs/security.md) is what keeps others off the
        arbiter's keys; this keeps a stray or forged publisher from mixing into the arbiter's view.

        x_hat: ``_applied`` multiplies it by the scenario's gain; of another length (a console
        started with another --scenario than the arbiter's, or a forgery) it is refused here,
        not raised on Zenoh's thread, where it cost the state after it."""
        with self._pin_lock:
            if msg.sender == self.arbiter:
                self._t_arbiter = now
            elif msg.sender.startswith("arbiter-") and (self.arbiter is None
                                                         or now - self._t_arbiter > ARBITER_SILENCE):
                previous, self.arbiter, self._t_arbiter = self.arbiter, msg.sender, now
                self._say(f"console {self.vehicle}: showing arbiter {msg.sender}"
                          + (f" ({previous} silent for {ARBITER_SILENCE:g} s)" if previous else ""))
            else:
                return self._refused("foreign-sender", f"{type(msg).__name__} from {msg.sender}, "
                                     f"not the vehicle's arbiter {self.arbiter}")
        if isinstance(msg, (P.State, P.Decision)) and len(msg.x_hat) != self.console.model.n:
            return self._refused("x_hat-length", f"{type(msg).__name__} with an x_hat of length {len(msg.x_hat)}, "
                                 f"the scenario's is {self.console.model.n} (is --scenario the arbiter's?)")
        return None

    def _refused(self, why: str, detail: str) -> str:
        if why not in self._told:  # once per reason: the counts say how often (/status, the exit line)
            self._told.add(why)
            self._say(f"console {self.vehicle}: refused ({why}): {detail}")
        return why

    def _say(self, text: str) -> None:
        if self.console.log is not None:
            self.console.log(text)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        with self._inbox_lock:
            msg = self.inbox.receive(sample.payload.to_bytes(), str(sample.key_expr), time.time())
        if msg is None or isinstance(msg, P.Refusal):
            return  # counted by the inbox
        self.console.counters["samples"] += 1
        triage = self.console.triage
        if triage is not None and isinstance(msg, P.Decision):
            triage.decision(msg, time.time())
        elif triage is not None and isinstance(msg, P.State):
            triage.state(msg)
        out = [{"type": msg.__struct_config__.tag, "vehicle": self.vehicle, "data": msgspec.to_builtins(msg)}]
        if isinstance(msg, P.Decision):
            # Step k's decision comes before step k's state, which says who applied u_{k-1}.
            self._decisions[(msg.episode, msg.k)] = msg
            while len(self._decisions) > 4:
                self._decisions.pop(next(iter(self._decisions)))
        elif isinstance(msg, P.State) and msg.k > 1:
            out.append(self._applied(msg))
        self.console.push(self, *out)

    def _on_person(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        now = time.time()
        msg = self.person_inbox.receive(sample.payload.to_bytes(), str(sample.key_expr), now)
        if isinstance(msg, str):  # counted by the person's inbox; said once per reason
            self._refused(f"person {msg}", self.person_inbox.last_detail)
            return
        self.console.counters["samples"] += 1
        self.console.triage.person_state(msg, now)

    def _applied(self, state: P.State) -> dict[str, Any]:
        """Who applied u_{k-1} and what it was: alpha_k is who held authority for step k - 1; the
        person's u is what the console answered, autonomy's is W_{k-1} x_hat_{k-1} (the
        scenario's gain: with external autonomy it is the gain's, not the process's)."""
        k, e = state.k - 1, state.episode
        u, model = None, self.console.model
        if state.authority == "H":
            u = self._answers.get((e, k))
        else:
            d = self._decisions.get((e, k))
            if d is not None and 1 <= k <= model.L:
                u = float((model.W[k - 1] @ d.x_hat)[0])
        return {"type": "applied", "vehicle": self.vehicle, "episode": e, "k": k, "by": state.authority, "u": u}

    def answered(self, decision: P.Decision, r) -> None:
        """The OperatorNode answered ``decision`` with the person's ``r``: keep u_k, tell the pages."""
        if r.u is not None:
            self._answers[(decision.episode, decision.k)] = r.u[0]
            while len(self._answers) > 1024:
                self._answers.pop(next(iter(self._answers)))
        self.console.push(self, {"type": "answer", "vehicle": self.vehicle, "episode": decision.episode,
                                 "k": decision.k, "intent": r.intent, "holds": r.holds_authority,
                                 "u": None if r.u is None else r.u[0]})

    def status(self) -> dict[str, Any]:
        node = self.node
        return {"pilot": self.pilot is not None, "answering": node is not None,
                "answers": self.answers + (node.stats.decisions if node is not None else 0),
                "intents": dict(node.stats.intents) if node is not None else {},
                "arbiter": self.arbiter, "zenoh_refused": {r: n for r, n in self.inbox.refusals.items() if n},
                "person_refused": {r: n for r, n in self.person_inbox.refusals.items() if n}}


def checked(console, page: Page, raw: str | bytes) -> Input | str | None:
    """A page message through the rules every console applies (live or playback): refused and
    counted if it does not parse or names a vehicle not served; the vehicle a Select turns to;
    an Input for the caller to act on; None for nothing to do."""
    msg = parse(raw, console.u_limit)
    if isinstance(msg, str):
        console.refuse(msg)
    elif isinstance(msg, Select):
        if msg.vehicle not in console.lanes:
            console.refuse("unknown-vehicle")
        elif msg.vehicle != page.lane.vehicle or (page.turning is not None and not page.turning.done()):
            return msg.vehicle  # (while a turn is answered, back to this vehicle too: the latest wins)
    else:
        return msg
    return None


class Console:
    def __init__(self, vehicles: list[str], zopts: ZenohOptions, *, model, target: float, u_limit: float,
                 page_timeout: float = 0.25, log=None, discover: bool = False):
        """``discover``: no ``vehicles``; those whose arbiter token the session sees (discovery.py)."""
        self.zopts = zopts
        self.model, self.target = model, float(target)
        self.u_limit, self.page_timeout = float(u_limit), float(page_timeout)
        self.log = log
        # The fleet view (triage.py): with more than one vehicle, or discovering them.
        self.triage = Triage(list(vehicles), self._push_all) if len(vehicles) > 1 or discover else None
        self.discovery = Discovery(self) if discover else None
        self.roster = 0  # discovery: changes of the vehicles served (the pages keep the latest list)
        self.lanes = {v: ConsoleVehicle(self, v) for v in vehicles}
        self.vehicles = list(self.lanes)
        self.refused: dict[str, int] = {r: 0 for r in REFUSALS}
        self.counters = {"pages": 0, "samples": 0, "dropped": 0, "pilot_lapses": 0, "selections": 0}
        self.pages: set[Page] = set()
        self.queries = Queries()
        self.loop: asyncio.AbstractEventLoop | None = None
        self.session: zenoh.Session | None = None
        self._lock = threading.Lock()  # pilots and nodes: the event loop and the watchdog

    # ------------------------------------------------------------------ Zenoh

    def open(self) -> None:
        self.session = open_session(self.zopts)
        for lane in self.lanes.values():
            lane.subscribe(self.session)
        if self.discovery is not None:
            self.discovery.open(self.session)

    def add_vehicle(self, vehicle: str) -> None:
        """Discovery (its thread): serve ``vehicle`` from now on, in the fleet view and the selector."""
        lane = ConsoleVehicle(self, vehicle)
        self.triage.add(vehicle, fleet_key, time.time())  # before its first decision reaches it
        lane.subscribe(self.session)
        with self._lock:
            self.lanes = {**self.lanes, vehicle: lane}  # a new dict: the other threads iterate the old one
            self.vehicles = sorted(self.lanes, key=fleet_key)
        self._roster_changed()

    def mark_gone(self, vehicle: str, gone: bool) -> None:
        """Discovery: ``vehicle``'s arbiter token went (or is back): marked, nothing of it deleted."""
        lane = self.lanes[vehicle]
        if lane.gone == gone:
            return  # (a vehicle just added is not gone)
        lane.gone = gone
        self.say(f"console {vehicle}: " + ("gone (its arbiter's token went)" if gone else "back"))
        self.triage.mark_gone(vehicle, gone, time.time())
        self._roster_changed()

    def _roster_changed(self) -> None:
        with self._lock:
            self.roster += 1
            text = json.dumps(self.roster_message(), separators=(",", ":"))
        loop = self.loop
        if loop is None or not self.pages:
            return  # a page that joins later has the roster in its hello
        try:
            loop.call_soon_threadsafe(self._roster_all, text)
        except RuntimeError:
            pass  # the loop is closing

    def _roster_all(self, text: str) -> None:
        """The latest roster to every page, in its slot (:attr:`Page.roster`): never dropped, and
        one waiting is replaced by this later one (the page keeps the latest by its number)."""
        for page in list(self.pages):
            page.roster = text
            page.ready.set()

    def roster_message(self) -> dict[str, Any]:
        return {"type": "vehicles", "vehicles": self.vehicles, "roster": self.roster,
                "gone": [v for v, lane in self.lanes.items() if lane.gone], "discover": self.discovery is not None}

    def say(self, text: str) -> None:
        if self.log is not None:
            self.log(text)

    def close(self) -> None:
        if self.discovery is not None:
            self.discovery.close()
        with self._lock:
            for lane in self.lanes.values():
                lane.detach()
        for lane in self.lanes.values():
            lane.unsubscribe()
        if self.session is not None:
            close_session(self.session)

    def other_operator(self, vehicle: str) -> bool:
        return self.lanes[vehicle].other_operator()

    # ------------------------------------------------------------------ pages

    def push(self, lane: ConsoleVehicle, *messages: dict[str, Any]) -> None:
        """Queue messages to every page viewing ``lane``'s vehicle (from any thread)."""
        loop = self.loop
        if loop is None or not self.pages:
            return
        texts = [json.dumps(m, separators=(",", ":")) for m in messages]
        try:
            loop.call_soon_threadsafe(self._fanout, lane, texts)
        except RuntimeError:
            pass  # the loop is closing

    def _push_all(self, message: dict[str, Any]) -> None:
        """Queue ``message`` to every page, whatever vehicle it views (the fleet view)."""
        loop = self.loop
        if loop is None or not self.pages:
            return
        text = json.dumps(message, separators=(",", ":"))
        try:
            loop.call_soon_threadsafe(self._fanout_all, text)
        except RuntimeError:
            pass  # the loop is closing

    def _fanout_all(self, text: str) -> None:
        for page in list(self.pages):
            self._to_page(page, text)

    def _fanout(self, lane: ConsoleVehicle, texts: list[str]) -> None:
        for page in list(self.pages):
            if page.lane is lane:
                for t in texts:
                    self._to_page(page, t)

    def _to_page(self, page: Page, text: str) -> None:
        if len(page.queue) == page.queue.maxlen:
            self.counters["dropped"] += 1
        page.queue.append(text)
        page.ready.set()

    def refuse(self, reason: str) -> None:
        self.refused[reason] += 1

    def hello(self, page: Page, why: str = "") -> str:
        return json.dumps({**self.roster_message(), "type": "hello", "vehicle": page.lane.vehicle,
                           "role": page.role, "why": why, "u_limit": self.u_limit, "target": self.target,
                           "L": self.model.L, "page_timeout": self.page_timeout})

    def _take(self, page: Page, lane: ConsoleVehicle, other_operator: bool) -> None:
        """Put ``page`` on ``lane``: its pilot if the vehicle has no operator yet (``other_operator``:
        the answer of :meth:`ConsoleVehicle.other_operator`, asked off the event loop), else read-only."""
        with self._lock:
            old = page.lane
            if old.pilot is page:
                old.detach()  # turning to another vehicle lets go of this one
            lapsed = page.role == "lapsed"
            page.lane, page.role = lane, "lapsed" if lapsed else "viewer"
            why = ""
            if lapsed:  # its person may have walked away: only a reload says someone is there again
                why = LAPSED
            elif lane.pilot is not None:
                why = "read-only: another tab flies this vehicle"
            elif other_operator:
                why = "read-only: another operator flies this vehicle"
            else:
                lane.attach(page)
        self._to_page(page, self.hello(page, why))
        if self.triage is not None:  # the fleet view's rows now, not at the next decision of the fleet
            self._to_page(page, json.dumps(self.triage.snapshot(time.time()), separators=(",", ":")))

    def join(self, ws, vehicle: str, other_operator: bool) -> Page:
        self.counters["pages"] += 1
        page = Page(ws, self.lanes[vehicle])
        self.pages.add(page)
        self._take(page, page.lane, other_operator)
        return page

    def select(self, page: Page, vehicle: str, other_operator: bool) -> None:
        self.counters["selections"] += 1
        self._take(page, self.lanes[vehicle], other_operator)

    def leave(self, page: Page) -> None:
        with self._lock:
            self.pages.discard(page)
            if page.lane.pilot is page:
                page.lane.detach()

    def receive(self, page: Page, raw: str | bytes) -> str | None:
        """Act on one page message; the vehicle the page asks to turn to, if any (the caller
        asks :meth:`ConsoleVehicle.other_operator` off the event loop, then calls :meth:`select`)."""
        msg = checked(self, page, raw)
        if isinstance(msg, Input):
            if page.lane.pilot is not page:
                self.refuse("read-only")
            else:
                # Three attribute stores, read by the Zenoh thread: at worst one answer pairs
                # the new key state with the old u, both of them the person's.
                page.lane.person.update(msg, time.monotonic())
            return None
        return msg

    def watch(self, stop: threading.Event, period: float = 0.02) -> None:
        """The watchdog: a pilot page silent for ``page_timeout`` (frozen) loses its vehicle."""
        while not stop.wait(period):
            lapsed = []
            with self._lock:
                now = time.monotonic()
                for lane in self.lanes.values():
                    page = lane.pilot
                    if page is not None and not lane.person.fresh(now, self.page_timeout):
                        lane.detach()
                        page.role = "lapsed"
                        self.counters["pilot_lapses"] += 1
                        lapsed.append(page)
            for page in lapsed:
                if self.log is not None:
                    self.log(f"console {page.lane.vehicle}: the page stopped reporting for "
                             f"{self.page_timeout:g} s: authority ended")
                loop = self.loop
                if loop is not None:
                    text = self.hello(page, LAPSED)
                    loop.call_soon_threadsafe(self._to_page, page, text)

    def status(self) -> dict[str, Any]:
        out = {"vehicles": {v: lane.status() for v, lane in self.lanes.items()}, "refused": dict(self.refused),
               "counters": dict(self.counters), "pages": len(self.pages), "queries": self.queries.status(),
               "queued": max((len(p.queue) for p in list(self.pages)), default=0)}
        if self.discovery is not None:
            out["discovery"] = self.discovery.status()
        return out
