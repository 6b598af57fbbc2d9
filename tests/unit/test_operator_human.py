"""operator_sim.human: the pure decision model."""

import math

import numpy as np
import pytest

from arbiter.io.scenario_file import load
from operator_sim.human import HumanModel, validate_profile

SC = load("quadrotor-altitude")
X = [1.0, -0.5]


def model(seed=0, p=None, rate=0.0):
    return HumanModel(SC.model.p if p is None else p, SC.model.K, seed=seed, spontaneous_rate=rate)


def test_deterministic_for_a_seed_and_independent_of_history():
    a, b = model(seed=3), model(seed=3)
    steps = [(e, k) for e in range(20) for k in range(1, 31)]
    ra = [a.respond(k=k, episode=e, authority="A", pi_H=1, pi_A=0, x_hat=X) for e, k in steps]
    rb = [b.respond(k=k, episode=e, authority="A", pi_H=1, pi_A=0, x_hat=X) for e, k in reversed(steps)]
    assert ra == rb[::-1]
    c = model(seed=4)
    rc = [c.respond(k=k, episode=e, authority="A", pi_H=1, pi_A=0, x_hat=X) for e, k in steps]
    assert [r.intent for r in ra] != [r.intent for r in rc]


@pytest.mark.parametrize("p", [0.05, 0.3, 0.7, 0.95])
def test_override_rate_is_bernoulli_p(p):
    h = model(seed=11, p=np.full(SC.model.L, p))
    n = 3000
    hits = sum(h.respond(k=1 + i % 30, episode=i // 30, authority="A", pi_H=1, pi_A=0, x_hat=X).pi_H
               for i in range(n))
    assert abs(hits / n - p) <= 4 * math.sqrt(p * (1 - p) / n)


def test_profile_is_used_per_step():
    h = model(seed=5)  # scenario p: 0.3 for k 1..9, 0.7 for 10..22, 0.4 for 23..30
    for k, p in ((5, 0.3), (15, 0.7), (25, 0.4)):
        n = 2000
        hits = sum(h.respond(k=k, episode=e, authority="A", pi_H=1, pi_A=0, x_hat=X).pi_H for e in range(n))
        assert abs(hits / n - p) <= 4 * math.sqrt(p * (1 - p) / n)


def test_regimes():
    h = model()
    K0 = SC.model.K[0]
    u = tuple(float(v) for v in K0 @ np.array(X))
    # under A, handoff accepted deterministically; the human then drives step k
    r = h.respond(k=1, episode=0, authority="A", pi_H=1, pi_A=1, x_hat=X)
    assert (r.intent, r.pi_H, r.holds_authority, r.spontaneous) == ("override", 1, True, False)
    assert r.u == pytest.approx(u)
    # under A, retain: idle, autonomy drives
    for pi_A in (0, 1):
        r = h.respond(k=1, episode=0, authority="A", pi_H=0, pi_A=pi_A, x_hat=X)
        assert (r.intent, r.pi_H, r.holds_authority, r.u) == ("idle", 0, False, None)
    # under H, handoff: request it and let go
    r = h.respond(k=1, episode=0, authority="H", pi_H=1, pi_A=1, x_hat=X)
    assert (r.intent, r.pi_H, r.holds_authority, r.u) == ("request-handoff", 1, False, None)
    # under H, retain: idle and keep driving
    r = h.respond(k=1, episode=0, authority="H", pi_H=0, pi_A=0, x_hat=X)
    assert (r.intent, r.holds_authority) == ("idle", True) and r.u == pytest.approx(u)
    # under H, (1, 0): the human asks, autonomy declines, the human keeps authority
    r = h.respond(k=1, episode=0, authority="H", pi_H=1, pi_A=0, x_hat=X)
    assert (r.intent, r.holds_authority) == ("request-handoff", True)
    # an exercised override holds authority with u = K_k x
    for e in range(50):
        r = h.respond(k=12, episode=e, authority="A", pi_H=1, pi_A=0, x_hat=X)
        assert r.holds_authority == (r.intent == "override")
        if r.holds_authority:
            assert r.u == pytest.approx(tuple(SC.model.K[11] @ np.array(X)))


def test_spontaneous_overrides():
    assert all(model(rate=0.0).respond(k=1 + i % 30, episode=i, authority="A", pi_H=0, pi_A=0,
                                       x_hat=X).intent == "idle" for i in range(300))
    h = model(seed=2, rate=0.2)
    rs = [h.respond(k=1 + i % 30, episode=i // 30, authority="A", pi_H=0, pi_A=0, x_hat=X) for i in range(3000)]
    hits = [r for r in rs if r.intent == "override"]
    assert all(r.spontaneous and r.holds_authority for r in hits)
    assert abs(len(hits) / 3000 - 0.2) <= 4 * math.sqrt(0.2 * 0.8 / 3000)
    # never spontaneous under H
    assert all(not h.respond(k=1, episode=e, authority="H", pi_H=0, pi_A=0, x_hat=X).spontaneous
               for e in range(200))


def test_bad_inputs():
    h = model()
    with pytest.raises(ValueError):
        h.respond(k=0, episode=0, authority="A", pi_H=1, pi_A=0, x_hat=X)
    with pytest.raises(ValueError):
        h.respond(k=31, episode=0, authority="A", pi_H=1, pi_A=0, x_hat=X)
    with pytest.raises(ValueError):
        h.respond(k=1, episode=0, authority="A", pi_H=1, pi_A=0, x_hat=[1.0])
    for bad in ([0.3] * 29, [0.0] + [0.3] * 29, [1.0] * 30, [float("nan")] * 30, []):
        with pytest.raises(ValueError):
            validate_profile(bad, 30)
    with pytest.raises(ValueError):
        HumanModel(SC.model.p, SC.model.K, seed=-1)
    with pytest.raises(ValueError):
        HumanModel(SC.model.p, SC.model.K, spontaneous_rate=1.0)
