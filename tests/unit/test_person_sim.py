"""operator_sim.person: the one person of a fleet (issue 26 section 1), the pure state machine.

The fleet is emulated here as its arbiters apply eqs. 3-4 to the person's intents (an override
passes authority to H, a release or an agreed handoff to A); the properties: never H on two
vehicles, the release before taking another, the switch time, the choice rule."""

import numpy as np
import pytest

from arbiter.io.scenario_file import load
from arbiter.wire import protocol as P
from operator_sim.human import HumanModel
from operator_sim.person import Call, Person, rank

SC = load("quadrotor-altitude")
X = [1.0, -0.5]
FLEET = ("v1", "v2", "v3")
T0 = 1_700_000_000.0


def person(switch_time=1.0, seed=0, rate=0.0, p=None, fleet=FLEET, **kw):
    humans = {v: HumanModel(SC.model.p if p is None else p, SC.model.K, seed=seed + i, spontaneous_rate=rate)
              for i, v in enumerate(fleet)}
    return Person(humans, switch_time=switch_time, **kw)


def next_alpha(alpha: str, pi_A: int, intent: str) -> str:
    """The arbiter's authority after the person's intent (eqs. 3-4; a release passes to A)."""
    if alpha == "A":
        return "H" if intent == "override" else "A"
    return "A" if intent == "release" or (intent == "request-handoff" and pi_A) else "H"


def wire(pe: Person, vehicle: str, now: float) -> P.Person:
    """The view as the wire's Person message: its consistency rules hold at every instant."""
    v = pe.view(now)
    msg = P.Outbox(vehicle, "person-test").make(
        P.Person, k=0, episode=0, stamp=now, person="p1", fleet=list(pe.fleet), activity=v.activity,
        holding=v.holding, attending=v.attending, switch_to=v.switch_to, switch_until=v.switch_until,
        switch_time=pe.switch_time, pending=[P.Request(vehicle=w, since=s, value=a) for w, s, a in v.pending])
    return P.decode(P.encode(msg))


def fly(pe: Person, rng, steps: int, dt: float = 0.1, valued: float = 0.5):
    """A random fleet: each round every vehicle (in a random order) decides at random, with an
    attention value with probability ``valued``. Yields (now, vehicle, alpha_k, decision, response,
    alphas after)."""
    alpha = dict.fromkeys(pe.fleet, "A")
    now = T0
    for step in range(steps):
        now += dt
        for v in [pe.fleet[i] for i in rng.permutation(len(pe.fleet))]:
            pi_H, pi_A = int(rng.random() < 0.5), int(rng.random() < 0.5)
            value = float(rng.normal()) if rng.random() < valued else None
            k = 1 + step % SC.model.L
            r = pe.respond(v, k=k, episode=step // SC.model.L, authority=alpha[v], pi_H=pi_H, pi_A=pi_A,
                           x_hat=X, now=now, attention=value)
            before = alpha[v]
            alpha[v] = next_alpha(before, pi_A, r.intent)
            yield now, v, before, (pi_H, pi_A), r, dict(alpha)


@pytest.mark.parametrize("switch_time", [0.0, 0.25, 1.0])
def test_never_authority_on_two_vehicles_and_never_a_setpoint_for_a_second(switch_time):
    """The hard invariant, over 3 x 4000 random decisions: at most one vehicle under H; the person's
    setpoints (holds_authority) go to the vehicle it holds only; the published state is consistent."""
    pe = person(switch_time, rate=0.05)
    rng = np.random.default_rng(1)
    held_by_arbiters, releases = 0, 0
    for now, v, before, _, r, alpha in fly(pe, rng, 4000):
        under_H = [w for w, a in alpha.items() if a == "H"]
        assert len(under_H) <= 1, (now, alpha)
        assert under_H == ([pe.holding] if pe.holding else []), (alpha, pe.holding)
        if r.holds_authority:
            assert pe.holding == v and r.u is not None
        held_by_arbiters += len(under_H)
        releases += int(r.intent == "release")
        wire(pe, v, now)
    # the run exercised what it claims: holds, switches between vehicles, releases
    assert held_by_arbiters > 1000 and pe.stats.switches > 20 and pe.stats.releases > 20, pe.stats
    assert releases == pe.stats.releases + pe.stats.disowned and pe.stats.contention > 100


def test_another_vehicle_is_taken_only_after_a_release_and_the_switch_time():
    """Every hold of a vehicle other than the last one flown begins at least S after the last hold
    ended, and a release (or a handoff) ended it: a take is never while another is held."""
    S = 0.35
    pe = person(S)
    rng = np.random.default_rng(2)
    last_end, last_vehicle, holding = None, None, None
    for now, v, before, _, r, alpha in fly(pe, rng, 3000, dt=0.05):
        if before == "H" and alpha[v] == "A":
            assert holding == v
            last_end, last_vehicle, holding = now, v, None
        if before == "A" and alpha[v] == "H":
            assert holding is None  # nothing held at a take
            if last_vehicle not in (None, v):
                assert now >= last_end + S - 1e-9, (now - last_end, S)
            holding = v
    assert pe.stats.switches > 30


def test_release_then_switch_then_take():
    """Flying v1 (value 1), v3 calls with the larger value (5): v3 is answered idle while v1 is
    flown; v1's next decision is answered release (no setpoint); during S the person is switching
    to v3 and v3's calls are idle; from S on, v3's handoff is accepted."""
    pe = person(switch_time=1.0)
    t = T0
    r = pe.respond("v1", k=1, episode=0, authority="A", pi_H=1, pi_A=1, x_hat=X, now=t, attention=1.0)
    assert r.intent == "override" and r.holds_authority and pe.holding == "v1"
    r = pe.respond("v3", k=1, episode=0, authority="A", pi_H=1, pi_A=1, x_hat=X, now=t + 0.05, attention=5.0)
    assert r.intent == "idle" and not r.holds_authority
    assert pe.view(t + 0.05).activity == "flying" and pe.view(t + 0.05).pending[0][0] == "v3"
    r = pe.respond("v1", k=2, episode=0, authority="H", pi_H=0, pi_A=0, x_hat=X, now=t + 0.1, attention=1.0)
    assert (r.intent, r.pi_H, r.holds_authority, r.u) == ("release", 1, False, None)
    v = pe.view(t + 0.2)
    assert (v.activity, v.holding, v.attending, v.switch_to, v.switch_until) == ("switching", None, "v1", "v3", t + 1.1)
    for dt in (0.15, 0.6, 1.05):
        r = pe.respond("v3", k=2, episode=0, authority="A", pi_H=1, pi_A=1, x_hat=X, now=t + dt, attention=5.0)
        assert r.intent == "idle", dt
    r = pe.respond("v3", k=3, episode=0, authority="A", pi_H=1, pi_A=1, x_hat=X, now=t + 1.1, attention=5.0)
    assert r.intent == "override" and pe.holding == "v3" and pe.stats.releases == 1 and pe.stats.switches == 1
    assert pe.view(t + 1.1).activity == "flying" and pe.view(t + 1.1).pending == ()


def test_without_values_the_person_keeps_the_vehicle_it_flies():
    pe = person(switch_time=0.0)
    pe.respond("v1", k=1, episode=0, authority="A", pi_H=1, pi_A=1, x_hat=X, now=T0)
    for i in range(1, 20):
        assert pe.respond("v2", k=i, episode=0, authority="A", pi_H=1, pi_A=1, x_hat=X, now=T0 + i).intent == "idle"
        r = pe.respond("v1", k=i + 1, episode=0, authority="H", pi_H=0, pi_A=0, x_hat=X, now=T0 + i)
        assert r.intent == "idle" and r.holds_authority
    # v1's arbiter hands back: v2 is taken at its next call (S = 0)
    pe.respond("v1", k=21, episode=0, authority="H", pi_H=1, pi_A=1, x_hat=X, now=T0 + 21)
    assert pe.respond("v2", k=21, episode=0, authority="A", pi_H=1, pi_A=1, x_hat=X, now=T0 + 21).intent == "override"


def test_the_choice_rule_value_then_oldest_then_fleet_order():
    order = {v: i for i, v in enumerate(("v1", "v2", "v10"))}
    c = lambda since, value=None: Call(since, since, value)  # noqa: E731
    assert rank({"v1": c(5.0), "v2": c(3.0), "v10": c(4.0)}, order) == ["v2", "v10", "v1"]  # oldest first
    assert rank({"v1": c(5.0, 1.0), "v2": c(3.0), "v10": c(4.0, 2.0)}, order) == ["v10", "v1", "v2"]  # valued first
    assert rank({"v1": c(3.0), "v10": c(3.0), "v2": c(3.0)}, order) == ["v1", "v2", "v10"]  # fleet order, not text
    assert rank({"v2": c(4.0, 2.0), "v10": c(3.0, 2.0), "v1": c(5.0, 2.0)}, order) == ["v10", "v2", "v1"]


def test_simultaneous_calls_to_a_free_person_the_first_by_the_rule_is_answered():
    """Three calls heard at once by a free person: with values, the largest's vehicle is taken and
    the others idle; without, the oldest's; ties, the first in the fleet."""
    first = [("v3", T0), ("v1", T0 + 0.01), ("v2", T0 + 0.02)]  # v3 calls first
    at_once = [("v3", T0), ("v2", T0), ("v1", T0)]
    for values, heard, taken in (((1.0, 3.0, 2.0), first, "v2"), ((None, None, None), first, "v3"),
                                 ((2.0, None, 2.0), first, "v3"), ((None, 2.0, None), first, "v2"),
                                 ((None, None, None), at_once, "v1"), ((1.0, 1.0, 1.0), at_once, "v1")):
        pe = person(switch_time=0.0)
        for v, t in heard:  # each heard once first: pending, the person not yet answering anyone
            pe.calls[v] = Call(t, t, values[int(v[1]) - 1])
        got = {}
        for v, t in heard:
            got[v] = pe.respond(v, k=1, episode=0, authority="A", pi_H=1, pi_A=1, x_hat=X, now=T0 + 0.03,
                                attention=values[int(v[1]) - 1]).intent
        assert [v for v, i in got.items() if i == "override"] == [taken], (values, got)


def test_a_call_expires_when_its_vehicle_goes_quiet():
    pe = person(request_timeout=2.0)
    pe.respond("v1", k=1, episode=0, authority="A", pi_H=1, pi_A=1, x_hat=X, now=T0)
    pe.respond("v2", k=1, episode=0, authority="A", pi_H=1, pi_A=1, x_hat=X, now=T0)  # pending behind v1's hold
    assert [p[0] for p in pe.view(T0 + 1.9).pending] == ["v2"]
    assert pe.view(T0 + 2.1).pending == ()


def test_a_decision_under_H_for_a_vehicle_not_flown_is_answered_release():
    pe = person()
    pe.respond("v1", k=1, episode=0, authority="A", pi_H=1, pi_A=1, x_hat=X, now=T0)
    r = pe.respond("v2", k=4, episode=0, authority="H", pi_H=0, pi_A=0, x_hat=X, now=T0 + 0.1)
    assert r.intent == "release" and not r.holds_authority and pe.holding == "v1" and pe.stats.disowned == 1


def test_the_arbiter_taking_the_vehicle_back_ends_the_hold():
    pe = person(switch_time=0.5)
    pe.respond("v1", k=1, episode=0, authority="A", pi_H=1, pi_A=1, x_hat=X, now=T0)
    pe.respond("v1", k=2, episode=0, authority="A", pi_H=0, pi_A=0, x_hat=X, now=T0 + 0.1)  # a failsafe
    assert pe.holding is None and pe.view(T0 + 0.1).switch_until == T0 + 0.6
    assert pe.respond("v2", k=1, episode=0, authority="A", pi_H=1, pi_A=1, x_hat=X, now=T0 + 0.2).intent == "idle"
    assert pe.respond("v2", k=2, episode=0, authority="A", pi_H=1, pi_A=1, x_hat=X, now=T0 + 0.6).intent == "override"


def test_free_and_ready_the_person_answers_as_the_vehicles_own_human():
    """[operator] p, drifts and draws per vehicle: a free person's answers to one vehicle are
    that vehicle's HumanModel's (its seed, its p_k of the episode)."""
    drift = ("linear", 0.9, 5)
    humans = {v: HumanModel(SC.model.p, SC.model.K, seed=7 + i, drift=drift) for i, v in enumerate(FLEET)}
    pe = Person(humans, switch_time=0.0)
    twin = HumanModel(SC.model.p, SC.model.K, seed=8, drift=drift)  # v2's
    for e in range(8):
        for k in range(1, 31):
            r = pe.respond("v2", k=k, episode=e, authority="A", pi_H=1, pi_A=0, x_hat=X, now=T0 + 30 * e + k)
            assert r == twin.respond(k=k, episode=e, authority="A", pi_H=1, pi_A=0, x_hat=X)
            if r.holds_authority:  # hand it straight back
                pe.respond("v2", k=k, episode=e, authority="H", pi_H=1, pi_A=1, x_hat=X, now=T0 + 30 * e + k)


def test_no_spontaneous_override_while_busy():
    pe = person(rate=0.9, switch_time=0.0)
    rng = np.random.default_rng(3)
    for now, v, before, (pi_H, _), r, _ in fly(pe, rng, 500, valued=0.0):
        if r.spontaneous:
            assert before == "A" and not pi_H and pe.holding == v and not pe.calls


def test_bad_input_is_a_value_error_and_changes_nothing():
    pe = person()
    for kw in (dict(vehicle="v9"), dict(k=0), dict(k=31), dict(x_hat=[1.0])):
        args = dict(vehicle="v1", k=1, episode=0, authority="A", pi_H=1, pi_A=1, x_hat=X, now=T0)
        args.update(kw)
        with pytest.raises(ValueError):
            pe.respond(args.pop("vehicle"), **args)
    assert pe.calls == {} and pe.holding is None and pe.heard["v1"] == (0, 0)
    with pytest.raises(ValueError):
        person(switch_time=-1.0)
    with pytest.raises(ValueError):
        person(switch_time=float("nan"))
