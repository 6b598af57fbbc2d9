"""The simulated operator's TRUE propensity p_k (the p of eq. 4's Bernoulli draw), episode by episode,
and its drifts: read by the simulated operator and the offline evaluation, never by the arbiter
(which only sees the overrides, and estimates p_k by :mod:`.estimators`)."""

from __future__ import annotations

import numpy as np


DRIFTS = ("linear", "exp", "step")


def override_uniform(seed: int, episode: int, k: int) -> float:
    """The simulated operator's one U(0, 1) draw of step k in ``episode``: an override called for
    there is exercised iff it is below p_k (``operator_sim.human.HumanModel.uniform``; the offline
    learner replays the same draws)."""
    return float(np.random.default_rng([int(seed), int(episode), int(k)]).random())


class OperatorTruth:
    """The true propensity of a simulated operator, episode by episode: ``p`` (L,) at episode 1
    and an optional drift towards ``end``:

    * ``linear:END:E``: linearly from p at episode 1 to END at episode E, then END;
    * ``exp:END:TAU``: ``END + (p - END) exp(-(e - 1) / TAU)``, an exponential decline (or rise);
    * ``step:END:E``: p before episode E, END from E on.

    A per-k profile drifts every step towards the same END. :meth:`parse` reads a SPEC and
    raises ValueError with one line naming the problem."""

    def __init__(self, p, drift: tuple[str, float, float] | None = None):
        self.p = np.asarray(p, dtype=float)
        self.drift = drift

    @staticmethod
    def parse_drift(spec: str) -> tuple[str, float, float]:
        parts = spec.split(":")
        if len(parts) != 3 or parts[0] not in DRIFTS:
            raise ValueError(f"drift {spec!r}: expected linear:END:EPISODE, exp:END:TAU or step:END:EPISODE")
        kind = parts[0]
        try:
            end, x = float(parts[1]), float(parts[2])
        except ValueError:
            raise ValueError(f"drift {spec!r}: END and the third field must be numbers") from None
        if not (np.isfinite(end) and 0.0 < end < 1.0):
            raise ValueError(f"drift {spec!r}: END {parts[1]} outside (0, 1)")
        if kind == "exp":
            if not (np.isfinite(x) and x > 0):
                raise ValueError(f"drift {spec!r}: TAU must be a positive number of episodes")
        elif not (x == int(x) and x >= 1 if np.isfinite(x) else False):
            raise ValueError(f"drift {spec!r}: EPISODE must be a whole number >= 1")
        return kind, end, x

    def fraction(self, episode: int) -> float:
        """How far episode ``episode`` (from 1) has moved from p (0) to END (1)."""
        if self.drift is None:
            return 0.0
        kind, _, x = self.drift
        if kind == "linear":
            return 1.0 if x <= 1 else float(min(max((episode - 1) / (x - 1), 0.0), 1.0))
        if kind == "exp":
            return float(1.0 - np.exp(-(episode - 1) / x))
        return 1.0 if episode >= x else 0.0

    def at(self, episode: int) -> np.ndarray:
        """The true profile p_k of ``episode`` (from 1), shape (L,)."""
        if self.drift is None:
            return self.p
        end = self.drift[1]
        return self.p + (end - self.p) * self.fraction(episode)
