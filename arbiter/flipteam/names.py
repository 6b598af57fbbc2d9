"""The strategies' names: :class:`Strategy` for the evaluation, :data:`LivePolicy` for the live
arbiter (``--policy optimal``), derived from it so that each name is written once.

Kept apart from :mod:`.strategies` (which builds the policies and imports the solvers) so that a
command line can offer the names as choices without importing numpy or scipy.
"""

from __future__ import annotations

from enum import StrEnum

_LIVE_PREFIX = "flipteam-"


class Strategy(StrEnum):
    ALWAYS_AUTONOMOUS = "always-autonomous"
    ALWAYS_HUMAN = "always-human"
    PERFORMANCE_THRESHOLD = "performance-threshold"
    FLIPTEAM_THEOREM = "flipteam-theorem"
    FLIPTEAM_STATE = "flipteam-state"
    FLIPTEAM_OPTIMAL = "flipteam-optimal"
    FLIPTEAM_ADAPTIVE = "flipteam-adaptive"

    @property
    def start_H(self) -> bool:
        """alpha_1 = H (only always-human starts with the human)."""
        return self is Strategy.ALWAYS_HUMAN

    @property
    def live(self) -> str | None:
        """The live arbiter's name of a Flip-Team policy (``optimal`` ...); None for the others
        (the baselines, and flipteam-adaptive: live, adaptation is a switch on any policy)."""
        if self.startswith(_LIVE_PREFIX) and self is not Strategy.FLIPTEAM_ADAPTIVE:
            return self.value.removeprefix(_LIVE_PREFIX)
        return None


#: The policies the live arbiter runs, ``theorem``, ``state``, ``optimal`` (its ``--policy``, the
#: ``policy`` of :class:`arbiter.core.arbitration.ArbiterConfig`, the demo's list).
LivePolicy = StrEnum("LivePolicy", [(s.live.upper(), s.live) for s in Strategy if s.live is not None])
LivePolicy.__doc__ = "A live Flip-Team policy: a :class:`Strategy` of the arbiter, by its short name."
LivePolicy.strategy = property(lambda self: Strategy(_LIVE_PREFIX + self.value))  # type: ignore[attr-defined]
LivePolicy.__module__ = __name__


#: The exploration rules of the learning arbiter (docs/mathematics.md, "Learning the operator"),
#: the first the default (``--explore``).
THOMPSON_FIRST, THOMPSON, OPTIMISTIC, UCB, GREEDY = "thompson-first", "thompson", "optimistic", "ucb", "greedy"
EXPLORATIONS = (THOMPSON_FIRST, THOMPSON, OPTIMISTIC, UCB, GREEDY)

#: The learner's discounts of its Beta counts (docs/mathematics.md): gamma per opportunity
#: (``--forgetting``) and gamma_e per episode (``--episode-forgetting``), the defaults of the live
#: arbiter, of ``flipteam learn`` and of the offline learner alike.
FORGETTING = 0.98
EPISODE_FORGETTING = 0.997
