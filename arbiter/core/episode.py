"""The account of the episodes: the cost J of eq. 5, switches, the share of steps under H, the
override opportunities and their outcomes (what eq. 24 counts), spontaneous overrides,
failsafes and the person's releases (apart from failsafes); one :class:`EpisodeAccount` per episode, and the :class:`Ledger` of them all."""

from __future__ import annotations

from collections import deque

from ..wire import protocol as P
from ..flipteam.cost import stage_cost, terminal_cost
from ..flipteam.model import TeamModel

RECENT_EPISODES = 1000  # episode summaries kept in memory (Ledger.results)


class EpisodeAccount:
    """One episode, step by step."""

    __slots__ = ("model", "J", "switches", "human_steps", "opportunity_steps", "override_steps",
                 "spontaneous", "failsafes", "release_steps")

    def __init__(self, model: TeamModel):
        self.model = model
        self.J = 0.0
        self.switches = self.human_steps = self.spontaneous = self.failsafes = 0
        self.opportunity_steps: list[int] = []
        self.override_steps: list[int] = []
        self.release_steps: list[int] = []

    def step(self, k: int, x, is_H: bool, pi_H: int, pi_A: int, next_H: bool) -> None:
        """Step k: alpha_k = H iff ``is_H``, (pi_H, pi_A) paid (eq. 5), alpha_{k+1} = H iff ``next_H``."""
        self.J += stage_cost(self.model, k, x, is_H, pi_H, pi_A)
        self.human_steps += is_H
        self.switches += next_H != is_H

    def opportunity(self, k: int, exercised: bool) -> None:
        """An override opportunity at step k (see :mod:`arbiter.flipteam.estimators`) and its outcome."""
        self.opportunity_steps.append(k)
        if exercised:
            self.override_steps.append(k)

    def close(self, x, is_H: bool) -> dict:
        """The terminal cost at x_{L+1}; the fields of the episode's summary (:class:`P.Episode`)."""
        self.J += terminal_cost(self.model, x, is_H)
        releases = {"release_steps": self.release_steps} if self.release_steps else {}  # see P.Episode
        return dict(J=self.J, switches=self.switches, human_fraction=self.human_steps / self.model.L,
                    opportunity_steps=self.opportunity_steps, override_steps=self.override_steps,
                    spontaneous=self.spontaneous, failsafes=self.failsafes, **releases)


class Ledger:
    """Every episode of the run: the most recent summaries (a long-running service must not grow
    without bound: the recording keeps them all) and running totals."""

    def __init__(self) -> None:
        self.results: deque[P.Episode] = deque(maxlen=RECENT_EPISODES)
        self.episodes_done = 0
        self.totals = {"J": 0.0, "switches": 0, "human_fraction": 0.0}

    def record(self, summary: P.Episode) -> None:
        self.results.append(summary)
        self.episodes_done += 1
        for name in self.totals:
            self.totals[name] += getattr(summary, name)
