"""The live operator's override propensity (paper Sec. IV-B): p_hat across episodes (eq. 24) and
within one (eq. 25), the alert of the decision rule (p_hat below Theorem 2's p_lower_k), and the
adaptive policy, solved on the learnt profile: :class:`arbiter.flipteam.propensity.AdaptiveProfile`,
the offline ``flipteam-adaptive``'s own implementation."""

from __future__ import annotations

from functools import partial

from ..flipteam.model import TeamModel
from ..flipteam.policy import Policy
from ..flipteam.propensity import AdaptiveProfile, EpisodeCounts, SmoothedPropensity, decision_rule, pooled
from ..flipteam.strategies import make_policy
from ..flipteam.threshold import thresholds
from .config import ArbiterConfig


class OperatorPropensity:
    """``counts`` (eq. 24), ``smoothed`` (eq. 25), ``policy`` (the adaptive one's when adaptive)."""

    def __init__(self, model: TeamModel, config: ArbiterConfig, policy: Policy | None = None):
        self.model = model
        self.prior, self.prior_weight = config.prior, config.prior_weight
        self.counts = EpisodeCounts(model.L, config.prior, config.prior_weight)
        self.smoothed = SmoothedPropensity(config.smoothing, config.prior)
        self.p_lower, self.p_upper = thresholds(model)
        self.alerting = False  # p_hat is below p_lower (alerted once when it fell)
        self.adaptive = AdaptiveProfile(model, partial(make_policy, config.policy), config.adapt_every,
                                        self.counts, config.clip) if config.adaptive else None
        if self.adaptive is None:
            self._policy = policy if policy is not None else make_policy(config.policy, model)

    @property
    def policy(self) -> Policy:
        return self.adaptive.policy if self.adaptive is not None else self._policy

    @property
    def believed(self) -> TeamModel:
        """The model the policy is solved on: the scenario's, or the learnt profile's."""
        return self.adaptive.believed if self.adaptive is not None else self.model

    @property
    def p_hat(self) -> float:
        return self.smoothed.p_hat

    def begin_episode(self) -> None:
        """Eq. 25 starts each episode from the pooled eq. 24 estimate of all episodes so far."""
        self.smoothed.p_hat = pooled(self.counts.N, self.counts.M, self.prior, self.prior_weight)
        self.alerting = False

    def observe(self, k: int, exercised: bool) -> bool:
        """An opportunity at step k and its outcome; True if p_hat has just fallen below p_lower_k."""
        self.counts.observe(k, exercised)
        self.smoothed.update(exercised)
        low = self.smoothed.p_hat < self.p_lower[k - 1]
        fell, self.alerting = low and not self.alerting, low
        return fell

    def bounds(self, k: int) -> tuple[float, float]:
        """(p_lower_k, p_upper_k) of Theorem 2."""
        return float(self.p_lower[k - 1]), float(self.p_upper[k - 1])

    def rule(self, k: int) -> str:
        return decision_rule(self.smoothed.p_hat, self.p_lower[k - 1], self.p_upper[k - 1])

    def episode_ended(self) -> bool:
        """One more episode for the adaptive policy; True if it was re-solved."""
        return self.adaptive is not None and self.adaptive.episodes_ended()
