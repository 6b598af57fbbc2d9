"""One person, many vehicles, in one vehicle's core (issue 26 section 2, arbiter/core/attention.py): the
value of the person's attention in each decision, the person-aware choice, and the hard invariant
(never authority H on two vehicles of one person) kept by refusing a takeover the person cannot make."""

from __future__ import annotations

import msgspec
import numpy as np

from arbiter.core.arbitration import Arbiter, ArbiterConfig, Liveliness, Publish, Sample, Telemetry
from arbiter.flipteam.person import Autonomy, PersonState, request
from arbiter.io.scenario_file import load
from arbiter.wire import protocol as P
from tests.support.recorded import assert_replays_identically

T0 = 1.0e9
PERSON: dict[str, P.Outbox] = {}  # the person's envelope per vehicle (its seq goes on)


def core_of(person: str, policy: str = "state") -> Arbiter:
    return Arbiter(load("quadrotor-altitude"), ArbiterConfig(person=person, policy=policy), "arbiter-test")


def decisions(out) -> list[P.Decision]:
    return [P.decode(a.payload) for a in out if isinstance(a, Publish) and a.key.endswith("/decision")]


def person_sample(now: float, activity: str = "free", holding=None, pending=(), vehicle="v1") -> Sample:
    fields = dict(person="p1", fleet=["v1", "v2", "v3"], activity=activity, holding=holding,
                  attending=holding, pending=[P.Request(vehicle=v, since=now - 1.0, value=val) for v, val in pending])
    msg = PERSON.setdefault(vehicle, P.Outbox(vehicle, "person-test")).make(P.Person, k=0, episode=0, stamp=now, **fields)
    return Sample(now=now, key=P.key(vehicle, "person"), payload=P.encode(msg))


OPERATOR = P.Outbox("v1", "operator-test")


def take(core, now, k, pi_H=1, kind="override"):
    """The console's answer to step k: its intent and its setpoint (H needs both)."""
    for key, msg in ((P.key("v1", "operator/intent"),
                      OPERATOR.make(P.Intent, k=k, episode=1, stamp=now, intent=kind, pi_H=pi_H)),
                     (P.key("v1", "operator/setpoint"),
                      OPERATOR.make(P.Setpoint, k=k, episode=1, stamp=now, u=[0.0], source="operator"))):
        core.handle(Sample(now=now, key=key, payload=P.encode(msg)))


def first_step(core, events=(), altitude=10.5, velocity=1.0):
    """The operator alive, the given events, then the first sample: step 1's actions."""
    out = core.handle(Liveliness(now=T0, key=core.keys.operator_alive, alive=True))
    for ev in events:
        out += core.handle(ev)
    return out + core.handle(Telemetry(now=T0 + 0.01, time_boot_ms=0, altitude=altitude, velocity=velocity))


def test_without_a_person_the_decision_has_no_attention_field():
    d, = decisions(first_step(core_of("none")))
    assert d.attention is msgspec.UNSET and b"attention" not in P.encode(d)


def test_each_decision_carries_the_value_of_attention_from_the_tables():
    """The value is flipteam.person.request's at x_hat_k, under alpha_k (eqs. 11, 13, autonomy to the end)."""
    core = core_of("blind", policy="optimal")
    d, = decisions(first_step(core))
    policy = core.propensity.policy
    expected = request(policy, Autonomy.of(core.model), 0, 1, np.array(d.x_hat), "A", PersonState()).value
    assert d.attention == expected and np.isfinite(expected)


def test_a_takeover_while_the_person_flies_another_vehicle_is_refused_and_authority_stays_A():
    """The hard invariant from the arbiter's side: the person holds v2, so the console's override of v1
    is filed as an idle answer (counted person/busy-elsewhere) and alpha_2 = A; the same intent
    with the person free gives H."""
    for busy in (True, False):
        core = core_of("blind")
        events = [person_sample(T0 + 0.005, "flying", holding="v2")] if busy else [person_sample(T0 + 0.005)]
        d, = decisions(first_step(core, events))
        take(core, T0 + 0.02, d.k)
        assert core.is_H is (not busy), busy
        assert core.refused.get("person/busy-elsewhere", 0) == (1 if busy else 0)


def test_a_stale_person_state_constrains_nothing():
    core = core_of("blind")
    d, = decisions(first_step(core, [person_sample(T0 - 5.0, "flying", holding="v2")]))
    take(core, T0 + 0.02, d.k)
    assert core.is_H and not core.refused


def test_aware_does_not_call_a_person_who_cannot_come():
    """At x = (0.5, 1) step 1's own policy calls (a handoff under A); with the person busy on v2 the
    aware decision retains (it would only pay h), with the person free it calls as the policy does."""
    free, = decisions(first_step(core_of("aware"), [person_sample(T0 + 0.005)]))
    busy, = decisions(first_step(core_of("aware"), [person_sample(T0 + 0.005, "flying", holding="v2")]))
    blind, = decisions(first_step(core_of("blind"), [person_sample(T0 + 0.005, "flying", holding="v2")]))
    assert free.regime != "retain" and free.pi_H == 1
    assert blind.regime == free.regime  # blind calls whatever the person does
    assert (busy.regime, busy.pi_H) == ("retain", 0)


def test_aware_leaves_the_person_to_a_larger_value_and_asks_to_hand_back_for_one():
    """Under A, a call waits when another vehicle's pending call is worth more; under H, the step asks
    to hand back (a handoff) when a pending call elsewhere is worth more than keeping the person."""
    core = core_of("aware")
    d, = decisions(first_step(core, [person_sample(T0 + 0.005, pending=[("v2", 1e9)])]))
    assert (d.regime, d.pi_H) == ("retain", 0)
    low, = decisions(first_step(core_of("aware"), [person_sample(T0 + 0.005, pending=[("v2", -1e9)])]))
    assert low.pi_H == 1
    core = core_of("aware")  # take v1, then a larger value waits elsewhere
    d, = decisions(first_step(core, [person_sample(T0 + 0.005)]))
    take(core, T0 + 0.02, d.k)
    assert core.is_H
    core.handle(person_sample(T0 + 0.03, "flying", holding="v1", pending=[("v2", 1e9)]))
    d2, = decisions(core.handle(Telemetry(now=T0 + 0.11, time_boot_ms=100, altitude=10.5, velocity=1.0)))
    assert (d2.authority, d2.regime, d2.pi_A) == ("H", "handoff", 1)


def test_a_run_with_the_persons_state_replays_identically(tmp_path):
    core = Arbiter(load("quadrotor-altitude"), ArbiterConfig(person="aware", policy="optimal"), "arbiter-test")
    events = [Liveliness(now=T0, key=core.keys.operator_alive, alive=True), person_sample(T0 + 0.005)]
    for i in range(40):
        events.append(Telemetry(now=T0 + 0.01 + i * 0.1, time_boot_ms=i * 100, altitude=10.5 - 0.01 * i,
                                velocity=1.0))
        if i == 10:
            events.append(person_sample(T0 + 1.05, "flying", holding="v2"))
    assert_replays_identically(tmp_path, core, events)


def test_an_opportunity_met_while_the_person_is_busy_elsewhere_is_not_evidence_of_p():
    """The propensity per context: under blind, the optimal policy's override opportunity at step 15
    (x = (1, 1)) unanswered because the person flies v2 is counted apart, not as an override not
    exercised; with the person free, the same unanswered opportunity is eq. 24's evidence."""
    counts = {}
    for busy in (True, False):
        core = core_of("blind", policy="optimal")
        out = first_step(core, [person_sample(T0 + 0.005, "flying", holding="v2") if busy else person_sample(T0 + 0.005)],
                         altitude=11.0, velocity=1.0)
        for i in range(1, 20):
            now = T0 + 0.01 + i * 0.1
            for d in decisions(out):
                core.handle(Sample(now=now - 0.05, key=P.key("v1", "operator/intent"), payload=P.encode(
                    OPERATOR.make(P.Intent, k=d.k, episode=1, stamp=now - 0.05, intent="idle", pi_H=0))))
            if i % 5 == 0:
                core.handle(person_sample(now - 0.02, "flying", holding="v2") if busy else person_sample(now - 0.02))
            out = core.handle(Telemetry(now=now, time_boot_ms=i * 100, altitude=11.0, velocity=1.0))
        counts[busy] = (core.propensity.counts.N.sum(), core.cycle.attention.busy_calls)
    assert counts[False][0] >= 1 and counts[False][1] == 0, counts
    assert counts[True] == (0, counts[False][0]), counts


# ------------------------------------------------------------------ the fleet's lockstep board (.board)

def board_of(vehicle: str = "v1", fleet=("v1", "v2", "v3"), person: str = "aware", switch: float = 0.0):
    from arbiter.core.board import Board

    return Board(person, load("quadrotor-altitude").model, vehicle, 2.0, fleet, switch, 0.1)


def entry(vehicle: str, k: int, now: float, episode: int = 1, authority: str = "A", regime: str = "override",
          value: float = 1.0, seq: list = [0]) -> tuple[bytes, str]:
    seq[0] += 1
    msg = P.StepRequest(vehicle=vehicle, sender="arbiter-test", seq=seq[0], k=k, episode=episode, stamp=now,
                        authority=authority, regime=regime, value=value, saving=value, arrival=None)
    return P.encode(msg), P.key(vehicle, "request")


def test_the_board_refuses_and_counts_what_is_not_an_entry_of_its_fleet():
    b, now = board_of(), T0
    raw, key = entry("v2", 1, now)
    assert b.receive(raw, P.key("v9", "request"), now) == "board/foreign-vehicle"
    assert b.receive(b"{", key, now) == "board/malformed"
    assert b.receive(raw, P.key("v3", "request"), now) == "board/wrong-kind"  # v2's payload on v3's key
    assert b.receive(raw, key, now + 10.0) == "board/stale"
    assert b.receive(*entry("v1", 1, now), now) is None and not b.complete(1, 1)  # our own, come back: not filed
    assert b.receive(raw, key, now) is None
    assert b.receive(raw, key, now) == "board/duplicate"
    assert not b.complete(1, 1)  # v1's own entry and v3's are missing


def test_a_whole_board_is_decided_by_the_offline_rule_and_the_invariant_is_checked_on_the_next():
    from arbiter.flipteam.person import decide
    from arbiter.flipteam.strategies import make_policy

    m = load("quadrotor-altitude").model
    b, now = board_of("v2"), T0
    x = np.array([2.0, 1.0])
    mine = b.own(make_policy("state", m), 1, 1, x, "A")
    assert not b.complete(1, 1)
    for v, value in (("v1", 50.0), ("v3", 1.0)):
        assert b.receive(*entry(v, 1, now, value=value), now) is None
    assert b.complete(1, 1)
    board = list(b.entries[(1, 1)])
    choice, note = b.decide(1, 1)
    assert note is None and choice == decide(1, board, PersonState(), 1, "aware")
    assert b.receive(*entry("v1", 1, now), now) == "board/late"  # that step is decided
    # step 2: v1 and v3 both under H, which no person's answer can make: counted and noted
    b.own(make_policy("state", m), 1, 2, x, "A")
    for v in ("v1", "v3"):
        assert b.receive(*entry(v, 2, now, authority="H", regime="retain"), now) is None
    _, note = b.decide(1, 2)
    assert b.invariant == 1 and "authority H on vehicles [0, 2]" in note
