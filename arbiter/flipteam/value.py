"""Value functions that are minima of quadratic forms, ``V(x) = min_i x' P_i x``.

Theorem 1's value is one quadratic per (k, alpha) (eq. 10); the exact team optimum is a minimum
of several (:mod:`.optimum`). Both are :class:`MinQuadratic`, so every policy evaluates its 2x2
tables the same way, for one state or a batch.
"""

from __future__ import annotations

import numpy as np


def outer_flat(X: np.ndarray) -> np.ndarray:
    """Rows ``vec(x x')`` of a batch ``X (N, n)``, so that ``x'Px = vec(x x') . vec(P)``."""
    N, n = X.shape
    return (X[:, :, None] * X[:, None, :]).reshape(N, n * n)


def quad(M: np.ndarray, XX: np.ndarray) -> np.ndarray:
    """``x'Mx`` for each row of ``XX = outer_flat(X)`` (compute XX once, reuse it for every M)."""
    return XX @ M.reshape(-1)


class MinQuadratic:
    """``V(x) = min_i x' P_i x`` over a stack of symmetric pieces ``P (m, n, n)``."""

    __slots__ = ("pieces", "_flat")

    def __init__(self, pieces: np.ndarray):
        pieces = np.asarray(pieces, dtype=float)
        if pieces.ndim == 2:
            pieces = pieces[None]
        self.pieces = (pieces + pieces.transpose(0, 2, 1)) / 2
        self.pieces.setflags(write=False)
        m, n, _ = self.pieces.shape
        self._flat = np.ascontiguousarray(self.pieces.reshape(m, n * n).T)  # (n*n, m)

    def __len__(self) -> int:
        return self.pieces.shape[0]

    def piece_values(self, X: np.ndarray) -> np.ndarray:
        """``x_j' P_i x_j`` for every state (rows) and piece (columns): shape (N, m)."""
        return outer_flat(np.atleast_2d(X)) @ self._flat

    def __call__(self, X: np.ndarray) -> np.ndarray:
        """V at each row of ``X (N, n)``; shape (N,)."""
        return self.piece_values(X).min(axis=1)

    @property
    def flat(self) -> np.ndarray:
        """The pieces as columns ``vec(P_i)``, shape (n*n, m): ``outer_flat(X) @ flat`` are the values."""
        return self._flat

    def compose(self, M: np.ndarray) -> "MinQuadratic":
        """``x -> V(M x)``: pieces ``M' P_i M``."""
        return MinQuadratic(M.T @ self.pieces @ M)
