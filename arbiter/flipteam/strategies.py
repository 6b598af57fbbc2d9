"""The strategies by name, and the policy of each: one :class:`Strategy` enum for every caller.

The evaluation compares all of them (paper Sec. V, plus the exact optimum and the adaptive one);
the live arbiter runs the three Flip-Team policies, named without the prefix (``--policy
optimal``): :data:`LivePolicy`. Both enums are in :mod:`.names` (no numpy, no scipy: a command
line can offer the names without importing the solvers).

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

from functools import cached_property

from .model import TeamModel
from .names import LivePolicy, Strategy
from .optimum import Optimum, solve_optimum
from .policy import AlwaysPolicy, OptimalPolicy, PerformanceThresholdPolicy, Policy, StatePolicy, TheoremPolicy
from .recursion import Schedule, theorem1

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
    strategy = Strategy(name)  # ValueError for an unknown name
    m = solved.model
    if strategy in (Strategy.ALWAYS_AUTONOMOUS, Strategy.ALWAYS_HUMAN):
        return AlwaysPolicy(strategy.value)
    if strategy is Strategy.PERFORMANCE_THRESHOLD:
        return PerformanceThresholdPolicy(1.0)
    if strategy is Strategy.FLIPTEAM_THEOREM:
        return TheoremPolicy(solved.schedule)
    if strategy is Strategy.FLIPTEAM_STATE:
        return StatePolicy(m, solved.schedule)
    if strategy is Strategy.FLIPTEAM_OPTIMAL:
        return OptimalPolicy(m, solved.optimum)
    raise KeyError(name)  # flipteam-adaptive: see .propensity.AdaptiveProfile


def make_policy(name: str, model: TeamModel) -> Policy:
    """The live policy ``theorem``, ``state`` or ``optimal`` (a :data:`LivePolicy`) of ``model``."""
    return policy_for(LivePolicy(name).strategy, Solved(model))
