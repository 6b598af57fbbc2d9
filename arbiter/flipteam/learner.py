"""The learner of the operator's propensity (paper Sec. IV-B; docs/mathematics.md, "Learning the
operator"): the family of policies it chooses among (:class:`PolicyGrid`, the belief shifted in
log-odds), the exploration rules that pick a propensity from eq. 24's pooled Beta posterior
(:func:`exploration_draw`) and the adaptive strategy that flies the chosen policy
(:class:`AdaptiveProfile`, also the re-solving ``flipteam-adaptive``). The counts it learns from
are :mod:`.estimators`'."""

from __future__ import annotations

from typing import Callable

import numpy as np

from .arithmetic import total
from .estimators import EpisodeCounts
from .model import TeamModel
from .names import EXPLORATIONS, GREEDY, OPTIMISTIC, THOMPSON, THOMPSON_FIRST, UCB
from .policy import Policy


#: The log-odds shifts theta of the policy grid (see :class:`PolicyGrid`): 0 (the belief itself)
#: and steps of 0.25 to +-6, enough to take any believed p_k in [0.01, 0.99] to near 0 or 1.
THETAS = np.round(np.arange(-24, 25) * 0.25, 2)

#: The credible level of the upper credible bound rule.
UCB_LEVEL = 0.9
#: thompson-first: Thompson sampling until the discounted opportunities (sum N_k) reach this, then
#: the posterior mean.
EVIDENCE = 10.0


def _logit(p):
    return np.log(p) - np.log1p(-p)


def shifted(p, theta: float, clip: float = 0.01) -> np.ndarray:
    """The profile p shifted by theta in log-odds, ``sigma(logit p_k + theta)``, kept in
    [clip, 1 - clip]; theta = 0 returns p itself (no rounding through the logit)."""
    p = np.asarray(p, dtype=float)
    if theta == 0:
        return p.copy()
    return np.clip(1.0 / (1.0 + np.exp(-(_logit(p) + theta))), clip, 1 - clip)


def solver(name: str, n_directions: int | None = None) -> Callable[[TeamModel], Policy]:
    """``model -> policy`` of the live policy ``name`` (``theorem``, ``state``, ``optimal``), the
    optimum solved on ``n_directions`` (default: the optimum's own): the grid's solver, one for
    the offline learner and the live arbiter so that both fly the same policies."""
    from .optimum import solve_optimum
    from .policy import OptimalPolicy
    from .strategies import make_policy

    if name == "optimal":
        return lambda model: OptimalPolicy(model, solve_optimum(model, n_directions=n_directions))
    return lambda model: make_policy(name, model)


class PolicyGrid:
    """The family of policies the learner chooses among, solved ahead (never in an event
    handler): the policy of the believed model with its profile shifted by each theta of
    ``thetas`` in log-odds (:func:`shifted`). The family keeps the belief's shape over k (the
    paper's profile has three phases) and moves its level; theta = 0 is the belief itself.

    Immutable once solved, so every vehicle of a fleet shares one. Offline, :meth:`policy` solves
    a point when first used; live, :meth:`solve_all` solves every point before the first event
    (the solve is deterministic: the same policies either way)."""

    def __init__(self, model: TeamModel, solve: Callable[[TeamModel], Policy], thetas=THETAS, clip: float = 0.01):
        self.thetas = np.asarray(thetas, dtype=float)
        if self.thetas.ndim != 1 or not np.any(self.thetas == 0) or np.any(np.diff(self.thetas) <= 0):
            raise ValueError("policy grid: thetas must increase and include 0 (the belief)")
        self.model, self.solve, self.clip = model, solve, clip
        self.models = [model if t == 0 else model.with_p(shifted(model.p, t, clip)) for t in self.thetas]
        self._policies: list[Policy | None] = [None] * len(self.thetas)
        # The midpoints between neighbouring thetas as odds ratios, exp((theta_i + theta_{i+1}) / 2):
        # :meth:`nearest` compares an odds ratio with them, in * and / only (no log at decision time).
        self.odds_bounds = np.exp((self.thetas[:-1] + self.thetas[1:]) / 2).tolist()

    @classmethod
    def restored(cls, model: TeamModel, thetas, profiles, odds_bounds, policies: list[Policy], clip: float) -> "PolicyGrid":
        """The grid of recorded data (the shifted profiles, the bounds and the solved policies),
        not solved again: see :mod:`.tables`."""
        grid = cls.__new__(cls)
        grid.thetas, grid.model, grid.solve, grid.clip = np.asarray(thetas, dtype=float), model, None, clip
        grid.models = [model.with_p(p) for p in profiles]
        grid._policies = list(policies)
        grid.odds_bounds = list(odds_bounds)
        return grid

    def __len__(self) -> int:
        return len(self.thetas)

    def index(self, theta: float) -> int:
        """The grid point nearest theta (beyond the ends, the end)."""
        return int(np.argmin(np.abs(self.thetas - theta)))

    def nearest(self, q: float, r: float) -> int:
        """The grid point nearest the log-odds shift from rate r to rate q, ``logit q - logit r``
        (:meth:`index` of it), found as the number of midpoints below the odds ratio
        ``q (1 - r) / ((1 - q) r)``: the same point but at a midpoint itself (where it takes the
        lower one, as :meth:`index` does), and the same bits on every machine."""
        ratio = (q * (1.0 - r)) / ((1.0 - q) * r)
        return sum(ratio > b for b in self.odds_bounds)

    def policy(self, i: int) -> Policy:
        if self._policies[i] is None:
            self._policies[i] = self.solve(self.models[i])
        return self._policies[i]  # type: ignore[return-value]

    def solve_all(self) -> "PolicyGrid":
        for i in range(len(self)):
            self.policy(i)
        return self

    @property
    def solved(self) -> int:
        return sum(p is not None for p in self._policies)


def exploration_draw(rule: str, a: float, b: float, seed: int, episode: int, evidence: float = 0.0) -> float:
    """The propensity the learner acts on in ``episode``, from the pooled posterior Beta(a, b):
    Thompson sampling (a draw), the upper credible bound (the UCB_LEVEL quantile) or greedy (the
    posterior mean); ``thompson-first`` is Thompson while ``evidence`` (the discounted number of
    opportunities, sum N_k) is below EVIDENCE, the posterior mean from then on (opportunities
    alone never take the evidence back below it: each adds 1, and gamma EVIDENCE + 1 >= EVIDENCE
    for gamma >= 0.9; the per-episode discount does, when nothing is asked for long enough, and
    Thompson sampling then resumes); ``optimistic`` is Thompson's draw where it lies above the mean, the mean
    otherwise (optimistic Bayesian sampling, May et al. 2012). The Thompson draw comes from ``default_rng([seed, episode, 0])``: a function
    of the seed and the episode only, so the live arbiter, replay and the offline learner draw
    alike (the simulated operator's draws are ``[seed, episode, k]`` with k >= 1: another stream)."""
    if rule == THOMPSON_FIRST:
        rule = THOMPSON if evidence < EVIDENCE else GREEDY
    if rule in (THOMPSON, OPTIMISTIC):
        draw = float(np.random.default_rng([int(seed), int(episode), 0]).beta(a, b))
        return draw if rule == THOMPSON else max(draw, a / (a + b))
    if rule == UCB:
        from scipy.stats import beta

        return float(beta.ppf(UCB_LEVEL, a, b))
    if rule == GREEDY:
        return a / (a + b)
    raise ValueError(f"exploration: expected one of {', '.join(EXPLORATIONS)}, got {rule!r}")


class AdaptiveProfile:
    """The adaptive strategy: decide on the learnt profile instead of the model's p; outcomes
    follow the true p. One implementation for the offline evaluation and the live arbiter, in
    two modes.

    Re-solving (``grid`` None: ``flipteam-adaptive`` offline in batches, the live ``--adaptive``):
    ``counts`` are the eq. 24 counts, ``believed`` the model with p = p_hat clipped to
    [clip, 1 - clip] (the model needs p in (0, 1)), ``policy`` ``solve(believed)``, solved at the
    start and after each ``every`` episodes.

    Learning (``grid`` a :class:`PolicyGrid`: ``flipteam learn``, the live ``--learn``): ``counts``
    are discounted at each opportunity (forgetting factor) with the believed profile as their Beta prior; at the start
    of each episode (:meth:`begin_episode`) the rule ``explore`` picks a propensity from the pooled
    posterior, and the policy is the grid's nearest to it: nothing is solved (``solve`` and
    ``every`` are unused). See docs/mathematics.md, "Learning the operator"."""

    def __init__(self, model: TeamModel, solve: Callable[[TeamModel], Policy], every: int,
                 counts: EpisodeCounts, clip: float = 0.01, grid: PolicyGrid | None = None,
                 explore: str = THOMPSON_FIRST, seed: int = 0, draw: Callable[..., float] = exploration_draw):
        """``draw``: :func:`exploration_draw` or what gives its values (the live arbiter's records
        them: its Beta draw and quantile use the C library's log and exp)."""
        if every < 1:
            raise ValueError(f"episodes between re-solves: must be >= 1, got {every}")
        if explore not in EXPLORATIONS:
            raise ValueError(f"exploration: expected one of {', '.join(EXPLORATIONS)}, got {explore!r}")
        self.model, self.solve, self.every, self.counts, self.clip = model, solve, int(every), counts, clip
        self.grid, self.explore, self.seed, self.draw = grid, explore, int(seed), draw
        self.episodes = 0
        if grid is None:
            self.believed = self.learnt()
            self.policy = solve(self.believed)
        else:
            self.acted_on = self.p_hat  # the propensity the current episode's policy is chosen for
            self.index = int(np.flatnonzero(grid.thetas == 0)[0])  # the belief itself
            self.believed, self.policy = grid.models[self.index], grid.policy(self.index)

    # -- learning mode ------------------------------------------------------------------------

    @property
    def p_hat(self) -> float:
        """The pooled posterior mean ``a / (a + b)`` (learning mode)."""
        a, b = self.counts.beta()
        return a / (a + b)

    def theta_of(self, p: float) -> float:
        """The log-odds shift that takes the prior profile's rate at the opportunities seen
        (:meth:`EpisodeCounts.believed_rate`) to the pooled rate p."""
        q = float(np.clip(p, self.clip, 1 - self.clip))
        r = float(np.clip(self.counts.believed_rate(), self.clip, 1 - self.clip))
        return float(_logit(q) - _logit(r))

    @property
    def theta_hat(self) -> float:
        return self.theta_of(self.p_hat)

    def profile(self) -> np.ndarray:
        """The estimated profile p_hat_k: the prior profile shifted by theta_hat."""
        return shifted(self.counts.prior, self.theta_hat, self.clip)

    def _choose(self, p: float) -> None:
        """The grid's policy for the propensity p: the point nearest :meth:`theta_of` p."""
        q = min(max(p, self.clip), 1 - self.clip)
        r = min(max(self.counts.believed_rate(), self.clip), 1 - self.clip)
        self.index = self.grid.nearest(q, r)  # type: ignore[union-attr]
        self.believed = self.grid.models[self.index]  # type: ignore[union-attr]
        self.policy = self.grid.policy(self.index)  # type: ignore[union-attr]

    def begin_episode(self, episode: int) -> None:
        """Choose the policy of ``episode`` (learning mode; nothing in re-solving mode)."""
        if self.grid is None:
            return
        self.counts.new_episode()
        a, b = self.counts.beta()
        self.acted_on = float(self.draw(self.explore, a, b, self.seed, episode, total(self.counts.N.tolist())))
        self._choose(self.acted_on)

    # -- both ---------------------------------------------------------------------------------

    def learnt(self) -> TeamModel:
        """The model with the learnt profile: p = p_hat (eq. 24), clipped."""
        return self.model.with_p(np.clip(self.counts.p_hat, self.clip, 1 - self.clip))

    def episodes_ended(self, n: int = 1) -> bool:
        """``n`` more episodes are counted; re-solve if a batch is complete (True if so). In
        learning mode nothing is solved (False): the next episode picks from the grid."""
        self.episodes += n
        if self.grid is not None:
            return False
        if self.episodes % self.every:
            return False
        self.believed = self.learnt()
        self.policy = self.solve(self.believed)
        return True
