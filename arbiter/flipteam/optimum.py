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
from typing import Callable

import numpy as np

from .model import ModelError, TeamModel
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


def _pairs(iX: np.ndarray, iY: np.ndarray, nY: int) -> np.ndarray:
    """The distinct columns of ``[iX; iY]`` in lexicographic order, as ``np.unique(axis=1)`` gives
    them: (i, j) is coded i * nY + j, whose order is the lexicographic one."""
    code = np.flatnonzero(np.bincount(iX * nY + iY))
    return np.stack([code // nY, code % nY])


def _kept(blocks: list[tuple[int, np.ndarray, Callable[[np.ndarray], np.ndarray]]]) -> np.ndarray:
    """The pruning: the indices, sorted, of the candidates that are the (first) minimum at some
    direction, ``np.unique(np.argmin(vals, axis=0))`` of the candidates' values ``vals`` stacked
    block after block, without computing every block at every direction.

    A block is ``(size, minimum, first)``: its minimum at each direction, and ``first(cols)``, the
    index of its first minimum at the directions ``cols``. At a direction, the first minimum of
    the stack is in the first block whose minimum is the stack's minimum (ties go to the lower
    index, as in ``np.argmin``), so each block's ``first`` is called only where it holds it."""
    least = np.minimum.reduce([minimum for _, minimum, _ in blocks])
    open_ = np.ones(least.shape, dtype=bool)  # directions whose first minimum is not found yet
    found, offset = [], 0
    for size, minimum, first in blocks:
        cols = np.flatnonzero(open_ & (minimum == least))
        if cols.size:
            found.append(offset + first(cols))
            open_[cols] = False
        offset += size
    return np.flatnonzero(np.bincount(np.concatenate(found), minlength=offset))


@dataclass(frozen=True, eq=False)
class Optimum:
    """The (pruned) exact value functions of ``model``: ``V_H[k-1]``, ``V_A[k-1]`` for k = 1..L+1."""

    V_H: tuple[MinQuadratic, ...]
    V_A: tuple[MinQuadratic, ...]
    directions: np.ndarray
    model: TeamModel

    def piece_counts(self) -> list[tuple[int, int]]:
        return [(len(h), len(a)) for h, a in zip(self.V_H, self.V_A)]

    def value(self, k: int, X: np.ndarray, authority: str) -> np.ndarray:
        """V^alpha_k at the rows of X."""
        return (self.V_H if authority == "H" else self.V_A)[k - 1](np.atleast_2d(X))


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    """The same array, bit for bit (-0.0 is not 0.0: a recomputation from it could differ)."""
    return a is b or (a.shape == b.shape and a.tobytes() == b.tobytes())


#: The data of step k that stage k of the recursion reads (besides V_{k+1}).
_STAGE = ("p", "Bt", "Ct", "H", "A", "G_H", "G_A")


def _shared_from(model: TeamModel, previous: Optimum | None, D: np.ndarray) -> int:
    """The first index i at which ``previous.V_H[i:]``, ``previous.V_A[i:]`` are ``model``'s own
    values (L + 1 if none is): V_k depends only on the terminal costs and on steps k..L."""
    L = model.L
    if previous is None or previous.model.L != L or not _same(previous.directions, D):
        return L + 1
    old = previous.model
    if not (_same(old.G_H_terminal, model.G_H_terminal) and _same(old.G_A_terminal, model.G_A_terminal)):
        return L + 1
    i = L
    while i > 0 and all(_same(getattr(old, name)[i - 1], getattr(model, name)[i - 1]) for name in _STAGE):
        i -= 1
    return i


def solve_optimum(model: TeamModel, *, n_directions: int | None = None, previous: Optimum | None = None) -> Optimum:
    """Backward recursion of the exact team optimum (eqs. 11-14 with the true minimum).

    ``previous``: an optimum already solved for a model that may share its last steps with this
    one (the adaptive strategy re-solves on a new p_hat, which moves p_k only at the steps where
    overrides were seen): the stages from the last step that differs on are taken from it, the
    same arrays a recomputation would give; ``previous`` itself if no step differs.

    Each stage prunes (:func:`_kept`) from each block's minimum at each direction, which is that
    of its own pieces: a rounded sum, or product with a positive factor, is non-decreasing in each
    operand, so the least ``vY_j + vHA`` is ``min_j vY_j + vHA``, and the least override pair is
    the pair of the least ``vX_i`` and the least ``vY_j``, which is a pair of the set by its
    definition. Only where a block holds the stack's first minimum are its values computed, to
    find which of its candidates it is."""
    L, n = model.L, model.n
    D = directions(n, n_directions)
    shared = _shared_from(model, previous, D)
    if shared == 0:
        return previous  # type: ignore[return-value]
    DD = outer_flat(D).T  # (n*n, s): x'Px at the directions = vec(P) @ DD
    at = np.arange(len(D))
    V_H: list[MinQuadratic | None] = [None] * (L + 1)
    V_A: list[MinQuadratic | None] = [None] * (L + 1)
    if shared <= L:
        V_H[shared:], V_A[shared:] = previous.V_H[shared:], previous.V_A[shared:]  # type: ignore[union-attr]
    else:
        V_H[L] = MinQuadratic(model.G_H_terminal)
        V_A[L] = MinQuadratic(model.G_A_terminal)
    # An overflow is reported below as one ModelError, not as numpy's warnings on the way to it.
    with np.errstate(over="ignore", invalid="ignore"):
        for i in range(min(shared, L) - 1, -1, -1):
            Bt, Ct, p = model.Bt[i], model.Ct[i], model.p[i]
            X = Bt.T @ V_H[i + 1].pieces @ Bt  # pieces of V^H_{k+1}(Bt x)
            Y = Ct.T @ V_A[i + 1].pieces @ Ct  # pieces of V^A_{k+1}(Ct x)
            vX, vY = X.reshape(len(X), -1) @ DD, Y.reshape(len(Y), -1) @ DD
            HA = model.H[i] + model.A[i]
            vHA, vH = HA.reshape(-1) @ DD, model.H[i].reshape(-1) @ DD
            iX, iY = np.argmin(vX, axis=0), np.argmin(vY, axis=0)
            mX, mY = vX[iX, at], vY[iY, at]
            if not all(np.isfinite(v).all() for v in (mX, mY, vH, vHA)):
                raise ModelError(f"exact optimum: the value overflows at k = {i + 1} (an unstable closed loop over L = {L} steps?)")

            # alpha = H: retain (X_i) or hand off (Y_j + H + A).
            cand_H = np.concatenate([X, Y + HA])
            kept_H = _kept([(len(X), mX, iX.__getitem__),
                            (len(Y), mY + vHA, lambda c: np.argmin(vY[:, c] + vHA[c], axis=0))])
            V_H[i] = MinQuadratic(model.G_H[i] + cand_H[kept_H])

            # alpha = A: retain (Y_j), override (pairs jointly minimal at some direction), handoff.
            pairs = _pairs(iX, iY, len(Y))
            over = p * X[pairs[0]] + (1 - p) * Y[pairs[1]] + model.H[i]
            cand_A = np.concatenate([Y, over, X + HA])
            kept_A = _kept([
                (len(Y), mY, iY.__getitem__),
                (len(over), p * mX + (1 - p) * mY + vH,
                 lambda c: np.argmin(p * vX[pairs[0][:, None], c] + (1 - p) * vY[pairs[1][:, None], c] + vH[c], axis=0)),
                (len(X), mX + vHA, lambda c: np.argmin(vX[:, c] + vHA[c], axis=0))])
            V_A[i] = MinQuadratic(model.G_A[i] + cand_A[kept_A])
    return Optimum(tuple(V_H), tuple(V_A), D, model)  # type: ignore[arg-type]
