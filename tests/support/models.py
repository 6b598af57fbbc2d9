"""Random small Flip-Team models for property tests (hypothesis strategies)."""

import numpy as np
from hypothesis import strategies as st

from arbiter.flipteam.model import TeamModel


def _psd(rng, n, scale, definite=False):
    M = rng.normal(size=(n, n))
    S = scale * M @ M.T / n
    return S + (0.05 * scale * np.eye(n) if definite else 0)


def random_model(seed: int, n: int, L: int) -> TeamModel:
    rng = np.random.default_rng(seed)
    E = np.eye(n) + 0.2 * rng.normal(size=(n, n))
    B = rng.normal(size=(n, 1))
    C = rng.normal(size=(n, 1))
    K = 0.3 * rng.normal(size=(1, n))
    W = 0.3 * rng.normal(size=(1, n))
    return TeamModel.from_arrays(
        E=E, B=B, C=C, K=K, W=W, G_H=_psd(rng, n, rng.uniform(0.2, 2)), G_A=_psd(rng, n, rng.uniform(0.2, 2)),
        H=_psd(rng, n, rng.uniform(0.01, 0.5), True), A=_psd(rng, n, rng.uniform(0.01, 0.5), True),
        p=rng.uniform(0.05, 0.95, size=L))


small_models = st.builds(random_model, seed=st.integers(0, 2**31), n=st.integers(1, 2), L=st.integers(1, 7))
states = st.lists(st.floats(-3, 3, allow_nan=False), min_size=2, max_size=2).map(np.array)
