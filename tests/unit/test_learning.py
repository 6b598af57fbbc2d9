"""The learning arbiter (issue 15): the estimator against closed forms, the operator's truth and
its drift, exploration out of the pessimistic trap (a derived bound), live = offline and replay
bit for bit with learning on, and the config default that keeps old recordings' behaviour."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from scipy.stats import beta as beta_dist

from arbiter.core.arbitration import Arbiter, ArbiterConfig, ConfigurationError, Note
from arbiter.evaluation.learning import LearnSettings, episode_draws, run_learning
from arbiter.flipteam.model import ModelError
from arbiter.flipteam.estimators import EpisodeCounts, SmoothedPropensity
from arbiter.flipteam.learner import AdaptiveProfile, PolicyGrid, exploration_draw, shifted, solver
from arbiter.flipteam.operator_truth import OperatorTruth, override_uniform
from arbiter.flipteam.regime import Regime
from arbiter.flipteam.scenario import loads
from arbiter.io.scenario_file import load
from operator_sim.human import HumanModel
from tests.support.pure_loop import PureLoop

PRONE = "tests/scenarios/override-prone.toml"


# ---------------------------------------------------------------- the estimator, closed forms


def _sequence(seed=3, n=200, L=6):
    rng = np.random.default_rng(seed)
    return rng.integers(1, L + 1, n), rng.random(n) < 0.35


@pytest.mark.parametrize("gamma", [1.0, 0.97, 0.8])
def test_discounted_counts_equal_their_closed_form(gamma):
    """N_k = sum_i gamma^(n-i) 1{k_i = k}, M_k likewise with the outcomes, sum of squared
    weights sum_i gamma^(2(n-i)); the Beta posterior is the prior's pseudo-counts plus them."""
    L, w, prior = 6, 2.5, np.linspace(0.2, 0.7, 6)
    ks, xs = _sequence(L=L)
    c = EpisodeCounts(L, prior, w, gamma)
    for k, x in zip(ks, xs):
        c.observe(int(k), bool(x))
    n = len(ks)
    weight = gamma ** (n - 1 - np.arange(n))  # the i-th opportunity, i = 0..n-1
    N = np.array([weight[ks == k].sum() for k in range(1, L + 1)])
    M = np.array([weight[(ks == k) & xs].sum() for k in range(1, L + 1)])
    np.testing.assert_allclose(c.N, N, rtol=1e-12)
    np.testing.assert_allclose(c.M, M, rtol=1e-12)
    a, b = c.beta()
    assert a == pytest.approx(w * prior.mean() + M.sum(), rel=1e-12)
    assert b == pytest.approx(w * (1 - prior.mean()) + N.sum() - M.sum(), rel=1e-12)
    assert c.effective == pytest.approx(weight.sum() ** 2 / (weight ** 2).sum(), rel=1e-12)
    assert c.believed_rate() == pytest.approx((w * prior.mean() + N @ prior) / (w + N.sum()), rel=1e-12)
    np.testing.assert_allclose(c.p_hat, (M + w * prior) / (N + w), rtol=1e-12)


def test_discounted_rate_is_eq25_smoothing_normalised():
    """With no prior (w = 0) the pooled discounted rate sum M / sum N is eq. 25's exponential
    smoothing with lambda = gamma, normalised by the weights it gave (no start value)."""
    gamma = 0.9
    ks, xs = _sequence(n=60)
    c = EpisodeCounts(6, 0.5, 0.0, gamma)
    s = SmoothedPropensity(gamma, 0.0)
    norm = 0.0
    for k, x in zip(ks, xs):
        c.observe(int(k), bool(x))
        s.update(bool(x))
        norm = gamma * norm + (1 - gamma)
    a, b = c.beta()
    assert a / (a + b) == pytest.approx(s.p_hat / norm, rel=1e-12)


def test_batches_count_as_the_live_arbiter_does():
    """A batch of episodes is counted in episode and step order, opportunity by opportunity."""
    rng = np.random.default_rng(0)
    opp, ex = rng.random((20, 8)) < 0.3, rng.random((20, 8)) < 0.6
    one, batch = EpisodeCounts(8, 0.3, 1.0, 0.9), EpisodeCounts(8, 0.3, 1.0, 0.9)
    for row, e in zip(opp, ex):
        for i in np.flatnonzero(row):
            one.observe(int(i) + 1, bool(e[i]))
    batch.observe_batch(opp, ex)
    assert one.N.tolist() == batch.N.tolist() and one.M.tolist() == batch.M.tolist() and one.W2 == batch.W2


def test_without_forgetting_the_counts_are_eq24():
    c = EpisodeCounts(3, 0.5, 0.0)
    for k, x in [(1, True), (1, False), (2, True), (1, True)]:
        c.observe(k, x)
    assert c.N.tolist() == [3, 1, 0] and c.M.tolist() == [2, 1, 0]
    np.testing.assert_allclose(c.p_hat, [2 / 3, 1.0, 0.5])


def test_shift_and_grid():
    p = np.array([0.3, 0.7, 0.4])
    assert shifted(p, 0.0).tolist() == p.tolist()  # the belief itself, no rounding
    lo = shifted(p, -1.0)
    np.testing.assert_allclose(np.log(lo / (1 - lo)), np.log(p / (1 - p)) - 1.0)
    m = load("quadrotor-altitude").model
    grid = PolicyGrid(m, solver("theorem"))
    assert grid.models[grid.index(0.0)] is m and grid.index(99) == len(grid) - 1
    assert grid.solved == 0 and grid.policy(3) is grid.policy(3) and grid.solved == 1
    with pytest.raises(ValueError, match="include 0"):
        PolicyGrid(m, solver("theorem"), thetas=[0.5, 1.0])


def test_exploration_rules():
    a, b = 3.0, 7.0
    assert exploration_draw("greedy", a, b, 0, 1) == pytest.approx(0.3)
    assert exploration_draw("ucb", a, b, 0, 1) == pytest.approx(beta_dist.ppf(0.9, a, b))
    draws = [exploration_draw("thompson", a, b, 4, e) for e in range(1, 4001)]
    assert [exploration_draw("optimistic", a, b, 4, e) for e in range(1, 50)] == \
        [max(d, 0.3) for d in draws[:49]]
    # thompson-first: Thompson's draw below 10 discounted opportunities, the mean from 10 on
    assert exploration_draw("thompson-first", a, b, 4, 1, evidence=9.99) == draws[0]
    assert exploration_draw("thompson-first", a, b, 4, 1, evidence=10.0) == pytest.approx(0.3)
    # seeded by the seed and the episode only, as docs/mathematics.md ("Exploration") writes the
    # stream out: numpy's Beta draw from default_rng([seed, episode, 0]), computed here apart
    assert draws == [float(np.random.default_rng([4, e, 0]).beta(a, b)) for e in range(1, 4001)]
    # The draws are Beta(a, b): mean a/(a+b) within 5 standard errors.
    assert abs(np.mean(draws) - 0.3) < 5 * math.sqrt(a * b / ((a + b) ** 2 * (a + b + 1)) / 4000)
    with pytest.raises(ValueError, match="exploration"):
        exploration_draw("bogus", a, b, 0, 1)


# ---------------------------------------------------------------- the operator's truth


def test_operator_truth_drifts():
    p = np.array([0.9, 0.8])
    lin = OperatorTruth(p, OperatorTruth.parse_drift("linear:0.3:501"))
    np.testing.assert_allclose(lin.at(1), p)
    np.testing.assert_allclose(lin.at(251), (p + 0.3) / 2)
    np.testing.assert_allclose(lin.at(501), 0.3) and np.testing.assert_allclose(lin.at(900), 0.3)
    ex = OperatorTruth(p, OperatorTruth.parse_drift("exp:0.2:50"))
    np.testing.assert_allclose(ex.at(101), 0.2 + (p - 0.2) * math.exp(-2))
    st = OperatorTruth(p, OperatorTruth.parse_drift("step:0.2:250"))
    assert st.at(249).tolist() == p.tolist() and np.allclose(st.at(250), 0.2)
    h = HumanModel(p, np.zeros((2, 1, 2)), seed=1, drift=OperatorTruth.parse_drift("step:0.05:3"))
    assert h.p_at(2).tolist() == p.tolist() and np.allclose(h.p_at(3), 0.05)


@pytest.mark.parametrize("spec, words", [("linear:0.3", "expected linear"), ("wave:0.3:5", "expected linear"),
                                         ("step:1.2:5", "outside (0, 1)"), ("step:0.2:0", "whole number"),
                                         ("exp:0.2:-1", "TAU"), ("linear:x:5", "numbers")])
def test_bad_drift_specs_get_one_line(spec, words):
    with pytest.raises(ValueError) as e:
        OperatorTruth.parse_drift(spec)
    assert words in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("section, words", [
    ('p = 0.9\ndrift = "step:0.2:250"', None),
    ("p = 1.5", "operator.p: 1.5 outside"),
    ("p = [0.5, 0.5]", "operator.p: 2 values, the horizon L is 30"),
    ("drift = 'step:0.2:3'", "operator.p: missing"),
    ("p = 0.5\nlevel = 3", "operator: unknown key(s) level"),
    ("p = 0.5\ndrift = 3", "operator.drift: must be a string"),
    ("p = 0.5\ndrift = 'step:0.2'", "operator.drift: drift 'step:0.2': expected"),
    ('p = "high"', "operator.p: must be a number"),
])
def test_operator_section(section, words):
    text = open(PRONE).read() + "\n[operator]\n" + section + "\n"
    if words is None:
        sc = loads("s.toml", text)
        assert sc.operator.at(1).tolist() == [0.9] * 30 and np.allclose(sc.operator.at(250), 0.2)
        assert sc.model.p.tolist() == [0.7] * 30  # the belief is unchanged
        return
    with pytest.raises(ModelError) as e:
        loads("s.toml", text)
    assert str(e.value).startswith("s.toml: " + words) and "\n" not in str(e.value)


# ---------------------------------------------------------------- exploration out of the trap


def test_exploration_reaches_the_true_p_from_a_pessimistic_prior():
    """Believed 0.2, true 0.9 on override-prone: the fixed belief never calls an override (the
    trap: no opportunity, nothing learnt). Thompson sampling must reach p = 0.9.

    The bound (docs/mathematics.md, "What the learner guarantees"): given the opportunities' weights
    w_i (gamma^age), the pooled discounted rate sum w_i X_i / sum w_i of Bernoulli(p) outcomes
    deviates from p by t with probability at most 2 exp(-2 t^2 n_eff), n_eff = (sum w)^2 / sum w^2
    (Hoeffding); the prior adds the deterministic bias W0 |prior - p| / (W0 + sum w). At
    delta = 1e-6 the test fails by chance once in a million runs."""
    sc = load(PRONE)
    m = sc.model.with_p(np.full(30, 0.2))
    truth = OperatorTruth(np.full(30, 0.9))
    d = episode_draws(sc.x1_mean, sc.x1_cov, 30, 11, 300)
    settings = LearnSettings()
    fixed = run_learning(m, truth, d, 11, LearnSettings(explore="greedy"), baselines=False)
    assert fixed.opportunities.sum() == 0  # the trap is real: the belief's policy never asks
    run = run_learning(m, truth, d, 11, settings, baselines=False)
    ad = run.learnt
    c = ad.counts
    assert c.effective >= 20, "exploration never left the trap"
    # thompson-first: a Thompson draw in episode 1 (no evidence), the posterior mean once ten
    # discounted opportunities are in
    assert run.acted_on[0] != run.p_start[0] and run.acted_on[-1] == run.p_start[-1]
    delta = 1e-6
    t_dev = math.sqrt(math.log(2 / delta) / (2 * c.effective))
    n = float(c.N.sum())
    bias = settings.prior_weight * abs(0.2 - 0.9) / (settings.prior_weight + n)
    assert abs(ad.p_hat - 0.9) <= t_dev + bias, (ad.p_hat, t_dev, bias, c.effective)
    # The bound holds for any seed; the seed is fixed, so the estimate is one number: pinned (a
    # seed-fixed value of main's arithmetic, to 1e-9 relative: a change in the learner that moves
    # it, even within the bound, goes red here and is re-pinned on purpose).
    assert ad.p_hat == pytest.approx(0.8967711211900569, rel=1e-9)
    assert c.effective == pytest.approx(87.12536119984946, rel=1e-9)


def test_the_thompson_stream_is_not_the_operators():
    """The learner's Thompson draw of episode e comes from ``default_rng([seed, e, 0])``, the
    simulated operator's uniform of step k from ``[seed, e, k]`` with k >= 1 (docs/mathematics.md,
    "Exploration"): on one seed the two are other streams, so what the learner acts on is not a
    function of the outcomes it then observes. The learner here is fed by that operator."""
    sc = load(PRONE)
    m, seed, L = sc.model, 9, sc.model.L
    counts = EpisodeCounts(L, m.p, 1.0, 0.98, 0.997)
    grid = PolicyGrid(m, solver("theorem"))
    ad = AdaptiveProfile(m, grid.solve, 1, counts, grid=grid, explore="thompson", seed=seed)
    for e in range(1, 41):
        ad.begin_episode(e)
        a, b = counts.beta()  # the posterior the draw was made from (nothing observed since)
        assert ad.acted_on == float(np.random.default_rng([seed, e, 0]).beta(a, b))
        for k in range(1, L + 1):  # the operator's streams of this episode: none of them
            assert ad.acted_on != float(np.random.default_rng([seed, e, k]).beta(a, b)), (e, k)
            assert override_uniform(seed, e, k) == float(np.random.default_rng([seed, e, k]).random())
        for k in range(1, L + 1, 3):  # some opportunities, decided by the operator's own draws
            counts.observe(k, override_uniform(seed, e, k) < 0.9)
    assert counts.N.sum() > 0 and 0 < counts.M.sum() < counts.N.sum()


# ---------------------------------------------------------------- live = offline, replay


def _learning_loop(episodes=40, seed=7, p_true=0.9, scenario=PRONE, explore="thompson-first"):
    config = ArbiterConfig(policy="optimal", episodes=episodes, reset_vehicle=True, seed=seed, learn=True,
                           explore=explore)
    loop = PureLoop(config, scenario=scenario, human_seed=seed, p_true=np.full(30, p_true))
    return loop, loop.run()


def test_live_learning_core_equals_the_offline_learner():
    """A true operator apart from the belief (0.9 against 0.7): the live core's episodes, p_hat
    and policy choices are the offline learner's on the same draws."""
    loop, res = _learning_loop()
    sc = loop.scenario
    d = episode_draws(sc.x1_mean, sc.x1_cov, 30, 7, len(res))
    off = run_learning(sc.model, OperatorTruth(np.full(30, 0.9)), d, 7, baselines=False)
    assert len(res) == 40
    np.testing.assert_allclose([e.J for e in res], off.learner, rtol=1e-9, atol=1e-9)
    assert sum(len(e.opportunity_steps) for e in res) == off.opportunities.sum() > 0
    notes = [a.text for a in loop.actions if isinstance(a, Note) and a.text.startswith("learn: episode")]
    acted = [float(re.search(r"acting on ([0-9.]+)", t).group(1)) for t in notes]
    np.testing.assert_allclose(acted, off.acted_on, atol=1e-6)  # the notes print 6 decimals
    assert len(set(np.round(acted, 3))) > 1  # Thompson draws, then the moving posterior mean


def test_every_grid_point_is_solved_before_the_first_event():
    """docs/mathematics.md ("Never block: a grid solved ahead"): live, every point of the learner's
    grid is solved before the first event, so the event handler never solves. A core built with
    learn on (no grid given: it builds its own, as ``core.propensity.learning_grid`` does for the
    service) has all 49 points solved before it has seen an event; its solver, watched from then
    on, is never called while it handles every event of several episodes whose Thompson draws
    visit several grid points."""
    config = ArbiterConfig(policy="optimal", episodes=8, reset_vehicle=True, seed=7, learn=True, explore="thompson")
    loop = PureLoop(config, scenario=PRONE, human_seed=7, p_true=np.full(30, 0.9))
    ad = loop.core.propensity.adaptive
    grid = ad.grid
    assert not loop.events and len(grid) == 49 and grid.solved == len(grid)
    calls = []
    grid.solve = lambda model, solve=grid.solve: calls.append(model) or solve(model)
    visited = set()
    while not loop.core.done:
        loop.run(max_events=1)
        visited.add(ad.index)
    assert len(loop.core.results) == 8 and len(visited) > 2
    assert calls == [], f"{len(calls)} grid points solved in the event handler"


def test_learning_replays_bit_for_bit():
    """The core's actions are a function of its events: replaying them through a fresh core with
    the recorded config (its grid solved before the first event) gives the same actions."""
    loop, _ = _learning_loop(episodes=12)
    again = Arbiter(loop.scenario, loop.core.config, "arbiter-test")
    actions = [a for ev in loop.events for a in again.handle(ev)]
    assert actions == loop.actions


def test_learning_is_off_by_default_and_refuses_adaptive_with_it():
    c = ArbiterConfig()
    assert c.learn is False  # old recordings (no such field) replay with today's behaviour
    with pytest.raises(ConfigurationError, match="adaptive and learn"):
        Arbiter(load("quadrotor-altitude"), ArbiterConfig(adaptive=True, learn=True), "s")
    with pytest.raises(ConfigurationError, match="forgetting"):
        Arbiter(load("quadrotor-altitude"), ArbiterConfig(learn=True, forgetting=1.5), "s")


# ---------------------------------------------------------------- a propensity that rises


def _noticing_bound(ad, x1s, delta, evidence=10.0):
    """Episodes after the change within which an opportunity comes with probability >= 1 - delta
    (docs/mathematics.md, "Noticing a propensity that rises"). ``ad``: the learner as the change
    finds it; ``x1s``: x_1 of the episodes after the change. While no opportunity comes, the counts
    at episode c + t are the change's times gamma_e^t; once their sum is below ``evidence`` the
    episode acts on a Thompson draw q ~ Beta(a_t, b_t), independent across episodes, and flies the
    grid point nearest theta(q); if that point's policy calls for an override at step 1 at the
    episode's x_1 (every episode starts under A), the episode has an opportunity. P_t is the Beta
    mass of those draws; P(no opportunity through c + T) <= prod_{t <= T} (1 - P_t)."""
    c, grid, g = ad.counts, ad.grid, ad.counts.episode_forgetting
    w, bar = c.prior_weight, float(c.prior.mean())
    r = float(np.clip(c.believed_rate(), ad.clip, 1 - ad.clip))
    mids = (grid.thetas[1:] + grid.thetas[:-1]) / 2
    edges = np.concatenate([[0.0], 1 / (1 + np.exp(-(np.log(r / (1 - r)) + mids))), [1.0]])  # q of each point
    n0, m0 = float(c.N.sum()), float(c.M.sum())
    log_miss = 0.0
    for t, x1 in enumerate(x1s, start=1):
        n, m = n0 * g ** t, m0 * g ** t
        if n < evidence:
            asks = np.array([grid.policy(i).decide(1, x1, "A").regime is Regime.OVERRIDE for i in range(len(grid))])
            cdf = beta_dist.cdf(edges, w * bar + m, w * (1 - bar) + n - m)
            p_t = float(np.sum(np.diff(cdf)[asks]))
            if p_t >= 1.0:
                return t
            log_miss += math.log1p(-p_t)
        if log_miss <= math.log(delta):
            return t
    return None


def test_a_propensity_that_rises_is_noticed_within_the_derived_bound():
    """Override-prone, believed 0.7, the operator 0.2 for 250 episodes then 0.9. At 0.2 overrides
    do not pay: the learner learns so and stops asking (the policy hands off at step 1). With the
    counts discounted per episode as well as per opportunity, the evidence decays while nothing is
    asked, Thompson sampling resumes, and the rise is noticed: the first opportunity after the
    change comes within the bound B(delta) derived from the learner's state at the change, and
    from c + B on every 50-episode window costs within 5 % of the oracle's on the same draws.
    Without the per-episode discount (gamma_e = 1) nothing after the change is ever asked."""
    sc = load(PRONE)
    c, horizon, seed, delta = 250, 600, 5, 1e-4
    truth = OperatorTruth(np.full(30, 0.2), OperatorTruth.parse_drift(f"step:0.9:{c + 1}"))
    before = run_learning(sc.model, truth, episode_draws(sc.x1_mean, sc.x1_cov, 30, seed, c), seed, baselines=False)
    assert before.learnt.p_hat < 0.4  # it has learnt that overrides do not pay (the grid asks from ~0.46 on)
    later = episode_draws(sc.x1_mean, sc.x1_cov, 30, seed, horizon, first=c + 1)
    B = _noticing_bound(before.learnt, later.x1, delta)
    assert B is not None, f"no bound within {horizon} episodes"
    # docs/mathematics.md quotes this run: B(1e-4) = 79 and the first opportunity at episode 277
    # (t = 27). Seed-fixed values of main's arithmetic, pinned: if they change, so must the doc.
    assert B == 79
    E = c + B + 100  # two windows past the bound
    d = episode_draws(sc.x1_mean, sc.x1_cov, 30, seed, E)
    run = run_learning(sc.model, truth, d, seed)
    np.testing.assert_array_equal(run.learner[:c], before.learner)  # the same run up to the change
    after = np.flatnonzero(run.opportunities[c:])
    assert after.size and after[0] + 1 <= B, (after[:3], B)
    assert c + after[0] + 1 == 277  # the first opportunity after the change, as the doc says
    worst = max(run.learner[s:s + 50].mean() / run.oracle[s:s + 50].mean() - 1 for s in range(c + B, E - 49))
    assert worst <= 0.05, (worst, B)
    stuck = run_learning(sc.model, truth, d, seed, LearnSettings(episode_forgetting=1.0), baselines=False)
    assert stuck.opportunities[c:].sum() == 0  # the gap this closes: the rise is never seen


def test_counts_discounted_per_episode_equal_their_closed_form():
    """With gamma_e, an opportunity i opportunities and e episode starts ago weighs gamma^i gamma_e^e."""
    g, ge = 0.9, 0.8
    c = EpisodeCounts(3, 0.5, 1.0, g, ge)
    seen = []  # (k, outcome, episode)
    for e, episode in enumerate([[(1, True), (2, False)], [], [], [(3, True)], []]):
        c.new_episode()
        for k, x in episode:
            c.observe(k, x)
            seen.append((k, x, e))
    n, starts = len(seen), 5
    N, M, W2 = np.zeros(3), np.zeros(3), 0.0
    for i, (k, x, e) in enumerate(seen):
        w = g ** (n - 1 - i) * ge ** (starts - 1 - e)
        N[k - 1] += w
        M[k - 1] += w * x
        W2 += w * w
    np.testing.assert_allclose(c.N, N, rtol=1e-12)
    np.testing.assert_allclose(c.M, M, rtol=1e-12)
    assert c.W2 == pytest.approx(W2, rel=1e-12)
    with pytest.raises(ValueError, match="per episode"):
        EpisodeCounts(3, 0.5, 1.0, 0.9, 0.0)
