"""TablePolicy.quantities, the live decision's arithmetic (eqs. 11-14 at one state), bit for bit the
sum of rows its docstring names: ``((xx_0 F_0 + xx_1 F_1) + ...)``, element-wise, then the groups'
minima. Held against that sum written out with numpy temporaries (the code before the buffers of
issue 27), so a faster path may not move a last bit: a recording's decisions replay only if it does
not."""

from __future__ import annotations

import struct

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from tests.support.models import random_model

from arbiter.flipteam.optimum import solve_optimum
from arbiter.flipteam.policy import OptimalPolicy, StatePolicy
from arbiter.flipteam.recursion import theorem1


def _reference(policy, k: int, x) -> tuple:
    """The documented order with a fresh array per product and per sum."""
    forms, _ = policy.forms
    F = forms[k - 1]
    xs = [float(v) for v in x]
    xx = [a * b for a in xs for b in xs]
    q = F[0] * xx[0]
    for r in range(1, len(xx)):
        q = q + F[r] * xx[r]
    return tuple(np.minimum.reduceat(q, policy._groups[k - 1]).tolist())


def _bits(values) -> bytes:
    return struct.pack(f"<{len(values)}d", *values)


def _assert_same_bits(policy, model, X) -> None:
    for x in X:
        for k in range(1, model.L + 1):
            assert _bits(policy.quantities(k, x)) == _bits(_reference(policy, k, x)), (k, x)


@settings(max_examples=25, deadline=None)
@given(data=st.data())
def test_quantities_are_the_documented_sum_bit_for_bit(data):
    """Random models of 1-4 states (vec(x x') of 1 to 16 entries), both table policies (few forms:
    the floats' path; many: the buffers'), states of every scale and signed zeros, one state after
    another through the same buffers (a call must not see the one before)."""
    model = random_model(data.draw(st.integers(0, 10**6)), n=data.draw(st.integers(1, 4)), L=data.draw(st.integers(1, 5)))
    rng = np.random.default_rng(data.draw(st.integers(0, 10**6)))
    X = rng.normal(0, 1, size=(30, model.n)) * 10.0 ** rng.integers(-6, 6, size=(30, 1))
    X[0] = -0.0
    X[1, 0] = -0.0
    for policy in (StatePolicy(model, theorem1(model)), OptimalPolicy(model, solve_optimum(model, n_directions=64))):
        _assert_same_bits(policy, model, X)


def test_quantities_on_the_paper_scenario_bit_for_bit():
    """The live service's model and optimal policy (up to ~170 forms a step), every k, x_hat as the
    filter gives it (a float64 array) and as a list."""
    from arbiter.io.scenario_file import load

    sc = load("quadrotor-altitude")
    policy = OptimalPolicy(sc.model, solve_optimum(sc.model))
    assert max(f.shape[1] for f in policy.forms[0]) > 8  # the buffers' path
    X = np.random.default_rng(1).multivariate_normal(sc.x1_mean, sc.x1_cov, size=60)
    _assert_same_bits(policy, sc.model, X)
    _assert_same_bits(policy, sc.model, [list(x) for x in X[:10]])
