"""Theorem 2: the critical override threshold p*_k(x) and its state-independent bounds.

    p*_k(x) = x'H_k x / x'(H_k + A_k) x                         (eq. 20)
    p_lower_k <= p*_k(x) <= p_upper_k,  the extreme generalised eigenvalues of (H_k, H_k + A_k)
                                                                (eq. 21)
Isotropic costs H = h I, A = a I give p_lower = p_upper = h / (h + a) (eq. 23).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from .model import ModelError, TeamModel


def p_star(H: np.ndarray, A: np.ndarray, x) -> float:
    """State-dependent threshold p*(x), eq. 20."""
    x = np.asarray(x, dtype=float)
    den = float(x @ (H + A) @ x)
    if den <= 0:
        raise ModelError("p*(x): x'(H + A)x = 0, the threshold is undefined at this x")
    return float(x @ H @ x) / den


def p_bounds(H: np.ndarray, A: np.ndarray) -> tuple[float, float]:
    """(p_lower, p_upper) of eq. 21: generalised eigenvalues of H v = lambda (H + A) v."""
    try:
        lam = scipy.linalg.eigh(H, H + A, eigvals_only=True)
    except np.linalg.LinAlgError:
        raise ModelError("threshold: H + A is singular, p*(x) is undefined on its null space") from None
    return float(lam[0]), float(lam[-1])


def thresholds(model: TeamModel) -> tuple[np.ndarray, np.ndarray]:
    """p_lower_k and p_upper_k for k = 1..L."""
    bounds = np.array([p_bounds(model.H[i], model.A[i]) for i in range(model.L)])
    return bounds[:, 0], bounds[:, 1]


def p_star_profile(model: TeamModel, x) -> np.ndarray:
    """p*_k(x) for k = 1..L."""
    return np.array([p_star(model.H[i], model.A[i], x) for i in range(model.L)])
