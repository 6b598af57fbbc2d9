"""The person at the console (arbiter/tools/console/pilot.py), pure: hold-to-fly answers each
decision as docs/console.md's table says (letting go under H is a release), their setpoint only
when they hold authority, and the page's messages parsed or refused by name."""

from __future__ import annotations

import pytest

from arbiter.wire import protocol as P
from arbiter.tools.console.pilot import Input, Person, Select, parse

OP = P.Outbox("v1", "arbiter-test")


def _decision(authority, pi_H, pi_A):
    return OP.make(P.Decision, k=3, episode=1, stamp=1.0, pi_H=pi_H, pi_A=pi_A, authority=authority,
                   regime=P.regime_of(authority, pi_H, pi_A), x_hat=[1.0, 0.0])


# docs/console.md's table and eqs. 3-4 written out, case by case (not computed by the code under
# test): (alpha_k, the policy's (pi_H, pi_A) in the decision, key held) -> (intent, spontaneous,
# alpha_{k+1}). Under A, holding the key is an override (pi_H = 1) that the person exercises, so
# eq. 4 gives H whatever pi_A is (a handoff if pi_A = 1, an override if 0); spontaneous when the
# policy's pi_H was 0. Not holding it is idle (pi_H = 0): A stays. Under H, holding it is idle
# (pi_H = 0): eq. 3 hands over only on (1, 1), so H stays. Letting go is a release, honoured
# whatever pi_A is: A at the next step (even where eq. 3 alone, pi_A = 0, would keep H).
EXPECTED = {
    ("A", (0, 0), True): ("override", True, "H"),
    ("A", (0, 1), True): ("override", True, "H"),
    ("A", (1, 0), True): ("override", False, "H"),
    ("A", (1, 1), True): ("override", False, "H"),
    ("A", (0, 0), False): ("idle", False, "A"),
    ("A", (0, 1), False): ("idle", False, "A"),
    ("A", (1, 0), False): ("idle", False, "A"),
    ("A", (1, 1), False): ("idle", False, "A"),
    ("H", (0, 0), True): ("idle", False, "H"),
    ("H", (0, 1), True): ("idle", False, "H"),
    ("H", (1, 0), True): ("idle", False, "H"),
    ("H", (1, 1), True): ("idle", False, "H"),
    ("H", (0, 0), False): ("release", False, "A"),
    ("H", (0, 1), False): ("release", False, "A"),
    ("H", (1, 0), False): ("release", False, "A"),
    ("H", (1, 1), False): ("release", False, "A"),
}
PI_H = {"override": 1, "release": 1, "idle": 0}  # docs/wire.md: the intent's pi_H
LIMIT = 5.0
# the person's u as the page reported it -> the u the answer carries: within the limit as set,
# beyond it clipped to the limit with its sign kept (Person.update does not refuse; parse does)
U = [(4.5, 4.5), (-2.0, -2.0), (0.0, 0.0), (LIMIT, LIMIT), (-LIMIT, -LIMIT),
     (7.5, LIMIT), (-7.5, -LIMIT), (1e300, LIMIT), (-1e300, -LIMIT)]


@pytest.mark.parametrize("authority, pair, hold", sorted(EXPECTED), ids=lambda v: str(v))
@pytest.mark.parametrize("u, carried", U)
def test_hold_to_fly(authority, pair, hold, u, carried):
    intent, spontaneous, after = EXPECTED[(authority, pair, hold)]
    person = Person(u_limit=LIMIT)
    person.update(Input(hold=hold, u=u), now=0.0)
    r = person.respond_to(_decision(authority, *pair))
    assert (r.intent, r.pi_H, r.spontaneous) == (intent, PI_H[intent], spontaneous)
    assert r.holds_authority == (after == "H")  # the person flies step k exactly when alpha_{k+1} = H
    assert r.u == ((carried,) if after == "H" else None)
    P.encode(OP.make(P.Intent, k=3, episode=1, stamp=1.0, intent=r.intent, pi_H=r.pi_H, spontaneous=r.spontaneous))


def test_the_table_is_complete():
    assert {(a, p, h) for a in "AH" for p in ((0, 0), (0, 1), (1, 0), (1, 1)) for h in (False, True)} == set(EXPECTED)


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
