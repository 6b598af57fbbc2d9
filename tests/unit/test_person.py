"""One person, many vehicles (issue 26): the person's model, the invariant, the choice rule, the
conditioned propensity, the values, the one decision path (the batch fleet Monte Carlo equals
the per-step functions the live core calls), the exact N = 2 fleet optimum against brute force,
and what docs/mathematics.md says is proved ("One person, many vehicles")."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from arbiter.evaluation import exact, fleet
from arbiter.evaluation.montecarlo import Draws
from arbiter.flipteam import person as P
from arbiter.flipteam.cost import stage_cost, terminal_cost
from arbiter.flipteam.model import TeamModel
from arbiter.flipteam.policy import Choice
from arbiter.flipteam.regime import Regime
from arbiter.flipteam.strategies import Solved, policy_for
from arbiter.io.scenario_file import load

PRONE = str(Path(__file__).parents[1] / "scenarios" / "override-prone.toml")
RETAIN, OVERRIDE, HANDOFF = (Choice.of(r) for r in Regime)


@pytest.fixture(scope="module", params=["quadrotor-altitude", PRONE], ids=["paper", "override-prone"])
def case(request):
    sc = load(request.param)
    return sc, policy_for("flipteam-optimal", Solved(sc.model))


def _request(vehicle, authority, own, value, saving=None, arrival=float("-inf")):
    return P.Request(vehicle, authority, own, value, value if saving is None else saving, arrival)


# ------------------------------------------------------------------ the person's model


def test_the_invariant_is_checked_and_goes_red_when_broken():
    P.check_invariant([False, True, False])
    with pytest.raises(P.InvariantError, match=r"vehicles \[0, 2\]"):
        P.check_invariant([True, False, True])
    person = P.PersonState(switch=3).taken(1)
    # advance refuses H on two vehicles (a take while flying another), a release and a take in one
    # step while the switch lasts, and a take while switching.
    with pytest.raises(P.InvariantError, match=r"vehicles \[0, 1\]"):
        P.advance(person, 4, [False, True, False], [True, True, False])
    with pytest.raises(P.InvariantError, match="switching"):
        P.advance(person, 4, [False, True, False], [False, False, True])
    assert P.advance(P.PersonState(switch=0).taken(1), 4, [False, True, False], [False, False, True]).flying == 2
    released = P.advance(person, 4, [False, True, False], [False, False, False])
    assert released == P.PersonState(switch=3, flying=None, attending=1, ready_at=7)
    with pytest.raises(P.InvariantError, match="switching"):
        P.advance(released, 5, [False] * 3, [True, False, False])
    assert P.advance(released, 5, [False] * 3, [False, True, False]).flying == 1  # back to vehicle 1: no switch
    assert P.advance(released, 7, [False] * 3, [True, False, False]).flying == 0  # the switch is over


def test_the_fleet_monte_carlo_checks_the_invariant(case):
    """The batch checker raises on a broken step (two H, or H on a vehicle the person does not fly)."""
    with pytest.raises(P.InvariantError):
        fleet._check(np.array([[True, True, False]]), np.array([0]), 3)
    with pytest.raises(P.InvariantError):
        fleet._check(np.array([[False, True, False]]), np.array([0]), 3)
    fleet._check(np.array([[False, True, False], [False, False, False]]), np.array([1, -1]), 3)


@pytest.mark.parametrize("rule", P.RULES)
def test_the_invariant_holds_in_the_fleet_monte_carlo(case, rule):
    sc, policy = case
    for N, S in ((2, 0), (5, 2), (10, 5)):
        draws = fleet.fleet_draws(200, N, sc.model.L, sc.x1_mean, sc.x1_cov, 1)
        run = fleet.simulate_fleet(sc.model, policy, draws, N, rule, S)
        assert run.H_count.max() <= 1
        assert run.human.sum(axis=1).max() <= 1 + 1e-12  # one person's steps, shared


def test_switch_steps():
    assert [P.switch_steps(s, 0.1) for s in (0, 0.1, 0.5, 0.55, 1.0)] == [0, 1, 5, 6, 10]
    with pytest.raises(ValueError):
        P.switch_steps(-1, 0.1)


def test_the_conditioned_propensity():
    free = P.PersonState(switch=4)
    assert P.propensity(0.7, free, 3, 1) == 0.7 and free.context(3, 1) == "free"
    flying = free.taken(2)
    assert P.propensity(0.7, flying, 3, 1) == 0.0 and flying.context(3, 1) == "busy"
    assert P.propensity(0.7, flying, 2, 1) == 0.0  # flying it already: nothing to take
    switching = flying.released(10)
    assert [P.propensity(0.7, switching, 3, k) for k in (10, 13, 14)] == [0.0, 0.0, 0.7]
    assert P.propensity(0.7, switching, 2, 11) == 0.7  # the attention is still there


def test_the_choice_rule():
    board = [_request(0, "A", HANDOFF, 1.0), _request(1, "A", OVERRIDE, 3.0), _request(2, "A", RETAIN, 9.0),
             _request(3, "A", HANDOFF, 3.0), _request(4, "H", RETAIN, 5.0)]
    free = P.PersonState()
    assert P.choose(board, free, 1) == 1  # the largest value among the calls; ties to the lower index
    assert P.choose(board, P.PersonState(switch=5, attending=3, ready_at=9), 2) == 3  # only 3 can be taken
    assert P.choose(board, free.taken(4), 1) is None
    # resolve: the choice rule's call answered, the others unanswered (contention).
    choices = [r.own for r in board]
    res = P.resolve(1, P.PersonState(), board[:4], choices[:4], [False] * 4)
    assert res.answered == 1 and res.after == (False, False, False, False) and res.unanswered == (0, 3)
    res = P.resolve(1, P.PersonState(), board[:4], choices[:4], [True] * 4)
    assert res.after == (False, True, False, False) and res.person.flying == 1


def test_aware_calls_only_where_the_person_can_come_and_hands_back():
    board = [_request(0, "H", RETAIN, 2.0, saving=1.0), _request(1, "A", HANDOFF, 4.0, arrival=1.5),
             _request(2, "A", HANDOFF, 3.0, arrival=0.5)]
    flying0 = P.PersonState(switch=0).taken(0)
    assert [P.decide(j, board, flying0, 1, P.BLIND) for j in range(3)] == [RETAIN, HANDOFF, HANDOFF]
    assert [P.decide(j, board, flying0, 1, P.AWARE_KEEP) for j in range(3)] == [RETAIN, RETAIN, RETAIN]
    # AWARE: vehicle 1's saving at the person's arrival (1.5) exceeds vehicle 0's (1.0): hand back,
    # and with S = 0 vehicle 1 calls in the same step; vehicle 2 does not pay h for nothing.
    assert [P.decide(j, board, flying0, 1, P.AWARE) for j in range(3)] == [HANDOFF, HANDOFF, RETAIN]
    assert P.may_take(flying0, board, 1, 1) and not P.may_take(flying0, board, 1, 1, P.AWARE_KEEP)
    # with a switch time the hand-back frees the person later: nobody calls in the step.
    flying0 = P.PersonState(switch=2).taken(0)
    assert [P.decide(j, board, flying0, 1, P.AWARE) for j in range(3)] == [HANDOFF, RETAIN, RETAIN]
    with pytest.raises(ValueError):
        P.decide(1, board, flying0, 1, "greedy")


# ------------------------------------------------------------------ the values


def test_the_values_and_their_signs(case):
    sc, policy = case
    autonomy = P.Autonomy.of(sc.model)
    # autonomy to the end: G^A_1 + Ct_1' W^A_2 Ct_1 is the always-autonomous matrix.
    W1 = sc.model.G_A[0] + np.array(autonomy.forms[0])
    assert np.allclose(W1, exact.fixed_authority_matrix(sc.model, human=False), rtol=1e-12)
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(300):
        k, x = int(rng.integers(1, sc.model.L + 1)), rng.normal(1, 1, sc.model.n)
        for authority in "HA":
            r = P.request(policy, autonomy, 0, k, x, authority, P.PersonState(switch=2))
            seen.add((authority, r.own.regime))
            if authority == "A":
                assert (r.saving > 0) == (r.own.regime is not Regime.RETAIN)
                assert r.value >= r.saving - 1e-6 * abs(r.value)  # autonomy for good costs no less
            else:
                assert (r.saving < 0) == (r.own.regime is Regime.HANDOFF)
    assert {a for a, _ in seen} == {"H", "A"}  # (override-prone: under A it always calls, under H retains)


def test_the_batch_fleet_equals_the_per_step_functions(case):
    """One decision path: the vectorised fleet Monte Carlo and the per-step functions of
    flipteam/person.py (the live core's) give the same episodes."""
    sc, policy = case
    for N, S, rule in ((2, 0, P.AWARE), (3, 5, P.AWARE), (4, 2, P.BLIND), (3, 1, P.AWARE_KEEP)):
        draws = fleet.fleet_draws(30, N, sc.model.L, sc.x1_mean, sc.x1_cov, 7)
        a = fleet.simulate_fleet(sc.model, policy, draws, N, rule, S)
        b = fleet.simulate_fleet_loop(sc.model, policy, draws, N, rule, S)
        assert np.allclose(a.cost, b.cost, rtol=1e-12, atol=1e-12)
        for f in ("switches", "human", "contention", "H_count"):
            assert np.array_equal(getattr(a, f), getattr(b, f)), f


# ------------------------------------------------------------------ what is proved


def test_aware_keep_is_never_worse_than_blind_episode_by_episode(case):
    """Proved (docs/mathematics.md): aware-keep's one caller is the call blind's person answers,
    so the trajectories are blind's and only blind's unanswered calls' h (+ a) is saved."""
    sc, policy = case
    for N, S in ((2, 5), (4, 0), (10, 5)):
        draws = fleet.fleet_draws(300, N, sc.model.L, sc.x1_mean, sc.x1_cov, 2)
        blind = fleet.simulate_fleet(sc.model, policy, draws, N, P.BLIND, S)
        keep = fleet.simulate_fleet(sc.model, policy, draws, N, P.AWARE_KEEP, S)
        assert np.array_equal(blind.switches, keep.switches) and np.array_equal(blind.human, keep.human)
        assert (keep.cost <= blind.cost + 1e-9).all()
        busy = blind.contention > 0
        assert busy.any() and (keep.cost[busy] < blind.cost[busy]).all()
        assert np.allclose(keep.cost[~busy], blind.cost[~busy], rtol=1e-12) and keep.contention.sum() == 0


def _tiny(L=4, seed=0) -> TeamModel:
    """A random model in which the person is worth having (G_A > G_H), the human's loop contracts
    fast and switching is cheap: the fleet optimum moves the person between the vehicles, so the
    switch time binds (seeds 0, 2, 5, 9: the value grows with S)."""
    rng = np.random.default_rng(seed)
    return TeamModel.from_arrays(E=np.eye(2) + 0.1 * rng.normal(size=(2, 2)), B=[[0.0], [0.5]], C=[[0.0], [0.1]],
                                 K=[[-1.5, -1.5]], W=[[-0.5, -0.5]], G_H=np.eye(2), G_A=3 * np.eye(2),
                                 H=0.05 * np.eye(2), A=rng.uniform(0.02, 0.2) * np.eye(2),
                                 p=rng.uniform(0.3, 0.9, L))


def _brute_force(model, x1, x2, switch) -> float:
    """The fleet optimum by enumeration: every pair of per-vehicle choices at every step (double
    calls included), resolved by person.resolve (the person's model), every override outcome. The
    choice rule needs only values: all equal here (ties to the lower index)."""
    def go(k, xs, is_H, person):
        if k > model.L:
            return sum(terminal_cost(model, x, h) for x, h in zip(xs, is_H))
        best = np.inf
        options = [(RETAIN, HANDOFF) if h else (RETAIN, OVERRIDE, HANDOFF) for h in is_H]
        for choices in itertools.product(*options):
            board = [_request(j, "H" if is_H[j] else "A", choices[j], 0.0) for j in range(2)]
            cost = sum(stage_cost(model, k, xs[j], is_H[j], choices[j].pi_H, choices[j].pi_A) for j in range(2))
            total = 0.0
            for outcome, prob in ((True, model.p[k - 1]), (False, 1 - model.p[k - 1])):
                res = P.resolve(k, person, board, choices, [outcome, outcome])
                nxt = [(model.Bt[k - 1] if h else model.Ct[k - 1]) @ x for x, h in zip(xs, res.after)]
                total += prob * go(k + 1, nxt, res.after, res.person)
            best = min(best, cost + total)
        return best

    return go(1, [np.asarray(x1, float), np.asarray(x2, float)], (False, False), P.PersonState(switch=switch))


@pytest.mark.parametrize("seed,switch", [(0, 0), (2, 1), (2, 2), (9, 1), (5, 0)])
def test_the_exact_fleet_optimum_equals_brute_force(seed, switch):
    model = _tiny(L=4, seed=seed)
    rng = np.random.default_rng(seed)
    x1, x2 = rng.normal(1, 1, 2), rng.normal(1, 1, 2)
    opt = fleet.fleet_optimum(model, x1, x2, switch)
    assert opt.value == pytest.approx(_brute_force(model, x1, x2, switch), rel=1e-12)
    if switch:  # the case is one where the switch time binds
        assert opt.value > fleet.fleet_optimum(model, x1, x2, 0).value + 1e-6
    # Proved: a person per vehicle is a lower bound (the single-vehicle optima, exact.exhaustive_optimum).
    ideal = exact.exhaustive_optimum(model, x1, False) + exact.exhaustive_optimum(model, x2, False)
    assert ideal <= opt.value + 1e-9


def test_the_fleet_optimum_is_a_bound_of_every_rule_in_expectation():
    """On a tiny model every rule's exact expectation (its Monte Carlo over many override draws of
    fixed x_1 pairs) is no lower than the fleet optimum, within the sampling error."""
    model = _tiny(L=5, seed=4)
    policy = policy_for("flipteam-optimal", Solved(model))
    rng = np.random.default_rng(4)
    for _ in range(2):
        x = rng.normal(1, 1, (2, 2))
        opt = fleet.fleet_optimum(model, x[0], x[1], 1).value / 2
        T = 1500
        draws = Draws(np.tile(x, (T, 1)), rng.random((2 * T, model.L)))
        for rule in P.RULES:
            run = fleet.simulate_fleet(model, policy, draws, 2, rule, 1)
            per = run.cost.mean(axis=1)
            assert per.mean() >= opt - 4 * per.std() / np.sqrt(T), rule
        run, values = fleet.simulate_fleet_optimum(model, draws, 1)
        assert np.allclose(values, opt) and run.H_count.max() <= 1
        per = run.cost.mean(axis=1)
        assert abs(per.mean() - opt) <= 4 * per.std() / np.sqrt(T) + 1e-12
