"""The estimators of the override propensity p_k (paper Sec. IV-B): eq. 24's counts over episodes
(:class:`EpisodeCounts`, :func:`pooled`), eq. 25's smoothing within one (:class:`SmoothedPropensity`)
and the decision rule on the estimate (:func:`decision_rule`).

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

from .arithmetic import mean, total


class EpisodeCounts:
    """Per-step counts over episodes, eq. 24: ``p_hat_k = sum_i M_k^(i) / sum_i N_k^(i)``.

    ``prior`` (a number or a profile) is returned where N_k = 0; with ``prior_weight`` w > 0 the
    estimate is ``(M_k + w prior_k) / (N_k + w)`` (a Beta prior), which is eq. 24 for w = 0.

    ``forgetting`` gamma in (0, 1]: before each opportunity is counted the counts are discounted,
    ``N_k <- gamma N_k``, ``M_k <- gamma M_k`` (every k), so that an opportunity i opportunities ago
    weighs gamma^i: eq. 25's exponential smoothing (updated at each opportunity only), carried
    across episodes (docs/mathematics.md, "Learning the operator"). Where no override is called
    for nothing is forgotten: a policy that stops asking keeps what it knew. gamma = 1 is eq. 24
    (the counts stay whole numbers, held as floats).

    ``episode_forgetting`` gamma_e in (0, 1]: at each episode's start (:meth:`new_episode`) every
    count is discounted once more, whether or not the episode brings an opportunity: what was seen
    e episodes ago weighs gamma_e^e. Without it, a policy that stops asking keeps what it knew
    for ever, and a propensity that rises meanwhile is never seen; with it the counts fall back
    towards the prior, the posterior widens and the exploration resumes (docs/mathematics.md,
    "Noticing a propensity that rises")."""

    def __init__(self, L: int, prior=0.5, prior_weight: float = 0.0, forgetting: float = 1.0,
                 episode_forgetting: float = 1.0):
        for name, g in (("forgetting factor", forgetting), ("forgetting factor per episode", episode_forgetting)):
            if not 0.0 < g <= 1.0:
                raise ValueError(f"{name}: must lie in (0, 1], got {g}")
        self.N = np.zeros(L)
        self.M = np.zeros(L)
        self.prior = np.broadcast_to(np.asarray(prior, dtype=float), (L,)).copy()
        self.prior_weight = float(prior_weight)
        self.forgetting = float(forgetting)
        self.episode_forgetting = float(episode_forgetting)
        self.W2 = 0.0  # sum of the squared weights of the pooled opportunities (their effective number)

    def _discount(self, g: float) -> None:
        if g != 1.0:
            self.N *= g
            self.M *= g
            self.W2 *= g * g

    def new_episode(self) -> None:
        """An episode begins: the counts are discounted by gamma_e (time passes)."""
        self._discount(self.episode_forgetting)

    def observe(self, k: int, exercised: bool) -> None:
        """One opportunity at step k (1-based) and its outcome."""
        self._discount(self.forgetting)
        self.N[k - 1] += 1
        self.M[k - 1] += bool(exercised)
        self.W2 += 1.0

    def observe_batch(self, opportunities: np.ndarray, exercised: np.ndarray) -> None:
        """Boolean arrays (episodes, L): opportunities and outcomes of a batch of episodes (with
        forgetting, one at a time in episode and step order, as live)."""
        if self.forgetting != 1.0:
            for row, ex in zip(opportunities, exercised):
                for i in np.flatnonzero(row):
                    self.observe(int(i) + 1, bool(ex[i]))
            return
        self.N += opportunities.sum(axis=0)
        self.M += (opportunities & exercised).sum(axis=0)
        self.W2 += float(opportunities.sum())

    @property
    def effective(self) -> float:
        """Kish's effective number of pooled opportunities, ``(sum N_k)^2 / sum of squared weights``
        (the plain count for gamma = 1): what a Hoeffding bound on the pooled rate may use."""
        n = total(self.N.tolist())
        return n * n / self.W2 if self.W2 > 0 else 0.0

    @property
    def p_hat(self) -> np.ndarray:
        w = self.prior_weight
        with np.errstate(invalid="ignore", divide="ignore"):
            est = (self.M + w * self.prior) / (self.N + w)
        return np.where(self.N + w > 0, est, self.prior)

    def beta(self) -> tuple[float, float]:
        """The pooled Beta posterior (a, b) of the rate at which called-for overrides are
        exercised: prior Beta(w mean(prior), w (1 - mean(prior))) updated by the (discounted)
        counts of every step, ``a = w prior_bar + sum M_k``, ``b = w (1 - prior_bar) + sum (N_k - M_k)``."""
        # Sums in flipteam.arithmetic, not numpy's (their order, and so their last bit, varies by
        # machine): the live learner's choice of a policy reads them.
        w, bar = self.prior_weight, mean(self.prior.tolist())
        m, n = total(self.M.tolist()), total(self.N.tolist())
        return w * bar + m, w * (1.0 - bar) + n - m

    def believed_rate(self) -> float:
        """The rate the prior profile predicts at the same opportunities, weighted alike:
        ``(w prior_bar + sum N_k prior_k) / (w + sum N_k)`` (the prior's mean where nothing was seen)."""
        w = self.prior_weight
        N, prior = self.N.tolist(), self.prior.tolist()
        n = total(N) + w
        if not n > 0:
            return mean(prior)
        return (w * mean(prior) + total(a * b for a, b in zip(N, prior))) / n


def pooled(N, M, prior: float | None = None, prior_weight: float = 0.0) -> float | None:
    """Eq. 24 pooled over a set of steps: ``(sum M_k + w prior) / (sum N_k + w)``, in [0, 1];
    ``prior`` where there is nothing to pool (no opportunity and w = 0). The arbiter starts each
    episode's eq. 25 estimate from it; the demo reports it for each level of the true p."""
    w = float(prior_weight)
    n = total(N.tolist() if isinstance(N, np.ndarray) else N) + w  # not numpy's sum: see EpisodeCounts.beta
    if not n > 0:
        return prior
    m = total(M.tolist() if isinstance(M, np.ndarray) else M)
    return min(max((m + w * (prior or 0.0)) / n, 0.0), 1.0)  # np.clip's value, a float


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
