"""The person at the console (arbiter/tools/console/pilot.py), pure: hold-to-fly answers each
decision as docs/console.md's table says (letting go under H is a release), their setpoint only
when they hold authority, and the page's messages parsed or refused by name."""

from __future__ import annotations

import pytest

from arbiter.core import protocol as P
from arbiter.flipteam.authority import next_authority
from arbiter.tools.console.pilot import Input, Person, Select, parse

OP = P.Outbox("v1", "arbiter-test")


def _decision(authority, pi_H, pi_A):
    return OP.make(P.Decision, k=3, episode=1, stamp=1.0, pi_H=pi_H, pi_A=pi_A, authority=authority,
                   regime=P.regime_of(authority, pi_H, pi_A), x_hat=[1.0, 0.0])


@pytest.mark.parametrize("authority", ["A", "H"])
@pytest.mark.parametrize("pair", [(0, 0), (1, 0), (1, 1), (0, 1)])
@pytest.mark.parametrize("hold", [False, True])
def test_hold_to_fly(authority, pair, hold):
    person = Person(u_limit=5.0)
    person.update(Input(hold=hold, u=4.5), now=0.0)
    d = _decision(authority, *pair)
    r = person.respond_to(d)
    expected = {("A", True): "override", ("A", False): "idle", ("H", True): "idle", ("H", False): "release"}
    assert r.intent == expected[(authority, hold)]
    assert r.pi_H == (0 if r.intent == "idle" else 1)
    # The person holds authority for the step exactly when they hold the key (eqs. 3-4 with a
    # release honoured): under A an override always passes it, under H idle always keeps it.
    assert r.holds_authority == hold
    if authority == "A" or r.intent != "release":
        assert r.holds_authority == bool(next_authority(authority == "H", r.pi_H, pair[1], bool(r.pi_H)))
    assert (r.u == (4.5,)) if hold else r.u is None
    assert r.spontaneous == (r.intent == "override" and pair[0] == 0)
    P.encode(OP.make(P.Intent, k=3, episode=1, stamp=1.0, intent=r.intent, pi_H=r.pi_H, spontaneous=r.spontaneous))


def test_a_page_that_went_lets_go():
    person = Person(u_limit=5.0)
    person.update(Input(hold=True, u=1.0), now=10.0)
    assert person.fresh(10.2, 0.25) and not person.fresh(10.3, 0.25)
    person.let_go()
    assert person.respond_to(_decision("H", 0, 0)).intent == "release"
    assert not person.fresh(10.0, 0.25)


@pytest.mark.parametrize("raw, reason", [
    ("not json", "malformed"), ("[]", "malformed"), ('{"type":"input","hold":true}', "malformed"),
    ('{"type":"input","hold":1,"u":0}', "malformed"), ('{"type":"input","hold":true,"u":"1"}', "malformed"),
    ('{"type":"input","hold":true,"u":0,"x":0}', "malformed"), ('{"type":"nope"}', "malformed"),
    (b"\xff\xfe", "malformed"), ('{"type":"select"}', "malformed"), ("{" * 100000, "malformed"),
    ('{"type":"input","hold":true,"u":5.0001}', "out-of-range"),
    ('{"type":"input","hold":true,"u":-1e300}', "out-of-range"),
    ('{"type":"input","hold":true,"u":1e999}', "malformed"),
])
def test_bad_page_messages_are_refused_by_name(raw, reason):
    assert parse(raw, u_limit=5.0) == reason


def test_good_page_messages_parse():
    assert parse('{"type":"input","hold":true,"u":-5}', 5.0) == Input(hold=True, u=-5.0)
    assert parse('{"type":"select","vehicle":"v2"}', 5.0) == Select(vehicle="v2")
