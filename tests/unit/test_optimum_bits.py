"""The exact optimum's pruning and the adaptive strategy's re-solves, bit for bit against the
plain computation: the speed-ups of issue 13 ("Start-up") change no piece of any value function.

The reference below is the pruning as first written (every candidate evaluated at every
direction, ``np.unique`` of ``np.argmin``): ``solve_optimum`` must keep the same pieces, in the
same order, with the same bits, whatever the model (ties included: duplicate pieces, the axes
among the directions, n = 1's single direction)."""

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from tests.support.models import random_model

from arbiter.evaluation import montecarlo, strategies
from arbiter.flipteam.model import ModelError, TeamModel
from arbiter.flipteam.optimum import directions, solve_optimum
from arbiter.flipteam.policy import OptimalPolicy
from arbiter.flipteam.estimators import EpisodeCounts
from arbiter.flipteam.learner import AdaptiveProfile
from arbiter.io.scenario_file import load
from arbiter.flipteam.value import MinQuadratic, outer_flat

SCENARIOS = Path(__file__).parents[1] / "scenarios"


def _reference(model: TeamModel, n_directions: int | None = None) -> tuple[list, list]:
    """The backward recursion with the pruning computed in full: (V_H, V_A) as piece stacks."""
    D = directions(model.n, n_directions)
    DD = outer_flat(D).T
    prune = lambda vals: np.unique(np.argmin(vals, axis=0))
    V_H, V_A = [MinQuadratic(model.G_H_terminal)], [MinQuadratic(model.G_A_terminal)]
    for i in range(model.L - 1, -1, -1):
        Bt, Ct, p = model.Bt[i], model.Ct[i], model.p[i]
        X, Y = Bt.T @ V_H[0].pieces @ Bt, Ct.T @ V_A[0].pieces @ Ct
        vX, vY = X.reshape(len(X), -1) @ DD, Y.reshape(len(Y), -1) @ DD
        HA = model.H[i] + model.A[i]
        vHA, vH = HA.reshape(-1) @ DD, model.H[i].reshape(-1) @ DD
        cand_H, vals_H = np.concatenate([X, Y + HA]), np.concatenate([vX, vY + vHA])
        pairs = np.unique(np.stack([np.argmin(vX, axis=0), np.argmin(vY, axis=0)]), axis=1)
        over = p * X[pairs[0]] + (1 - p) * Y[pairs[1]] + model.H[i]
        v_over = p * vX[pairs[0]] + (1 - p) * vY[pairs[1]] + vH
        cand_A, vals_A = np.concatenate([Y, over, X + HA]), np.concatenate([vY, v_over, vX + vHA])
        V_H.insert(0, MinQuadratic(model.G_H[i] + cand_H[prune(vals_H)]))
        V_A.insert(0, MinQuadratic(model.G_A[i] + cand_A[prune(vals_A)]))
    return V_H, V_A


def _assert_same_bits(optimum, reference) -> None:
    for alpha, got, want in (("H", optimum.V_H, reference[0]), ("A", optimum.V_A, reference[1])):
        assert len(got) == len(want)
        for k, (g, w) in enumerate(zip(got, want), start=1):
            assert g.pieces.shape == w.pieces.shape, (alpha, k, g.pieces.shape, w.pieces.shape)
            assert g.pieces.tobytes() == w.pieces.tobytes(), (alpha, k)


def _tied(seed: int, n: int, L: int) -> TeamModel:
    """A model full of exact ties: both agents alike (X_i and Y_j coincide), diagonal costs (equal
    values along the axes, which are among the directions), a repeated p."""
    m = random_model(seed, n, L)
    d = np.diag(np.diag(m.G_H[0]))
    return TeamModel.from_arrays(E=m.E[0], B=m.B[0], C=m.B[0], K=m.K[0], W=m.K[0], G_H=d, G_A=d,
                                 H=np.diag(np.diag(m.H[0])), A=np.diag(np.diag(m.H[0])), p=[0.5] * L)


def _switch_free(seed: int, n: int, L: int) -> TeamModel:
    """The tied model without switching costs (H = A = 0): retain, override and handoff are then
    equal at many directions, so the blocks of candidates tie with each other."""
    m = _tied(seed, n, L)
    return TeamModel.from_arrays(E=m.E[0], B=m.B[0], C=m.C[0], K=m.K[0], W=m.W[0], G_H=m.G_H[0],
                                 G_A=m.G_A[0], H=0 * m.H[0], A=0 * m.A[0], p=m.p)


#: block -> (the stage cost scaled 1e18 at k = 3, the scales of H and A at k = 2)
_SPIKES = {"handoff under H": ("G_H", 1e16, 1e16), "override": ("G_A", 1e16, 1e19), "handoff under A": ("G_A", 1e16, 1e16)}


def _rounding_ties(seed: int, block: str) -> TeamModel:
    """Ties made by rounding inside a block: at step k = 2, switching costs 1e16 times the others
    beside a stage cost 1e18 times them at k = 3 (the human's where the handoff from H must be the
    least, autonomy's where it is the override or the handoff from A; the override's rival, the
    handoff, made dearer by A 1e19 times), so that adding them maps distinct values of the pieces
    of V_3 onto one float where that block is the least. Its first minimum is then not that of
    the pieces alone."""
    m = random_model(seed, 2, 8)
    G = {"G_H": np.array(m.G_H), "G_A": np.array(m.G_A)}
    stage, h, a = _SPIKES[block]
    G[stage][2] *= 1e18
    H, A = np.array(m.H), np.array(m.A)
    H[1] *= h
    A[1] *= a
    return TeamModel.from_arrays(E=m.E, B=m.B, C=m.C, K=m.K, W=m.W, G_H=G["G_H"], G_A=G["G_A"], H=H, A=A, p=m.p)


@pytest.mark.parametrize("block", list(_SPIKES))
@pytest.mark.parametrize("seed", range(6))
def test_ties_by_rounding_inside_a_block_are_broken_as_argmin_does(seed, block):
    model = _rounding_ties(seed, block)
    _assert_same_bits(solve_optimum(model), _reference(model))


@pytest.mark.parametrize("scenario, n_directions", [
    ("quadrotor-altitude", None), ("quadrotor-altitude", 512),  # the evaluation's two solves
    (str(SCENARIOS / "override-prone.toml"), None)])
def test_scenarios_optimum_is_the_full_pruning_bit_for_bit(scenario, n_directions):
    model = load(scenario).model
    _assert_same_bits(solve_optimum(model, n_directions=n_directions), _reference(model, n_directions))


@given(st.integers(0, 2**31), st.integers(1, 4), st.integers(1, 8), st.sampled_from([random_model, _tied, _switch_free]),
       st.sampled_from([None, 16, 64]))
def test_random_models_optimum_is_the_full_pruning_bit_for_bit(seed, n, L, family, n_directions):
    model = family(seed, n, L)
    _assert_same_bits(solve_optimum(model, n_directions=n_directions), _reference(model, n_directions))


def test_a_re_solve_recomputes_only_the_steps_up_to_the_last_p_k_that_moved():
    """solve_optimum(previous=...): V_k for k beyond the last changed p_k are the previous
    solve's own objects; the rest is recomputed, and the whole is the plain solve's bits."""
    model = load("quadrotor-altitude").model
    first = solve_optimum(model, n_directions=512)
    p = model.p.copy()
    p[[3, 11]] = (0.45, 0.65)  # steps k = 4 and 12 move
    moved = model.with_p(p)
    again = solve_optimum(moved, n_directions=512, previous=first)
    _assert_same_bits(again, _reference(moved, 512))
    for k in range(1, model.L + 2):
        shared = k > 12
        assert (again.V_H[k - 1] is first.V_H[k - 1]) == shared and (again.V_A[k - 1] is first.V_A[k - 1]) == shared, k
    # Nothing moved: the previous optimum itself. Another direction set or terminal cost: no reuse.
    assert solve_optimum(model.with_p(model.p.copy()), n_directions=512, previous=first) is first
    other = solve_optimum(model, n_directions=256, previous=first)
    assert not any(a is b for a, b in zip(other.V_H, first.V_H))
    heavier = TeamModel(model.E, model.B, model.C, model.K, model.W, model.G_H, model.G_A,
                        2 * model.G_H_terminal, model.G_A_terminal, model.H, model.A, model.p)
    _assert_same_bits(solve_optimum(heavier, n_directions=512, previous=first), _reference(heavier, 512))


def test_adaptive_re_solves_give_the_plain_re_solves_trajectories():
    """simulate_adaptive (each re-solve from the previous one, the policy kept when p_hat did not
    move) against AdaptiveProfile with a fresh solve at every batch, on a model whose policy
    calls for overrides, so that p_hat moves at some steps and not at others."""
    sc = load("quadrotor-altitude")
    m = sc.model
    model = TeamModel(m.E, m.B, m.C, m.K, m.W, m.G_H, m.G_A, m.G_H_terminal, m.G_A_terminal, m.H,
                      np.broadcast_to(np.eye(2), m.A.shape).copy(), np.full(m.L, 0.8))
    draws = montecarlo.draw(600, model.L, sc.x1_mean, sc.x1_cov, seed=2)
    settings = strategies.AdaptiveSettings()
    fast, history = strategies.simulate_adaptive(model, draws, settings)
    plain = AdaptiveProfile(model, lambda b: OptimalPolicy(b, solve_optimum(b, n_directions=settings.n_directions)),
                            settings.batch, EpisodeCounts(model.L, settings.prior, settings.prior_weight), settings.clip)
    parts = []
    for start in range(0, len(draws.x1), settings.batch):
        part = montecarlo.simulate(plain.believed, plain.policy, montecarlo.Draws(
            draws.x1[start:start + settings.batch], draws.U[start:start + settings.batch]), start_H=False, p_true=model.p)
        plain.counts.observe_batch(part.opportunities, part.exercised)
        parts.append(part)
        plain.episodes_ended(len(part.cost))
    slow = montecarlo.Trajectories.concatenate(parts)
    moved = np.any(history[1:] != history[:-1], axis=0)
    assert moved.any() and not moved.all()  # the case the reuse is for: some steps move, some not
    for field in ("stage", "is_H", "codes", "opportunities", "exercised"):
        assert getattr(fast, field).tobytes() == getattr(slow, field).tobytes(), field


def test_a_value_that_overflows_is_one_model_error():
    """An unstable closed loop over a long horizon overflows the value to inf, where the pruning's
    comparisons would mean nothing: one ModelError naming the step, not a silent wrong optimum."""
    model = TeamModel.from_arrays(E=[[10.0]], B=[[1.0]], C=[[1.0]], K=[[0.0]], W=[[0.0]], G_H=[[1.0]],
                                  G_A=[[1.0]], H=[[0.1]], A=[[0.1]], p=[0.5] * 400)
    with pytest.raises(ModelError, match=r"exact optimum: the value overflows at k = \d+"):
        solve_optimum(model)


def test_a_numpy_riccati_fixed_point_is_not_scipys_dare_bit_for_bit():
    """Why the LQR gains still import scipy.linalg (docs/measurements.md, "Start-up"): iterating
    the Riccati equation in numpy until it stops moving gives a P within 1e-13 (relative) of
    scipy's solve_discrete_are but not its bits, so the gains, and every output, would change."""
    import scipy.linalg

    sc = load("quadrotor-altitude")
    E, B = sc.model.E[0], sc.model.B[0]
    for Q, R in ((3.5 * np.eye(2), np.eye(1)), (np.eye(2), 4.0 * np.eye(1))):
        P_scipy = scipy.linalg.solve_discrete_are(E, B, Q, R)
        P = Q.copy()
        for _ in range(10000):
            nxt = E.T @ P @ E - E.T @ P @ B @ np.linalg.solve(R + B.T @ P @ B, B.T @ P @ E) + Q
            nxt = (nxt + nxt.T) / 2
            if np.array_equal(nxt, P):
                break
            P = nxt
        assert np.allclose(P, P_scipy, rtol=1e-13, atol=0)
        assert P.tobytes() != P_scipy.tobytes()
