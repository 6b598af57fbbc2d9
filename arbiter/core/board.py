"""The fleet's lockstep board (issue 26, "live equals offline, episode by episode"): each vehicle's
core decides step k on the requests of every vehicle of the person's fleet at k, with exactly the
offline fleet's functions (:func:`arbiter.flipteam.person.decide`, ``advance``, ``resolve``, as
:func:`arbiter.evaluation.fleet.simulate_fleet_loop` calls them). Pure: no I/O, no clock.

``ArbiterConfig.board`` (``flipteam arbiter --board M``: the fleet v1..vM, in its order) turns it on,
with ``person`` the rule (``aware``: :data:`~arbiter.flipteam.person.AWARE`, ``blind``:
:data:`~arbiter.flipteam.person.BLIND`) and ``switch_time`` the person's switch S (whole steps of dt,
:func:`~arbiter.flipteam.person.switch_steps`). At step k the core:

1. computes its own entry, ``request(policy, autonomy, j, k, x_hat_k, alpha_k, person)`` (step 1 of
   :mod:`arbiter.flipteam.person`'s contract), and publishes it as a
   :class:`arbiter.wire.protocol.StepRequest` on ``flipteam/<v>/request``;
2. waits, not acting, until it holds the entry of every vehicle of the fleet for (episode, k): the
   board (the entries arrive as Zenoh samples, events like any other, recorded and replayed);
3. advances the person's state from the previous board to this one, ``advance(person, k - 1,
   alpha_{k-1}, alpha_k)`` (the authorities of every vehicle on the two boards: alpha_k is on the
   board of k), and decides ``decide(j, board, person, k, rule)``: step 2 of the contract.

So every core, in any process, computes the same person state from the same boards, and the
decision is the offline rule's, not a heuristic of its own. A step's board waits as long as it
takes (a lockstep plant waits for its setpoint too); the person state starts afresh at each
episode's k = 1, as the offline episodes do. The hard invariant (never H on two vehicles) is
checked by ``advance`` at every step: a violation is counted (``board/invariant``) and noted.
"""

from __future__ import annotations

from ..flipteam.person import (AWARE, BLIND, InvariantError, PersonState, Request, advance, decide,
                               may_take, request, resolve, switch_steps)
from ..flipteam.policy import Choice
from ..flipteam.regime import Regime
from ..wire import protocol as P
from .attention import Attention
from .events import Action, Note, Publish
from .sources import PendingStep

RULE_OF = {"aware": AWARE, "blind": BLIND}
_REGIME = {r.label: r for r in Regime}
_NEG_INF = float("-inf")


class Board(Attention):
    """One vehicle's view of the fleet's board: :meth:`own` at the step's estimate, :meth:`receive`
    each other vehicle's entry, :meth:`complete` and :meth:`decide` once the board is whole.
    An :class:`.attention.Attention` for the rest (``may_take`` from the board's person state)."""

    def __init__(self, mode: str, model, vehicle: str, max_age: float, fleet: tuple[str, ...], switch_time: float,
                 dt: float, future_tolerance: float = 0.5):
        super().__init__(mode, model, vehicle, max_age)
        self.rule = RULE_OF[mode]
        self.fleet = tuple(fleet)
        self.index = {v: i for i, v in enumerate(self.fleet)}
        self.me = self.index[vehicle]
        self.switch = switch_steps(switch_time, dt)
        self.future_tolerance = future_tolerance
        self.entries: dict[tuple[int, int], list] = {}  # (episode, k) -> the fleet's entries (None: not yet)
        self.state = PersonState(switch=self.switch)  # the person at the start of the step decided last
        self.previous: tuple[int, int, list] | None = None  # (episode, k, board) decided last
        self.decided: tuple[int, int] = (0, 0)  # (episode, k) decided last: older entries are late
        self.contention = 0  # this episode's calls the person did not answer
        self.invariant = 0  # violations seen by advance (never, unless a bug or a foreign authority)
        self.value: float | None = None  # the value of attention of this vehicle's last entry

    def _file(self, episode: int, k: int, r: Request) -> None:
        slot = self.entries.get((episode, k))
        if slot is None:
            slot = self.entries[(episode, k)] = [None] * len(self.fleet)
        slot[r.vehicle] = r

    def own(self, policy, episode: int, k: int, x, authority: str) -> Request:
        """This vehicle's entry of (episode, k), filed on its board."""
        r = request(policy, self.autonomy, self.me, k, x, authority, PersonState(switch=self.switch))
        self._file(episode, k, r)
        return r

    def receive(self, raw: bytes, key_expr: str, now: float) -> str | None:
        """Validate and file another vehicle's entry; the refusal's name (counted by the core), or
        None (filed, or our own entry come back, which is already filed)."""
        parsed = P.parse_key(key_expr)
        if parsed is None or parsed[1] != "request" or parsed[0] not in self.index:
            return "board/foreign-vehicle"
        try:
            msg = P.decode(bytes(raw))
        except P.ProtocolError as exc:
            return f"board/{exc.reason.value}"
        if type(msg) is not P.StepRequest or msg.vehicle != parsed[0]:
            return "board/wrong-kind"
        if msg.stamp < now - self.max_age or msg.stamp > now + self.future_tolerance:
            return "board/stale"
        if msg.vehicle == self.vehicle:
            return None
        if (msg.episode, msg.k) <= self.decided:
            return "board/late"
        slot = self.entries.get((msg.episode, msg.k))
        j = self.index[msg.vehicle]
        if slot is not None and slot[j] is not None:
            return "board/duplicate"
        arrival = _NEG_INF if msg.arrival is None else msg.arrival
        self._file(msg.episode, msg.k, Request(j, msg.authority, Choice.of(_REGIME[msg.regime]), msg.value,
                                               msg.saving, arrival))
        return None

    def complete(self, episode: int, k: int) -> bool:
        slot = self.entries.get((episode, k))
        return slot is not None and None not in slot

    def decide(self, episode: int, k: int) -> tuple[Choice, str | None]:
        """Step k's choice on the whole board (step 2 of the contract), and a note if the invariant
        failed. The person state first advances from the previous board (step 3 of k - 1)."""
        board = self.entries.pop((episode, k))
        note = None
        if k == 1 or self.previous is None or self.previous[:2] != (episode, k - 1):
            self.state, self.contention = PersonState(switch=self.switch), 0  # a new episode (or a gap)
        else:
            before = [r.authority == "H" for r in self.previous[2]]
            try:
                self.state = advance(self.state, k - 1, before, [r.authority == "H" for r in board])
            except InvariantError as exc:
                note = f"board: {exc}"
                self.state = PersonState(switch=self.switch)
        rule, state = self.rule, self.state
        choices = [decide(j, board, state, k, rule) for j in range(len(board))]
        try:  # the calls the person will not answer (contention): resolve's, whatever is exercised
            if self.me in resolve(k, state, board, choices, [False] * len(board)).unanswered:
                self.contention += 1
        except InvariantError as exc:
            note = note or f"board: {exc}"
        self.invariant += note is not None  # a step's violation counted once
        self.previous = (episode, k, board)
        self.decided = (episode, k)
        for stale in [key for key in self.entries if key <= self.decided]:
            del self.entries[stale]
        return choices[self.me], note

    def may_take(self, now: float) -> bool:
        """A takeover of this vehicle at the step decided last keeps the invariant (the board's
        person state after that step's release, :func:`arbiter.flipteam.person.may_take`)."""
        if self.previous is None:
            return True
        episode, k, board = self.previous
        return may_take(self.state, board, self.me, k, self.rule)


def request_step(cycle, now: float, ms: int, x, authority: str, policy) -> list[Action]:
    """Step k of ``cycle`` (a :class:`.step.StepCycle` with a board): its request published, the
    step pending undecided (no deadline: the board is waited for as long as it takes), and decided
    at once if the board is whole already (:func:`on_board`)."""
    board = cycle.board
    r = board.own(policy, cycle.episode, cycle.k, x, authority)
    key_expr, payload = cycle.outbox.encode(
        P.StepRequest, k=cycle.k, episode=cycle.episode, stamp=now, authority=authority, regime=r.own.regime.label,
        value=r.value, saving=r.saving, arrival=None if r.arrival == _NEG_INF else r.arrival)
    cycle.pending = PendingStep(cycle.k, x, None, float("inf"), ms)
    board.value = r.value  # published with the decision, as without the board
    return [Publish(key=key_expr, payload=payload)] + on_board(cycle, now)


def on_board(cycle, now: float) -> list[Action]:
    """``cycle``'s pending step decided, if its board is whole (:meth:`Board.decide`); else nothing."""
    p, board = cycle.pending, cycle.board
    if p is None or p.choice is not None or not board.complete(cycle.episode, p.k):
        return []
    choice, note = board.decide(cycle.episode, p.k)
    actions: list[Action] = [] if note is None else [Note(text=note)]
    cycle.pending = None  # nothing is filed before the decision: the operator answers the decision
    return actions + cycle.decide(now, p.time_boot_ms, p.x, (choice, board.value))


def on_request(a, ev, awaiting: bool) -> None:
    """The Arbiter ``a``'s sample ``ev`` of another vehicle's request: filed on the board (or refused
    and counted), and the pending step decided (``awaiting``: one is) if its board is now whole."""
    refusal = a.cycle.board.receive(ev.payload, ev.key, ev.now)
    if refusal is not None:
        a.refused[refusal] = a.refused.get(refusal, 0) + 1
    elif awaiting:
        a.out += on_board(a.cycle, ev.now)


def attention_for(config, model, dt: float) -> Attention | None:
    """The core's view of the person (:mod:`.attention`), a :class:`Board` with ``config.board``;
    None without a person."""
    if config.person == "none":
        return None
    if not config.board:
        return Attention(config.person, model, config.vehicle, config.max_age)
    return Board(config.person, model, config.vehicle, config.max_age, config.board, config.switch_time, dt,
                 config.future_tolerance)


def episode_fields(board: Board | None) -> dict:
    """The episode summary's fields of the board (:class:`arbiter.wire.protocol.Episode`): its contention."""
    return {} if board is None else {"contention": board.contention}
