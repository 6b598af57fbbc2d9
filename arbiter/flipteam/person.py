"""One person, many vehicles (issue 26): the person's model, the value of the person's attention,
and the person-aware switching rule. Pure: no I/O, no clock; Python floats in a fixed order on
the per-step path (the values come from :meth:`.policy.TablePolicy.quantities`).

Contract for the live core (and for :mod:`arbiter.evaluation.fleet`, whose vectorised Monte
Carlo is held equal to these functions by tests/unit/test_person.py)
========================================================================================

A fleet of vehicles 0..N-1 shares one person, whose state is a :class:`PersonState` (whom the
person flies, where the attention is, when it is free again; the switch time S in steps). All
vehicles step together: k = 1..L. At each step k:

1. **Request** (per vehicle, from its own state and the person state): ``r = request(policy,
   autonomy, j, k, x_hat, alpha, person)``, ``autonomy = Autonomy.of(model)`` built once.
   ``r.own`` is the single-vehicle policy's choice (a person of its own: eqs. 11-14 at x_hat);
   ``r.value`` the value of the person's attention at this vehicle (below): what the console
   ranks by, what the person's choice rule ranks by, and what the vehicle publishes;
   ``r.saving`` and ``r.arrival`` what the hand-back compares. ``policy`` is a
   :class:`.policy.TablePolicy` (``flipteam-state`` or ``flipteam-optimal``).
2. **Decide** (per vehicle, pure in the step's shared data): ``choice = decide(j, board, person,
   k, rule)`` with ``board`` every vehicle's request of the step (``board[j]`` its own) and
   ``person`` the state at the step's start. Every vehicle computes the same allocation from the
   same board, so the fleet needs no arbiter of arbiters: only the board and the person state
   are shared. ``rule`` is :data:`AWARE` (the default), :data:`AWARE_KEEP` (aware without the
   hand-back) or :data:`BLIND` (today's policy: ``r.own``, whatever the person does).
3. **Answer and advance**: the person answers (live: the operator's intents; offline:
   :func:`resolve` with the person's choice rule and the override draws), the authorities
   alpha_{k+1} follow, and ``person = advance(person, k, before, after)`` from alpha_k and
   alpha_{k+1} of every vehicle. :func:`advance` raises :class:`InvariantError` if after has
   authority H on two vehicles, or if a vehicle was taken that the person could not take
   (:meth:`PersonState.can_take`); :func:`check_invariant` checks one step's authorities alone.
   ``may_take(person, board, j, k)`` is the check a takeover intent of vehicle j must pass
   before it is granted (the live core's, once wired).

k is the fleet's common step (``ready_at`` counts in it). A live fleet whose vehicles do not
step in lockstep can use any common count of dt-steps for k (the switch time is S of them), and
the latest request of each vehicle as its board entry; what a vehicle decides is then a pure
function of that board and the person state, as here.

The person's model
------------------
* The person holds authority on at most one vehicle: **hard invariant**, never alpha = H on two
  vehicles of one person at the same step.
* Taking vehicle j while flying vehicle i needs a release of i (priced as a (1, 1) handoff of i,
  eq. 5, as the live core prices a release) and S steps of attention switch: after releasing i
  at step r the person can take i again at once, any other vehicle from step r + S on (S = 0:
  in the release's own step). A person who has flown nothing yet takes any vehicle at once.
* Propensity conditioned on availability (eq. 4's p_k): a call from vehicle j at step k is
  exercised with probability p_k if the person can take j then ("free"), 0 if the person flies
  another vehicle or is switching ("busy elsewhere"): :func:`propensity`. A handoff (1, 1) takes
  the person with certainty if free, not at all if busy. A call that finds the person busy still
  pays h (and a for a handoff), as any pi_H = 1 does in eq. 5: that is contention.
* **Choice rule** for simultaneous requests (:func:`choose`): the person considers one request
  per step, the one with the largest value of attention among the calls the person can take
  (after this step's release, if any); ties go to the lowest vehicle index. It is then exercised
  with probability p_k (an override, (1, 0)) or 1 (a handoff, (1, 1)). The other calls of the
  step are unanswered (contention). The same rule for every policy, so the policies are compared
  for one person.

The value of the person's attention (``request(...).value``) and the savings
--------------------------------------------------------------------------------
From the 2x2 tables (eqs. 11, 13) at x = x_hat_k, with the policy's continuation values
``vH = V^H_{k+1}(Bt_k x)``, ``vA = V^A_{k+1}(Ct_k x)`` (eq. 10's quadratics ``x'P x`` for
Theorem 1's P, eqs. 16, 18; minima of quadratics for the exact optimum), ``h = x'H_k x``,
``a = x'A_k x`` (eq. 8), and the cost-to-go of autonomy to the end, ``w = W^A_{k+1}(Ct_k x)``,
``W^A_k = G^A_k + Ct_k' W^A_{k+1} Ct_k``, ``W^A_{L+1} = G^A_{L+1}`` (the always-autonomous
recursion, eq. 5 with alpha = A throughout; :class:`Autonomy`):

* ``value`` under A, the expected cost a takeover now saves against the autonomy flying on to
  the end: ``w - min(p_k vH + (1 - p_k) vA + h,  vH + h + a)`` (the best call's entry of Xi^A,
  eq. 13). With Theorem 1's P (``vH = x'Bt'P^H_{k+1}Bt x``) this is the issue's
  "x'(P^A - P^H)x less h" with P^A read as autonomy for good and taken at the step's
  continuation (the step's own stage cost x'G x is paid whatever is decided).
  Under H, the cost that keeping the person saves against releasing to autonomy for good:
  ``(w + h + a) - vH``.
* ``saving``, the same against the single-vehicle values (a person of its own, who may come
  back): under A ``vA - min(...)`` (> 0 exactly when the own policy calls; ties retain), under H
  ``(vA + h + a) - vH`` (< 0 exactly when the own policy hands back). With the propensity
  conditioned on a busy person (0, and no handoff) a call's saving would be ``-h < 0``: a vehicle
  does not call a person who cannot come.
* ``arrival`` (under A, calling): the saving at the step the person could arrive if released
  now, k + S, at the state autonomy leads to, ``Ct_{k+S-1} ... Ct_k x`` (-inf if k + S > L).

What is proved and what is a heuristic (docs/mathematics.md, "One person, many vehicles")
-----------------------------------------------------------------------------------------
* Proved: a person per vehicle (``ideal``, each vehicle the single-vehicle optimum) is a lower
  bound of the mean cost of every one-person policy (the person's constraint only removes
  actions of each vehicle's own decision problem).
* Proved: :data:`AWARE_KEEP` costs no more than :data:`BLIND` on every episode (same draws): its
  one caller is the one the person's choice rule answers among blind's calls, so the
  trajectories are the same, and it does not pay h (+ a) for the calls blind makes to a busy
  person; the saving is exactly their sum.
* Heuristic: the ranking by ``value`` (the choice rule), and :data:`AWARE`'s hand-back: release
  the flown vehicle i when a waiting vehicle's ``arrival`` exceeds i's ``saving`` (both against
  the single-vehicle values, so a vehicle is handed back only for a saving available when the
  person can get there). Measured against the exact fleet optimum (N = 2,
  :mod:`arbiter.evaluation.fleet`) by bench/people.py.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Sequence

from .arithmetic import dot, matvec
from .cost import quadratic
from .model import TeamModel
from .policy import Choice, TablePolicy
from .regime import Regime

RETAIN, OVERRIDE, HANDOFF = Regime.RETAIN, Regime.OVERRIDE, Regime.HANDOFF

#: The rules of :func:`decide`.
AWARE, AWARE_KEEP, BLIND = "aware", "aware-keep", "blind"
RULES = (AWARE, AWARE_KEEP, BLIND)

#: The attention switch of the simulated person, seconds (``--switch-time``), when not given.
DEFAULT_SWITCH_TIME = 0.5


class InvariantError(AssertionError):
    """Authority H on two vehicles of one person, or a vehicle taken that the person could not take."""


def switch_steps(seconds: float, dt: float) -> int:
    """The switch time S in whole steps of dt: the least number of steps that lasts ``seconds``
    (rounded to the nearest step first within 1e-9, so 0.5 s at dt = 0.1 s is 5 steps)."""
    if not seconds >= 0 or not dt > 0:
        raise ValueError(f"switch time {seconds!r} s at dt {dt!r} s: need a time >= 0 and dt > 0")
    steps = seconds / dt
    nearest = round(steps)
    return int(nearest) if abs(steps - nearest) <= 1e-9 * max(1.0, steps) else int(steps) + 1


@dataclass(frozen=True)
class PersonState:
    """The one person of a fleet: ``flying`` the vehicle with authority H (None: free);
    ``attending`` the vehicle last released and ``ready_at`` the first step at which another
    vehicle can be taken (the attention switch: release step + ``switch``); ``switch`` S in steps."""

    switch: int = 0
    flying: int | None = None
    attending: int | None = None
    ready_at: int = 0

    def can_take(self, vehicle: int, k: int) -> bool:
        """Whether the person can take ``vehicle`` by a decision of step k: free, and either the
        attention is already there or the switch is over."""
        return self.flying is None and (vehicle == self.attending or k >= self.ready_at)

    def context(self, vehicle: int, k: int) -> str:
        """``free`` or ``busy`` (elsewhere, or switching): the context of the conditioned
        propensity (the learner of issue 15 counts per context)."""
        return "free" if self.can_take(vehicle, k) else "busy"

    def released(self, k: int) -> "PersonState":
        """The state after the person lets go of the flown vehicle at step k."""
        return replace(self, flying=None, attending=self.flying, ready_at=k + self.switch)

    def taken(self, vehicle: int) -> "PersonState":
        return replace(self, flying=vehicle, attending=vehicle)


def propensity(p_k: float, person: PersonState, vehicle: int, k: int) -> float:
    """eq. 4's p_k conditioned on availability: p_k if the person can take ``vehicle`` now, else 0."""
    return p_k if person.can_take(vehicle, k) else 0.0


@dataclass(frozen=True, eq=False)
class Autonomy:
    """Autonomy to the end, per step k (fixed-order floats, the same bits on every machine):
    ``forms[k-1] = Ct_k' W^A_{k+1} Ct_k`` (so ``W^A_{k+1}(Ct_k x) = x' forms[k-1] x``) and the
    closed loops ``Ct[k-1] = E_k + C_k W_k`` (eq. 9), as nested lists."""

    forms: tuple
    Ct: tuple
    L: int

    @classmethod
    def of(cls, model: TeamModel) -> "Autonomy":
        def product(P, Q):  # P Q, each entry a dot in a fixed order
            columns = list(zip(*Q))
            return [[dot(row, col) for col in columns] for row in P]

        def transpose(P):
            return [list(col) for col in zip(*P)]

        L = model.L
        Ct = [[[e + dot(c_row, w_col) for e, w_col in zip(e_row, zip(*model.W[i].tolist()))]
               for e_row, c_row in zip(model.E[i].tolist(), model.C[i].tolist())] for i in range(L)]
        W = model.G_A_terminal.tolist()
        forms: list = [None] * L
        for i in range(L - 1, -1, -1):
            forms[i] = product(transpose(Ct[i]), product(W, Ct[i]))
            W = [[g + f for g, f in zip(g_row, f_row)] for g_row, f_row in zip(model.G_A[i].tolist(), forms[i])]
        return cls(tuple(forms), tuple(Ct), L)

    def predict(self, k: int, x, steps: int) -> list[float]:
        """The state autonomy leads x_k to in ``steps`` steps: ``Ct_{k+steps-1} ... Ct_k x``."""
        y = [float(v) for v in x]
        for i in range(k - 1, k - 1 + steps):
            y = matvec(self.Ct[i], y)
        return y


@dataclass(frozen=True)
class Request:
    """One vehicle's step: its authority (``"H"``/``"A"``), its own single-vehicle choice, the
    value of the person's attention, and the savings (module docstring)."""

    vehicle: int
    authority: str
    own: Choice
    value: float
    saving: float
    arrival: float = float("-inf")

    @property
    def calls(self) -> bool:
        """Under A, the own policy calls for the person (override or handoff)."""
        return self.authority == "A" and self.own.regime is not RETAIN


def _entries(policy: TablePolicy, k: int, x):
    vH, vA, h, a = policy.quantities(k, x)
    return (vH, vA, h, a), policy.entries(vH, vA, h, a, float(policy.model.p[k - 1]))


def call_saving(policy: TablePolicy, k: int, x) -> float:
    """Under A: ``vA - min(override, handoff)`` of Xi^A (eq. 13) at x, step k."""
    _, (_, (keep_A, override_A, handoff_A)) = _entries(policy, k, x)
    return keep_A - min(override_A, handoff_A)


def request(policy: TablePolicy, autonomy: Autonomy, vehicle: int, k: int, x, authority: str,
            person: PersonState) -> Request:
    """Step 1 of the contract: the vehicle's own choice, the value of the person's attention and
    the savings (module docstring), in floats."""
    own = policy.decide(k, x, authority)
    (vH, vA, h, a), ((keep_H, handoff_H), (keep_A, override_A, handoff_A)) = _entries(policy, k, x)
    w = quadratic(autonomy.forms[k - 1], [float(v) for v in x])
    if authority == "H":
        return Request(vehicle, authority, own, (w + h + a) - keep_H, handoff_H - keep_H)
    best = min(override_A, handoff_A)
    arrival = float("-inf")
    if own.regime is not RETAIN and k + person.switch <= autonomy.L:
        y = autonomy.predict(k, x, person.switch)
        arrival = call_saving(policy, k + person.switch, y)
    return Request(vehicle, authority, own, w - best, keep_A - best, arrival)


def choose(board: Sequence[Request], person: PersonState, k: int, calling=None) -> int | None:
    """The person's choice rule: among the vehicles that call (``calling``, default: those whose
    own policy calls) and that the person can take at step k, the largest value; ties go to the
    lowest index. None if there is none."""
    best = None
    for r in board:
        if (r.calls if calling is None else calling[r.vehicle]) and person.can_take(r.vehicle, k):
            if best is None or r.value > board[best].value:
                best = r.vehicle
    return best


def _best_arrival(board: Sequence[Request], flown: int) -> float | None:
    best = None
    for r in board:
        if r.vehicle != flown and r.calls and (best is None or r.arrival > best):
            best = r.arrival
    return best


def _release(board: Sequence[Request], person: PersonState, k: int, rule: str) -> bool:
    """Whether the flown vehicle lets go at step k: its own policy hands back, or (AWARE) a waiting
    vehicle's saving at the person's arrival exceeds the flown one's saving (the hand-back)."""
    i = person.flying
    if i is None:
        return False
    me = board[i]
    if me.own.regime is HANDOFF:
        return True
    if rule != AWARE:
        return False
    best = _best_arrival(board, i)
    return best is not None and best > me.saving


def after_releases(board: Sequence[Request], person: PersonState, k: int, rule: str) -> PersonState:
    """The person state once step k's release, if any, is done (what the callers of the step face)."""
    return person.released(k) if _release(board, person, k, rule) else person


_RETAIN = Choice.of(RETAIN)
_HANDOFF = Choice.of(HANDOFF)


def decide(vehicle: int, board: Sequence[Request], person: PersonState, k: int, rule: str = AWARE) -> Choice:
    """Step 2 of the contract: vehicle's (pi_H, pi_A) at step k under ``rule``.

    BLIND: the own choice. AWARE / AWARE_KEEP: the flown vehicle keeps its own choice, or (AWARE)
    hands back when :func:`_release` says so; a vehicle under A calls only if the person can come
    (propensity conditioned on availability: 0 otherwise, so the call would only pay h) and it is
    the one the person's choice rule would answer (:func:`choose`); otherwise it retains."""
    me = board[vehicle]
    if rule == BLIND:
        return me.own
    if rule not in RULES:
        raise ValueError(f"rule {rule!r}: expected one of {', '.join(RULES)}")
    if me.authority == "H":
        return _HANDOFF if _release(board, person, k, rule) else me.own
    if not me.calls:
        return me.own
    return me.own if choose(board, after_releases(board, person, k, rule), k) == vehicle else _RETAIN


def may_take(person: PersonState, board: Sequence[Request], vehicle: int, k: int, rule: str = AWARE) -> bool:
    """Whether a takeover of ``vehicle`` at step k keeps the invariant: the person can take it once
    the step's release (if any) is done."""
    return after_releases(board, person, k, rule).can_take(vehicle, k)


def check_invariant(is_H: Sequence[bool], k: int | None = None) -> None:
    """The hard invariant: authority H on at most one vehicle of the person. InvariantError if not."""
    held = [j for j, h in enumerate(is_H) if h]
    if len(held) > 1:
        at = f" at step {k}" if k is not None else ""
        raise InvariantError(f"one person: authority H on vehicles {held}{at}")


def advance(person: PersonState, k: int, before: Sequence[bool], after: Sequence[bool]) -> PersonState:
    """Step 3 of the contract: the person state after step k, from alpha_k (``before``) and
    alpha_{k+1} (``after``) of every vehicle (True: H). Raises InvariantError if ``after`` holds H on
    two vehicles, if a vehicle is H that the person did not fly, or if a vehicle was taken that the
    person could not take at step k (flying another, or switching)."""
    check_invariant(after, k + 1)
    if person.flying is not None and not before[person.flying]:
        raise InvariantError(f"one person: flying vehicle {person.flying}, which is not under H at step {k}")
    state = person
    if person.flying is not None and not after[person.flying]:
        state = person.released(k)
    for j, (was, now) in enumerate(zip(before, after)):
        if now and not was:
            if not state.can_take(j, k):
                raise InvariantError(f"one person: vehicle {j} taken at step {k}, but the person "
                                     f"{'flies vehicle %d' % state.flying if state.flying is not None else 'is switching'}")
            state = state.taken(j)
    return state


@dataclass(frozen=True)
class Resolution:
    """One step answered by the simulated person: alpha_{k+1} per vehicle (True: H), the person
    after it, the vehicle answered (None: none) and the calls that found the person busy."""

    after: tuple[bool, ...]
    person: PersonState
    answered: int | None
    unanswered: tuple[int, ...]


def resolve(k: int, person: PersonState, board: Sequence[Request], choices: Sequence[Choice],
            exercised: Sequence[bool]) -> Resolution:
    """The simulated person's answer to step k's choices (offline; the live operator answers by its
    intents): the flown vehicle's handoff is a release; then the choice rule (:func:`choose`) over
    the vehicles that call (under A, pi_H = 1) and that the person can take after the release;
    that call is exercised with certainty (handoff) or iff ``exercised[j]`` (override, the
    Bernoulli(p_k) draw of vehicle j); every other call is unanswered."""
    before = [r.authority == "H" for r in board]
    after = list(before)
    state = person
    if person.flying is not None and choices[person.flying].regime is HANDOFF:
        after[person.flying] = False
        state = person.released(k)
    calling = [not before[j] and choices[j].pi_H == 1 for j in range(len(board))]
    pick = choose(board, state, k, calling)
    if pick is not None and (choices[pick].regime is HANDOFF or exercised[pick]):
        after[pick] = True
    unanswered = tuple(j for j in range(len(board)) if calling[j] and j != pick)
    return Resolution(tuple(after), advance(person, k, before, after), pick, unanswered)
