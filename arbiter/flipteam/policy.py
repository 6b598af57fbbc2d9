"""Switching policies: ``decide(k, x, alpha) -> (pi_H, pi_A)``, for one state or a batch.

One decision path: the offline Monte Carlo, the exhaustive evaluator, the live arbiter and replay
all call :meth:`Policy.decide_batch` (``decide`` is the one-state wrapper).

* :class:`TheoremPolicy`: Theorem 1's regimes (eqs. 15, 17), state-independent.
* :class:`StatePolicy`: the 2x2 tables Xi^H, Xi^A (eqs. 11, 13) evaluated at the current x with
  Theorem 1's P matrices, true minimum over the action pairs.
* :class:`OptimalPolicy`: the same tables with the exact value functions of :mod:`.optimum`.
* :class:`AlwaysPolicy`, :class:`PerformanceThresholdPolicy`: the paper's baselines (Sec. V).

Regimes are coded RETAIN = 0, OVERRIDE = 1, HANDOFF = 2; :data:`PI_H`, :data:`PI_A` map a code to
the action pair. Ties go to the lower code: no switch when nothing is gained.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .model import TeamModel
from .optimum import Optimum
from .recursion import Schedule
from .value import MinQuadratic, outer_flat, quad

RETAIN, OVERRIDE, HANDOFF = 0, 1, 2
REGIME_NAMES = ("retain", "override", "handoff")
PI_H = np.array([0, 1, 1], dtype=np.int8)
PI_A = np.array([0, 0, 1], dtype=np.int8)


@dataclass(frozen=True)
class Decision:
    """One decision: the regime and its action pair (pi_H, pi_A)."""

    regime: str
    pi_H: int
    pi_A: int


class Policy:
    """Base class: subclasses implement ``decide_batch``."""

    name = "policy"

    def decide_batch(self, k: int, X: np.ndarray, is_H: np.ndarray) -> np.ndarray:
        """Regime codes (N,) at step k (1-based) for states ``X (N, n)`` under authority ``is_H``."""
        raise NotImplementedError

    def decide(self, k: int, x, authority: str) -> Decision:
        """The decision for one state; ``authority`` is "H" or "A"."""
        code = int(self.decide_batch(k, np.atleast_2d(np.asarray(x, dtype=float)),
                                     np.array([authority == "H"]))[0])
        return Decision(REGIME_NAMES[code], int(PI_H[code]), int(PI_A[code]))


class TheoremPolicy(Policy):
    """Theorem 1's regimes, eqs. 15 and 17: a regime per (k, alpha), whatever the state."""

    name = "flipteam-theorem"

    def __init__(self, schedule: Schedule):
        code = {name: i for i, name in enumerate(REGIME_NAMES)}
        self.schedule = schedule
        self._H = np.array([code[r] for r in schedule.regime_H], dtype=np.int8)
        self._A = np.array([code[r] for r in schedule.regime_A], dtype=np.int8)

    def decide_batch(self, k, X, is_H):
        return np.where(is_H, self._H[k - 1], self._A[k - 1]).astype(np.int8)


class TablePolicy(Policy):
    """Minimise the 2x2 cost-to-go tables Xi^H_{k+1}, Xi^A_{k+1} (eqs. 11-14) at the current x,
    for given continuation values V^H_{k+1}, V^A_{k+1} (each a :class:`MinQuadratic`)."""

    def __init__(self, model: TeamModel, V_H: tuple[MinQuadratic, ...], V_A: tuple[MinQuadratic, ...]):
        self.model = model
        # V^H_{k+1}(Bt_k x) and V^A_{k+1}(Ct_k x) as functions of x_k, composed once.
        self._via_H = [V_H[i + 1].compose(model.Bt[i]) for i in range(model.L)]
        self._via_A = [V_A[i + 1].compose(model.Ct[i]) for i in range(model.L)]

    def tables(self, k: int, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Relevant entries of Xi^H (N, 2: retain, handoff) and Xi^A (N, 3: retain, override,
        handoff) at the rows of X; the stage cost, common to all entries, is left out."""
        i = k - 1
        vH, vA = self._via_H[i](X), self._via_A[i](X)
        XX = outer_flat(X)
        h, a, p = quad(self.model.H[i], XX), quad(self.model.A[i], XX), self.model.p[i]
        table_H = np.column_stack([vH, vA + h + a])
        table_A = np.column_stack([vA, p * vH + (1 - p) * vA + h, vH + h + a])
        return table_H, table_A

    def decide_batch(self, k, X, is_H):
        table_H, table_A = self.tables(k, X)
        code_H = np.where(np.argmin(table_H, axis=1) == 0, RETAIN, HANDOFF)
        return np.where(is_H, code_H, np.argmin(table_A, axis=1)).astype(np.int8)


class StatePolicy(TablePolicy):
    """Tables with Theorem 1's quadratic values ``x'P_k x``: the true minimum at the current x."""

    name = "flipteam-state"

    def __init__(self, model: TeamModel, schedule: Schedule):
        super().__init__(model, tuple(MinQuadratic(P) for P in schedule.P_H),
                         tuple(MinQuadratic(P) for P in schedule.P_A))


class OptimalPolicy(TablePolicy):
    """Tables with the exact team-optimal values: the exact optimum (up to pruning, see
    :mod:`.optimum`)."""

    name = "flipteam-optimal"

    def __init__(self, model: TeamModel, optimum: Optimum):
        super().__init__(model, optimum.V_H, optimum.V_A)
        self.optimum = optimum


class AlwaysPolicy(Policy):
    """Never switch: always-autonomous or always-human, depending on the start authority."""

    def __init__(self, name: str):
        self.name = name

    def decide_batch(self, k, X, is_H):
        return np.zeros(len(X), dtype=np.int8)


class PerformanceThresholdPolicy(Policy):
    """The paper's reactive baseline: under A, the human attempts an override while
    ||x_k|| > eps (succeeding with probability p_k); under H, both hand off once ||x_k|| < eps."""

    name = "performance-threshold"

    def __init__(self, eps: float = 1.0):
        self.eps = eps

    def decide_batch(self, k, X, is_H):
        norm = np.linalg.norm(X, axis=1)
        return np.where(is_H, np.where(norm < self.eps, HANDOFF, RETAIN),
                        np.where(norm > self.eps, OVERRIDE, RETAIN)).astype(np.int8)
