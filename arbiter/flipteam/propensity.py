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

from typing import Callable

import numpy as np

from .model import TeamModel
from .policy import Policy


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


def pooled(N, M, prior: float | None = None, prior_weight: float = 0.0) -> float | None:
    """Eq. 24 pooled over a set of steps: ``(sum M_k + w prior) / (sum N_k + w)``, in [0, 1];
    ``prior`` where there is nothing to pool (no opportunity and w = 0). The arbiter starts each
    episode's eq. 25 estimate from it; the demo reports it for each level of the true p."""
    w = float(prior_weight)
    n = np.sum(N) + w
    if not n > 0:
        return prior
    return float(np.clip((np.sum(M) + w * (prior or 0.0)) / n, 0, 1))


class AdaptiveProfile:
    """The adaptive strategy: decide on the learnt profile p_hat (eq. 24) instead of the model's
    p, re-solving the policy after every ``every`` episodes; outcomes follow the true p.

    One implementation for the offline ``flipteam-adaptive`` (a batch of episodes at a time) and
    the live ``--adaptive`` (episode by episode): ``counts`` are the eq. 24 counts, ``believed``
    the model with p = p_hat clipped to [clip, 1 - clip] (the model needs p in (0, 1)), ``policy``
    ``solve(believed)``, solved at the start and after each ``every`` episodes."""

    def __init__(self, model: TeamModel, solve: Callable[[TeamModel], Policy], every: int,
                 counts: EpisodeCounts, clip: float = 0.01):
        if every < 1:
            raise ValueError(f"episodes between re-solves: must be >= 1, got {every}")
        self.model, self.solve, self.every, self.counts, self.clip = model, solve, int(every), counts, clip
        self.episodes = 0
        self.believed = self.learnt()
        self.policy = solve(self.believed)

    def learnt(self) -> TeamModel:
        """The model with the learnt profile: p = p_hat (eq. 24), clipped."""
        return self.model.with_p(np.clip(self.counts.p_hat, self.clip, 1 - self.clip))

    def episodes_ended(self, n: int = 1) -> bool:
        """``n`` more episodes are counted; re-solve if a batch is complete (True if so)."""
        self.episodes += n
        if self.episodes % self.every:
            return False
        self.believed = self.learnt()
        self.policy = self.solve(self.believed)
        return True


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
