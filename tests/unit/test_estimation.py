"""The live state estimate: the cached-gain filter of arbiter.core.estimation against a filterpy
KalmanFilter stepped in full on the same samples."""

from __future__ import annotations

import numpy as np
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter

from arbiter.core.estimation import AltitudeEstimator, CovarianceChain, double_integrator

SIGMA, Q = (0.01, 0.01), 1e-3
TARGET = 10.0


def full_filter(sigma=SIGMA):
    kf = KalmanFilter(dim_x=2, dim_z=2, dim_u=1)
    kf.H = np.eye(2)
    kf.R = np.diag(np.square(sigma))
    return kf


def run_both(taus, seed=0, sigma=SIGMA):
    """x_hat and P of both filters after each sample; a restart every 150 samples (an episode)."""
    rng = np.random.default_rng(seed)
    est, kf = AltitudeEstimator(TARGET, sigma, Q), full_filter(sigma)
    ours, theirs = [], []
    for n, tau in enumerate(taus):
        if n % 150 == 0:
            est.restart()
        u, h, v = rng.normal(0, 2), TARGET + rng.normal(0, 1), rng.normal(0, 1)
        ours.append((est.step(tau, u, h, v), est.P))
        z = np.array([h - TARGET, v])
        if n % 150 == 0:
            kf.x, kf.P = z.reshape(2, 1), kf.R.copy()
        else:
            if tau > 0:
                F, B = double_integrator(tau)
                kf.predict(u=np.array([[u]]), B=B, F=F, Q=Q_continuous_white_noise(2, tau, Q))
            kf.update(z)
        theirs.append((kf.x[:, 0].copy(), kf.P.copy()))
    return ours, theirs


def test_the_cached_gain_filter_gives_filterpys_estimates():
    rng = np.random.default_rng(1)
    taus = rng.choice([0.02, 0.02, 0.02, 0.1, 0.0, 0.013], size=3000).tolist()
    ours, theirs = run_both(taus)
    dx = max(float(np.max(np.abs(a[0] - b[0]))) for a, b in zip(ours, theirs))
    dP = max(float(np.max(np.abs(a[1] - b[1]))) for a, b in zip(ours, theirs))
    assert dx < 1e-12, dx
    assert dP < 1e-15, dP  # P ~ 1e-4: the same to rounding


def test_unequal_sigmas_give_filterpys_estimates():
    """With sigma_h != sigma_v the gain K is not symmetric (with equal sigmas it is, and a transposed
    K or F went unseen): its entries, and F's, each in their place."""
    rng = np.random.default_rng(2)
    taus = rng.choice([0.02, 0.02, 0.1, 0.0, 0.013], size=1500).tolist()
    ours, theirs = run_both(taus, sigma=(0.05, 0.3))
    dx = max(float(np.max(np.abs(a[0] - b[0]))) for a, b in zip(ours, theirs))
    assert dx < 1e-12, dx


def test_regular_samples_reuse_the_chain_across_episodes_and_estimators():
    chain_before = AltitudeEstimator(TARGET, SIGMA, Q).chain
    first = AltitudeEstimator(TARGET, SIGMA, Q)
    assert first.chain is chain_before  # one chain per noise model: a fleet shares it
    for _ in range(3):  # three episodes of 150 samples at 50 Hz
        first.restart()
        for _ in range(150):
            first.step(0.02, 0.0, TARGET, 0.0)
    computed = first.chain.computed
    second = AltitudeEstimator(TARGET, SIGMA, Q)
    for _ in range(150):
        second.step(0.02, 0.0, TARGET + 0.1, 0.0)
    assert first.chain.computed == computed  # nothing new to compute


def test_irregular_gaps_keep_the_cache_bounded_and_the_estimate_exact():
    chain = CovarianceChain(np.diag(np.square(SIGMA)), Q)
    rng = np.random.default_rng(2)
    P = chain.start
    for tau in rng.uniform(0.001, 0.2, size=CovarianceChain.MAX_TRANSITIONS + 500):
        P = chain.transition(P, float(tau))[0]
        assert len(chain) <= CovarianceChain.MAX_TRANSITIONS
    taus = rng.uniform(0.001, 0.2, size=600).tolist()
    ours, theirs = run_both(taus, seed=3)
    assert max(float(np.max(np.abs(a[0] - b[0]))) for a, b in zip(ours, theirs)) < 1e-12


def test_a_cleared_cache_leaves_the_other_estimators_of_the_chain_exact(monkeypatch):
    """Estimators of a fleet share one chain: one that fills it (irregular gaps) must not spoil
    the covariance the others are at."""
    monkeypatch.setattr(CovarianceChain, "MAX_TRANSITIONS", 64)
    rng = np.random.default_rng(4)
    other, kf = AltitudeEstimator(TARGET, SIGMA, Q), full_filter()
    filler = AltitudeEstimator(TARGET, SIGMA, Q)
    assert other.chain is filler.chain
    kf.x, kf.P = np.array([[0.1], [0.0]]), kf.R.copy()
    other.step(0.0, 0.0, TARGET + 0.1, 0.0)
    worst = 0.0
    for n in range(300):
        for tau in rng.uniform(0.001, 0.2, size=5):  # fills the cache, clears it
            filler.step(float(tau), 0.0, TARGET, 0.0)
        u, h, v = rng.normal(), TARGET + rng.normal(0, 0.1), rng.normal(0, 0.1)
        x = other.step(0.02, u, h, v)
        F, B = double_integrator(0.02)
        kf.predict(u=np.array([[u]]), B=B, F=F, Q=Q_continuous_white_noise(2, 0.02, Q))
        kf.update(np.array([h - TARGET, v]))
        worst = max(worst, float(np.max(np.abs(x - kf.x[:, 0]))))
    assert worst < 1e-12, worst


def test_a_prediction_to_a_grid_time_between_samples_is_filterpys_predict():
    """predict_to(t_k): filterpy's predict over the gap to t_k (no update); the next sample goes on
    from t_k (predict over the rest of the gap, then update), so the estimate after it is the same
    as filterpy's filter given the same prediction points."""
    rng = np.random.default_rng(3)
    est, kf = AltitudeEstimator(TARGET, SIGMA, Q), full_filter()
    ms, u = 0, 0.0
    for n in range(400):
        h, v = TARGET + rng.normal(0, 1), rng.normal(0, 1)
        z = np.array([h - TARGET, v])
        if n == 0:
            est.take(ms, u, h, v)
            kf.x, kf.P = z.reshape(2, 1), kf.R.copy()
        else:
            gap = int(rng.integers(5, 60))
            cut = int(rng.integers(1, gap))  # the grid time t_k inside the gap
            x_k = est.predict_to(ms + cut, u)
            F, B = double_integrator(cut / 1000.0)
            kf.predict(u=np.array([[u]]), B=B, F=F, Q=Q_continuous_white_noise(2, cut / 1000.0, Q))
            assert np.max(np.abs(x_k - kf.x[:, 0])) < 1e-12 and np.max(np.abs(est.P - kf.P)) < 1e-15, n
            ms += gap
            x = est.take(ms, u, h, v)
            tau = (gap - cut) / 1000.0
            F, B = double_integrator(tau)
            kf.predict(u=np.array([[u]]), B=B, F=F, Q=Q_continuous_white_noise(2, tau, Q))
            kf.update(z)
            assert np.max(np.abs(x - kf.x[:, 0])) < 1e-12 and np.max(np.abs(est.P - kf.P)) < 1e-15, n
        u = float(rng.normal(0, 2))
