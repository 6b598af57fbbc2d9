"""A lower bound of the one-person fleet optimum tighter than ``ideal`` (issue 26): the Lagrangian
relaxation of the person's constraint.

The person's constraint is ``sum_j 1[alpha^j_k = H] <= 1`` at every step k = 1..L+1. Price it:
for any prices lambda_k >= 0 and any one-person policy, pointwise
``sum_j J_j >= sum_j (J_j + sum_k lambda_k 1[alpha^j_k = H]) - sum_k lambda_k``; and, as in the
proof that ``ideal`` is a bound (docs/mathematics.md, "One person, many vehicles", 1.), each
vehicle's trajectory is that of a policy of its own single-vehicle problem, so taking
expectations given the x_1's of an episode,

    E[sum_j J_j | x_1^1..x_1^N] >= sum_j f_lambda(x_1^j) - sum_k lambda_k,
    f_lambda(x) = min_pi E[J + sum_k lambda_k 1[alpha_k = H]]  (one vehicle, a person of its own),

for every lambda >= 0 (lambda = 0 is ``ideal``). It ignores the switch time S (a relaxation of
it too), so one bound serves every S.

f_lambda is eqs. 11-14's dynamic programming with lambda_k added to the stage cost under H: a
minimum of "pieces" ``x'P x + lambda . n``, where n is the piece's expected occupancy of H per
step (so ``c = lambda . n`` is its constant, and n, by Danskin's theorem, a supergradient of
f_lambda in lambda). The constants break the homogeneity that lets :mod:`..flipteam.optimum` prune
on directions, so a stage keeps the candidates that are the minimum at some point of a polar grid
(directions times radii, :func:`grid`): at those points the stage update is exact; elsewhere the
computed f_lambda can only be above the true one (every piece is a real policy's cost), by at most
what a piece minimal only between grid points would have saved. That pruning error is what the
bound is "up to"; tests/unit/test_fleet_bound.py holds f_lambda to a recursion over every
authority sequence and override outcome (no pruning) and the bound below the exact N = 2 fleet optimum.

Any lambda gives a valid bound of each episode, so each episode takes the best of the prices
tried (:func:`lagrangian_bound`): the choice only affects how tight the bound is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..flipteam.model import TeamModel
from ..flipteam.value import outer_flat


def grid(directions: int = 128, radii: int = 24, r_min: float = 0.01, r_max: float = 20.0) -> np.ndarray:
    """The pruning grid: ``directions`` angles on the half circle (x'Px is even in x) times
    ``radii`` radii log-spaced in [r_min, r_max] (the constants make the scale matter)."""
    theta = np.pi * np.arange(directions) / directions
    r = np.geomspace(r_min, r_max, radii)
    U = np.column_stack([np.cos(theta), np.sin(theta)])
    return (r[:, None, None] * U[None]).reshape(-1, 2)


@dataclass(frozen=True, eq=False)
class Pieces:
    """``f(x) = min_i x'P_i x + lam . n_i``: P (m, n*n) flattened, n (m, L+1) the occupancy of H per step."""

    P: np.ndarray
    n: np.ndarray

    def values(self, X: np.ndarray, lam: np.ndarray) -> np.ndarray:
        return outer_flat(np.atleast_2d(X)) @ self.P.T + self.n @ lam

    def composed(self, M: np.ndarray) -> np.ndarray:
        d = M.shape[0]
        return np.einsum("ab,mac,cd->mbd", M, self.P.reshape(-1, d, d), M).reshape(len(self.P), -1)


def _kept(values: np.ndarray) -> np.ndarray:
    return np.unique(values.argmin(axis=1))


def penalised_value(model: TeamModel, lam, points: np.ndarray | None = None) -> Pieces:
    """f_lambda's pieces under A at step 1 (module docstring): ``lam[k-1]`` the price of H at step
    k = 1..L+1."""
    lam = np.asarray(lam, dtype=float)
    L, d = model.L, model.n
    if lam.shape != (L + 1,) or (lam < 0).any():
        raise ValueError(f"prices: need {L + 1} values >= 0, got shape {lam.shape}")
    pts = grid() if points is None else points
    XX = outer_flat(pts)
    e = np.eye(L + 1)
    VH = Pieces(model.G_H_terminal.reshape(1, -1), e[L][None])
    VA = Pieces(model.G_A_terminal.reshape(1, -1), np.zeros((1, L + 1)))
    for i in range(L - 1, -1, -1):
        Bt, Ct, p = model.Bt[i], model.Ct[i], float(model.p[i])
        XB, YC = VH.composed(Bt), VA.composed(Ct)  # x -> V^H_{k+1}(Bt x), V^A_{k+1}(Ct x)
        vX, vY = XX @ XB.T + VH.n @ lam, XX @ YC.T + VA.n @ lam
        HA, Hm = (model.H[i] + model.A[i]).reshape(-1), model.H[i].reshape(-1)
        # under H at step k: keep (V^H) or hand back (V^A + h + a); both pay G^H_k and lambda_k
        vals = np.hstack([vX, vY + (XX @ HA)[:, None]])
        keep = _kept(vals)
        cand_P = np.vstack([XB, YC + HA])
        cand_n = np.vstack([VH.n, VA.n]) + e[i]
        newH = Pieces(cand_P[keep] + model.G_H[i].reshape(-1), cand_n[keep])
        # under A: retain, override pairs (the jointly minimal ones), handoff
        pairs = np.unique(np.stack([vX.argmin(axis=1), vY.argmin(axis=1)], axis=1), axis=0)
        vO = p * vX[:, pairs[:, 0]] + (1 - p) * vY[:, pairs[:, 1]] + (XX @ Hm)[:, None]
        vals = np.hstack([vY, vO, vX + (XX @ HA)[:, None]])
        keep = _kept(vals)
        cand_P = np.vstack([YC, p * XB[pairs[:, 0]] + (1 - p) * YC[pairs[:, 1]] + Hm, XB + HA])
        cand_n = np.vstack([VA.n, p * VH.n[pairs[:, 0]] + (1 - p) * VA.n[pairs[:, 1]], VH.n])
        newA = Pieces(cand_P[keep] + model.G_A[i].reshape(-1), cand_n[keep])
        VH, VA = newH, newA
    return VA


@dataclass(frozen=True)
class Bound:
    """The bound per vehicle-episode (the mean over the episodes of ``per_episode``, each episode's
    best over the prices tried), the prices tried, and the bound at lambda = 0 (``ideal``'s exact
    value, for comparison)."""

    value: float
    per_episode: np.ndarray
    prices: list
    at_zero: float


def episode_bounds(model: TeamModel, X1: np.ndarray, lam, points=None) -> tuple[np.ndarray, np.ndarray]:
    """Per episode (X1 (T, N, n)): ``(sum_j f_lambda(x_1^j) - sum_k lambda_k) / N``, and the mean
    occupancy supergradient (L+1,) of the mean of those over the episodes."""
    lam = np.asarray(lam, dtype=float)
    T, N, d = X1.shape
    pieces = penalised_value(model, lam, points)
    vals = pieces.values(X1.reshape(-1, d), lam)
    best = vals.argmin(axis=1)
    f = vals[np.arange(len(best)), best].reshape(T, N)
    occupancy = pieces.n[best].mean(axis=0)
    return f.mean(axis=1) - lam.sum() / N, occupancy - 1.0 / N


def price_profiles(L: int, ends=(3, 5, 7, 9, 12, 16, 21, 31), levels=(0.05, 0.1, 0.2, 0.4, 0.8, 1.6, 3.2)) -> list:
    """Prices mu on steps 2..K (the person is scarce early, when every vehicle wants the person):
    each episode takes the best of them (its own lambda: the bound holds per episode)."""
    out = []
    for K in sorted({min(K, L + 1) for K in ends}):
        for mu in levels:
            lam = np.zeros(L + 1)
            lam[1:K] = mu
            out.append(lam)
    return out


def lagrangian_bound(model: TeamModel, X1: np.ndarray, target: float, iterations: int = 30, profiles=None,
                     points=None) -> Bound:
    """Each episode's best bound over the prices tried: the iterates of a projected supergradient
    ascent of the mean bound (Polyak's step ``(target - bound) / |g|^2``, ``target`` the mean J of
    a feasible policy on these episodes, above the dual) and :func:`price_profiles`. Every price
    vector gives a valid bound of every episode, so the choice only affects how tight it is."""
    lam = np.zeros(model.L + 1)
    best, zero, tried = None, None, []
    candidates = list(profiles if profiles is not None else price_profiles(model.L))
    for t in range(iterations + len(candidates)):
        per, g = episode_bounds(model, X1, lam, points)
        tried.append(lam)
        zero = float(per.mean()) if zero is None else zero
        best = per if best is None else np.maximum(best, per)
        if t < iterations - 1:
            norm = float(g @ g)
            step = max(target - float(per.mean()), 0.0) / norm if norm else 0.0
            lam = np.maximum(0.0, lam + step * g)
        else:
            if not candidates:
                break
            lam = candidates.pop(0)
    return Bound(float(best.mean()), best, tried, zero)
