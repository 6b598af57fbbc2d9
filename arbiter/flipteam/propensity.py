"""Online estimates of the override propensity p_k (paper Sec. IV-B).

What counts. An *opportunity* at step k is a step where autonomy holds authority (alpha_k = A),
autonomy does not request a handoff (pi_A = 0) and the team policy calls for an override
(pi_H = 1): exactly the (1, 0) entry of eq. 4, whose outcome is a Bernoulli(p_k) draw. The
*outcome* is whether the override was exercised (authority passed to H). The paper's N_k counts
every step with alpha_k = A and pi_A = 0; counting the steps where the policy said "retain" too
would bias the estimate down by the share of such steps, since an operator who follows the team
policy does not override there. Overrides the policy did not call for (spontaneous) are not
opportunities; the live service counts them apart.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from .arithmetic import mean, total
from .names import EPISODE_FORGETTING, EXPLORATIONS, FORGETTING, GREEDY, OPTIMISTIC, THOMPSON, THOMPSON_FIRST, UCB  # noqa: F401 (re-exported)
from .model import TeamModel
from .policy import Policy


class EpisodeCounts:
    """Per-step counts over episodes, eq. 24: ``p_hat_k = sum_i M_k^(i) / sum_i N_k^(i)``.

    ``prior`` (a number or a profile) is returned where N_k = 0; with ``prior_weight`` w > 0 the
    estimate is ``(M_k + w prior_k) / (N_k + w)`` (a Beta prior), which is eq. 24 for w = 0.

    ``forgetting`` gamma in (0, 1]: before each opportunity is counted the counts are discounted,
    ``N_k <- gamma N_k``, ``M_k <- gamma M_k`` (every k), so that an opportunity i opportunities ago
    weighs gamma^i: eq. 25's exponential smoothing (updated at each opportunity only), carried
    across episodes (docs/mathematics.md, "Learning the operator"). Where no override is called
    for nothing is forgotten: a policy that stops asking keeps what it knew. gamma = 1 is eq. 24
    (the counts stay whole numbers, held as floats).

    ``episode_forgetting`` gamma_e in (0, 1]: at each episode's start (:meth:`new_episode`) every
    count is discounted once more, whether or not the episode brings an opportunity: what was seen
    e episodes ago weighs gamma_e^e. Without it, a policy that stops asking keeps what it knew
    for ever, and a propensity that rises meanwhile is never seen; with it the counts fall back
    towards the prior, the posterior widens and the exploration resumes (docs/mathematics.md,
    "Noticing a propensity that rises")."""

    def __init__(self, L: int, prior=0.5, prior_weight: float = 0.0, forgetting: float = 1.0,
                 episode_forgetting: float = 1.0):
        for name, g in (("forgetting factor", forgetting), ("forgetting factor per episode", episode_forgetting)):
            if not 0.0 < g <= 1.0:
                raise ValueError(f"{name}: must lie in (0, 1], got {g}")
        self.N = np.zeros(L)
        self.M = np.zeros(L)
        self.prior = np.broadcast_to(np.asarray(prior, dtype=float), (L,)).copy()
        self.prior_weight = float(prior_weight)
        self.forgetting = float(forgetting)
        self.episode_forgetting = float(episode_forgetting)
        self.W2 = 0.0  # sum of the squared weights of the pooled opportunities (their effective number)

    def _discount(self, g: float) -> None:
        if g != 1.0:
            self.N *= g
            self.M *= g
            self.W2 *= g * g

    def new_episode(self) -> None:
        """An episode begins: the counts are discounted by gamma_e (time passes)."""
        self._discount(self.episode_forgetting)

    def observe(self, k: int, exercised: bool) -> None:
        """One opportunity at step k (1-based) and its outcome."""
        self._discount(self.forgetting)
        self.N[k - 1] += 1
        self.M[k - 1] += bool(exercised)
        self.W2 += 1.0

    def observe_batch(self, opportunities: np.ndarray, exercised: np.ndarray) -> None:
        """Boolean arrays (episodes, L): opportunities and outcomes of a batch of episodes (with
        forgetting, one at a time in episode and step order, as live)."""
        if self.forgetting != 1.0:
            for row, ex in zip(opportunities, exercised):
                for i in np.flatnonzero(row):
                    self.observe(int(i) + 1, bool(ex[i]))
            return
        self.N += opportunities.sum(axis=0)
        self.M += (opportunities & exercised).sum(axis=0)
        self.W2 += float(opportunities.sum())

    @property
    def effective(self) -> float:
        """Kish's effective number of pooled opportunities, ``(sum N_k)^2 / sum of squared weights``
        (the plain count for gamma = 1): what a Hoeffding bound on the pooled rate may use."""
        n = total(self.N.tolist())
        return n * n / self.W2 if self.W2 > 0 else 0.0

    @property
    def p_hat(self) -> np.ndarray:
        w = self.prior_weight
        with np.errstate(invalid="ignore", divide="ignore"):
            est = (self.M + w * self.prior) / (self.N + w)
        return np.where(self.N + w > 0, est, self.prior)

    def beta(self) -> tuple[float, float]:
        """The pooled Beta posterior (a, b) of the rate at which called-for overrides are
        exercised: prior Beta(w mean(prior), w (1 - mean(prior))) updated by the (discounted)
        counts of every step, ``a = w prior_bar + sum M_k``, ``b = w (1 - prior_bar) + sum (N_k - M_k)``."""
        # Sums in flipteam.arithmetic, not numpy's (their order, and so their last bit, varies by
        # machine): the live learner's choice of a policy reads them.
        w, bar = self.prior_weight, mean(self.prior.tolist())
        m, n = total(self.M.tolist()), total(self.N.tolist())
        return w * bar + m, w * (1.0 - bar) + n - m

    def believed_rate(self) -> float:
        """The rate the prior profile predicts at the same opportunities, weighted alike:
        ``(w prior_bar + sum N_k prior_k) / (w + sum N_k)`` (the prior's mean where nothing was seen)."""
        w = self.prior_weight
        N, prior = self.N.tolist(), self.prior.tolist()
        n = total(N) + w
        if not n > 0:
            return mean(prior)
        return (w * mean(prior) + total(a * b for a, b in zip(N, prior))) / n


def pooled(N, M, prior: float | None = None, prior_weight: float = 0.0) -> float | None:
    """Eq. 24 pooled over a set of steps: ``(sum M_k + w prior) / (sum N_k + w)``, in [0, 1];
    ``prior`` where there is nothing to pool (no opportunity and w = 0). The arbiter starts each
    episode's eq. 25 estimate from it; the demo reports it for each level of the true p."""
    w = float(prior_weight)
    n = total(N.tolist() if isinstance(N, np.ndarray) else N) + w  # not numpy's sum: see EpisodeCounts.beta
    if not n > 0:
        return prior
    m = total(M.tolist() if isinstance(M, np.ndarray) else M)
    return min(max((m + w * (prior or 0.0)) / n, 0.0), 1.0)  # np.clip's value, a float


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


class SmoothedPropensity:
    """Exponential smoothing within an episode, eq. 25:
    ``p_hat <- lam p_hat + (1 - lam) 1{override exercised}``, updated at each opportunity only
    (updating at every step would decay the estimate whenever the policy says retain)."""

    def __init__(self, lam: float = 0.9, p0: float = 0.5):
        if not 0.0 < lam < 1.0:
            raise ValueError(f"lambda: must lie in (0, 1), got {lam}")
        self.lam = float(lam)
        self.p_hat = float(p0)

    def update(self, exercised: bool) -> float:
        self.p_hat = self.lam * self.p_hat + (1.0 - self.lam) * float(bool(exercised))
        return self.p_hat


ANTICIPATE, STATE_DEPENDENT, ALERT = "anticipate-override", "state-dependent", "alert"


def decision_rule(p_hat: float, p_lower: float, p_upper: float) -> str:
    """The paper's rule (Sec. IV-B): anticipate an override if p_hat >= p_upper; it depends on the
    state if p_lower <= p_hat < p_upper; below p_lower do not rely on the human: alert."""
    if p_hat >= p_upper:
        return ANTICIPATE
    if p_hat >= p_lower:
        return STATE_DEPENDENT
    return ALERT


# ---------------------------------------------------------------------------------------------
# The simulated operator's TRUE propensity: read by the simulated operator and the offline
# evaluation, never by the arbiter (which only sees the overrides).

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
