"""The Lagrangian lower bound of the one-person fleet optimum (arbiter/evaluation/fleet_bound.py):
f_lambda against a recursion over every authority sequence and override outcome, the bound below
the exact N = 2 fleet optimum episode by episode (where the switch time binds too), equal to
ideal at lambda = 0 and strictly above it where the person is contended."""

from __future__ import annotations

import numpy as np
import pytest

from arbiter.evaluation import exact, fleet
from arbiter.evaluation import fleet_bound as FB
from arbiter.flipteam.cost import stage_cost, terminal_cost
from arbiter.flipteam.regime import Regime
from arbiter.io.scenario_file import load
from tests.unit.test_person import PRONE, _tiny


def _recursion(model, x, lam) -> float:
    """min over policies of E[J + sum_k lam_k 1[alpha_k = H]] from x under A at step 1, by
    plain recursion over every choice and override outcome (eq. 5's costs, no pruning)."""
    def go(k, x, H):
        if k > model.L:
            return terminal_cost(model, x, H) + (lam[k - 1] if H else 0.0)
        price = lam[k - 1] if H else 0.0
        Bx, Cx = model.Bt[k - 1] @ x, model.Ct[k - 1] @ x
        options = [Regime.RETAIN, Regime.HANDOFF] if H else list(Regime)
        best = np.inf
        for r in options:
            pi_H, pi_A = {Regime.RETAIN: (0, 0), Regime.OVERRIDE: (1, 0), Regime.HANDOFF: (1, 1)}[r]
            c = stage_cost(model, k, x, H, pi_H, pi_A) + price
            if H:
                c += go(k + 1, Cx, False) if r is Regime.HANDOFF else go(k + 1, Bx, True)
            elif r is Regime.RETAIN:
                c += go(k + 1, Cx, False)
            elif r is Regime.HANDOFF:
                c += go(k + 1, Bx, True)
            else:
                p = model.p[k - 1]
                c += p * go(k + 1, Bx, True) + (1 - p) * go(k + 1, Cx, False)
            best = min(best, c)
        return best

    return go(1, np.asarray(x, float), False)


@pytest.mark.parametrize("seed", [0, 2, 5])
def test_the_penalised_value_equals_the_recursion(seed):
    rng = np.random.default_rng(seed)
    for model in (_tiny(L=5, seed=seed), fleet.truncated(load(PRONE).model, 5)):
        for _ in range(3):
            lam, x = rng.uniform(0, 2, model.L + 1), rng.normal(1, 1, 2)
            pieces = FB.penalised_value(model, lam)
            assert pieces.values(x, lam).min() == pytest.approx(_recursion(model, x, lam), rel=1e-9)
    with pytest.raises(ValueError, match="prices"):
        FB.penalised_value(model, -np.ones(model.L + 1))


@pytest.mark.parametrize("seed,switch", [(0, 0), (2, 1), (9, 1), (4, 2)])
def test_the_bound_is_below_the_exact_fleet_optimum_and_above_ideal(seed, switch):
    """Proved: for every lambda >= 0, E[sum J | x_1's] >= sum_j f_lambda(x_1^j) - sum lambda; the
    bound is checked against the exact N = 2 fleet optimum per episode, and it must be tighter
    than ideal (lambda = 0, the single-vehicle optima) where the person is contended."""
    model = _tiny(L=5, seed=seed)
    X1 = np.random.default_rng(seed).normal(1, 1, (12, 2, 2))
    opt = np.array([fleet.fleet_optimum(model, x[0], x[1], switch).value / 2 for x in X1])
    ideal = np.array([(exact.exhaustive_optimum(model, x[0], False) + exact.exhaustive_optimum(model, x[1], False)) / 2
                      for x in X1])
    bound = FB.lagrangian_bound(model, X1, target=float(opt.mean()))
    assert bound.at_zero == pytest.approx(ideal.mean(), rel=1e-9)
    assert (bound.per_episode <= opt + 1e-9 * opt).all()
    assert (bound.per_episode >= ideal - 1e-9 * ideal).all()
    assert bound.value > ideal.mean() + 1e-3 * (opt.mean() - ideal.mean())


def test_the_bound_on_the_scenarios_cut_to_six_steps():
    for name in ("quadrotor-altitude", PRONE):
        sc = load(name)
        model = fleet.truncated(sc.model, 6)
        X1 = fleet.fleet_draws(15, 2, 6, sc.x1_mean, sc.x1_cov, 3).x1.reshape(-1, 2, 2)
        opt = np.array([fleet.fleet_optimum(model, x[0], x[1], 0).value / 2 for x in X1])
        bound = FB.lagrangian_bound(model, X1, target=float(opt.mean()), iterations=10)
        assert (bound.per_episode <= opt + 1e-9 * opt).all(), name
