"""arbiter.wire.protocol: key expressions, payload round trips, every refusal reason, garbage never raises."""

import json
import math

import msgspec
import pytest
from hypothesis import given, strategies as st

from arbiter.wire import protocol as P

NOW = 1_700_000_000.0


def outbox(vehicle="v1", sender="arbiter-test"):
    return P.Outbox(vehicle, sender)


def one_of_each(o: P.Outbox, stamp=NOW):
    return [
        o.make(P.State, k=1, episode=0, stamp=stamp, authority="A", x_hat=[1.0, -0.5], t=0.0),
        o.make(P.Decision, k=1, episode=0, stamp=stamp, pi_H=1, pi_A=0, regime="override",
               authority="A", x_hat=[1.0, -0.5], p_hat=0.4, policy="flip-team"),
        o.make(P.Decision, k=2, episode=0, stamp=stamp, pi_H=1, pi_A=1, regime="handoff",
               authority="H", x_hat=[1.0, -0.5]),
        o.make(P.Intent, k=1, episode=0, stamp=stamp, intent="override", pi_H=1, spontaneous=True),
        o.make(P.Intent, k=1, episode=0, stamp=stamp, intent="request-handoff", pi_H=1),
        o.make(P.Intent, k=1, episode=0, stamp=stamp, intent="idle", pi_H=0),
        o.make(P.Setpoint, k=1, episode=0, stamp=stamp, u=[0.25], source="operator"),
        o.make(P.Setpoint, k=1, episode=0, stamp=stamp, u=[-0.25], source="autonomy"),
        o.make(P.Alert, k=3, episode=0, stamp=stamp, reason="p_hat below p_lower", p_hat=0.1,
               p_lower=0.6, p_upper=0.6),
        o.make(P.Diagnostics, k=0, episode=0, stamp=stamp, fields={"rate_hz": 10.0, "selected": "H"}),
        o.make(P.Episode, k=30, episode=0, stamp=stamp, J=43.2, switches=2, human_fraction=0.5),
    ]


def test_keys_and_vehicle_validation():
    keys = P.VehicleKeys("uav-7_b")
    assert keys.decision == "flipteam/uav-7_b/decision"
    assert keys.operator_intent == "flipteam/uav-7_b/operator/intent"
    assert keys.autonomy_setpoint == "flipteam/uav-7_b/autonomy/setpoint"
    assert keys.operator_alive == "flipteam/uav-7_b/operator/alive"
    assert keys.arbiter_alive == "flipteam/uav-7_b/arbiter/alive"
    assert {keys.state, keys.alert, keys.diagnostics, keys.episode, keys.operator_setpoint} == {
        f"flipteam/uav-7_b/{c}" for c in ("state", "alert", "diagnostics", "episode", "operator/setpoint")}
    assert P.parse_key("flipteam/v1/operator/intent") == ("v1", "operator/intent")
    assert P.parse_key("flipteam/v1/nope") is None
    assert P.parse_key("other/v1/state") is None
    for bad in ["", "a/b", "a*", "$x", "a b", "x" * 65, "v1/**", "é", None, 3]:
        with pytest.raises(ValueError):
            P.validate_vehicle(bad)
    with pytest.raises(ValueError):
        P.key("v1", "nope")
    P.validate_vehicle("x" * 64)


def test_round_trip_every_kind():
    o = outbox()
    for msg in one_of_each(o):
        raw = P.encode(msg)
        doc = json.loads(raw)
        assert doc["schema"] == 1 and doc["kind"] == msg.__struct_config__.tag
        for field in ("vehicle", "sender", "seq", "k", "episode", "stamp"):
            assert field in doc
        assert P.decode(raw) == msg
    seqs = [m.seq for m in one_of_each(o)]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)


def test_outbox_encode_gives_the_channel_key():
    o = outbox()
    assert o.encode(P.Intent, k=1, episode=0, stamp=NOW, intent="idle", pi_H=0)[0] == "flipteam/v1/operator/intent"
    assert o.encode(P.Setpoint, k=1, episode=0, stamp=NOW, u=[0.0], source="autonomy")[0] == "flipteam/v1/autonomy/setpoint"
    assert o.encode(P.Decision, k=1, episode=0, stamp=NOW, pi_H=0, pi_A=0, regime="retain",
                    authority="H", x_hat=[0.0])[0] == "flipteam/v1/decision"


def test_regime_of_matches_eqs_3_4():
    assert P.regime_of("A", 0, 0) == "retain"
    assert P.regime_of("A", 1, 0) == "override"
    assert P.regime_of("A", 1, 1) == "handoff"
    assert P.regime_of("A", 0, 1) == "retain"
    assert P.regime_of("H", 1, 1) == "handoff"
    assert P.regime_of("H", 1, 0) == "retain"


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_refused_on_encode(bad):
    o = outbox()
    with pytest.raises(P.ProtocolError) as e:
        P.encode(o.make(P.State, k=1, episode=0, stamp=NOW, authority="H", x_hat=[bad], t=0.0))
    assert e.value.reason is P.Refusal.MALFORMED
    with pytest.raises(P.ProtocolError):
        P.encode(o.make(P.Setpoint, k=1, episode=0, stamp=NOW, u=[0.0, bad], source="operator"))


def test_inconsistent_messages_refused():
    o = outbox()
    with pytest.raises((ValueError, msgspec.ValidationError)):
        o.make(P.Decision, k=1, episode=0, stamp=NOW, pi_H=1, pi_A=0, regime="retain", authority="A", x_hat=[0.0])
    with pytest.raises((ValueError, msgspec.ValidationError)):
        o.make(P.Intent, k=1, episode=0, stamp=NOW, intent="idle", pi_H=1)
    with pytest.raises((ValueError, msgspec.ValidationError)):
        o.make(P.Intent, k=1, episode=0, stamp=NOW, intent="request-handoff", pi_H=1, spontaneous=True)


def _decision_bytes(**over):
    o = outbox(sender=over.pop("sender", "arbiter-test"))
    o.seq = over.pop("seq", 1) - 1
    msg = o.make(P.Decision, k=1, episode=0, stamp=over.pop("stamp", NOW), pi_H=1, pi_A=0,
                 regime="override", authority="A", x_hat=[1.0, 2.0])
    doc = json.loads(P.encode(msg))
    doc.update(over)
    return json.dumps(doc).encode()


def test_every_refusal_reason_is_produced_and_counted():
    ib = P.Inbox("v1", max_age=1.0, future_tolerance=0.2)
    key = "flipteam/v1/decision"
    cases = [
        (b"not json", key, P.Refusal.MALFORMED),
        (b'{"kind": "decision"}', key, P.Refusal.MALFORMED),
        (_decision_bytes(pi_H="1"), key, P.Refusal.MALFORMED),          # wrong type, no coercion
        (_decision_bytes(pi_H=True), key, P.Refusal.MALFORMED),         # bool is not an int
        (_decision_bytes(k=1.0), key, P.Refusal.MALFORMED),            # float for an int
        (_decision_bytes(k=0.5), key, P.Refusal.MALFORMED),
        (_decision_bytes(x_hat=[]), key, P.Refusal.MALFORMED),
        (_decision_bytes(extra=1), key, P.Refusal.MALFORMED),           # unknown field
        (_decision_bytes().replace(b"[1.0, 2.0]", b"[1e999, 2.0]"), key, P.Refusal.MALFORMED),
        (_decision_bytes().replace(b"[1.0, 2.0]", b"[NaN, 2.0]"), key, P.Refusal.MALFORMED),
        (_decision_bytes(regime="handoff"), key, P.Refusal.MALFORMED),  # contradicts (pi_H, pi_A)
        (_decision_bytes(), "flipteam/v1", P.Refusal.MALFORMED),        # not a data key
        (_decision_bytes(schema=2), key, P.Refusal.WRONG_SCHEMA_VERSION),
        (_decision_bytes(schema=2, bogus=[1]), key, P.Refusal.WRONG_SCHEMA_VERSION),
        (_decision_bytes(), "flipteam/v2/decision", P.Refusal.FOREIGN_VEHICLE),
        (_decision_bytes(vehicle="v2"), key, P.Refusal.FOREIGN_VEHICLE),
        (_decision_bytes(), "flipteam/v1/state", P.Refusal.WRONG_KIND),
        (_decision_bytes(), "flipteam/v1/operator/alive", P.Refusal.WRONG_KIND),
        (_decision_bytes(stamp=NOW - 1.5), key, P.Refusal.STALE),
        (_decision_bytes(stamp=NOW + 0.5), key, P.Refusal.FROM_THE_FUTURE),
    ]
    for raw, k, reason in cases:
        assert ib.receive(raw, k, NOW) is reason, (raw, k)
    assert ib.accepted == 0
    # seq: 5 accepted, 5 again duplicate, 3 out of order, 6 accepted, 5 still a duplicate
    assert isinstance(ib.receive(_decision_bytes(seq=5), key, NOW), P.Decision)
    assert ib.receive(_decision_bytes(seq=5), key, NOW) is P.Refusal.DUPLICATE
    assert ib.receive(_decision_bytes(seq=3), key, NOW) is P.Refusal.OUT_OF_ORDER
    assert isinstance(ib.receive(_decision_bytes(seq=6), key, NOW), P.Decision)
    assert ib.receive(_decision_bytes(seq=5), key, NOW) is P.Refusal.DUPLICATE
    # a restarted sender has a new id and starts fresh
    assert isinstance(ib.receive(_decision_bytes(seq=1, sender="arbiter-restarted"), key, NOW), P.Decision)
    # within tolerance both ways is fine
    assert isinstance(ib.receive(_decision_bytes(seq=7, stamp=NOW - 0.9), key, NOW), P.Decision)
    assert isinstance(ib.receive(_decision_bytes(seq=8, stamp=NOW + 0.1), key, NOW), P.Decision)
    expected = {r.value: 0 for r in P.Refusal}
    for _, _, reason in cases:
        expected[reason.value] += 1
    expected["duplicate"] += 2
    expected["out-of-order"] += 1
    assert ib.refusals == expected
    assert set(ib.refusals) == {r.value for r in P.Refusal}
    assert ib.accepted == 5 and ib.refused == sum(expected.values())


def test_refused_messages_do_not_advance_seq():
    ib = P.Inbox("v1", max_age=1.0)
    key = "flipteam/v1/decision"
    assert ib.receive(_decision_bytes(seq=10, stamp=NOW - 5), key, NOW) is P.Refusal.STALE
    assert isinstance(ib.receive(_decision_bytes(seq=9), key, NOW), P.Decision)


def test_kinds_filter():
    ib = P.Inbox("v1", kinds=(P.Decision,))
    o = outbox()
    k, raw = o.encode(P.State, k=1, episode=0, stamp=NOW, authority="H", x_hat=[0.0], t=0.0)
    assert ib.receive(raw, k, NOW) is P.Refusal.WRONG_KIND
    assert isinstance(ib.receive(_decision_bytes(seq=4), "flipteam/v1/decision", NOW), P.Decision)


def test_seq_tracked_per_channel():
    """One seq counter per sender over all keys; the receiver tracks (sender, channel), so
    interleaved channels never look out of order."""
    ib = P.Inbox("v1")
    o = outbox()
    k2, state = o.encode(P.State, k=1, episode=0, stamp=NOW, authority="A", x_hat=[0.0], t=0.0)
    k1, dec = o.encode(P.Decision, k=1, episode=0, stamp=NOW, pi_H=0, pi_A=0, regime="retain",
                       authority="A", x_hat=[0.0])
    assert isinstance(ib.receive(dec, k1, NOW), P.Decision)
    assert isinstance(ib.receive(state, k2, NOW), P.State)


def test_new_sender_ids_differ():
    ids = {P.new_sender_id("operator") for _ in range(100)}
    assert len(ids) == 100 and all(i.startswith("operator-") for i in ids)


KEYS = st.sampled_from(["flipteam/v1/decision", "flipteam/v1/state", "flipteam/v2/decision",
                        "flipteam/v1/operator/intent", "junk", "flipteam/v1/operator/alive", ""])


@given(raw=st.binary(max_size=300), key=KEYS, now=st.floats(allow_nan=True, allow_infinity=True))
def test_random_bytes_never_raise_always_counted(raw, key, now):
    ib = P.Inbox("v1")
    out = ib.receive(raw, key, now)
    assert isinstance(out, P.Refusal)
    assert ib.refused == 1 and ib.refusals[out.value] == 1


JSONISH = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids, max_size=4),
    max_leaves=12)


@given(mutation=st.dictionaries(st.sampled_from(
    ["kind", "schema", "vehicle", "sender", "seq", "k", "episode", "stamp", "pi_H", "pi_A",
     "regime", "authority", "x_hat", "p_hat", "policy", "zzz"]), JSONISH, min_size=1, max_size=4))
def test_mutated_decisions_never_raise(mutation):
    """Valid decisions with fields replaced by arbitrary JSON: a Decision or a counted refusal."""
    doc = json.loads(_decision_bytes())
    doc.update(mutation)
    raw = json.dumps(doc, allow_nan=True).encode()
    ib = P.Inbox("v1")
    out = ib.receive(raw, "flipteam/v1/decision", NOW)
    if isinstance(out, P.Refusal):
        assert ib.refused == 1
    else:
        assert isinstance(out, P.Decision) and ib.accepted == 1
        assert all(math.isfinite(v) for v in out.x_hat)
        assert out.regime == P.regime_of(out.authority, out.pi_H, out.pi_A)


# The step's two messages, encoded once (Outbox.encode_decision / encode_state): the core's domain.
_finite = st.floats(allow_nan=False, allow_infinity=False)
_stamp = st.one_of(st.floats(0.0, 1e11), st.integers(0, 10**11))  # the shell's time (an int in tests)
_x_hat = st.lists(_finite, min_size=1, max_size=8)
# The policy's choices: under H only retain (0, 0) or handoff (1, 1) (eq. 3); under A all three.
_choice = st.sampled_from([("H", 0, 0, "retain"), ("H", 1, 1, "handoff"), ("A", 0, 0, "retain"),
                           ("A", 1, 0, "override"), ("A", 1, 1, "handoff")])


@given(k=st.integers(1, 2**31), episode=st.integers(0, 2**31), stamp=_stamp, choice=_choice, x_hat=_x_hat,
       p_hat=st.one_of(st.none(), st.floats(0.0, 1.0)),
       policy=st.sampled_from(["optimal", "theorem", "state", "always-autonomous", ""]))
def test_the_decision_encoded_once_is_the_checked_encoding_and_is_accepted(k, episode, stamp, choice, x_hat,
                                                                           p_hat, policy):
    authority, pi_H, pi_A, regime = choice
    once = outbox().encode_decision(k, episode, stamp, pi_H, pi_A, regime, authority, x_hat, p_hat, policy)
    checked = outbox().encode(P.Decision, k=k, episode=episode, stamp=stamp, pi_H=pi_H, pi_A=pi_A, regime=regime,
                              authority=authority, x_hat=x_hat, p_hat=p_hat, policy=policy)
    assert once == checked
    msg = P.Inbox("v1").receive(once[1], once[0], float(stamp))
    assert isinstance(msg, P.Decision) and (msg.k, msg.x_hat, msg.regime, msg.p_hat) == (k, x_hat, regime, p_hat)


@given(k=st.integers(1, 2**31), episode=st.integers(0, 2**31), stamp=_stamp,
       authority=st.sampled_from(["H", "A"]), x_hat=_x_hat, t=_finite)
def test_the_state_encoded_once_is_the_checked_encoding_and_is_accepted(k, episode, stamp, authority, x_hat, t):
    once = outbox().encode_state(k, episode, stamp, authority, x_hat, t)
    assert once == outbox().encode(P.State, k=k, episode=episode, stamp=stamp, authority=authority, x_hat=x_hat, t=t)
    msg = P.Inbox("v1").receive(once[1], once[0], float(stamp))
    assert isinstance(msg, P.State) and (msg.k, msg.x_hat, msg.t) == (k, x_hat, t)


def test_an_arbiters_declared_input_keys_are_the_data_keys_under_its_subscriptions():
    """The keys the arbiter declares in its Zenoh session (so that Zenoh keeps their routes) are
    exactly the data channels under its wildcard subscriptions: the operator's intent and
    setpoint and autonomy's setpoint, each of them under one subscription."""
    import zenoh

    keys = P.VehicleKeys("v3")
    assert keys.inputs == ("flipteam/v3/operator/intent", "flipteam/v3/operator/setpoint",
                           "flipteam/v3/autonomy/setpoint")
    assert keys.input_subscriptions == ("flipteam/v3/operator/*", "flipteam/v3/autonomy/*")
    data_keys = [P.key("v3", channel) for channel in P.CHANNEL_KIND]
    under = {k for k in data_keys
             if any(zenoh.KeyExpr(sub).includes(zenoh.KeyExpr(k)) for sub in keys.input_subscriptions)}
    assert set(keys.inputs) == under


# ------------------------------------------------------------------ the person of a fleet (issue 26)

FLEET = ["v1", "v2", "v3"]


def person(o=None, **fields):
    """A Person message of ``o`` (v1's outbox by default): flying v1, v3 calling since NOW - 2."""
    base = dict(person="p1", fleet=FLEET, activity="flying", holding="v1", attending="v1", switch_time=1.5,
                pending=[P.Request(vehicle="v3", since=NOW - 2.0, value=4.5)])
    base.update(fields)
    return (o or outbox()).make(P.Person, k=7, episode=2, stamp=NOW, **base)


def test_person_round_trips_on_its_key_and_is_accepted():
    o = outbox(sender="person-test")
    msg = person(o)
    key_expr, raw = o.key_of(msg), P.encode(msg)
    assert key_expr == "flipteam/v1/person" == P.VehicleKeys("v1").person
    doc = json.loads(raw)
    assert doc["kind"] == "person" and doc["pending"] == [{"vehicle": "v3", "since": NOW - 2.0, "value": 4.5}]
    assert doc["rule"] == "value-then-oldest"
    assert P.decode(raw) == msg
    assert P.parse_key(key_expr) == ("v1", "person")
    got = P.Inbox("v1").receive(raw, key_expr, NOW)
    assert got == msg and got.busy_elsewhere("v3") and not got.busy_elsewhere("v1")
    # the person's key is not under the arbiter's input subscriptions: an arbiter of today never sees it
    assert key_expr not in P.VehicleKeys("v1").inputs
    # on another vehicle's key, or another kind on the person's key: refused
    assert P.Inbox("v2").receive(raw, key_expr, NOW) is P.Refusal.FOREIGN_VEHICLE
    intent = P.encode(o.make(P.Intent, k=1, episode=0, stamp=NOW, intent="idle", pi_H=0))
    assert P.Inbox("v1").receive(intent, key_expr, NOW) is P.Refusal.WRONG_KIND
    assert P.Inbox("v1").receive(raw, "flipteam/v1/operator/intent", NOW) is P.Refusal.WRONG_KIND


def test_every_consistent_activity_is_accepted():
    """free before any hold, free just after one (switch_until set), switching, flying."""
    for fields in (dict(activity="free", holding=None, attending=None, pending=[]),
                   dict(activity="free", holding=None, attending="v2", switch_until=NOW + 1.0),
                   dict(activity="switching", holding=None, attending="v1", switch_to="v3", switch_until=NOW + 1.0),
                   dict(activity="flying", pending=[P.Request(vehicle="v2", since=NOW), P.Request(vehicle="v3", since=NOW)])):
        msg = person(**fields)
        assert P.decode(P.encode(msg)) == msg
    free = person(activity="free", holding=None, attending="v2", pending=[])
    assert not any(free.busy_elsewhere(v) for v in FLEET)
    switching = person(activity="switching", holding=None, attending="v1", switch_to="v3", switch_until=NOW + 1)
    assert switching.busy_elsewhere("v1") and switching.busy_elsewhere("v2") and not switching.busy_elsewhere("v3")


INCONSISTENT_PERSONS = [
    (dict(holding="v9", attending="v9"), "not in the person's fleet"),
    (dict(fleet=["v1", "v1"]), "twice"),
    (dict(pending=[P.Request(vehicle="v3", since=NOW), P.Request(vehicle="v3", since=NOW)]), "twice"),
    (dict(activity="free"), "contradicts"),                                  # free while holding v1
    (dict(activity="flying", holding=None), "contradicts"),
    (dict(switch_to="v3"), "contradicts"),                                   # flying and switching
    (dict(attending="v2"), "flying"),                                        # flying v1, attending v2
    (dict(pending=[P.Request(vehicle="v1", since=NOW)]), "flying"),          # its own vehicle pending
    (dict(switch_until=NOW + 1), "flying"),
    (dict(activity="switching", holding=None, attending="v3", switch_to="v3", switch_until=NOW), "switching"),
    (dict(activity="switching", holding=None, attending="v1", switch_to="v2", switch_until=NOW), "switching"),
    (dict(activity="switching", holding=None, attending="v1", switch_to="v3"), "switching"),
    (dict(activity="free", holding=None, attending=None, switch_until=NOW), "without a vehicle attended"),
]


@pytest.mark.parametrize("fields,words", INCONSISTENT_PERSONS)
def test_an_inconsistent_person_is_refused(fields, words):
    """Built in code: a ValueError naming the contradiction; on the wire: malformed, counted."""
    with pytest.raises(ValueError, match=words):
        person(**fields)
    good = json.loads(P.encode(person()))
    doc = dict(good, **{k: (msgspec.to_builtins(v) if k == "pending" else v) for k, v in fields.items()})
    ib = P.Inbox("v1")
    assert ib.receive(json.dumps(doc).encode(), "flipteam/v1/person", NOW) is P.Refusal.MALFORMED
    assert ib.refusals["malformed"] == 1 and ib.accepted == 0


@pytest.mark.parametrize("change", [
    {"activity": "asleep"}, {"switch_time": -1.0}, {"switch_time": math.inf}, {"rule": "random"},
    {"person": "p 1"}, {"fleet": []}, {"pending": [{"vehicle": "v3", "since": NOW, "extra": 1}]},
    {"pending": [{"vehicle": "v3", "since": NOW, "value": math.nan}]}, {"mood": "tired"}])
def test_a_bad_person_field_is_malformed(change):
    doc = dict(json.loads(P.encode(person())), **change)
    raw = json.dumps(doc).encode()  # NaN and Infinity as JSON's non-standard tokens
    with pytest.raises(P.ProtocolError) as exc:
        P.decode(raw)
    assert exc.value.reason is P.Refusal.MALFORMED


def test_a_decisions_attention_is_optional_and_absent_from_todays_bytes():
    o = outbox()
    plain = o.make(P.Decision, k=1, episode=0, stamp=NOW, pi_H=1, pi_A=0, regime="override", authority="A",
                   x_hat=[1.0, -0.5])
    assert "attention" not in json.loads(P.encode(plain))
    valued = o.make(P.Decision, k=1, episode=0, stamp=NOW, pi_H=1, pi_A=0, regime="override", authority="A",
                    x_hat=[1.0, -0.5], attention=-2.25)
    assert P.decode(P.encode(valued)).attention == -2.25
    with pytest.raises(P.ProtocolError):
        P.encode(o.make(P.Decision, k=1, episode=0, stamp=NOW, pi_H=1, pi_A=0, regime="override", authority="A",
                        x_hat=[1.0, -0.5], attention=math.nan))
