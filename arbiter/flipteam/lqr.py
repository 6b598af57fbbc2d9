"""LQR gains for the two agents' controllers (Assumption 1, eq. 9).

Sign convention of this package: ``u = K x`` (the gain includes the minus sign), so the closed
loop is ``E + B K``. python-control's ``dlqr`` returns the gain of ``u = -K x``.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from .model import ModelError


def dlqr(E: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Infinite-horizon discrete LQR: returns ``(K, P)`` with ``u = K x`` and P the stabilising
    solution of the discrete algebraic Riccati equation ``P = E'PE - E'PB (R + B'PB)^-1 B'PE + Q``."""
    try:
        P = scipy.linalg.solve_discrete_are(E, B, Q, R)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise ModelError(f"LQR: no stabilising Riccati solution for these (E, B, Q, R): {exc}") from None
    K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ E)
    return K, P


def finite_horizon_lqr(E: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Time-varying LQR over per-step stacks ``E (L, n, n)``, ``B (L, n, m)``, ``Q (L, n, n)``,
    ``R (L, m, m)``, terminal cost ``Q_L``: backward Riccati recursion, gains ``K (L, m, n)``."""
    L = E.shape[0]
    P = Q[-1]
    K = np.empty((L, B.shape[-1], E.shape[-1]))
    for k in range(L - 1, -1, -1):
        K[k] = -np.linalg.solve(R[k] + B[k].T @ P @ B[k], B[k].T @ P @ E[k])
        Acl = E[k] + B[k] @ K[k]
        P = Q[k] + K[k].T @ R[k] @ K[k] + Acl.T @ P @ Acl
    return K


def gains(E: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, name: str) -> np.ndarray:
    """Per-step gain stack: the steady-state ``dlqr`` gain when (E, B, Q, R) are constant over the
    horizon, the finite-horizon gains otherwise. ``name`` labels errors ("Q_H/R_H", ...)."""
    n, m = E.shape[-1], B.shape[-1]
    if Q.shape[1:] != (n, n):
        raise ModelError(f"{name}: Q must be {n}x{n}, got {Q.shape[1:]}")
    if R.shape[1:] != (m, m):
        raise ModelError(f"{name}: R must be {m}x{m}, got {R.shape[1:]}")
    if np.any(np.linalg.eigvalsh((R + R.transpose(0, 2, 1)) / 2) <= 0):
        raise ModelError(f"{name}: R must be positive definite")
    constant = all(np.allclose(X, X[0]) for X in (E, B, Q, R))
    if constant:
        K, _ = dlqr(E[0], B[0], Q[0], R[0])
        return np.broadcast_to(K, (E.shape[0],) + K.shape).copy()
    return finite_horizon_lqr(E, B, Q, R)
