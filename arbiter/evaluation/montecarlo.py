"""Vectorised Monte Carlo of a switching policy over N trajectories (numpy, seeded).

All trajectories advance together: at each step the policy decides for the whole batch
(``Policy.decide_batch``), the authority transition (eqs. 3-4) applies the Bernoulli(p_k)
override draws, and the closed loop of the *new* authority maps x_k to x_{k+1}. Costs follow J
(eq. 5): stage ``x_k'G^{alpha_k}x_k``, switching ``pi_H h + pi_A a`` whenever an agent acts, and
the terminal ``x_{L+1}'G^{alpha_{L+1}}_{L+1}x_{L+1}``.

The random inputs (x_1 and the uniforms behind the override draws) are drawn once per seed
(:func:`draw`), so every strategy sees the same trajectories (common random numbers).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..flipteam.authority import next_authority
from ..flipteam.cost import stage_cost, terminal_cost
from ..flipteam.model import TeamModel
from ..flipteam.policy import Policy
from ..flipteam.regime import PI_A, PI_H, Regime
from ..flipteam.value import outer_flat, quad


@dataclass(frozen=True)
class Draws:
    """x_1 (N, n) and the override uniforms U (N, L): an override at step k is exercised iff
    U[:, k-1] < p_k."""

    x1: np.ndarray
    U: np.ndarray


def draw(N: int, L: int, mean: np.ndarray, cov: np.ndarray, seed: int) -> Draws:
    rng = np.random.default_rng(seed)
    x1 = rng.multivariate_normal(mean, cov, size=N, method="cholesky")
    return Draws(x1, rng.random((N, L)))


@dataclass(frozen=True, eq=False)
class Trajectories:
    """Per-trajectory results. ``stage[:, k-1]`` is the cost paid at step k (k = 1..L, stage plus
    switching), ``stage[:, L]`` the terminal cost; ``is_H[:, k-1]`` is alpha_k = H (k = 1..L+1)."""

    stage: np.ndarray  # (N, L+1)
    is_H: np.ndarray  # (N, L+1)
    codes: np.ndarray  # (N, L) regime codes
    opportunities: np.ndarray  # (N, L) override called for under A (see flipteam.estimators)
    exercised: np.ndarray  # (N, L) the override draw came through

    @property
    def cost(self) -> np.ndarray:
        return self.stage.sum(axis=1)

    @property
    def switches(self) -> np.ndarray:
        return (self.is_H[:, 1:] != self.is_H[:, :-1]).sum(axis=1)

    @property
    def human_fraction(self) -> np.ndarray:
        return self.is_H[:, :-1].mean(axis=1)

    def cost_to_go(self) -> np.ndarray:
        """Cost from step k to the end, (N, L+1)."""
        return np.cumsum(self.stage[:, ::-1], axis=1)[:, ::-1]

    def metrics(self) -> dict:
        c = self.cost
        return {"cost_mean": float(c.mean()), "cost_p25": float(np.percentile(c, 25)),
                "cost_p75": float(np.percentile(c, 75)), "switches_mean": float(self.switches.mean()),
                "human_fraction": float(self.human_fraction.mean())}

    @staticmethod
    def concatenate(parts: list["Trajectories"]) -> "Trajectories":
        return Trajectories(*(np.concatenate([getattr(t, f) for t in parts]) for f in
                              ("stage", "is_H", "codes", "opportunities", "exercised")))


def stage_costs(model: TeamModel, i: int, X: np.ndarray, is_H: np.ndarray, pi_H, pi_A) -> np.ndarray:
    """eq. 5's cost of step k = i + 1 for the rows of X: ``x'G^alpha x + pi_H x'Hx + pi_A x'Ax``."""
    XX = outer_flat(X)
    g = np.where(is_H, quad(model.G_H[i], XX), quad(model.G_A[i], XX))
    return g + pi_H * quad(model.H[i], XX) + pi_A * quad(model.A[i], XX)


def terminal_costs(model: TeamModel, X: np.ndarray, is_H: np.ndarray) -> np.ndarray:
    """eq. 5's terminal cost ``x'G^alpha_{L+1} x`` for the rows of X."""
    XX = outer_flat(X)
    return np.where(is_H, quad(model.G_H_terminal, XX), quad(model.G_A_terminal, XX))


def simulate(model: TeamModel, policy: Policy, draws: Draws, start_H: bool,
             p_true: np.ndarray | None = None, releases: np.ndarray | None = None) -> Trajectories:
    """Run ``policy`` on every trajectory of ``draws``; overrides succeed with ``p_true``
    (default: the model's own profile).

    ``releases`` (N, L) bool: the person lets go at step k (``releases[:, k-1]``), as the live
    core honours an Intent ``release``: where alpha_k = H, alpha_{k+1} = A whatever the policy
    decided, and the step is priced like a handoff (pi_H = pi_A = 1 in eq. 5); ignored under A.
    None (the paper's evaluation): no release, and the arithmetic is the same as without it."""
    p_true = model.p if p_true is None else np.asarray(p_true)
    N, L = draws.U.shape
    X = draws.x1.copy()
    is_H = np.full(N, start_H)
    stage = np.empty((N, L + 1))
    auth = np.empty((N, L + 1), dtype=bool)
    codes = np.empty((N, L), dtype=np.int8)
    exercised = draws.U < p_true[None, :L]
    for i in range(L):
        k = i + 1
        auth[:, i] = is_H
        code = policy.decide_batch(k, X, is_H)
        codes[:, i] = code
        pi_H, pi_A = PI_H[code], PI_A[code]
        released = None
        if releases is not None:
            # A release is a handoff the person makes: (1, 1) under H, which eq. 3 passes to A.
            released = is_H & releases[:, i]
            pi_H, pi_A = np.where(released, 1, pi_H), np.where(released, 1, pi_A)
        stage[:, i] = stage_costs(model, i, X, is_H, pi_H, pi_A)
        is_H = next_authority(is_H, pi_H, pi_A, exercised[:, i])
        X = np.where(is_H[:, None], X @ model.Bt[i].T, X @ model.Ct[i].T)
    auth[:, L] = is_H
    stage[:, L] = terminal_costs(model, X, is_H)
    opportunities = ~auth[:, :L] & (codes == Regime.OVERRIDE)
    return Trajectories(stage, auth, codes, opportunities, exercised & opportunities)


def simulate_loop(model: TeamModel, policy: Policy, draws: Draws, start_H: bool) -> np.ndarray:
    """The same Monte Carlo, one trajectory and one step at a time in plain Python: the
    reference for the vectorised version (tests) and its speed-up (bench). Returns the costs."""
    N, L = draws.U.shape
    costs = np.empty(N)
    for j in range(N):
        x = draws.x1[j].copy()
        authority = "H" if start_H else "A"
        J = 0.0
        for i in range(L):
            d = policy.decide(i + 1, x, authority)
            J += stage_cost(model, i + 1, x, authority == "H", d.pi_H, d.pi_A)
            nxt = next_authority(authority == "H", d.pi_H, d.pi_A, draws.U[j, i] < model.p[i])
            authority = "H" if nxt else "A"
            x = (model.Bt[i] if authority == "H" else model.Ct[i]) @ x
        costs[j] = J + terminal_cost(model, x, authority == "H")
    return costs
