"""The linear-quadratic Flip-Team model (paper Sec. III-B, eqs. 6-9).

``TeamModel`` holds, for steps k = 1..L (stored 0-based: index k-1):

* dynamics ``x_{k+1} = E_k x_k + B_k u_k`` under the human and ``E_k x_k + C_k w_k`` under
  autonomy (eqs. 6-7), with linear feedback ``u = K_k x``, ``w = W_k x`` (eq. 9), hence the closed
  loops ``Bt_k = E_k + B_k K_k`` and ``Ct_k = E_k + C_k W_k``;
* quadratic costs (eq. 8): stage ``x' G^alpha_k x``, switching ``x' H_k x`` (paid whenever the human
  acts, pi_H = 1) and ``x' A_k x`` (whenever autonomy acts, pi_A = 1), terminal ``G^alpha_{L+1}``;
* the override propensity profile ``p_k`` in (0, 1) (eq. 4).

Every array is stored per step (shape ``(L, ...)``), so constant and time-varying models are one
type. Construction validates everything and raises :class:`ModelError` with a message that names
the offending field; nothing downstream re-checks.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

#: Relative tolerance of the symmetry and semidefiniteness checks on cost matrices.
COST_RTOL = 1e-9


class ModelError(ValueError):
    """An invalid model; the message names the field (and the step, when time-varying)."""


def _as_steps(name: str, value, L: int, ndim: int) -> np.ndarray:
    """Broadcast a constant array (``ndim`` dims) or a per-step stack (``ndim + 1`` dims) to
    shape ``(L, ...)``."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ModelError(f"{name}: not a numeric array") from None
    if arr.ndim == ndim:
        arr = np.broadcast_to(arr, (L,) + arr.shape).copy()
    elif arr.ndim == ndim + 1:
        if arr.shape[0] != L:
            raise ModelError(f"{name}: {arr.shape[0]} per-step matrices for horizon L = {L}")
    else:
        raise ModelError(f"{name}: expected a {ndim}-D array or a list of L of them, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ModelError(f"{name}: contains NaN or Inf")
    return arr


def _check_cost(name: str, M: np.ndarray) -> None:
    """Cost matrices must be symmetric positive semidefinite (eq. 8). The first step that is not
    is named; every step is checked at once (numpy's stacked eigvalsh), as each model the adaptive
    strategy re-solves is built, and validated, anew."""
    stack = M if M.ndim == 3 else M[None]
    scale = np.maximum(1.0, np.abs(stack).max(axis=(1, 2)))
    asym = np.abs(stack - stack.transpose(0, 2, 1)).max(axis=(1, 2))
    lam = np.linalg.eigvalsh(stack).min(axis=1)
    bad = np.flatnonzero((asym > COST_RTOL * scale) | (lam < -COST_RTOL * scale))
    if not bad.size:
        return
    i = int(bad[0])
    where = f" at k = {i + 1}" if M.ndim == 3 and len(stack) > 1 else ""
    if asym[i] > COST_RTOL * scale[i]:
        raise ModelError(f"{name}: not symmetric{where} (max |M - M'| = {float(asym[i]):.3g})")
    raise ModelError(f"{name}: not positive semidefinite{where} (smallest eigenvalue {float(lam[i]):.3g})")


@dataclass(frozen=True, eq=False)
class TeamModel:
    """Validated Flip-Team LQ model; build it with :meth:`from_arrays` or ``scenario.loads``."""

    E: np.ndarray  # (L, n, n)
    B: np.ndarray  # (L, n, m)
    C: np.ndarray  # (L, n, q)
    K: np.ndarray  # (L, m, n)  human gain, u = K x
    W: np.ndarray  # (L, q, n)  autonomy gain, w = W x
    G_H: np.ndarray  # (L, n, n)
    G_A: np.ndarray  # (L, n, n)
    G_H_terminal: np.ndarray  # (n, n)
    G_A_terminal: np.ndarray  # (n, n)
    H: np.ndarray  # (L, n, n)
    A: np.ndarray  # (L, n, n)
    p: np.ndarray  # (L,)

    @classmethod
    def from_arrays(cls, *, E, B, C, K, W, G_H, G_A, H, A, p, G_H_terminal=None, G_A_terminal=None,
                    horizon: int | None = None) -> "TeamModel":
        """Build from constant matrices or per-step stacks; ``p`` is a sequence of length L, or a
        number together with ``horizon``. Terminal costs default to the stage costs (of step L)."""
        L = _horizon(p, horizon)
        p_arr = _as_steps("p", p, L, 0)
        E_, B_, C_ = _as_steps("E", E, L, 2), _as_steps("B", B, L, 2), _as_steps("C", C, L, 2)
        K_, W_ = _as_steps("K", K, L, 2), _as_steps("W", W, L, 2)
        G_H_, G_A_ = _as_steps("G_H", G_H, L, 2), _as_steps("G_A", G_A, L, 2)
        H_, A_ = _as_steps("H", H, L, 2), _as_steps("A", A, L, 2)
        GHT = G_H_[-1] if G_H_terminal is None else _as_steps("G_H_terminal", G_H_terminal, 1, 2)[0]
        GAT = G_A_[-1] if G_A_terminal is None else _as_steps("G_A_terminal", G_A_terminal, 1, 2)[0]
        return cls(E_, B_, C_, K_, W_, G_H_, G_A_, GHT, GAT, H_, A_, p_arr)

    def __post_init__(self) -> None:
        L, n = self.E.shape[0], self.E.shape[-1]
        if self.E.shape[1:] != (n, n):
            raise ModelError(f"E: must be square, got {self.E.shape[1:]}")
        m, q = self.B.shape[-1], self.C.shape[-1]
        expected = {"B": (n, m), "C": (n, q), "K": (m, n), "W": (q, n), "G_H": (n, n), "G_A": (n, n),
                    "H": (n, n), "A": (n, n)}
        for name, shape in expected.items():
            got = getattr(self, name).shape[1:]
            if got != shape:
                raise ModelError(f"{name}: shape {got}, expected {shape} (n = {n} states)")
        for name in ("G_H_terminal", "G_A_terminal"):
            if getattr(self, name).shape != (n, n):
                raise ModelError(f"{name}: shape {getattr(self, name).shape}, expected {(n, n)}")
        for name in ("G_H", "G_A", "G_H_terminal", "G_A_terminal", "H", "A"):
            _check_cost(name, getattr(self, name))
        if self.p.shape != (L,):
            raise ModelError(f"p: expected {L} values, got shape {self.p.shape}")
        bad = np.flatnonzero((self.p <= 0.0) | (self.p >= 1.0))
        if bad.size:
            raise ModelError(f"p: p_k must lie in the open interval (0, 1); p_{bad[0] + 1} = {self.p[bad[0]]:g}")
        for arr in (self.E, self.B, self.C, self.K, self.W, self.G_H, self.G_A, self.G_H_terminal,
                    self.G_A_terminal, self.H, self.A, self.p):
            arr.setflags(write=False)

    @property
    def L(self) -> int:
        """Horizon: number of decision steps."""
        return int(self.E.shape[0])

    @property
    def n(self) -> int:
        """State dimension."""
        return int(self.E.shape[-1])

    @cached_property
    def stage_forms(self) -> tuple:
        """``(G_H, G_A, H, A)`` of each step as nested Python lists: eq. 5 for one state in floats
        (:mod:`.cost`), where numpy's per-call overhead would be most of the cost of a 2x2 form."""
        return tuple(tuple(M[i].tolist() for M in (self.G_H, self.G_A, self.H, self.A)) for i in range(self.L))

    @cached_property
    def terminal_forms(self) -> tuple:
        """``(G_H, G_A)`` of step L+1 as nested Python lists (see :attr:`stage_forms`)."""
        return self.G_H_terminal.tolist(), self.G_A_terminal.tolist()

    @cached_property
    def Bt(self) -> np.ndarray:
        """Closed loop under the human, ``Bt_k = E_k + B_k K_k`` (shape (L, n, n))."""
        out = self.E + self.B @ self.K
        out.setflags(write=False)
        return out

    @cached_property
    def Ct(self) -> np.ndarray:
        """Closed loop under autonomy, ``Ct_k = E_k + C_k W_k`` (shape (L, n, n))."""
        out = self.E + self.C @ self.W
        out.setflags(write=False)
        return out

    def with_p(self, p) -> "TeamModel":
        """The same model with another propensity profile (validated)."""
        return TeamModel(self.E, self.B, self.C, self.K, self.W, self.G_H, self.G_A, self.G_H_terminal,
                         self.G_A_terminal, self.H, self.A, _as_steps("p", p, self.L, 0))


def _horizon(p, horizon) -> int:
    if np.ndim(p) == 0:
        if horizon is None:
            raise ModelError("p: a single number needs 'horizon' (the number of steps L)")
    elif horizon is not None and int(horizon) != len(p):
        raise ModelError(f"horizon: {horizon} disagrees with the {len(p)} values of p")
    L = int(horizon) if np.ndim(p) == 0 else len(p)
    if horizon is not None and (int(horizon) != horizon or horizon < 1):
        raise ModelError(f"horizon: must be a positive integer, got {horizon!r}")
    if L < 1:
        raise ModelError("p: the horizon must have at least one step")
    return L
