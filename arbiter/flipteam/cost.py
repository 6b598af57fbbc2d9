"""The cost J of eq. 5 for one trajectory, step by step (the live service and the loop reference).

Stage k: ``x_k' G^{alpha_k}_k x_k + pi_H x_k' H_k x_k + pi_A x_k' A_k x_k`` (switching costs are
paid whenever an agent acts, whether or not authority changes); terminal:
``x_{L+1}' G^{alpha_{L+1}}_{L+1} x_{L+1}``. The vectorised Monte Carlo computes the same sums for
a batch with :func:`arbiter.flipteam.value.quad`.
"""

from __future__ import annotations

from .model import TeamModel


def quadratic(M: list, x: list) -> float:
    """``x' M x`` for one state, in floats: the columns of ``x @ M``, then their dot with x, summed
    in this order from 0.0 (recordings hold the bits of the episodes' J)."""
    if len(x) == 2:  # the paper's altitude model: the same sums unrolled, without the loops' cost
        (m00, m01), (m10, m11) = M
        x0, x1 = x
        return (0.0 + (0.0 + x0 * m00 + x1 * m10) * x0) + (0.0 + x0 * m01 + x1 * m11) * x1
    total = 0.0
    for j, xj in enumerate(x):
        column = 0.0
        for i, xi in enumerate(x):
            column += xi * M[i][j]
        total += column * xj
    return total


def stage_cost(model: TeamModel, k: int, x, is_H: bool, pi_H: int, pi_A: int) -> float:
    """Cost paid at step k (1-based), eq. 5."""
    G_H, G_A, H, A = model.stage_forms[k - 1]
    x = [float(v) for v in x]
    cost = quadratic(G_H if is_H else G_A, x)
    if pi_H:
        cost += pi_H * quadratic(H, x)
    if pi_A:
        cost += pi_A * quadratic(A, x)
    return cost


def terminal_cost(model: TeamModel, x, is_H: bool) -> float:
    """Terminal cost at step L+1, eq. 5."""
    G_H, G_A = model.terminal_forms
    return quadratic(G_H if is_H else G_A, [float(v) for v in x])
