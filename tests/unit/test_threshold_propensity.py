"""Theorem 2 and the propensity estimators (eqs. 20-25)."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from tests.support.models import random_model

from arbiter.flipteam import propensity, threshold
from arbiter.flipteam.scenario import load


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
    est = propensity.EpisodeCounts(len(p_true), prior=0.5)
    episodes = 4000
    called = rng.random((episodes, len(p_true))) < 0.5
    exercised = rng.random((episodes, len(p_true))) < p_true
    for i in range(0, episodes, 500):
        est.observe_batch(called[i:i + 500], exercised[i:i + 500])
    sd = np.sqrt(p_true * (1 - p_true) / est.N)
    assert np.all(np.abs(est.p_hat - p_true) <= 5 * sd)


def test_episode_counts_single_observations_and_prior():
    est = propensity.EpisodeCounts(3, prior=[0.2, 0.5, 0.9], prior_weight=0.0)
    est.observe(1, True)
    est.observe(1, False)
    assert est.p_hat.tolist() == [0.5, 0.5, 0.9]  # eq. 24 where seen, the prior elsewhere
    beta = propensity.EpisodeCounts(1, prior=0.5, prior_weight=2.0)
    beta.observe(1, True)
    assert beta.p_hat[0] == pytest.approx((1 + 1.0) / 3)


@given(st.floats(0.05, 0.95), st.sampled_from([0.8, 0.9, 0.95]), st.integers(0, 2**31))
def test_smoothed_estimate_tracks_p(p, lam, seed):
    rng = np.random.default_rng(seed)
    est = propensity.SmoothedPropensity(lam, p0=0.5)
    trace = np.array([est.update(rng.random() < p) for _ in range(6000)])[500:]
    # Stationary mean p; the sample mean of the AR(1) has sd ~ sqrt(p(1-p)/N (1+lam)/(1-lam) (1-lam)/(1+lam)).
    assert abs(trace.mean() - p) <= 5 * np.sqrt(p * (1 - p) / len(trace) * (1 + lam) / (1 - lam)) + 1e-3


def test_smoothing_rejects_bad_lambda():
    with pytest.raises(ValueError, match="lambda"):
        propensity.SmoothedPropensity(1.0)


def test_decision_rule():
    assert propensity.decision_rule(0.7, 0.6, 0.6) == propensity.ANTICIPATE
    assert propensity.decision_rule(0.5, 0.4, 0.6) == propensity.STATE_DEPENDENT
    assert propensity.decision_rule(0.3, 0.6, 0.6) == propensity.ALERT
