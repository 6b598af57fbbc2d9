"""Online estimates of the override propensity p_k (paper Sec. IV-B).

What counts. An *opportunity* at step k is a step where autonomy holds authority (alpha_k = A),
autonomy does not request a handoff (pi_A = 0) and the team policy calls for an override
(pi_H = 1): exactly the (1, 0) entry of eq. 4, whose outcome is a Bernoulli(p_k) draw. The
*outcome* is whether the override was exercised (authority passed to H). The paper's N_k counts
every step with alpha_k = A and pi_A = 0; counting the steps where the policy said "retain" too
would bias the estimate down by the share of such steps, since an operator who follows the team
policy does not override there. Overrides the policy did not call for (spontaneous) are not
opportunities; the live service counts them apart.
"""

from __future__ import annotations

import numpy as np


class EpisodeCounts:
    """Per-step counts over episodes, eq. 24: ``p_hat_k = sum_i M_k^(i) / sum_i N_k^(i)``.

    ``prior`` (a number or a profile) is returned where N_k = 0; with ``prior_weight`` w > 0 the
    estimate is ``(M_k + w prior_k) / (N_k + w)`` (a Beta prior), which is eq. 24 for w = 0."""

    def __init__(self, L: int, prior=0.5, prior_weight: float = 0.0):
        self.N = np.zeros(L, dtype=np.int64)
        self.M = np.zeros(L, dtype=np.int64)
        self.prior = np.broadcast_to(np.asarray(prior, dtype=float), (L,)).copy()
        self.prior_weight = float(prior_weight)

    def observe(self, k: int, exercised: bool) -> None:
        """One opportunity at step k (1-based) and its outcome."""
        self.N[k - 1] += 1
        self.M[k - 1] += bool(exercised)

    def observe_batch(self, opportunities: np.ndarray, exercised: np.ndarray) -> None:
        """Boolean arrays (episodes, L): opportunities and outcomes of a batch of episodes."""
        self.N += opportunities.sum(axis=0)
        self.M += (opportunities & exercised).sum(axis=0)

    @property
    def p_hat(self) -> np.ndarray:
        w = self.prior_weight
        with np.errstate(invalid="ignore", divide="ignore"):
            est = (self.M + w * self.prior) / (self.N + w)
        return np.where(self.N + w > 0, est, self.prior)


class SmoothedPropensity:
    """Exponential smoothing within an episode, eq. 25:
    ``p_hat <- lam p_hat + (1 - lam) 1{override exercised}``, updated at each opportunity only
    (updating at every step would decay the estimate whenever the policy says retain)."""

    def __init__(self, lam: float = 0.9, p0: float = 0.5):
        if not 0.0 < lam < 1.0:
            raise ValueError(f"lambda: must lie in (0, 1), got {lam}")
        self.lam = float(lam)
        self.p_hat = float(p0)

    def update(self, exercised: bool) -> float:
        self.p_hat = self.lam * self.p_hat + (1.0 - self.lam) * float(bool(exercised))
        return self.p_hat


ANTICIPATE, STATE_DEPENDENT, ALERT = "anticipate-override", "state-dependent", "alert"


def decision_rule(p_hat: float, p_lower: float, p_upper: float) -> str:
    """The paper's rule (Sec. IV-B): anticipate an override if p_hat >= p_upper; it depends on the
    state if p_lower <= p_hat < p_upper; below p_lower do not rely on the human: alert."""
    if p_hat >= p_upper:
        return ANTICIPATE
    if p_hat >= p_lower:
        return STATE_DEPENDENT
    return ALERT
