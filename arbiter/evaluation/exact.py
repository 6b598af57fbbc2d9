"""Exact expected costs, without sampling.

* :func:`exhaustive_cost`: a policy's expected cost from one x_1, over the whole tree of override
  outcomes. From any node the next state depends only on the next authority (Bt x under H, Ct x
  under A), so the tree has at most 2^(k-1) nodes at depth k; evaluated level by level, batched.
* :func:`exhaustive_optimum`: the true team optimum from x_1 by dynamic programming over the
  complete tree of authority sequences (2^L leaves): the oracle of :mod:`..flipteam.optimum`.
* :func:`gaussian_quadratic`: E[x'Mx] = m'Mm + tr(M S) for x ~ N(m, S): the exact expected cost of
  a state-independent strategy whose cost-to-go is a quadratic (always-H, always-A, Theorem 1).
* :func:`gaussian_min_quadratic`: E[min_i x'P_i x] for x ~ N(m, S), n = 2: the exact optimum's
  value over the scenario's x_1.
"""

from __future__ import annotations

import numpy as np

from ..flipteam.authority import next_authority
from ..flipteam.model import ModelError, TeamModel
from ..flipteam.policy import Policy
from ..flipteam.regime import PI_A, PI_H, Regime
from ..flipteam.value import outer_flat, quad

MAX_EXHAUSTIVE_HORIZON = 22  # 2^22 leaves: a few hundred MB, seconds


def _check_horizon(model: TeamModel) -> None:
    if model.L > MAX_EXHAUSTIVE_HORIZON:
        raise ModelError(f"--exact: the exhaustive evaluator handles horizons up to "
                         f"{MAX_EXHAUSTIVE_HORIZON}, this model has L = {model.L}")


def exhaustive_cost(model: TeamModel, policy: Policy, x1, start_H: bool) -> float:
    """Exact expected J (eq. 5) of ``policy`` from ``x1``, summing over all override outcomes."""
    _check_horizon(model)
    X = np.atleast_2d(np.asarray(x1, dtype=float))
    is_H = np.array([start_H])
    prob = np.ones(1)
    total = 0.0
    for i in range(model.L):
        code = policy.decide_batch(i + 1, X, is_H)
        pi_H, pi_A = PI_H[code], PI_A[code]
        XX = outer_flat(X)
        g = np.where(is_H, quad(model.G_H[i], XX), quad(model.G_A[i], XX))
        total += float(prob @ (g + pi_H * quad(model.H[i], XX) + pi_A * quad(model.A[i], XX)))
        # Children: the "exercised" branch for every node, the "not exercised" one only where an
        # override was attempted under A (elsewhere the outcome does not matter).
        branching = ~is_H & (code == Regime.OVERRIDE)
        p = model.p[i]
        H_yes = next_authority(is_H, pi_H, pi_A, True)
        H_no = next_authority(is_H[branching], pi_H[branching], pi_A[branching], False)
        is_H = np.concatenate([H_yes, H_no])
        parents = np.concatenate([X, X[branching]])
        prob = np.concatenate([np.where(branching, prob * p, prob), prob[branching] * (1 - p)])
        X = np.where(is_H[:, None], parents @ model.Bt[i].T, parents @ model.Ct[i].T)
    XX = outer_flat(X)
    return total + float(prob @ np.where(is_H, quad(model.G_H_terminal, XX), quad(model.G_A_terminal, XX)))


def tree_levels(model: TeamModel, x1) -> list[np.ndarray]:
    """The states of every authority sequence from ``x1``: ``levels[d]`` (2^d, n) at depth d (step
    d + 1); node m's children are m (H: Bt x) and m + 2^d (A: Ct x)."""
    levels = [np.atleast_2d(np.asarray(x1, dtype=float))]
    for i in range(model.L):
        X = levels[-1]
        levels.append(np.concatenate([X @ model.Bt[i].T, X @ model.Ct[i].T]))
    return levels


def exhaustive_optimum(model: TeamModel, x1, start_H: bool) -> float:
    """The team-optimal expected J from ``x1`` (eqs. 11-14 with the true minimum), by dynamic
    programming over every authority sequence."""
    _check_horizon(model)
    levels = tree_levels(model, x1)
    XX = outer_flat(levels[-1])
    V_H, V_A = quad(model.G_H_terminal, XX), quad(model.G_A_terminal, XX)
    for i in range(model.L - 1, -1, -1):
        XX = outer_flat(levels[i])
        half = len(levels[i])
        nH, nA = V_H[:half], V_A[half:]  # V^H_{k+1}(Bt x), V^A_{k+1}(Ct x)
        h, a, p = quad(model.H[i], XX), quad(model.A[i], XX), model.p[i]
        V_H = quad(model.G_H[i], XX) + np.minimum(nH, nA + h + a)
        V_A = quad(model.G_A[i], XX) + np.minimum.reduce([nA, p * nH + (1 - p) * nA + h, nH + h + a])
    return float((V_H if start_H else V_A)[0])


def gaussian_quadratic(M: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> float:
    """E[x'Mx] for x ~ N(mean, cov): m'Mm + tr(M S)."""
    return float(mean @ M @ mean + np.trace(M @ cov))


def gaussian_min_quadratic(pieces: np.ndarray, mean: np.ndarray, cov: np.ndarray, count: int = 1 << 16) -> float:
    """E[min_i x'P_i x] for x ~ N(mean, cov) in two dimensions (the exact optimum's value over the
    scenario's x_1, docs/mathematics.md). In polar form x = r u(theta) the value is r^2 v(theta),
    v = min_i u'P_i u, and the radial integral of r^3 times the density is closed-form (a Gaussian's
    partial third moment, (t^3 + 3t) Phi(t) + (t^2 + 2) phi(t)); what remains is a 1-D integral over
    theta on ``count`` even angles. Exact for one piece up to rounding (gaussian_quadratic), and
    for a minimum of pieces the angular rule's error, 1e-9 relative at 2^16 on the paper scenario."""
    from scipy.special import ndtr

    theta = 2 * np.pi * np.arange(count) / count
    U = np.column_stack([np.cos(theta), np.sin(theta)])
    pieces = np.asarray(pieces, dtype=float)
    if pieces.shape[1:] != (2, 2):
        raise ValueError(f"gaussian_min_quadratic is for n = 2, got pieces of shape {pieces.shape[1:]}")
    v = (outer_flat(U) @ pieces.reshape(len(pieces), 4).T).min(axis=1)
    Si = np.linalg.inv(cov)
    a = np.einsum("si,ij,sj->s", U, Si, U)
    b = U @ Si @ mean
    c = mean @ Si @ mean
    s = 1 / np.sqrt(a)
    t = b * s  # the radial Gaussian's mean b/a over its sd s
    partial3 = (t ** 3 + 3 * t) * ndtr(t) + (t * t + 2) * np.exp(-t * t / 2) / np.sqrt(2 * np.pi)
    radial = np.exp(b * b / (2 * a)) * np.sqrt(2 * np.pi) * s ** 4 * partial3  # int_0^inf r^3 e^(-a r^2/2 + b r) dr
    density = np.exp(-c / 2) / (2 * np.pi * np.sqrt(np.linalg.det(cov)))
    return float(np.sum(v * radial) * density * 2 * np.pi / count)


def fixed_authority_matrix(model: TeamModel, human: bool) -> np.ndarray:
    """Cost-to-go matrix of never switching (always-human or always-autonomous):
    M_k = G_k + Cl_k' M_{k+1} Cl_k, M_{L+1} = G_{L+1}. Returns M_1."""
    M = model.G_H_terminal if human else model.G_A_terminal
    for i in range(model.L - 1, -1, -1):
        Cl, G = (model.Bt[i], model.G_H[i]) if human else (model.Ct[i], model.G_A[i])
        M = G + Cl.T @ M @ Cl
    return M
