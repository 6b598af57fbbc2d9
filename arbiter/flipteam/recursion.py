"""Theorem 1 as the paper writes it: the backward recursion for P^H_k, P^A_k and the regimes.

For k = L..1, with ``P~_{k+1} = Ct_k' P^A_{k+1} Ct_k - Bt_k' P^H_{k+1} Bt_k``:

* alpha = H (eqs. 15-16): retain (0,0) if ``P~ + H_k + A_k > 0``, otherwise handoff (1,1);
* alpha = A (eqs. 17-18): retain (0,0) if ``P~ < H_k / p_k``; override (1,0) if
  ``H_k / p_k <= P~ <= A_k / (1 - p_k)``; otherwise handoff (1,1);

terminal ``P^H_{L+1} = G^H_{L+1}``, ``P^A_{L+1} = G^A_{L+1}``. The tests are those of the theorem,
strict where it is strict (see :mod:`.definiteness`).

Each P is the exact expected cost-to-go of *the theorem's own policy* (a regime per (k, alpha)),
but not the team optimum: see docs/mathematics.md ("Two defects") and :mod:`.optimum`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .definiteness import is_pd, is_psd
from .model import TeamModel
from .regime import Regime

RETAIN, OVERRIDE, HANDOFF = Regime.RETAIN, Regime.OVERRIDE, Regime.HANDOFF


@dataclass(frozen=True, eq=False)
class Schedule:
    """Theorem 1's solution. ``P_H[k-1]`` is P^H_k for k = 1..L+1; ``regime_H[k-1]`` the regime at
    step k under alpha_k = H (likewise for A)."""

    P_H: np.ndarray  # (L+1, n, n)
    P_A: np.ndarray  # (L+1, n, n)
    regime_H: tuple[Regime, ...]
    regime_A: tuple[Regime, ...]

    def to_json(self) -> dict:
        return {"P_H": self.P_H.tolist(), "P_A": self.P_A.tolist(),
                "regime_H": [r.label for r in self.regime_H], "regime_A": [r.label for r in self.regime_A]}


def theorem1(model: TeamModel) -> Schedule:
    """Backward recursion of Theorem 1 (eqs. 15-18)."""
    L, n = model.L, model.n
    P_H = np.empty((L + 1, n, n))
    P_A = np.empty((L + 1, n, n))
    P_H[L], P_A[L] = model.G_H_terminal, model.G_A_terminal
    regime_H: list[Regime] = [RETAIN] * L
    regime_A: list[Regime] = [RETAIN] * L
    for i in range(L - 1, -1, -1):  # i = k - 1
        Bt, Ct, H, A, p = model.Bt[i], model.Ct[i], model.H[i], model.A[i], model.p[i]
        via_H = Bt.T @ P_H[i + 1] @ Bt  # Bt' P^H_{k+1} Bt
        via_A = Ct.T @ P_A[i + 1] @ Ct  # Ct' P^A_{k+1} Ct
        Pt = via_A - via_H  # P~_{k+1}
        if is_pd(Pt + H + A):  # eq. 15
            regime_H[i], P_H[i] = RETAIN, model.G_H[i] + via_H
        else:
            regime_H[i], P_H[i] = HANDOFF, model.G_H[i] + via_A + H + A
        if is_pd(H / p - Pt):  # eq. 17, first case: P~ < H/p
            regime_A[i], P_A[i] = RETAIN, model.G_A[i] + via_A
        elif is_psd(A / (1 - p) - Pt) and is_psd(Pt - H / p):
            regime_A[i], P_A[i] = OVERRIDE, model.G_A[i] + p * via_H + H + (1 - p) * via_A
        else:
            regime_A[i], P_A[i] = HANDOFF, model.G_A[i] + via_H + A + H
        # Symmetrise: the products are symmetric in exact arithmetic; keep them so in floating point.
        P_H[i] = (P_H[i] + P_H[i].T) / 2
        P_A[i] = (P_A[i] + P_A[i].T) / 2
    return Schedule(P_H, P_A, tuple(regime_H), tuple(regime_A))
