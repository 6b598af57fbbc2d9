"""The live operator's override propensity (paper Sec. IV-B): p_hat across episodes (eq. 24) and
within one (eq. 25), the alert of the decision rule (p_hat below Theorem 2's p_lower_k), and the
adaptive policy, solved on the learnt profile: :class:`arbiter.flipteam.learner.AdaptiveProfile`,
the offline ``flipteam-adaptive``'s own implementation; or, with ``learn``, the same class in its
learning mode (``flipteam learn``'s learner): discounted counts, exploration, and a grid of
policies solved before the first event, so that the event handler never solves."""

from __future__ import annotations

import numpy as np

from ..wire import protocol as P
from ..flipteam.model import TeamModel
from ..flipteam.policy import Policy
from ..flipteam.estimators import EpisodeCounts, SmoothedPropensity, decision_rule, pooled
from ..flipteam.learner import AdaptiveProfile, PolicyGrid, exploration_draw, solver
from ..flipteam.strategies import make_policy
from ..flipteam.tables import grid_data, grid_of, policy_data, policy_of, thresholds_data, thresholds_of
from .computed import Computations
from .config import ArbiterConfig


class OperatorPropensity:
    """``counts`` (eq. 24), ``smoothed`` (eq. 25), ``policy`` (the adaptive one's when adaptive).

    Every table it decides with (the policy, the learner's grid, Theorem 2's thresholds) and the
    learner's draws come from ``compute`` (:mod:`.computed`), so that a recording carries them."""

    def __init__(self, model: TeamModel, config: ArbiterConfig, compute: Computations):
        self.model = model
        self.prior, self.prior_weight = config.prior, config.prior_weight
        self.p_lower, self.p_upper = compute("thresholds", {}, lambda: thresholds_data(model), thresholds_of,
                                             shared=True)
        self.alerting = False  # p_hat is below p_lower (alerted once when it fell)
        self.learning = config.learn
        self.leased = config.role != "solo" and config.summary_counts  # the counts go with each summary
        name = config.policy

        def solve(believed: TeamModel) -> Policy:  # the adaptive policy's re-solve, at an episode's end
            return compute("policy", {"policy": name, "p": believed.p.tolist()},
                           lambda: policy_data(make_policy(name, believed)), lambda d: policy_of(believed, d))

        def draw(rule: str, a: float, b: float, seed: int, episode: int, evidence: float) -> float:
            return compute("draw", {"rule": rule, "a": a, "b": b, "seed": seed, "episode": episode,
                                    "evidence": evidence},
                           lambda: exploration_draw(rule, a, b, seed, episode, evidence), float)

        if config.learn:  # the believed profile is the Beta prior; counts discounted across episodes
            self.counts = EpisodeCounts(model.L, model.p, config.prior_weight, config.forgetting,
                                        config.episode_forgetting)
            grid = compute("grid", {"policy": name, "directions": config.learn_directions, "clip": config.clip},
                           lambda: grid_data(learning_grid(model, config)), lambda d: grid_of(model, d), shared=True)
            self.adaptive = AdaptiveProfile(model, grid.solve, 1, self.counts, config.clip, grid=grid,
                                            explore=config.explore, seed=config.seed, draw=draw)
        else:
            self.counts = EpisodeCounts(model.L, config.prior, config.prior_weight)
            self.adaptive = AdaptiveProfile(model, solve, config.adapt_every, self.counts,
                                            config.clip) if config.adaptive else None
        self.smoothed = SmoothedPropensity(config.smoothing, config.prior)
        if self.adaptive is None:
            self._policy = compute("policy", {"policy": name}, lambda: policy_data(make_policy(name, model)),
                                   lambda d: policy_of(model, d), shared=True)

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

    def begin_episode(self, episode: int) -> None:
        """Eq. 25 starts each episode from the pooled eq. 24 estimate of all episodes so far (with
        ``learn``: the discounted posterior mean, and the learner picks this episode's policy)."""
        if self.learning:
            self.adaptive.begin_episode(episode)  # type: ignore[union-attr]
            self.smoothed.p_hat = self.adaptive.p_hat  # type: ignore[union-attr]
        else:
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

    def episode_note(self, episode: int) -> str | None:
        """With ``learn``, the log line of what the learner knows and acts on in this episode."""
        if not self.learning:
            return None
        ad = self.adaptive
        return (f"learn: episode {episode}: p_hat {ad.p_hat:.6f}, acting on {ad.acted_on:.6f} "  # type: ignore[union-attr]
                f"(theta {ad.grid.thetas[ad.index]:+.2f})")  # type: ignore[union-attr]

    def counts_field(self) -> dict:
        """The episode summary's ``counts`` (eq. 24) with a lease, for a standby started late; none solo."""
        c = self.counts
        return {"counts": P.Counts(N=c.N.tolist(), M=c.M.tolist(), W2=c.W2)} if self.leased else {}

    def adopt(self, counts) -> None:
        """The active arbiter's counts (eq. 24) from its episode summary: a standby started late has
        only those of the opportunities it followed."""
        c = self.counts
        c.N, c.M, c.W2 = np.array(counts.N, dtype=float), np.array(counts.M, dtype=float), float(counts.W2)

    def episode_ended(self) -> bool:
        """One more episode for the adaptive policy; True if it was re-solved (never when learning:
        the counts are discounted, the next episode picks from the grid)."""
        return self.adaptive is not None and self.adaptive.episodes_ended()


def learning_grid(model: TeamModel, config: ArbiterConfig) -> PolicyGrid:
    """The learner's policy grid for ``config``, every point solved: built once per scenario
    before the service starts (the vehicles of a fleet share it; policies are immutable)."""
    return PolicyGrid(model, solver(config.policy, config.learn_directions), clip=config.clip).solve_all()
