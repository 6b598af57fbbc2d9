"""The simulated human's decision model. Pure: no I/O, no clock, no globals.

Given the team decision (pi_H, pi_A) for step k under authority alpha_k (eqs. 3-4 of the paper):

- under A, regime ``override`` (1, 0): the human exercises the called-for override with its own
  TRUE propensity p_k of this episode (a Bernoulli(p_k) draw; p drifts across episodes if a drift
  is given, :class:`arbiter.flipteam.operator_truth.OperatorTruth`): intent ``override`` (pi_H = 1) and authority
  passes to H for step k, or ``idle`` (pi_H = 0) and A keeps it;
- under A, ``handoff`` (1, 1): the human accepts deterministically: ``override``, holds authority;
- under A, ``retain`` ((0, 0) or (0, 1)): ``idle``, unless a spontaneous override fires
  (Bernoulli(spontaneous_rate)): ``override`` with ``spontaneous = True``; a human override is
  always honoured, so the human then holds authority;
- under H, ``handoff`` (1, 1): ``request-handoff`` (pi_H = 1); authority passes to A;
- under H otherwise: the human follows the decision's pi_H (``request-handoff`` for (1, 0),
  which A declines, ``idle`` for (0, *)) and keeps authority.

Whether the human holds authority for step k is alpha_{k+1} of eqs. 3-4
(:func:`arbiter.flipteam.authority.next_authority` with the human's actual pi_H; the loop that maps
x_k to x_{k+1} is the one selected by alpha_{k+1}); when it does, its input is u_k = K_k x_hat
(K_k = K[k-1], the human's LQR gain, shape (m, n)).

Randomness: every draw for (episode, k) comes from ``numpy.random.default_rng([seed, episode, k])``,
one uniform per step: the response to a decision depends only on the seed and the decision, not
on which decisions came before or were lost, so a re-sent decision gets the same answer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from arbiter.flipteam.authority import next_authority
from arbiter.flipteam.operator_truth import OperatorTruth, override_uniform


@dataclass(frozen=True)
class Response:
    """The human's answer to the decision for step k."""

    intent: str  # "override" | "request-handoff" | "idle"
    pi_H: int
    spontaneous: bool
    holds_authority: bool  # alpha_{k+1} == H: the human's u_k drives step k
    u: tuple[float, ...] | None  # K_k x_hat when holds_authority, else None


def validate_profile(p, L: int | None = None) -> np.ndarray:
    """A propensity profile: finite values strictly inside (0, 1), length L if given."""
    arr = np.asarray(p, dtype=float)
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError("propensity profile must be a non-empty list of numbers")
    if L is not None and arr.size != L:
        raise ValueError(f"propensity profile has {arr.size} values, the scenario's horizon L is {L}")
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0.0) or np.any(arr >= 1.0):
        bad = next(v for v in arr if not (np.isfinite(v) and 0.0 < v < 1.0))
        raise ValueError(f"propensity {float(bad)!r} outside (0, 1)")
    return arr


class HumanModel:
    """The simulated operator. ``p``: true propensity profile, shape (L,); ``K``: human gains,
    shape (L, m, n), u_k = K[k-1] x; ``seed``: int >= 0; ``spontaneous_rate``: per-step
    probability of an override the decision did not call for (under A, regime retain); ``drift``:
    a drift of p across episodes (``OperatorTruth.parse_drift``), None for a constant p."""

    def __init__(self, p, K, *, seed: int = 0, spontaneous_rate: float = 0.0, drift=None):
        K = np.asarray(K, dtype=float)
        if K.ndim != 3:
            raise ValueError(f"K must have shape (L, m, n), got {K.shape}")
        self.L = K.shape[0]
        self.p = validate_profile(p, self.L)
        self.K = K
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self.seed = int(seed)
        rate = float(spontaneous_rate)
        if not (np.isfinite(rate) and 0.0 <= rate < 1.0):
            raise ValueError(f"spontaneous rate {spontaneous_rate!r} outside [0, 1)")
        self.spontaneous_rate = rate
        self.truth = OperatorTruth(self.p, drift)

    def p_at(self, episode: int) -> np.ndarray:
        """The true profile of ``episode``."""
        return self.truth.at(episode)

    @property
    def m(self) -> int:
        return self.K.shape[1]

    @property
    def n(self) -> int:
        return self.K.shape[2]

    def uniform(self, episode: int, k: int) -> float:
        """The one U(0, 1) draw of step k in ``episode`` (see the module docstring)."""
        return override_uniform(self.seed, episode, k)

    def check(self, *, k: int, authority: str, x_hat) -> np.ndarray:
        """x_hat as an array, if this model can answer step k under ``authority``; else ValueError
        (k outside 1..L, an authority other than H or A, an x_hat of the wrong length)."""
        if not (1 <= k <= self.L):
            raise ValueError(f"step k = {k} outside the scenario's horizon 1..{self.L}")
        if authority not in ("H", "A"):
            raise ValueError(f"authority must be 'H' or 'A', got {authority!r}")
        x = np.asarray(x_hat, dtype=float)
        if x.shape != (self.n,):
            raise ValueError(f"x_hat has {x.size} values, the scenario's state has {self.n}")
        return x

    def respond(self, *, k: int, episode: int, authority: str, pi_H: int, pi_A: int,
                x_hat) -> Response:
        """The human's response to the team decision (pi_H, pi_A) for step k under ``authority``.
        Raises ValueError for k outside 1..L or an x_hat of the wrong length."""
        x = self.check(k=k, authority=authority, x_hat=x_hat)
        spontaneous = False
        if authority == "A":
            if pi_H and pi_A:
                human = 1
            elif pi_H:
                human = int(self.uniform(episode, k) < self.p_at(episode)[k - 1])
            else:
                human = int(self.spontaneous_rate > 0 and self.uniform(episode, k) < self.spontaneous_rate)
                spontaneous = bool(human)
            intent = "override" if human else "idle"
        else:
            human = 1 if pi_H else 0
            intent = "request-handoff" if human else "idle"
        holds = bool(next_authority(authority == "H", human, int(bool(pi_A)), bool(human)))
        u = tuple(float(v) for v in self.K[k - 1] @ x) if holds else None
        return Response(intent=intent, pi_H=human, spontaneous=spontaneous, holds_authority=holds, u=u)

    def respond_to(self, decision) -> Response:
        """:meth:`respond` to an :class:`arbiter.wire.protocol.Decision`."""
        return self.respond(k=decision.k, episode=decision.episode, authority=decision.authority,
                            pi_H=decision.pi_H, pi_A=decision.pi_A, x_hat=decision.x_hat)
