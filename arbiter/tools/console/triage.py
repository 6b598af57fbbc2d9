"""The console's fleet view (issue 26 section 3): where the person's attention is worth most.

Each vehicle's arbiter publishes with its decision for step k the value of the person's attention
(:attr:`arbiter.wire.protocol.Decision.attention`: the expected cost a takeover now saves against
autonomy, from the value functions of Theorem 1); the person answering the fleet publishes its
state (:class:`arbiter.wire.protocol.Person` on ``flipteam/<v>/person``: where it is, and the
calls pending in its own order). :func:`rank` orders the vehicles, and it is the only place the
order is computed: :class:`Triage` sends the pages the rows in that order (a ``fleet`` message at
every decision and every change of the person's state) and the page shows them as they come.

Sans-I/O apart from the lock: ``now`` (unix time) is the caller's; nothing here reads a clock.
"""

from __future__ import annotations

import threading
from typing import Any

import msgspec

from arbiter.wire import protocol as P

# [s] A vehicle's last decision older than this has no value any more (its arbiter is silent:
# it is ranked with the vehicles that publish none); and a person not heard for this long is
# unknown (docs/wire.md, "The person of a fleet": a copy at least once a second, max_age 2 s).
SILENT = 2.0
# [s] Another person's (or another copy's) sender is adopted only after this silence of the one
# shown, as the console adopts a new arbiter (bridge.ARBITER_SILENCE).
PERSON_SILENCE = 3.0


def rank(values: dict[str, float | None], fleet: list[str]) -> list[str]:
    """The vehicles of ``fleet`` in triage order: those with a value of attention first, the
    largest first ("where your takeover saves most"); then those without (their arbiter publishes
    none, or is silent); ties, and the vehicles without a value among themselves, by their place
    in ``fleet`` (v1, v2, ..., v10: the console's order, not the string order)."""
    place = {v: i for i, v in enumerate(fleet)}

    def key(v: str):
        a = values.get(v)
        return (0, -a, place[v]) if a is not None else (1, 0.0, place[v])
    return sorted(fleet, key=key)


def calls(d: P.Decision) -> bool:
    """A decision that calls for the person: regime override or handoff under A (docs/wire.md)."""
    return d.authority == "A" and d.regime in ("override", "handoff")


def attention_of(d: P.Decision) -> float | None:
    a = d.attention
    return None if a is msgspec.UNSET else float(a)


class _Lane:
    """What the fleet view keeps of one vehicle: its last decision (and when it was heard), the
    start of its unbroken run of calls, and whether its last state says the safety pilot holds H."""

    __slots__ = ("decision", "t_heard", "calling_since", "pilot", "gone")

    def __init__(self):
        self.decision: P.Decision | None = None
        self.t_heard = 0.0
        self.calling_since: float | None = None
        self.pilot = False
        self.gone = False  # discovery: its arbiter's token went (the row is kept, silent)


class Triage:
    """The fleet view's state and its ``fleet`` messages. ``push(message)``: sends one message to
    every page (called under this object's lock, so that the pages get the messages in ``seq``
    order)."""

    def __init__(self, fleet: list[str], push):
        self.fleet = list(fleet)
        self.push = push
        self.lanes = {v: _Lane() for v in self.fleet}
        self.person: P.Person | None = None
        self.t_person = 0.0
        self._shape = None
        self.seq = 0
        self._lock = threading.Lock()

    def add(self, vehicle: str, place, now: float) -> None:
        """Discovery: a vehicle joins the fleet at its place (``place``: the sort key of the
        fleet's order, discovery.fleet_key), and the pages get the rows with it."""
        with self._lock:
            if vehicle not in self.lanes:
                self.lanes[vehicle] = _Lane()
                self.fleet = sorted([*self.fleet, vehicle], key=place)
                self._send(now)

    def mark_gone(self, vehicle: str, gone: bool, now: float) -> None:
        """Discovery: the vehicle's arbiter token went (``gone``) or is back; its row is kept."""
        with self._lock:
            lane = self.lanes[vehicle]
            if lane.gone != gone:
                lane.gone = gone
                self._send(now)

    def decision(self, d: P.Decision, now: float) -> None:
        with self._lock:
            lane = self.lanes[d.vehicle]
            if calls(d):
                # The run goes on while each decision calls (an episode's end breaks it).
                prev = lane.decision
                if lane.calling_since is None or prev is None or prev.episode != d.episode:
                    lane.calling_since = d.stamp
            else:
                lane.calling_since = None
            lane.decision, lane.t_heard = d, now
            self._send(now)

    def state(self, s: P.State) -> None:
        with self._lock:
            self.lanes[s.vehicle].pilot = s.authority == "H" and s.source == "pilot"

    def person_state(self, p: P.Person, now: float) -> None:
        """A copy of the person's state (one arrives per vehicle): shown when it changed."""
        with self._lock:
            self.person, self.t_person = p, now
            shape = (p.person, p.activity, p.holding, p.attending, p.switch_to, p.switch_until,
                     tuple((r.vehicle, r.since, r.value) for r in p.pending))
            if shape != self._shape:
                self._shape = shape
                self._send(now)

    def snapshot(self, now: float) -> dict[str, Any]:
        """The rows as they are, for a page that joins (its seq is the last one sent: a page that
        has it or a later one keeps its own). The pages get rows at every decision otherwise, and
        a fleet whose vehicles publish none yet (discovered from their tokens) would show none."""
        with self._lock:
            return self.message(now)

    def _send(self, now: float) -> None:
        self.seq += 1
        self.push(self.message(now))

    def message(self, now: float) -> dict[str, Any]:
        """The rows in :func:`rank`'s order, and the person (None when not heard for :data:`SILENT`)."""
        person = self.person if self.person is not None and now - self.t_person <= SILENT else None
        place = {} if person is None else {r.vehicle: (i + 1, r.since) for i, r in enumerate(person.pending)}
        values, rows = {}, {}
        for v, lane in self.lanes.items():
            d = lane.decision
            silent = d is None or now - lane.t_heard > SILENT or lane.gone
            values[v] = None if silent else attention_of(d)
            queued = place.get(v)
            rows[v] = {
                "vehicle": v, "episode": None if d is None else d.episode, "k": None if d is None else d.k,
                "authority": None if d is None else d.authority, "pilot": lane.pilot,
                "attention": values[v], "silent": silent, "gone": lane.gone,
                "calling": not silent and calls(d),
                # The person's own account of the call when it lists it, else the arbiter's (the
                # stamp of the first decision of the run).
                "since": queued[1] if queued else (None if silent else lane.calling_since),
                "pending": queued[0] if queued else None,
                "person": None if person is None else _where(person, v)}
        out = {"type": "fleet", "seq": self.seq, "now": now, "rows": [rows[v] for v in rank(values, self.fleet)],
               "person": None}
        if person is not None:
            out["person"] = {"person": person.person, "activity": person.activity, "holding": person.holding,
                             "attending": person.attending, "switch_to": person.switch_to,
                             "switch_until": person.switch_until, "sender": person.sender, "seq": person.seq,
                             "pending": [{"vehicle": r.vehicle, "since": r.since, "value": r.value}
                                         for r in person.pending]}
        return out


def _where(p: P.Person, v: str) -> str:
    """Where the person is, for vehicle ``v``: flying it, switching to it, attending it, or ''."""
    if p.holding == v:
        return "flying"
    if p.switch_to == v:
        return "switching here"
    return "attending" if p.attending == v else ""


class PersonInbox:
    """The person's state on one vehicle's ``person`` key: the protocol's Inbox (kinds Person only),
    then one sender, the first ``person-...`` heard, while it is heard (another after
    :data:`PERSON_SILENCE` of its silence). :meth:`receive` returns the message, or the refusal
    reason (an Inbox reason, or ``foreign-sender``), counted in :attr:`refusals`."""

    def __init__(self, vehicle: str):
        self.inbox = P.Inbox(vehicle, kinds=(P.Person,))
        self.refusals = self.inbox.refusals
        self.refusals.setdefault("foreign-sender", 0)
        self.sender: str | None = None
        self.t_sender = 0.0
        self.last_detail = ""
        self._lock = threading.Lock()

    def receive(self, raw: bytes, key_expr: str, now: float) -> P.Person | str:
        with self._lock:
            msg = self.inbox.receive(raw, key_expr, now)
            if isinstance(msg, P.Refusal):
                self.last_detail = self.inbox.last_detail
                return msg.value
            if msg.sender == self.sender or (msg.sender.startswith("person-") and (
                    self.sender is None or now - self.t_sender > PERSON_SILENCE)):
                self.sender, self.t_sender = msg.sender, now
                return msg
            self.refusals["foreign-sender"] += 1
            self.last_detail = f"person state from {msg.sender}, not the person's {self.sender}"
            return "foreign-sender"
