"""Theorem 1, the exact optimum and the policies, against the exhaustive oracle."""

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from tests.support.models import random_model, small_models

from arbiter.evaluation.exact import exhaustive_cost, exhaustive_optimum
from arbiter.flipteam.model import TeamModel
from arbiter.flipteam.optimum import solve_optimum
from arbiter.flipteam.policy import (AlwaysPolicy, OptimalPolicy, PerformanceThresholdPolicy, StatePolicy,
                                     TheoremPolicy)
from arbiter.flipteam.recursion import theorem1
from arbiter.flipteam.regime import Regime


def _x(model, seed):
    return np.random.default_rng(seed).normal(size=model.n) * 2


def _policies(model):
    sched = theorem1(model)
    return sched, {"theorem": TheoremPolicy(sched), "state": StatePolicy(model, sched),
                   "optimal": OptimalPolicy(model, solve_optimum(model)),
                   "always": AlwaysPolicy("always"), "threshold": PerformanceThresholdPolicy(1.0)}


@given(st.integers(0, 2**31), st.integers(1, 4), st.integers(1, 7))
def test_theorem_P_are_eqs_15_18_and_symmetric_before_symmetrising(seed, n, L):
    """Each stored P^alpha_k is eqs. 15-18's product for its regime, from the stored P_{k+1},
    computed here without the recursion's final symmetrisation; that product is symmetric to
    rounding, so the symmetrisation only removes rounding (it cannot hide an asymmetric formula)."""
    model = random_model(seed, n, L)
    sched = theorem1(model)
    for i in range(model.L):
        Bt, Ct, H, A, p = model.Bt[i], model.Ct[i], model.H[i], model.A[i], model.p[i]
        via_H, via_A = Bt.T @ sched.P_H[i + 1] @ Bt, Ct.T @ sched.P_A[i + 1] @ Ct
        raw_H = {Regime.RETAIN: model.G_H[i] + via_H, Regime.HANDOFF: model.G_H[i] + via_A + H + A}
        raw_A = {Regime.RETAIN: model.G_A[i] + via_A, Regime.OVERRIDE: model.G_A[i] + p * via_H + H + (1 - p) * via_A,
                 Regime.HANDOFF: model.G_A[i] + via_H + A + H}
        for raw, P in ((raw_H[sched.regime_H[i]], sched.P_H[i]), (raw_A[sched.regime_A[i]], sched.P_A[i])):
            scale = np.abs(raw).max()
            assert np.abs(raw - raw.T).max() <= 1e-12 * scale
            assert np.abs(P - raw).max() <= 1e-12 * scale


@given(small_models, st.integers(0, 1000), st.booleans())
def test_theorem_P_is_the_exact_cost_of_its_own_policy(model, seed, start_H):
    sched, pols = _policies(model)
    x = _x(model, seed)
    P = sched.P_H[0] if start_H else sched.P_A[0]
    assert exhaustive_cost(model, pols["theorem"], x, start_H) == pytest.approx(x @ P @ x, rel=1e-9, abs=1e-12)


@given(small_models, st.integers(0, 1000), st.booleans())
def test_optimal_equals_the_oracle_and_beats_every_strategy(model, seed, start_H):
    sched, pols = _policies(model)
    x = _x(model, seed)
    oracle = exhaustive_optimum(model, x, start_H)
    costs = {name: exhaustive_cost(model, pol, x, start_H) for name, pol in pols.items()}
    assert costs["optimal"] == pytest.approx(oracle, rel=1e-5, abs=1e-12)
    for name, c in costs.items():
        assert oracle <= c * (1 + 1e-12) + 1e-12, name
    # Policy improvement: greedy on the theorem's own cost-to-go is never worse than the theorem.
    assert costs["state"] <= costs["theorem"] * (1 + 1e-9) + 1e-12
    # The pruned value is an upper bound of the optimum (guaranteed), and a tight one.
    opt = pols["optimal"].optimum
    v = float(opt.value(1, x, "H" if start_H else "A")[0])
    assert v >= oracle * (1 - 1e-9) - 1e-12
    assert v == pytest.approx(oracle, rel=1e-5, abs=1e-12)


@pytest.mark.parametrize("n", [3, 4])
def test_optimal_policy_equals_the_oracle_for_n_3_and_4(n):
    """The n >= 3 direction set (the axes and 256 n scrambled-Sobol directions): 30 fixed random
    models of each n, L = 1..5, three starts each (180 cases). The greedy policy's exact cost
    equals the exhaustive oracle to 1e-5; the pruned value is an upper bound of both (guarantees
    1 and 3, docs/mathematics.md), within 2 % of the oracle. Unlike n <= 2 it is not always tight:
    one case (seed 103, n = 4, L = 4) is 1.1 % above, with its policy still exact."""
    worst = 0.0
    for seed in range(100, 130):
        model = random_model(seed, n, 1 + seed % 5)
        opt = solve_optimum(model)
        policy = OptimalPolicy(model, opt)
        rng = np.random.default_rng(seed)
        for j in range(3):
            x, start_H = rng.normal(size=n) * 2, bool(j % 2)
            oracle = exhaustive_optimum(model, x, start_H)
            cost = exhaustive_cost(model, policy, x, start_H)
            v = float(opt.value(1, x, "H" if start_H else "A")[0])
            assert cost == pytest.approx(oracle, rel=1e-5, abs=1e-12), (seed, j)
            assert v >= cost * (1 - 1e-9) - 1e-12 and v >= oracle * (1 - 1e-9) - 1e-12, (seed, j)
            worst = max(worst, (v - oracle) / oracle)
    assert worst < 0.02


def _scalar(Bt, Ct, H, A, p, GH_T, GA_T, G=0.0):
    return TeamModel.from_arrays(E=[[0.0]], B=[[1.0]], C=[[1.0]], K=[[Bt]], W=[[Ct]], G_H=[[G]], G_A=[[G]],
                                 H=[[H]], A=[[A]], p=[p], G_H_terminal=[[GH_T]], G_A_terminal=[[GA_T]])


def test_defect_b_retain_where_handoff_is_cheaper():
    # Scalar: H = 0.3, A = 0.2, p = 0.3, P~ = 0.75 (Bt = 0 so Bt'P^H Bt = 0; Ct = 1, P^A_2 = 0.75).
    model = _scalar(Bt=0.0, Ct=1.0, H=0.3, A=0.2, p=0.3, GH_T=1.0, GA_T=0.75)
    sched, pols = _policies(model)
    assert sched.regime_A[0] == Regime.RETAIN  # P~ = 0.75 < H/p = 1
    assert pols["optimal"].decide(1, [1.0], "A").regime == Regime.HANDOFF
    assert exhaustive_cost(model, pols["theorem"], [1.0], False) == pytest.approx(0.75)
    assert exhaustive_cost(model, pols["optimal"], [1.0], False) == pytest.approx(0.5)  # h + a


def test_defect_a_indefinite_test_falls_into_handoff():
    # P~ + H + A indefinite: Theorem 1 hands off under H everywhere, and P^H misstates the value.
    I = np.eye(2)
    model = TeamModel.from_arrays(E=I, B=I[:, :1], C=I[:, :1], K=[[0.0, 0.0]], W=[[0.0, 0.0]], G_H=0 * I,
                                  G_A=0 * I, H=0.01 * I, A=0.01 * I, p=[0.5], G_H_terminal=np.diag([0.0, 2.0]),
                                  G_A_terminal=np.diag([2.0, 0.0]))
    sched, pols = _policies(model)
    assert sched.regime_H[0] == Regime.HANDOFF
    x = np.array([1.0, 0.0])
    assert x @ sched.P_H[0] @ x == pytest.approx(2.02)
    assert exhaustive_optimum(model, x, True) == pytest.approx(0.0)
    assert pols["optimal"].decide(1, x, "H").regime == Regime.RETAIN
    assert pols["state"].decide(1, x, "H").regime == Regime.RETAIN


def test_tie_prefers_no_switch():
    model = _scalar(Bt=1.0, Ct=1.0, H=0.0, A=0.0, p=0.5, GH_T=1.0, GA_T=1.0)
    _, pols = _policies(model)
    for alpha in "HA":
        assert pols["optimal"].decide(1, [1.0], alpha).regime == Regime.RETAIN


def _assert_decide_equals_batch(policy, model, X):
    for k in range(1, model.L + 1):
        for authority in ("H", "A"):
            batch = policy.decide_batch(k, X, np.full(len(X), authority == "H"))
            single = [policy.decide(k, x, authority).regime for x in X]
            assert single == [Regime(c) for c in batch], (k, authority)


@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_single_state_decide_equals_the_batch_path(data):
    """TablePolicy.decide (floats: the live service's per-step call) gives decide_batch's regime
    (the evaluation's and replay's call) at 400 states of random models of 1-4 states, at every k
    and under both authorities."""
    model = random_model(data.draw(st.integers(0, 10**6)), n=data.draw(st.integers(1, 4)), L=data.draw(st.integers(1, 6)))
    X = np.random.default_rng(data.draw(st.integers(0, 10**6))).normal(0, 2, size=(400, model.n))
    for policy in (StatePolicy(model, theorem1(model)), OptimalPolicy(model, solve_optimum(model, n_directions=64))):
        _assert_decide_equals_batch(policy, model, X)


def test_single_state_decide_equals_the_batch_path_on_the_paper_scenario():
    """The same on the paper scenario, the live service's model: 2000 states drawn from the
    scenario's x_1 distribution and wider, every k = 1..30, both authorities, for the state and the
    optimal policies (default directions, as the service solves them)."""
    from arbiter.io.scenario_file import load

    sc = load("quadrotor-altitude")
    rng = np.random.default_rng(0)
    X = np.vstack([rng.multivariate_normal(sc.x1_mean, sc.x1_cov, size=1000), rng.normal(0, 3, size=(1000, 2))])
    for policy in (StatePolicy(sc.model, theorem1(sc.model)), OptimalPolicy(sc.model, solve_optimum(sc.model))):
        _assert_decide_equals_batch(policy, sc.model, X)


@settings(max_examples=30, deadline=None)
@given(data=st.data())
def test_stage_and_terminal_cost_in_floats_equal_the_matrix_forms(data):
    """eq. 5 for one state, computed in floats (cost.quadratic), equals x'Gx + pi_H x'Hx + pi_A x'Ax
    with numpy, for models of 1 to 4 states."""
    from arbiter.flipteam.cost import stage_cost, terminal_cost

    model = random_model(data.draw(st.integers(0, 10**6)), n=data.draw(st.integers(1, 4)), L=3)
    rng = np.random.default_rng(data.draw(st.integers(0, 10**6)))
    for x in rng.normal(0, 3, size=(20, model.n)):
        for k in range(1, model.L + 1):
            for is_H, pi_H, pi_A in ((True, 0, 0), (True, 1, 0), (False, 0, 1), (False, 1, 1)):
                G = model.G_H[k - 1] if is_H else model.G_A[k - 1]
                want = x @ G @ x + pi_H * (x @ model.H[k - 1] @ x) + pi_A * (x @ model.A[k - 1] @ x)
                assert stage_cost(model, k, x, is_H, pi_H, pi_A) == pytest.approx(want, rel=1e-12, abs=1e-12)
        for is_H in (True, False):
            G = model.G_H_terminal if is_H else model.G_A_terminal
            assert terminal_cost(model, list(x), is_H) == pytest.approx(x @ G @ x, rel=1e-12, abs=1e-12)


_entry = st.floats(-1e6, 1e6)  # -0.0 included


@given(M=st.lists(st.lists(_entry, min_size=2, max_size=2), min_size=2, max_size=2),
       x=st.lists(_entry, min_size=2, max_size=2))
@example(M=[[-1.0, -1.0], [-1.0, -1.0]], x=[0.0, 0.0])  # -0.0 products: the sums must start from 0.0
def test_the_two_state_quadratic_gives_the_bits_of_the_loops(M, x):
    """cost.quadratic's unrolled n = 2 case sums in the loops' order from 0.0, so the episodes' J
    of every recording keep their bits (signed zeros too)."""
    import struct

    from arbiter.flipteam.cost import quadratic

    want = 0.0
    for j in range(2):
        column = 0.0
        for i in range(2):
            column += x[i] * M[i][j]
        want += column * x[j]
    assert struct.pack("<d", quadratic(M, x)) == struct.pack("<d", want)
