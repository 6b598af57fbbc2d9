"""Synthetic Flip-Team models of any size for the benchmarks (stable LQR closed loops)."""

import numpy as np

from arbiter.flipteam.lqr import dlqr
from arbiter.flipteam.model import TeamModel


def synthetic_model(n: int, L: int, seed: int = 0) -> TeamModel:
    """n states, 1 input per agent, time-invariant; the human LQR weights state more than autonomy."""
    rng = np.random.default_rng(seed)
    E = np.eye(n) + 0.1 * rng.normal(size=(n, n)) / np.sqrt(n)
    B = rng.normal(size=(n, 1))
    K, _ = dlqr(E, B, 3.5 * np.eye(n), np.eye(1))
    W, _ = dlqr(E, B, np.eye(n), 4 * np.eye(1))
    return TeamModel.from_arrays(E=E, B=B, C=B, K=K, W=W, G_H=1.13 * np.eye(n), G_A=0.59 * np.eye(n),
                                 H=0.3 * np.eye(n), A=0.2 * np.eye(n),
                                 p=np.where(np.arange(L) % 30 < 9, 0.3, 0.7))
