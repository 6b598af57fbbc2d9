"""The one person of a fleet, as one vehicle's core sees it (issue 26 section 2): the value of the
person's attention at each step, published in the step's decision, the person-aware choice, and the
refusal of a takeover the person cannot make. Pure: no I/O, no clock (``now`` is the event's).

The person's state reaches the core as the ``person`` message on ``flipteam/<vehicle>/person``
(docs/wire.md, "The person of a fleet"), published by whoever is the person (``flipteam operator
--fleet N --people 1``), one copy per vehicle: the fleet's arbiters, in one process or many, share
it through Zenoh, never through memory. A copy older than the Inbox's ``max_age`` is no state.

``ArbiterConfig.person``:

- ``none`` (the default, every recording before it): nothing of this module; the decision's bytes
  are today's.
- ``blind``: today's policy, with the value of attention published (what the console ranks by)
  and the hard invariant kept: a takeover (pi_H = 1) from the console while the person holds or
  goes to another vehicle is refused (counted ``person/busy-elsewhere``, filed as an idle answer:
  the step goes on under its policy). So authority H is never on two vehicles of one person from
  the arbiters' side too, whatever the person's client does.
- ``aware``: besides, the choice is conditioned on the person's availability
  (:func:`arbiter.flipteam.person.propensity`: p_k when the person can come, 0 when busy
  elsewhere). Under A, a step whose own policy calls for the person (override or handoff) retains
  instead when the person is busy elsewhere (the call would only pay h, eq. 5), or when another
  vehicle's pending call has a larger value (the person's choice rule, value-then-oldest, answers
  that one first). Under H, the step asks to hand back (the (1, 1) handoff of eq. 4: the person's
  release) when another vehicle's pending call has a larger value than keeping the person here.

The propensity is learnt per context (issue 15's learner and eq. 24's counts): an override
opportunity met while the person is busy elsewhere is the busy context, where the person cannot come
(p = 0, :func:`arbiter.flipteam.person.propensity`): it is counted apart (``busy_calls``), not as
evidence of p_k, which p_hat estimates in the free context only.

The value (:func:`arbiter.flipteam.person.request`'s ``value``, from Theorem 1's tables at x_hat_k,
eqs. 11 and 13, against autonomy to the end): under A, the expected cost a takeover now saves;
under H, the cost keeping the person saves against releasing to autonomy for good. Only the table
policies (state, optimal) have the tables; under the theorem policy no value is published and the
choice is not conditioned (the refusal still holds).

Without a board the vehicles do not step together and see each other only through the person's
state, so the hand-back compares the published values, not the offline rule's savings at the
person's arrival (:func:`arbiter.flipteam.person.decide`): this live aware rule is a heuristic of its
own, and does not equal the offline fleet evaluation episode by episode. With the fleet's lockstep
board (``ArbiterConfig.board``, :class:`.board.Board`, a subclass of :class:`Attention`) each step is
decided by the offline rule itself on every vehicle's request of the step, and live equals offline
(docs/mathematics.md, tests/system/test_fleet_lockstep.py).
"""

from __future__ import annotations

import msgspec

from ..flipteam.person import Autonomy, PersonState, request
from ..flipteam.policy import Choice, TablePolicy
from ..flipteam.regime import Regime
from ..wire import protocol as P

MODES = ("none", "blind", "aware")
BUSY_ELSEWHERE = "person/busy-elsewhere"  # the refusal of a takeover the person cannot make
_RETAIN, _HANDOFF = Choice.of(Regime.RETAIN), Choice.of(Regime.HANDOFF)
_FREE = PersonState()  # the value does not depend on the switch time but through `arrival`, unused here


class Attention:
    """One vehicle's view of the person: ``hear`` each person message; ``step`` at each decision;
    ``may_take`` before honouring a takeover."""

    def __init__(self, mode: str, model, vehicle: str, max_age: float):
        self.mode, self.vehicle, self.max_age = mode, vehicle, max_age
        self.autonomy = Autonomy.of(model)  # fixed-order floats: the same bits on every machine
        self.person: P.Person | None = None
        self.t_heard: float | None = None
        self.retained = 0  # calls not made: the person busy elsewhere or going to a larger value
        self.handed_back = 0  # steps under H that asked to hand back for a larger value elsewhere
        self.busy_calls = 0  # override opportunities met while the person was busy elsewhere (.step)

    def hear(self, msg: P.Person, now: float) -> None:
        self.person, self.t_heard = msg, now

    def current(self, now: float) -> P.Person | None:
        """The person's state, None if none was heard within ``max_age``."""
        if self.t_heard is None or now - self.t_heard > self.max_age:
            return None
        return self.person

    def may_take(self, now: float) -> bool:
        """A takeover of this vehicle keeps the invariant: the person is not holding, or going to,
        another vehicle (an unknown person: no constraint from here)."""
        person = self.current(now)
        return person is None or not person.busy_elsewhere(self.vehicle)

    def filed(self, intent: P.Intent, now: float) -> P.Intent:
        """The intent to file under A: a takeover the person cannot make (:meth:`may_take`) becomes
        an idle answer (never H on two vehicles of one person; the step goes on under its policy)."""
        if not intent.pi_H or self.may_take(now):
            return intent
        return msgspec.structs.replace(intent, intent="idle", pi_H=0, spontaneous=False)

    def step(self, policy, k: int, x, authority: str, choice: Choice, now: float) -> tuple[Choice, float | None]:
        """Step k's (choice, value of attention): the value None without the tables; the choice
        the policy's, or with ``aware`` and a known person, conditioned as the module says."""
        if not isinstance(policy, TablePolicy):
            return choice, None
        value = request(policy, self.autonomy, 0, k, x, authority, _FREE).value
        person = self.current(now) if self.mode == "aware" else None
        if person is None:
            return choice, value
        elsewhere = max((r.value for r in person.pending if r.vehicle != self.vehicle and r.value is not None),
                        default=None)
        if authority == "A" and choice.regime is not Regime.RETAIN:
            if person.busy_elsewhere(self.vehicle) or (elsewhere is not None and elsewhere > value):
                self.retained += 1
                return _RETAIN, value
        elif authority == "H" and person.holding == self.vehicle and elsewhere is not None and elsewhere > value:
            self.handed_back += 1
            return _HANDOFF, value
        return choice, value
