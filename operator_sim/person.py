"""One simulated person answering a fleet's vehicles (issue 26 section 1). Pure: no I/O, no clock
(``now``, the caller's unix time, is passed in), no threads.

The person is one pair of hands: authority H (alpha = H, eqs. 3-4 of the paper) on at most one
vehicle at a time. Each vehicle's decisions reach the person one by one (:meth:`Person.respond`);
the answer for vehicle v is its own :class:`~operator_sim.human.HumanModel`'s (the true p_k of the
[operator] section or ``--profile``, its drift across the episodes of issue 15, its gains K_k, its
draws) whenever the person can attend v, and otherwise ``idle``, or ``release``:

- **Calls.** A decision under A that calls for the human (pi_H = 1: regime ``override`` (1, 0) or
  ``handoff`` (1, 1)) is a call; it stays pending while the vehicle's decisions keep calling, until
  the person takes the vehicle, or for ``request_timeout`` s after its last decision (its arbiter
  is gone). ``since`` is the time of the first call of the unbroken run; ``value`` the latest
  ``attention`` of the vehicle's decisions (None when none is published).
- **The choice rule** (:func:`rank`, ``value-then-oldest``): the calls with a value first, the
  largest first; then those without, the oldest first; ties by the vehicle's place in the fleet.
  The person answers only the first call (the others are answered ``idle``: contention); a call
  the person can answer is answered as the vehicle's HumanModel does (a handoff accepted, an
  override exercised with probability p_k).
- **Flying** v, the person answers v as its HumanModel under H (the person keeps H unless the
  decision is a handoff (1, 1)) and every other vehicle ``idle``. The person leaves v for the
  first call w only when both have a value and w's is the larger: at v's next decision it answers
  ``release`` (pi_H = 1 under H: authority passes to autonomy at once, no setpoint).
- **The attention switch.** Once a hold ends (the release, a handoff, or the arbiter taking
  authority back), the person can take a vehicle other than the one just flown only ``switch_time``
  S seconds later (the switch, published as ``switching`` while a call waits elsewhere); the
  vehicle just flown it can take again at once.
- **No spontaneous override** while the person flies a vehicle, switches, or has a call waiting:
  a spontaneous override (HumanModel's ``--spontaneous-rate``) fires only for a vehicle the person
  could take at once, with no call pending.
- **A decision under H for a vehicle the person does not fly** (its arbiter missed the end of a
  hold) is answered ``release``: the person never flies two vehicles, whatever it is told.

:meth:`Person.view` is the state published on the wire (:class:`arbiter.wire.protocol.Person`).
"""

from __future__ import annotations

from dataclasses import dataclass

from arbiter.flipteam.authority import next_authority

from .human import HumanModel, Response

RULE = "value-then-oldest"


@dataclass(frozen=True)
class Call:
    """A vehicle's pending call: ``since`` its first decision's time, ``last`` its latest's, ``value``."""

    since: float
    last: float
    value: float | None


def rank(calls: dict[str, Call], order: dict[str, int]) -> list[str]:
    """The vehicles of ``calls`` in the order the person answers them (``value-then-oldest``):
    with a value first, the largest first; then without, the oldest ``since`` first; ties by the
    vehicle's place ``order[v]`` in the fleet."""
    def key(v: str):
        c = calls[v]
        return (0, -c.value, c.since, order[v]) if c.value is not None else (1, 0.0, c.since, order[v])
    return sorted(calls, key=key)


@dataclass(frozen=True)
class View:
    """The person's state at one instant: the fields of :class:`arbiter.wire.protocol.Person`."""

    activity: str  # "free" | "flying" | "switching"
    holding: str | None
    attending: str | None
    switch_to: str | None
    switch_until: float | None
    pending: tuple[tuple[str, float, float | None], ...]  # (vehicle, since, value), in rank order

    def shape(self) -> tuple:
        """What a change is (values move every step: a new order is a change, a new value is not)."""
        return (self.activity, self.holding, self.attending, self.switch_to, self.switch_until,
                tuple(p[:2] for p in self.pending))


@dataclass
class PersonStats:
    takes: int = 0        # holds begun (an override or an accepted handoff)
    releases: int = 0     # releases to go to another vehicle's call
    disowned: int = 0     # decisions under H for a vehicle not flown, answered release
    contention: int = 0   # calls answered idle: the person flying, switching or at another call
    switches: int = 0     # holds begun on another vehicle than the last one flown


IDLE = Response(intent="idle", pi_H=0, spontaneous=False, holds_authority=False, u=None)
RELEASE = Response(intent="release", pi_H=1, spontaneous=False, holds_authority=False, u=None)


class Person:
    """The person of a fleet. ``humans``: one HumanModel per vehicle, in the fleet's order;
    ``switch_time``: S [s] >= 0; ``request_timeout``: [s] > 0, a call's life after its vehicle's
    last decision; ``person_id``: the id published."""

    def __init__(self, humans: dict[str, HumanModel], *, switch_time: float = 0.0,
                 request_timeout: float = 2.0, person_id: str = "p1"):
        if not humans:
            raise ValueError("a person needs at least one vehicle")
        if not (switch_time >= 0.0 and switch_time < float("inf")):
            raise ValueError(f"switch time {switch_time!r} must be a finite number of seconds >= 0")
        if not (request_timeout > 0.0 and request_timeout < float("inf")):
            raise ValueError(f"request timeout {request_timeout!r} must be a positive number of seconds")
        self.humans = dict(humans)
        self.fleet = list(self.humans)
        self.order = {v: i for i, v in enumerate(self.fleet)}
        self.switch_time = float(switch_time)
        self.request_timeout = float(request_timeout)
        self.person_id = person_id
        self.holding: str | None = None
        self.attending: str | None = None
        self.hold_end: float | None = None
        self.calls: dict[str, Call] = {}
        self.values: dict[str, float | None] = dict.fromkeys(self.fleet)
        self.heard: dict[str, tuple[int, int]] = dict.fromkeys(self.fleet, (0, 0))  # (episode, k)
        self.stats = PersonStats()

    # ------------------------------------------------------------------ the state

    def ready_for(self, vehicle: str, now: float) -> bool:
        """Whether the person's attention can be on ``vehicle`` now (not flying anything)."""
        return (self.attending in (None, vehicle) or self.hold_end is None
                or now >= self.hold_end + self.switch_time)

    def ranked(self) -> list[str]:
        return rank(self.calls, self.order)

    def view(self, now: float) -> View:
        """The state published at ``now`` (:class:`arbiter.wire.protocol.Person`'s fields)."""
        self._expire(now)
        pending = tuple((v, self.calls[v].since, self.calls[v].value) for v in self.ranked())
        if self.holding is not None:
            return View("flying", self.holding, self.holding, None, None, pending)
        until = None
        if self.hold_end is not None and now < self.hold_end + self.switch_time:
            until = self.hold_end + self.switch_time
        top = pending[0][0] if pending else None
        if until is not None and top is not None and top != self.attending:
            return View("switching", None, self.attending, top, until, pending)
        return View("free", None, self.attending, None, until, pending)

    def _expire(self, now: float) -> None:
        for v in [v for v, c in self.calls.items() if c.last < now - self.request_timeout]:
            del self.calls[v]

    def _take(self, vehicle: str) -> None:
        assert self.holding is None, f"taking {vehicle} while flying {self.holding}"  # the invariant
        if self.attending not in (None, vehicle):
            self.stats.switches += 1
        self.holding = self.attending = vehicle
        self.calls.pop(vehicle, None)
        self.stats.takes += 1

    def _end_hold(self, now: float) -> None:
        self.holding, self.hold_end = None, now

    def _leaving(self) -> bool:
        """Flying, whether the first call outranks the vehicle flown: both valued, the call's larger."""
        ranked = self.ranked()
        if self.holding is None or not ranked:
            return False
        mine, theirs = self.values[self.holding], self.calls[ranked[0]].value
        return mine is not None and theirs is not None and theirs > mine

    # ------------------------------------------------------------------ the answers

    def respond(self, vehicle: str, *, k: int, episode: int, authority: str, pi_H: int, pi_A: int,
                x_hat, now: float, attention: float | None = None) -> Response:
        """The person's answer to ``vehicle``'s decision (pi_H, pi_A) for step k under ``authority``
        (alpha_k), heard at ``now``; ``attention``: the decision's value of the person's attention.
        Raises ValueError, the state untouched, for a vehicle not in the fleet, k outside 1..L or an
        x_hat of the wrong length."""
        human = self.humans.get(vehicle)
        if human is None:
            raise ValueError(f"vehicle {vehicle!r} is not in the person's fleet")
        human.check(k=k, authority=authority, x_hat=x_hat)
        self.values[vehicle] = attention
        self.heard[vehicle] = (episode, k)
        self._expire(now)
        if authority == "H":
            self.calls.pop(vehicle, None)  # the vehicle flown does not call
            if self.holding != vehicle:
                self.stats.disowned += 1
                return RELEASE
            if self._leaving():
                self._end_hold(now)
                self.stats.releases += 1
                return RELEASE
            r = human.respond(k=k, episode=episode, authority="H", pi_H=pi_H, pi_A=pi_A, x_hat=x_hat)
            if not r.holds_authority:
                self._end_hold(now)  # a handoff: authority passes to A at step k (eq. 3)
            return r
        if self.holding == vehicle:
            self._end_hold(now)  # the arbiter took the vehicle back (a failsafe, a lost intent)
        if pi_H:
            c = self.calls.get(vehicle)
            self.calls[vehicle] = Call(now if c is None else c.since, now, attention)
        else:
            self.calls.pop(vehicle, None)
        if self.holding is not None or not self.ready_for(vehicle, now):
            self.stats.contention += int(bool(pi_H))
            return IDLE
        if pi_H and self.ranked()[0] != vehicle or not pi_H and self.calls:
            self.stats.contention += int(bool(pi_H))
            return IDLE
        r = human.respond(k=k, episode=episode, authority="A", pi_H=pi_H, pi_A=pi_A, x_hat=x_hat)
        if r.holds_authority:
            assert next_authority(False, r.pi_H, pi_A, True)  # an override or an accepted handoff
            self._take(vehicle)
        return r

    def respond_to(self, decision, now: float) -> Response:
        """:meth:`respond` to an :class:`arbiter.wire.protocol.Decision` (its ``attention`` if set)."""
        a = decision.attention  # UNSET when the arbiter publishes none
        value = float(a) if isinstance(a, (int, float)) and not isinstance(a, bool) else None
        return self.respond(decision.vehicle, k=decision.k, episode=decision.episode,
                            authority=decision.authority, pi_H=decision.pi_H, pi_A=decision.pi_A,
                            x_hat=decision.x_hat, now=now, attention=value)


class LockstepPerson:
    """The person of a fleet's lockstep board (issue 26, ``flipteam operator --fleet N --people 1
    --lockstep``): the offline fleet's person, live. It waits until it holds the decision of every
    vehicle of the fleet for (episode, k), then answers them all at once by
    :func:`arbiter.flipteam.person.resolve` on that board, as
    :func:`arbiter.evaluation.fleet.simulate_fleet_loop` does: the flown vehicle's handoff is a
    release; the person's choice rule picks one caller (largest value of attention, ties to the
    lowest place in the fleet), exercised iff vehicle j's own draw says so (its HumanModel's
    uniform of (episode, k) below its p_k: the draws of ``--seed`` + j); every other call is
    answered ``idle`` (contention). The answers of the vehicle flown and of the one picked are
    their HumanModels' (u_k = K_k x_hat under H). The person state starts afresh at each episode's
    k = 1. ``switch`` is S in whole steps (:func:`arbiter.flipteam.person.switch_steps`)."""

    def __init__(self, humans: dict[str, HumanModel], switch: int, person_id: str = "p1"):
        from arbiter.flipteam.person import PersonState

        if not humans:
            raise ValueError("a person needs at least one vehicle")
        self.humans = dict(humans)
        self.fleet = list(self.humans)
        self.order = {v: i for i, v in enumerate(self.fleet)}
        self.switch, self.person_id = switch, person_id
        self.state = PersonState(switch=switch)
        self.waiting: dict[tuple[int, int], dict] = {}  # (episode, k) -> vehicle -> Decision
        self.answered: tuple[int, int] = (0, 0)
        self.stats = PersonStats()

    def hear(self, decision) -> list[tuple[object, Response]]:
        """File one vehicle's decision; once the step's board is whole, every vehicle's (decision,
        answer), in the fleet's order; else nothing. ValueError for a vehicle not in the fleet."""
        from arbiter.flipteam.person import PersonState, Request, resolve
        from arbiter.flipteam.policy import Choice
        from arbiter.flipteam.regime import Regime

        if decision.vehicle not in self.order:
            raise ValueError(f"vehicle {decision.vehicle!r} is not in the person's fleet")
        step = (decision.episode, decision.k)
        if step <= self.answered:
            return []  # a late copy: that step is answered
        got = self.waiting.setdefault(step, {})
        got[decision.vehicle] = decision
        if len(got) < len(self.fleet):
            return []
        del self.waiting[step]
        self.answered = step
        episode, k = step
        if k == 1:
            self.state = PersonState(switch=self.switch)
        ds = [got[v] for v in self.fleet]
        choices = [Choice.of(Regime.RETAIN if not d.pi_H else Regime.HANDOFF if d.pi_A else Regime.OVERRIDE)
                   for d in ds]
        value = [d.attention if isinstance(d.attention, float) else 0.0 for d in ds]
        board = [Request(j, d.authority, c, value[j], 0.0) for j, (d, c) in enumerate(zip(ds, choices))]
        exercised = [self.humans[v].uniform(episode, k) < self.humans[v].p_at(episode)[k - 1] for v in self.fleet]
        res = resolve(k, self.state, board, choices, exercised)
        self.stats.contention += len(res.unanswered)
        answers = []
        for j, (v, d) in enumerate(zip(self.fleet, ds)):
            if d.authority == "H" or j == res.answered:
                r = self.humans[v].respond_to(d)
            else:
                r = IDLE
            if r.holds_authority != res.after[j]:  # the board's answer is the HumanModel's
                raise AssertionError(f"{v} step {k}: the person's answer {r.intent} against resolve's alpha_k+1")
            if res.after[j] and d.authority == "A":
                self.stats.takes += 1
                self.stats.switches += self.state.attending not in (None, j)
            answers.append((d, r))
        self.state = res.person
        return answers
