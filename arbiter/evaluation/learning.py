"""The learning arbiter offline: episodes in sequence, the learner against the oracle and the fixed
belief on the same draws (``flipteam learn``, bench/learning.py).

The learner is :class:`arbiter.flipteam.learner.AdaptiveProfile` in learning mode, the live
``--learn`` arbiter's own implementation: at each episode's start it picks a policy of a
:class:`~arbiter.flipteam.learner.PolicyGrid` from the discounted pooled posterior, flies one
episode, counts its opportunities and discounts. The *oracle* flies, in each episode, the optimum
solved for that episode's true profile; the *fixed* belief flies the optimum of the believed
model throughout. All three see the same x_1 and override uniforms (common random numbers): the
live run's draws, ``episode_x1(seed, e)`` and ``override_uniform(seed, e, k)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..flipteam.model import TeamModel
from ..flipteam.names import EPISODE_FORGETTING, FORGETTING
from ..flipteam.estimators import EpisodeCounts
from ..flipteam.learner import AdaptiveProfile, PolicyGrid, solver
from ..flipteam.names import THOMPSON_FIRST
from ..flipteam.operator_truth import OperatorTruth, override_uniform
from ..flipteam.scenario import episode_x1
from .montecarlo import Draws, simulate


@dataclass(frozen=True)
class LearnSettings:
    """The learner's settings; the defaults are the live ``ArbiterConfig``'s."""

    prior_weight: float = 1.0  # Beta pseudo-count of the believed profile
    forgetting: float = FORGETTING  # gamma: the counts of an opportunity i opportunities ago weigh gamma^i
    episode_forgetting: float = EPISODE_FORGETTING  # gamma_e: and those of e episodes ago gamma_e^e
    explore: str = THOMPSON_FIRST
    policy: str = "optimal"  # the live policy the grid is solved for (theorem, state, optimal)
    n_directions: int = 512  # direction set of the grid's and the oracle's optima
    clip: float = 0.01


def episode_draws(x1_mean, x1_cov, L: int, seed: int, episodes: int, first: int = 1) -> Draws:
    """x_1 and the operator's uniforms of episodes ``first``..``first + episodes - 1``, as the live
    arbiter (x_1) and the simulated operator (the uniforms) draw them."""
    es = range(first, first + episodes)
    x1 = np.array([episode_x1(x1_mean, x1_cov, seed, e) for e in es])
    U = np.array([[override_uniform(seed, e, k) for k in range(1, L + 1)] for e in es])
    return Draws(x1, U)


@dataclass(frozen=True, eq=False)
class LearnRun:
    """Per episode (rows from episode 1): costs of the learner, the oracle and the fixed belief,
    the true profile, the learner's estimated profile after the episode, the propensity it acted
    on and its pooled p_hat at the episode's start, its opportunities; ``p_lower``, ``p_upper`` are Theorem 2's bounds of the believed model."""

    learner: np.ndarray
    oracle: np.ndarray
    fixed: np.ndarray
    true_p: np.ndarray  # (E, L)
    p_hat: np.ndarray  # (E, L)
    acted_on: np.ndarray  # (E,)
    p_start: np.ndarray  # (E,) the pooled posterior mean at each episode's start, discounted (what the live core notes)
    opportunities: np.ndarray  # (E,)
    learnt: AdaptiveProfile | None = None  # the learner after the last episode (its counts, its grid)

    def regret(self) -> tuple[np.ndarray, np.ndarray]:
        """Cumulative regret against the oracle, of the learner and of the fixed belief."""
        return np.cumsum(self.learner - self.oracle), np.cumsum(self.fixed - self.oracle)

    def windows(self, W: int) -> list[dict]:
        out = []
        for s in range(0, len(self.learner), W):
            sl = slice(s, s + W)
            out.append({"start": s + 1, "end": min(s + W, len(self.learner)),
                        "learner": float(self.learner[sl].mean()), "oracle": float(self.oracle[sl].mean()),
                        "fixed": float(self.fixed[sl].mean()), "true_p": float(self.true_p[sl].mean()),
                        "p_hat": float(self.p_hat[sl].mean())})
        return out

    def summary(self, W: int) -> dict:
        rl, rf = self.regret()
        return {"windows": self.windows(W), "regret": {"learner": float(rl[-1]), "fixed": float(rf[-1])},
                "p_hat_final": [float(v) for v in self.p_hat[-1]]}


class Oracle:
    """The optimum of each distinct true profile, solved once (episodes that share a profile
    share it)."""

    def __init__(self, model: TeamModel, n_directions: int):
        self.model, self.solve, self._cache = model, solver("optimal", n_directions), {}

    def policy(self, p: np.ndarray):
        key = np.asarray(p, dtype=float).tobytes()
        if key not in self._cache:
            self._cache[key] = self.solve(self.model.with_p(p))
        return self._cache[key]


def _grouped(model: TeamModel, policy_of, truths: np.ndarray, draws: Draws) -> np.ndarray:
    """Costs of the episodes, each flown by ``policy_of(true profile)`` under its true profile,
    one vectorised Monte Carlo per distinct profile."""
    costs = np.empty(len(truths))
    keys: dict[bytes, list[int]] = {}
    for e, p in enumerate(truths):
        keys.setdefault(p.tobytes(), []).append(e)
    for rows in keys.values():
        idx = np.array(rows)
        p = truths[idx[0]]
        t = simulate(model, policy_of(p), Draws(draws.x1[idx], draws.U[idx]), start_H=False, p_true=p)
        costs[idx] = t.cost
    return costs


def learner(model: TeamModel, settings: LearnSettings, seed: int, grid: PolicyGrid | None = None) -> AdaptiveProfile:
    """The learner of the believed ``model`` (its profile is the Beta prior's), on ``grid``
    (default: a new one, solved on demand)."""
    grid = grid or PolicyGrid(model, solver(settings.policy, settings.n_directions), clip=settings.clip)
    counts = EpisodeCounts(model.L, model.p, settings.prior_weight, settings.forgetting, settings.episode_forgetting)
    return AdaptiveProfile(model, grid.solve, 1, counts, settings.clip, grid=grid, explore=settings.explore,
                           seed=seed)


def run_learning(model: TeamModel, truth: OperatorTruth, draws: Draws, seed: int,
                 settings: LearnSettings = LearnSettings(), grid: PolicyGrid | None = None,
                 progress=None, baselines: bool = True) -> LearnRun:
    """Episodes 1..len(draws) in sequence. ``model`` is the believed one; ``truth`` the operator's
    true propensity per episode; ``seed`` the learner's (the Thompson draws). ``baselines`` False
    skips the oracle and the fixed belief (their costs are then NaN)."""
    E, L = draws.U.shape
    ad = learner(model, settings, seed, grid)
    truths = np.array([truth.at(e) for e in range(1, E + 1)])
    cost = np.empty(E)
    p_hat = np.empty((E, L))
    acted = np.empty(E)
    p_start = np.empty(E)
    opp = np.empty(E, dtype=np.int64)
    for i in range(E):
        ad.begin_episode(i + 1)
        p_start[i], acted[i] = ad.p_hat, ad.acted_on
        t = simulate(ad.believed, ad.policy, Draws(draws.x1[i:i + 1], draws.U[i:i + 1]), start_H=False,
                     p_true=truths[i])
        ad.counts.observe_batch(t.opportunities, t.exercised)
        ad.episodes_ended(1)
        cost[i], p_hat[i], opp[i] = t.cost[0], ad.profile(), t.opportunities.sum()
        if progress is not None:
            progress("learner", i + 1, E)
    if baselines:
        oracle = Oracle(model, settings.n_directions)
        fixed_policy = ad.grid.policy(ad.grid.index(0.0))  # type: ignore[union-attr]
        oracle_cost = _grouped(model, oracle.policy, truths, draws)
        fixed_cost = _grouped(model, lambda p: fixed_policy, truths, draws)
    else:
        oracle_cost = fixed_cost = np.full(E, np.nan)
    return LearnRun(cost, oracle_cost, fixed_cost, truths, p_hat, acted, p_start, opp, ad)


def learning_figures(run: LearnRun, p_lower: np.ndarray, p_upper: np.ndarray, out) -> None:
    """``p_hat.png``: the learner's p_hat and the true p per episode (means over k) with Theorem 2's
    p_lower, p_upper of the believed model; ``regret.png``: the cumulative regret of the learner and
    of the fixed belief."""
    from pathlib import Path

    from .plots import _pyplot

    plt = _pyplot()
    out = Path(out)
    e = np.arange(1, len(run.learner) + 1)
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(e, run.true_p.mean(axis=1), color="k", label="true p")
    ax.plot(e, run.p_hat.mean(axis=1), color="#dd8452", label="p_hat (learner)")
    ax.axhline(float(np.mean(p_lower)), color="#4c72b0", ls="--", label="p_lower")
    ax.axhline(float(np.mean(p_upper)), color="#c44e52", ls=":", label="p_upper")
    ax.set_xlabel("episode")
    ax.set_ylabel("propensity (mean over k)")
    ax.set_ylim(0, 1)
    ax.legend(loc="best")
    fig.tight_layout()
    fig.savefig(out / "p_hat.png", dpi=120)
    plt.close(fig)
    rl, rf = run.regret()
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(e, rl, label="learner")
    ax.plot(e, rf, label="fixed belief")
    ax.set_xlabel("episode")
    ax.set_ylabel("cumulative regret (cost - oracle's)")
    ax.legend(loc="best")
    fig.tight_layout()
    fig.savefig(out / "regret.png", dpi=120)
    plt.close(fig)
