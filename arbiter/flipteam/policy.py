"""Switching policies: ``decide(k, x, alpha) -> (pi_H, pi_A)``, for one state or a batch.

One decision path: the offline Monte Carlo, the exhaustive evaluator, the live arbiter and replay
all call :meth:`Policy.decide_batch` (``decide`` is the one-state wrapper).

* :class:`TheoremPolicy`: Theorem 1's regimes (eqs. 15, 17), state-independent.
* :class:`StatePolicy`: the 2x2 tables Xi^H, Xi^A (eqs. 11, 13) evaluated at the current x with
  Theorem 1's P matrices, true minimum over the action pairs.
* :class:`OptimalPolicy`: the same tables with the exact value functions of :mod:`.optimum`.
* :class:`AlwaysPolicy`, :class:`PerformanceThresholdPolicy`: the paper's baselines (Sec. V).

A decision is a :class:`Choice` (not the wire message :class:`arbiter.wire.protocol.Decision`):
a :class:`.regime.Regime` and its action pair. Regimes are coded RETAIN = 0, OVERRIDE = 1,
HANDOFF = 2; :data:`PI_H`, :data:`PI_A` map a code to the action pair. Ties go to the lower code:
no switch when nothing is gained.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .model import TeamModel
from .optimum import Optimum
from .recursion import Schedule
from .regime import PI_A, PI_H, Regime
from .value import MinQuadratic, outer_flat

RETAIN, OVERRIDE, HANDOFF = Regime.RETAIN, Regime.OVERRIDE, Regime.HANDOFF


@dataclass(frozen=True)
class Choice:
    """The policy's choice at one state: the regime and its action pair (pi_H, pi_A)."""

    regime: Regime
    pi_H: int
    pi_A: int

    @staticmethod
    def of(code: int) -> "Choice":
        return _CHOICES[code]


_CHOICES = tuple(Choice(r, int(PI_H[r]), int(PI_A[r])) for r in Regime)  # immutable: one of each


class Policy:
    """Base class: subclasses implement ``decide_batch``."""

    name = "policy"

    def decide_batch(self, k: int, X: np.ndarray, is_H: np.ndarray) -> np.ndarray:
        """Regime codes (N,) at step k (1-based) for states ``X (N, n)`` under authority ``is_H``."""
        raise NotImplementedError

    def decide(self, k: int, x, authority: str) -> Choice:
        """The choice for one state; ``authority`` is "H" or "A"."""
        code = int(self.decide_batch(k, np.atleast_2d(np.asarray(x, dtype=float)),
                                     np.array([authority == "H"]))[0])
        return Choice.of(code)


class TheoremPolicy(Policy):
    """Theorem 1's regimes, eqs. 15 and 17: a regime per (k, alpha), whatever the state."""

    name = "flipteam-theorem"

    def __init__(self, schedule: Schedule):
        self.schedule = schedule
        self._set(schedule.regime_H, schedule.regime_A)

    def _set(self, regime_H, regime_A) -> None:
        self._H = np.array(regime_H, dtype=np.int8)
        self._A = np.array(regime_A, dtype=np.int8)

    @classmethod
    def restored(cls, regime_H, regime_A) -> "TheoremPolicy":
        """The policy of recorded regimes (codes per k under H and under A), not re-solved."""
        policy = cls.__new__(cls)
        policy.schedule = None
        policy._set(regime_H, regime_A)
        return policy

    @property
    def regimes(self) -> tuple[list[int], list[int]]:
        """The regime codes per k under H and under A: all that the policy decides with."""
        return self._H.tolist(), self._A.tolist()

    def decide_batch(self, k, X, is_H):
        return np.where(is_H, self._H[k - 1], self._A[k - 1]).astype(np.int8)


#: At most this many forms in a step, :meth:`TablePolicy.decide` sums in Python floats.
_FEW_FORMS = 8


class TablePolicy(Policy):
    """Minimise the 2x2 cost-to-go tables Xi^H_{k+1}, Xi^A_{k+1} (eqs. 11-14) at the current x,
    for given continuation values V^H_{k+1}, V^A_{k+1} (each a :class:`MinQuadratic`).

    The policy is its ``forms``: for each step k, every quadratic form of the step side by side
    as columns vec(P) (the pieces of V^H_{k+1}(Bt x), those of V^A_{k+1}(Ct x), then H_k and A_k),
    with ``split[k-1]`` pieces of V^H. That is all a decision reads, so a recording carries it
    (:mod:`.tables`) and replay decides with the very numbers the service decided with."""

    def __init__(self, model: TeamModel, V_H: tuple[MinQuadratic, ...], V_A: tuple[MinQuadratic, ...]):
        # V^H_{k+1}(Bt_k x) and V^A_{k+1}(Ct_k x) as functions of x_k, composed once.
        via_H = [V_H[i + 1].compose(model.Bt[i]) for i in range(model.L)]
        via_A = [V_A[i + 1].compose(model.Ct[i]) for i in range(model.L)]
        forms = [np.hstack([via_H[i].flat, via_A[i].flat, model.H[i].reshape(-1, 1), model.A[i].reshape(-1, 1)])
                 for i in range(model.L)]
        self._set(model, forms, [len(v) for v in via_H])

    def _set(self, model: TeamModel, forms: list[np.ndarray], split: list[int]) -> None:
        self.model = model
        self._forms = [np.ascontiguousarray(f, dtype=float) for f in forms]
        self._split = [int(m) for m in split]
        # Where each group of columns starts (V^H pieces, V^A pieces, H_k, A_k): one
        # np.minimum.reduceat gives min V^H, min V^A, h and a of one state.
        self._groups = [np.array([0, m, f.shape[1] - 2, f.shape[1] - 1]) for m, f in zip(self._split, self._forms)]
        # Where a step has few forms (StatePolicy: 4), its columns as Python floats, whose
        # arithmetic there costs less than numpy's per-call overhead (the same operations in the
        # same order: the same bits).
        self._columns = [tuple(tuple(c) for c in f.T.tolist()) if f.shape[1] <= _FEW_FORMS else None
                         for f in self._forms]
        # Where a step has many forms (OptimalPolicy: up to ~170), :meth:`quantities` works in these
        # buffers: vec(x x') as a column, the products, their rows (views) and the sum; one product
        # ufunc for every row and no array allocated per call, for the same products and sums in
        # the same order as ``rows[0] * xx[0] + rows[1] * xx[1] + ...`` (the same bits).
        self._buffers = [None if c is not None else self._buffer(f) for c, f in zip(self._columns, self._forms)]
        self._p = self.model.p.tolist()

    @staticmethod
    def _buffer(form: np.ndarray) -> tuple:
        products = np.empty_like(form)
        return np.empty((form.shape[0], 1)), products, tuple(products), np.empty(form.shape[1])

    @classmethod
    def restored(cls, model: TeamModel, forms: list[np.ndarray], split: list[int]) -> "TablePolicy":
        """The policy of recorded ``forms`` and ``split`` (see the class docstring), not re-solved."""
        policy = cls.__new__(cls)
        policy._set(model, forms, split)
        return policy

    @property
    def forms(self) -> tuple[list[np.ndarray], list[int]]:
        """``(forms, split)``: what the policy decides with (see the class docstring)."""
        return self._forms, self._split

    @staticmethod
    def entries(vH, vA, h, a, p):
        """The entries of Xi^H (retain, handoff) and Xi^A (retain, override, handoff), eqs. 11-14,
        without the stage cost common to all; from V^H_{k+1}(Bt x), V^A_{k+1}(Ct x), h(x), a(x)
        and p_k. Arrays (a batch) or floats (one state) alike."""
        return (vH, vA + h + a), (vA, p * vH + (1 - p) * vA + h, vH + h + a)

    def tables(self, k: int, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Xi^H (N, 2) and Xi^A (N, 3) (see :meth:`entries`) at the rows of X."""
        i = k - 1
        q = outer_flat(X) @ self._forms[i]
        mH = self._split[i]
        table_H, table_A = self.entries(q[:, :mH].min(axis=1), q[:, mH:-2].min(axis=1), q[:, -2], q[:, -1],
                                        self.model.p[i])
        return np.column_stack(table_H), np.column_stack(table_A)

    def decide_batch(self, k, X, is_H):
        table_H, table_A = self.tables(k, X)
        code_H = np.where(table_H[:, 1] < table_H[:, 0], HANDOFF, RETAIN)  # ties: no switch
        return np.where(is_H, code_H, table_A.argmin(axis=1)).astype(np.int8)

    def decide(self, k: int, x, authority: str) -> Choice:
        """One state: the same :meth:`entries` on Python floats (the live service's per-step call;
        the tests check it equals :meth:`decide_batch`). The quantities are :meth:`quantities`'."""
        table_H, table_A = self.entries(*self.quantities(k, x), self._p[k - 1])
        if authority == "H":
            code = HANDOFF if table_H[1] < table_H[0] else RETAIN
        else:
            # The first minimum, as min(range(3), key=table_A.__getitem__) finds it, without its
            # per-call cost: ties go to the lower code.
            code = 0
            if table_A[1] < table_A[code]:
                code = 1
            if table_A[2] < table_A[code]:
                code = 2
        return Choice.of(code)

    def quantities(self, k: int, x) -> tuple[float, float, float, float]:
        """``(V^H_{k+1}(Bt x), V^A_{k+1}(Ct x), h_k(x), a_k(x))`` at one state, in Python floats
        (what :meth:`decide` and :mod:`.person`'s value of attention read).

        Its arithmetic is the same on every machine: vec(x x') . vec(P) for all the step's forms
        at once as a sum of rows, ``((xx_0 F_0 + xx_1 F_1) + ...)``, element-wise products and sums
        in that order, each rounded once (IEEE 754). A matrix product (``@``) would go to BLAS,
        whose kernels (SIMD width, FMA, the order of the sum) differ between CPUs and builds:
        the same state then gave another last bit elsewhere, and a recording did not replay."""
        i = k - 1
        # x_hat's Python floats (tolist: the same values as float() of each, without a call per entry)
        xs = x.tolist() if type(x) is np.ndarray and x.dtype.kind == "f" else [float(v) for v in x]
        if len(xs) == 2:  # the paper's state (eq. 26): vec(x x') unrolled, the same four products
            x0, x1 = xs
            xx = [x0 * x0, x0 * x1, x1 * x0, x1 * x1]
        else:
            xx = [a * b for a in xs for b in xs]  # vec(x x') in outer_flat's order: x_a x_b, b fastest
        columns = self._columns[i]
        if columns is not None:  # few forms: each column's sum in floats, in the rows' order
            q = []
            for column in columns:
                total = column[0] * xx[0]
                for r in range(1, len(xx)):
                    total = total + column[r] * xx[r]
                q.append(total)
            g = self._groups[i].tolist()
            return min(q[g[0]:g[1]]), min(q[g[1]:g[2]]), q[g[2]], q[g[3]]
        xx_column, products, rows, q = self._buffers[i]  # rows: the products' rows, xx_r F_r each
        xx_column[:, 0] = xx
        np.multiply(self._forms[i], xx_column, out=products)
        if len(xx) == 1:
            q = rows[0]
        else:
            np.add(rows[0], rows[1], out=q)
            for r in range(2, len(xx)):
                np.add(q, rows[r], out=q)
        vH, vA, h, a_ = np.minimum.reduceat(q, self._groups[i]).tolist()
        return vH, vA, h, a_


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
