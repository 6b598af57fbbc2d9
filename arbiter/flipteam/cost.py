"""The cost J of eq. 5 for one trajectory, step by step (the live service and the loop reference).

Stage k: ``x_k' G^{alpha_k}_k x_k + pi_H x_k' H_k x_k + pi_A x_k' A_k x_k`` (switching costs are
paid whenever an agent acts, whether or not authority changes); terminal:
``x_{L+1}' G^{alpha_{L+1}}_{L+1} x_{L+1}``. The vectorised Monte Carlo computes the same sums for
a batch with :func:`arbiter.flipteam.value.quad`.
"""

from __future__ import annotations

import numpy as np

from .model import TeamModel


def stage_cost(model: TeamModel, k: int, x, is_H: bool, pi_H: int, pi_A: int) -> float:
    """Cost paid at step k (1-based), eq. 5."""
    i = k - 1
    x = np.asarray(x, dtype=float)
    G = model.G_H[i] if is_H else model.G_A[i]
    return float(x @ G @ x + pi_H * (x @ model.H[i] @ x) + pi_A * (x @ model.A[i] @ x))


def terminal_cost(model: TeamModel, x, is_H: bool) -> float:
    """Terminal cost at step L+1, eq. 5."""
    x = np.asarray(x, dtype=float)
    return float(x @ (model.G_H_terminal if is_H else model.G_A_terminal) @ x)
