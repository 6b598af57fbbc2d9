"""Theorem 2 and the propensity estimators (eqs. 20-25)."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from tests.support.models import random_model

from arbiter.flipteam import estimators, threshold
from arbiter.io.scenario_file import load


@given(st.integers(0, 2**31), st.integers(1, 5), st.integers(0, 1000))
def test_rayleigh_bounds_hold_at_random_x(seed, n, xseed):
    model = random_model(seed, n, 3)
    lo, hi = threshold.thresholds(model)
    x = np.random.default_rng(xseed).normal(size=n)
    ps = threshold.p_star_profile(model, x)
    assert np.all(lo - 1e-12 <= ps) and np.all(ps <= hi + 1e-12)
    assert np.all((0 <= lo) & (hi <= 1))


@given(st.floats(0.01, 10), st.floats(0.01, 10), st.integers(1, 6))
def test_isotropic_threshold(h, a, n):
    lo, hi = threshold.p_bounds(h * np.eye(n), a * np.eye(n))
    assert lo == pytest.approx(h / (h + a)) and hi == pytest.approx(h / (h + a))


def test_paper_threshold_is_0_6():
    lo, hi = threshold.thresholds(load("quadrotor-altitude").model)
    assert np.allclose(lo, 0.6) and np.allclose(hi, 0.6)


@given(st.lists(st.floats(0.05, 0.95), min_size=1, max_size=6), st.integers(0, 2**31))
def test_episode_counts_converge_to_true_p(p_true, seed):
    """A simulated operator overrides with probability p_k when an override is called for; the
    policy calls for one at step k in a random share of episodes. eq. 24 -> p_k (binomial bound)."""
    rng = np.random.default_rng(seed)
    p_true = np.array(p_true)
    est = estimators.EpisodeCounts(len(p_true), prior=0.5)
    episodes = 4000
    called = rng.random((episodes, len(p_true))) < 0.5
    exercised = rng.random((episodes, len(p_true))) < p_true
    for i in range(0, episodes, 500):
        est.observe_batch(called[i:i + 500], exercised[i:i + 500])
    sd = np.sqrt(p_true * (1 - p_true) / est.N)
    assert np.all(np.abs(est.p_hat - p_true) <= 5 * sd)


def test_episode_counts_single_observations_and_prior():
    est = estimators.EpisodeCounts(3, prior=[0.2, 0.5, 0.9], prior_weight=0.0)
    est.observe(1, True)
    est.observe(1, False)
    assert est.p_hat.tolist() == [0.5, 0.5, 0.9]  # eq. 24 where seen, the prior elsewhere
    beta = estimators.EpisodeCounts(1, prior=0.5, prior_weight=2.0)
    beta.observe(1, True)
    assert beta.p_hat[0] == pytest.approx((1 + 1.0) / 3)


def smoothed_mean_moments(p: float, lam: float, p0: float, t0: int, n: int) -> tuple[float, float]:
    """Exact mean and standard deviation of the mean of eq. 25's p_hat after updates t0+1..t0+n,
    updates fed iid Bernoulli(p) outcomes, from p_hat = p0 (docs/mathematics.md, "The spread of
    eq. 25's estimate"): p_t = lam^t p0 + (1-lam) sum_{s<=t} lam^(t-s) b_s, so the mean is
    const + (1/n) sum_s c_s b_s with c_s = lam^(a-s) (1 - lam^(t0+n-a+1)), a = max(s, t0+1)."""
    t = np.arange(t0 + 1, t0 + n + 1)
    mean = p + (p0 - p) * np.sum(lam ** t) / n
    s = np.arange(1, t0 + n + 1)
    a = np.maximum(s, t0 + 1)
    c = lam ** (a - s) * (1 - lam ** (t0 + n - a + 1))
    return float(mean), float(np.sqrt(p * (1 - p) * np.sum(c ** 2)) / n)


def smoothed_trace_mean(p: float, lam: float, rng, t0: int, n: int, p0: float = 0.5) -> float:
    est = estimators.SmoothedPropensity(lam, p0=p0)
    outcomes = rng.random(t0 + n) < p
    return float(np.mean([est.update(b) for b in outcomes][t0:]))


@given(st.floats(0.05, 0.95), st.sampled_from([0.8, 0.9, 0.95]), st.integers(0, 2**31))
def test_smoothed_estimate_tracks_p(p, lam, seed):
    """The mean of eq. 25's p_hat over a long run is p, within 5 of its exact standard deviations
    (about sqrt(p(1-p)/n), whatever lam: 0.0067 at p = 0.5; 5, not 4: up to 60 examples a run, so
    a false alarm about once in 30000 runs). A bias of 0.03 in p_hat fails at every p and lam."""
    mean, sd = smoothed_mean_moments(p, lam, 0.5, 500, 5500)
    m = smoothed_trace_mean(p, lam, np.random.default_rng(seed), 500, 5500)
    assert abs(m - mean) <= 5 * sd


@pytest.mark.parametrize("p,lam", [(0.5, 0.95), (0.2, 0.8)])
def test_smoothed_estimate_spread_matches_its_derivation(p, lam):
    """The derived standard deviation is the real one: 1000 independent runs of the estimator
    (SmoothedPropensity itself), short ones so that the start and the edges count, their sample
    standard deviation within 10 % of the formula (the sample's own relative error is ~2.2 %), and
    their average within 4 standard errors of the derived mean."""
    rng = np.random.default_rng(7)
    t0, n, runs = 20, 200, 1000
    mean, sd = smoothed_mean_moments(p, lam, 0.5, t0, n)
    ms = np.array([smoothed_trace_mean(p, lam, rng, t0, n) for _ in range(runs)])
    assert abs(ms.std(ddof=1) / sd - 1) < 0.10
    assert abs(ms.mean() - mean) < 4 * sd / np.sqrt(runs)
    # the old tolerance, sqrt((1+lam)/(1-lam)) times this, was 3-6x too wide for lam in [0.8, 0.95]
    assert sd < 1.1 * np.sqrt(p * (1 - p) / n)


def test_smoothing_rejects_bad_lambda():
    with pytest.raises(ValueError, match="lambda"):
        estimators.SmoothedPropensity(1.0)


def test_decision_rule():
    assert estimators.decision_rule(0.7, 0.6, 0.6) == estimators.ANTICIPATE
    assert estimators.decision_rule(0.5, 0.4, 0.6) == estimators.STATE_DEPENDENT
    assert estimators.decision_rule(0.3, 0.6, 0.6) == estimators.ALERT
