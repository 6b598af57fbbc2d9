"""The strategies of the evaluation (paper Sec. V, plus the exact optimum and the adaptive one).

The names, the start authority and the policy of each are :mod:`arbiter.flipteam.strategies`'
(:class:`Strategy`, :func:`policy_for`); this module runs them on Monte Carlo draws, including
``flipteam-adaptive`` (:class:`arbiter.flipteam.learner.AdaptiveProfile` in batches).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..flipteam.model import TeamModel
from ..flipteam.optimum import solve_optimum
from ..flipteam.policy import OptimalPolicy
from ..flipteam.estimators import EpisodeCounts
from ..flipteam.learner import AdaptiveProfile
from ..flipteam.names import Strategy
from ..flipteam.strategies import Solved, policy_for
from .montecarlo import Draws, Trajectories, simulate

__all__ = ["STRATEGIES", "START_H", "Solved", "Strategy", "policy_for", "AdaptiveSettings", "simulate_adaptive", "run_all"]

STRATEGIES = tuple(Strategy)  # every strategy, in the evaluation's order (members are their names)
START_H = {s.value: True for s in Strategy if s.start_H}  # alpha_1 = H; the others start under A


@dataclass(frozen=True)
class AdaptiveSettings:
    prior: float = 0.5  # p_hat where no opportunity has been seen yet
    prior_weight: float = 1.0  # Beta pseudo-count of the prior in eq. 24
    batch: int = 100  # episodes between re-solves
    n_directions: int = 512  # direction set of the re-solves (cheaper than the default)
    clip: float = 0.01  # p_hat is kept in [clip, 1 - clip], as the model needs p in (0, 1)


class _Resolve:
    """The adaptive strategy's solver, ``believed model -> policy``: each re-solve starts from the
    previous one (``solve_optimum(previous=...)``: only the steps up to the last p_hat_k that moved
    are solved again), and the previous policy is itself the answer when no p_hat_k moved."""

    def __init__(self, n_directions: int):
        self.n_directions = n_directions
        self.policy: OptimalPolicy | None = None

    def __call__(self, model: TeamModel) -> OptimalPolicy:
        previous = self.policy.optimum if self.policy else None
        optimum = solve_optimum(model, n_directions=self.n_directions, previous=previous)
        if optimum is not previous:
            self.policy = OptimalPolicy(model, optimum)
        return self.policy  # type: ignore[return-value]


def simulate_adaptive(model: TeamModel, draws: Draws, settings: AdaptiveSettings = AdaptiveSettings()
                      ) -> tuple[Trajectories, np.ndarray]:
    """flipteam-adaptive: episodes in batches; after each batch the counts (eq. 24) update p_hat
    and the optimum is re-solved with it. Outcomes always follow the true p (the model's).
    Returns the trajectories and the p_hat profile after each batch, (batches, L)."""
    adaptive = AdaptiveProfile(model, _Resolve(settings.n_directions), settings.batch,
                               EpisodeCounts(model.L, settings.prior, settings.prior_weight), settings.clip)
    parts, history = [], []
    N = len(draws.x1)
    for start in range(0, N, settings.batch):
        part = simulate(adaptive.believed, adaptive.policy, Draws(draws.x1[start:start + settings.batch],
                                                                  draws.U[start:start + settings.batch]),
                        start_H=False, p_true=model.p)
        adaptive.counts.observe_batch(part.opportunities, part.exercised)
        parts.append(part)
        history.append(adaptive.counts.p_hat.copy())
        if start + settings.batch < N:  # no re-solve after the last batch
            adaptive.episodes_ended(len(part.cost))
    return Trajectories.concatenate(parts), np.array(history)


def run_all(model: TeamModel, draws: Draws, names=STRATEGIES, solved: Solved | None = None,
            adaptive: AdaptiveSettings = AdaptiveSettings(), progress=None) -> dict[str, Trajectories]:
    """Monte Carlo of each named strategy on the same draws."""
    solved = solved or Solved(model)
    out = {}
    for name in names:
        strategy = Strategy(name)
        if strategy is Strategy.FLIPTEAM_ADAPTIVE:
            out[name], _ = simulate_adaptive(model, draws, adaptive)
        else:
            out[name] = simulate(model, policy_for(strategy, solved), draws, strategy.start_H)
        if progress:
            progress(name)
    return out
