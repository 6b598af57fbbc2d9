"""The strategies of the evaluation (paper Sec. V, plus the exact optimum and the adaptive one).

=====================  =====  ===================================================================
name                   start  policy
=====================  =====  ===================================================================
always-autonomous      A      never switch
always-human           H      never switch
performance-threshold  A      under A, attempt an override while ||x|| > 1; under H, hand off
                              once ||x|| < 1 (paper's baseline 3)
flipteam-theorem       A      Theorem 1's regimes (the paper's Flip-Team)
flipteam-state         A      Xi tables at x with Theorem 1's P
flipteam-optimal       A      Xi tables at x with the exact team-optimal value
flipteam-adaptive      A      flipteam-optimal on a learnt profile p_hat (eq. 24 across episodes),
                              re-solved after every batch of episodes; does not know p
=====================  =====  ===================================================================
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..flipteam.model import TeamModel
from ..flipteam.optimum import Optimum, solve_optimum
from ..flipteam.policy import (AlwaysPolicy, OptimalPolicy, PerformanceThresholdPolicy, Policy, StatePolicy,
                               TheoremPolicy)
from ..flipteam.propensity import EpisodeCounts
from ..flipteam.recursion import Schedule, theorem1
from .montecarlo import Draws, Trajectories, simulate

STRATEGIES = ("always-autonomous", "always-human", "performance-threshold", "flipteam-theorem",
              "flipteam-state", "flipteam-optimal", "flipteam-adaptive")
START_H = {"always-human": True}


class Solved:
    """Theorem 1's schedule and the exact optimum of one model, each solved once, when first used."""

    def __init__(self, model: TeamModel):
        self.model = model

    @cached_property
    def schedule(self) -> Schedule:
        return theorem1(self.model)

    @cached_property
    def optimum(self) -> Optimum:
        return solve_optimum(self.model)


def policy_for(name: str, solved: Solved) -> Policy:
    """The policy of a (non-adaptive) strategy."""
    m = solved.model
    if name in ("always-autonomous", "always-human"):
        return AlwaysPolicy(name)
    if name == "performance-threshold":
        return PerformanceThresholdPolicy(1.0)
    if name == "flipteam-theorem":
        return TheoremPolicy(solved.schedule)
    if name == "flipteam-state":
        return StatePolicy(m, solved.schedule)
    if name == "flipteam-optimal":
        return OptimalPolicy(m, solved.optimum)
    raise KeyError(name)


@dataclass(frozen=True)
class AdaptiveSettings:
    prior: float = 0.5  # p_hat where no opportunity has been seen yet
    prior_weight: float = 1.0  # Beta pseudo-count of the prior in eq. 24
    batch: int = 100  # episodes between re-solves
    n_directions: int = 512  # direction set of the re-solves (cheaper than the default)
    clip: float = 0.01  # p_hat is kept in [clip, 1 - clip], as the model needs p in (0, 1)


def simulate_adaptive(model: TeamModel, draws: Draws, settings: AdaptiveSettings = AdaptiveSettings()
                      ) -> tuple[Trajectories, np.ndarray]:
    """flipteam-adaptive: episodes in batches; after each batch the counts (eq. 24) update p_hat
    and the optimum is re-solved with it. Outcomes always follow the true p (the model's).
    Returns the trajectories and the p_hat profile after each batch, (batches, L)."""
    counts = EpisodeCounts(model.L, settings.prior, settings.prior_weight)
    parts, history = [], []
    N = len(draws.x1)
    for start in range(0, N, settings.batch):
        p_hat = np.clip(counts.p_hat, settings.clip, 1 - settings.clip)
        believed = model.with_p(p_hat)
        policy = OptimalPolicy(believed, solve_optimum(believed, n_directions=settings.n_directions))
        part = simulate(believed, policy, Draws(draws.x1[start:start + settings.batch],
                                                draws.U[start:start + settings.batch]),
                        start_H=False, p_true=model.p)
        counts.observe_batch(part.opportunities, part.exercised)
        parts.append(part)
        history.append(counts.p_hat.copy())
    return Trajectories.concatenate(parts), np.array(history)


def run_all(model: TeamModel, draws: Draws, names=STRATEGIES, solved: Solved | None = None,
            adaptive: AdaptiveSettings = AdaptiveSettings(), progress=None) -> dict[str, Trajectories]:
    """Monte Carlo of each named strategy on the same draws."""
    solved = solved or Solved(model)
    out = {}
    for name in names:
        if name == "flipteam-adaptive":
            out[name], _ = simulate_adaptive(model, draws, adaptive)
        else:
            out[name] = simulate(model, policy_for(name, solved), draws, START_H.get(name, False))
        if progress:
            progress(name)
    return out
