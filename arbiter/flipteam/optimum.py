"""The exact team optimum of the LQ Flip-Team problem, which Theorem 1 does not always give.

Dynamic programming over eqs. 11-14 with the true ``min`` (not a definiteness test) gives, for
each (k, alpha), a value that is a minimum of quadratics (docs/mathematics.md, "The exact optimum"):

    V^H_k(x) = x'G^H_k x + min( V^H_{k+1}(Bt x),  V^A_{k+1}(Ct x) + x'(H+A)x )
    V^A_k(x) = x'G^A_k x + min( V^A_{k+1}(Ct x),
                                p V^H_{k+1}(Bt x) + (1-p) V^A_{k+1}(Ct x) + x'H x,
                                V^H_{k+1}(Bt x) + x'(H+A)x )

(the (0,1) entries and, under H, (1,0) are dominated: they add a cost and change nothing). With
``V^H_{k+1} = min_i x'X_i x`` and ``V^A_{k+1} = min_j x'Y_j x`` every entry is again a minimum of
quadratics; the override entry is a minimum over *pairs* (i, j), ``p X_i + (1-p) Y_j``.

Pruning. The number of pieces would grow geometrically, so each stage keeps only pieces that are
the minimum at some direction of a fixed set D of unit vectors (quadratic forms are homogeneous:
direction is all that matters), and only pairs (i, j) that are jointly the minimisers at some
direction. Guarantees (docs/mathematics.md):

* every kept piece is the exact expected cost of an actual policy, so the computed value is an
  upper bound of the true optimum everywhere, and acting greedily on it (``policy.OptimalPolicy``)
  costs no more than that bound;
* at every direction of D the stage update is exact (equal to the un-pruned Bellman update of the
  previous stage's value);
* n = 1 is exact (one direction is all); for n = 2, D is an even grid of the half circle, so a
  dropped piece can only be the minimum on an arc narrower than the grid step.

Measured on the paper scenario (bench/solve.py): with the default 2048 directions the value is
within 5e-6 (relative) of the exhaustive optimum. The tests hold it to 1e-5 of the exhaustive
oracle: tests/unit/test_flipteam_core.py (``test_optimal_equals_the_oracle_and_beats_every_strategy``,
random small models) and tests/system/test_evaluation.py (``test_cli_exact``, the paper scenario
cut to L = 12).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .model import TeamModel
from .value import MinQuadratic, outer_flat

#: Default number of directions: half-circle grid for n = 2, quasi-random for n >= 3.
DEFAULT_DIRECTIONS_2D = 2048
DEFAULT_DIRECTIONS_PER_DIM = 256


def directions(n: int, count: int | None = None, seed: int = 0) -> np.ndarray:
    """The deterministic direction set D (rows are unit vectors in R^n)."""
    if n == 1:
        return np.ones((1, 1))
    if n == 2:
        count = count or DEFAULT_DIRECTIONS_2D
        theta = np.pi * np.arange(count) / count  # x and -x give the same quadratic form
        return np.column_stack([np.cos(theta), np.sin(theta)])
    # Imported here, not at the top: scipy.stats costs ~0.5 s of start-up and only n >= 3 needs it
    # (the paper scenario is n = 2; bench/startup.py).
    from scipy.stats import norm, qmc

    count = count or DEFAULT_DIRECTIONS_PER_DIM * n
    m = int(np.ceil(np.log2(max(count, 2))))
    u = qmc.Sobol(d=n, scramble=True, seed=seed).random_base2(m)[:count]
    Z = norm.ppf(np.clip(u, 1e-12, 1 - 1e-12))
    Z = np.vstack([np.eye(n), Z])  # the axes, so that diagonal structure is always seen
    return Z / np.linalg.norm(Z, axis=1, keepdims=True)


def _prune(vals: np.ndarray) -> np.ndarray:
    """Indices of the candidate pieces that are the minimum at some direction (``vals (c, s)``:
    candidate values at the s directions; ties go to the lower index, so duplicates drop out).
    ``np.unique`` of the argmins, by counting rather than sorting (the same sorted indices)."""
    return np.flatnonzero(np.bincount(np.argmin(vals, axis=0), minlength=len(vals)))


def _pairs(iX: np.ndarray, iY: np.ndarray, nY: int) -> np.ndarray:
    """The distinct columns of ``[iX; iY]`` in lexicographic order, as ``np.unique(axis=1)`` gives
    them: (i, j) is coded i * nY + j, whose order is the lexicographic one."""
    code = np.flatnonzero(np.bincount(iX * nY + iY))
    return np.stack([code // nY, code % nY])


@dataclass(frozen=True, eq=False)
class Optimum:
    """The (pruned) exact value functions: ``V_H[k-1]``, ``V_A[k-1]`` for k = 1..L+1."""

    V_H: tuple[MinQuadratic, ...]
    V_A: tuple[MinQuadratic, ...]
    directions: np.ndarray

    def piece_counts(self) -> list[tuple[int, int]]:
        return [(len(h), len(a)) for h, a in zip(self.V_H, self.V_A)]

    def value(self, k: int, X: np.ndarray, authority: str) -> np.ndarray:
        """V^alpha_k at the rows of X."""
        return (self.V_H if authority == "H" else self.V_A)[k - 1](np.atleast_2d(X))


def solve_optimum(model: TeamModel, *, n_directions: int | None = None) -> Optimum:
    """Backward recursion of the exact team optimum (eqs. 11-14 with the true minimum)."""
    L, n = model.L, model.n
    D = directions(n, n_directions)
    DD = outer_flat(D).T  # (n*n, s): x'Px at the directions = vec(P) @ DD
    V_H: list[MinQuadratic | None] = [None] * (L + 1)
    V_A: list[MinQuadratic | None] = [None] * (L + 1)
    V_H[L] = MinQuadratic(model.G_H_terminal)
    V_A[L] = MinQuadratic(model.G_A_terminal)
    for i in range(L - 1, -1, -1):
        Bt, Ct, p = model.Bt[i], model.Ct[i], model.p[i]
        X = Bt.T @ V_H[i + 1].pieces @ Bt  # pieces of V^H_{k+1}(Bt x)
        Y = Ct.T @ V_A[i + 1].pieces @ Ct  # pieces of V^A_{k+1}(Ct x)
        vX, vY = X.reshape(len(X), -1) @ DD, Y.reshape(len(Y), -1) @ DD
        HA = model.H[i] + model.A[i]
        vHA, vH = HA.reshape(-1) @ DD, model.H[i].reshape(-1) @ DD

        # alpha = H: retain (X_i) or hand off (Y_j + H + A).
        cand_H = np.concatenate([X, Y + HA])
        vals_H = np.concatenate([vX, vY + vHA])
        V_H[i] = MinQuadratic(model.G_H[i] + cand_H[_prune(vals_H)])

        # alpha = A: retain (Y_j), override (pairs jointly minimal at some direction), handoff.
        pairs = _pairs(np.argmin(vX, axis=0), np.argmin(vY, axis=0), len(Y))
        over = p * X[pairs[0]] + (1 - p) * Y[pairs[1]] + model.H[i]
        v_over = p * vX[pairs[0]] + (1 - p) * vY[pairs[1]] + vH
        cand_A = np.concatenate([Y, over, X + HA])
        vals_A = np.concatenate([vY, v_over, vX + vHA])
        V_A[i] = MinQuadratic(model.G_A[i] + cand_A[_prune(vals_A)])
    return Optimum(tuple(V_H), tuple(V_A), D)  # type: ignore[arg-type]
