"""One person, many vehicles, offline (issue 26): the fleet Monte Carlo and the exact fleet optimum.

A fleet episode is N vehicles of one model, each from its own x_1, stepping together k = 1..L,
with one person (:mod:`arbiter.flipteam.person`: its model, the choice rule, the rules). The
draws are :func:`.montecarlo.draw`'s for T N trajectories: vehicle j of episode t is row
t N + j, its override at step k exercised iff ``U[t N + j, k-1] < p_k`` (when the person
considers it), so every policy, the ideal one included, sees the same x_1 and the same draws.

* :func:`ideal`: a person per vehicle: :func:`.montecarlo.simulate` of the single-vehicle policy
  on the T N trajectories (a lower bound, docs/mathematics.md).
* :func:`simulate_fleet`: one person under ``blind``, ``aware`` or ``aware-keep``, vectorised
  over the T episodes; :func:`simulate_fleet_loop` is the same with the per-step functions of
  :mod:`..flipteam.person` (the live core's path), the reference the tests hold it to.
* :func:`fleet_optimum`: N = 2, the exact fleet optimum by dynamic programming over every pair of
  authority sequences (``exact.tree_levels`` per vehicle), and its policy run on the same draws.

The invariant (never H on two vehicles of the person) is checked at every step of every episode
(:class:`InvariantError`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..flipteam.cost import stage_cost, terminal_cost
from ..flipteam.model import ModelError, TeamModel
from ..flipteam.person import AWARE, BLIND, RULES, Autonomy, InvariantError, PersonState, decide, request, resolve
from ..flipteam.policy import TablePolicy
from ..flipteam.regime import PI_A, PI_H, Regime
from ..flipteam.value import outer_flat, quad
from .exact import tree_levels
from .montecarlo import Draws, simulate, stage_costs, terminal_costs

RETAIN, OVERRIDE, HANDOFF = Regime.RETAIN, Regime.OVERRIDE, Regime.HANDOFF

#: The exact fleet optimum's horizon limit (N = 2): 4^L joint nodes at the last depth.
MAX_FLEET_EXACT_HORIZON = 10

#: The 95 % normal quantile of the confidence half-widths.
Z95 = 1.959963984540054


@dataclass(frozen=True, eq=False)
class FleetRun:
    """Per vehicle-episode results, (T, N): J (eq. 5), switches, the share of steps under H, the
    calls that found the person busy; ``H_count`` the most vehicles under H at any step of each
    episode (the invariant: at most 1 for one person)."""

    cost: np.ndarray
    switches: np.ndarray
    human: np.ndarray
    contention: np.ndarray
    H_count: np.ndarray

    def summary(self) -> dict:
        """The CLI's figures: the mean J per vehicle-episode and its 95 % half-width (the
        episodes are the independent samples: the fleet's mean per episode; None for one episode),
        the means of the switches, the share under H and the contention per vehicle-episode."""
        per_episode = self.cost.mean(axis=1)
        T = len(per_episode)
        ci = Z95 * float(per_episode.std(ddof=1)) / np.sqrt(T) if T > 1 else None
        return {"J": float(per_episode.mean()), "ci": ci, "switches": float(self.switches.mean()),
                "human_share": float(self.human.mean()), "contention": float(self.contention.mean())}


def fleet_draws(T: int, N: int, L: int, mean, cov, seed: int) -> Draws:
    """Draws for T fleet episodes of N vehicles: :func:`.montecarlo.draw` of T N trajectories."""
    from .montecarlo import draw

    return draw(T * N, L, mean, cov, seed)


def _exercised(model: TeamModel, draws: Draws, N: int) -> np.ndarray:
    """(T, N, L): the person exercises vehicle j's override of step k when considered."""
    U = draws.U.reshape(-1, N, draws.U.shape[1])
    return U < model.p[None, None, :U.shape[2]]


def ideal(model: TeamModel, policy: TablePolicy, draws: Draws, N: int) -> FleetRun:
    """A person per vehicle: each vehicle its own single-vehicle policy, unconstrained."""
    t = simulate(model, policy, draws, start_H=False)
    shape = (-1, N)
    return FleetRun(t.cost.reshape(shape), t.switches.reshape(shape), t.human_fraction.reshape(shape),
                    np.zeros(t.cost.shape).reshape(shape), t.is_H.max(axis=1).reshape(shape).astype(int))


def _check(is_H: np.ndarray, flying: np.ndarray, k: int) -> None:
    """The invariant on a batch (T, N): at most one vehicle under H, and it is the one the person flies."""
    count = is_H.sum(axis=1)
    held = np.where(count > 0, is_H.argmax(axis=1), -1)
    bad = np.flatnonzero((count > 1) | (held != flying))
    if bad.size:
        t = int(bad[0])
        raise InvariantError(f"one person: authority H on vehicles {np.flatnonzero(is_H[t]).tolist()} of episode {t} "
                             f"at step {k} (the person flies {int(flying[t])})")


def _pick(candidates: np.ndarray, value: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The person's choice rule on a batch: (whether any, the first vehicle of largest value)."""
    return candidates.any(axis=1), np.where(candidates, value, -np.inf).argmax(axis=1)


def _requests(model: TeamModel, policy: TablePolicy, W: np.ndarray, k: int, X: np.ndarray, is_H: np.ndarray,
              switch: int, arrivals: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`..flipteam.person.request`'s value, saving and arrival for a batch of states."""
    i = k - 1
    table_H, table_A = policy.tables(k, X)
    XX = outer_flat(X)
    w, h, a = quad(W[i], XX), quad(model.H[i], XX), quad(model.A[i], XX)
    best = np.minimum(table_A[:, 1], table_A[:, 2])
    value = np.where(is_H, ((w + h) + a) - table_H[:, 0], w - best)
    saving = np.where(is_H, table_H[:, 1] - table_H[:, 0], table_A[:, 0] - best)
    arrival = np.full(len(X), -np.inf)
    if arrivals and k + switch <= model.L:
        Y = X
        for j in range(i, i + switch):
            Y = Y @ model.Ct[j].T
        _, later = policy.tables(k + switch, Y)
        arrival = np.where(is_H, -np.inf, later[:, 0] - np.minimum(later[:, 1], later[:, 2]))
    return value, saving, arrival


def simulate_fleet(model: TeamModel, policy: TablePolicy, draws: Draws, N: int, rule: str, switch: int) -> FleetRun:
    """One person for the N vehicles of each of T episodes, under ``rule``: the batch form of
    :func:`..flipteam.person.decide` and :func:`..flipteam.person.resolve` (module docstring)."""
    if rule not in RULES:
        raise ValueError(f"rule {rule!r}: expected one of {', '.join(RULES)}")
    L, n = model.L, model.n
    W = np.array(Autonomy.of(model).forms)
    X = draws.x1.reshape(-1, N, n).copy()
    T = len(X)
    exercised = _exercised(model, draws, N)
    rows, cols = np.arange(T), np.arange(N)[None, :]
    is_H = np.zeros((T, N), dtype=bool)
    flying, attending, ready = np.full(T, -1), np.full(T, -1), np.zeros(T, dtype=int)
    cost, human = np.zeros((T, N)), np.zeros((T, N))
    switches, contention, H_count = np.zeros((T, N), dtype=int), np.zeros((T, N), dtype=int), np.zeros((T, N), dtype=int)
    for i in range(L):
        k = i + 1
        flat = X.reshape(-1, n)
        value, saving, arrival = _requests(model, policy, W, k, flat, is_H.reshape(-1), switch, rule == AWARE)
        value, saving, arrival = value.reshape(T, N), saving.reshape(T, N), arrival.reshape(T, N)
        own = policy.decide_batch(k, flat, is_H.reshape(-1)).reshape(T, N)
        code = own.copy()
        has_flyer = flying >= 0
        fly = np.where(has_flyer, flying, 0)
        calls = ~is_H & (own != RETAIN)
        if rule == AWARE:  # the hand-back: a waiting vehicle's saving at the person's arrival above the flown one's
            best = np.where(calls, arrival, -np.inf).max(axis=1)
            hand_back = has_flyer & (own[rows, fly] == RETAIN) & (best > saving[rows, fly])
            code[rows[hand_back], fly[hand_back]] = HANDOFF
        release = has_flyer & (code[rows, fly] == HANDOFF)
        attending = np.where(release, flying, attending)
        ready = np.where(release, k + switch, ready)
        flying = np.where(release, -1, flying)
        can_take = (flying[:, None] < 0) & ((cols == attending[:, None]) | (k >= ready[:, None]))
        if rule != BLIND:  # one caller: the person's pick among the calls it can take
            has, pick = _pick(calls & can_take, value)
            chosen = has[:, None] & (cols == pick[:, None])
            code = np.where(~is_H & ~chosen, RETAIN, code)
        pi_H, pi_A = PI_H[code], PI_A[code]
        cost += stage_costs(model, i, X.reshape(-1, n), is_H.reshape(-1), pi_H.reshape(-1),
                            pi_A.reshape(-1)).reshape(T, N)
        calling = ~is_H & (pi_H == 1)
        has, pick = _pick(calling & can_take, value)
        picked = has[:, None] & (cols == pick[:, None])
        taken = has & ((code[rows, pick] == HANDOFF) | exercised[rows, pick, i])
        contention += calling & ~picked
        nxt = is_H.copy()
        nxt[rows[release], fly[release]] = False
        nxt[rows[taken], pick[taken]] = True
        flying = np.where(taken, pick, flying)
        attending = np.where(taken, pick, attending)
        _check(nxt, flying, k + 1)
        human += is_H
        switches += nxt != is_H
        is_H = nxt
        H_count = np.maximum(H_count, is_H.sum(axis=1, keepdims=True))
        X = np.where(is_H[:, :, None], X @ model.Bt[i].T, X @ model.Ct[i].T)
    cost += terminal_costs(model, X.reshape(-1, n), is_H.reshape(-1)).reshape(T, N)
    return FleetRun(cost, switches, human / L, contention, H_count)


def simulate_fleet_loop(model: TeamModel, policy: TablePolicy, draws: Draws, N: int, rule: str, switch: int) -> FleetRun:
    """The same fleet, one episode and one step at a time through :mod:`..flipteam.person`'s
    per-step functions (``request``, ``decide``, ``resolve``, which calls ``advance``): the live
    core's path, and the reference of :func:`simulate_fleet`."""
    L, n = model.L, model.n
    autonomy = Autonomy.of(model)
    X1 = draws.x1.reshape(-1, N, n)
    exercised = _exercised(model, draws, N)
    T = len(X1)
    out = {f: np.zeros((T, N)) for f in ("cost", "switches", "human", "contention", "H_count")}
    for t in range(T):
        xs = [X1[t, j].copy() for j in range(N)]
        is_H = [False] * N
        person = PersonState(switch=switch)
        for i in range(L):
            k = i + 1
            board = [request(policy, autonomy, j, k, xs[j], "H" if is_H[j] else "A", person) for j in range(N)]
            choices = [decide(j, board, person, k, rule) for j in range(N)]
            for j in range(N):
                out["cost"][t, j] += stage_cost(model, k, xs[j], is_H[j], choices[j].pi_H, choices[j].pi_A)
            res = resolve(k, person, board, choices, exercised[t, :, i].tolist())
            for j in res.unanswered:
                out["contention"][t, j] += 1
            for j in range(N):
                out["human"][t, j] += is_H[j]
                out["switches"][t, j] += res.after[j] != is_H[j]
            is_H, person = list(res.after), res.person
            out["H_count"][t] = np.maximum(out["H_count"][t], sum(is_H))
            xs = [(model.Bt[i] if is_H[j] else model.Ct[i]) @ xs[j] for j in range(N)]
        for j in range(N):
            out["cost"][t, j] += terminal_cost(model, xs[j], is_H[j])
    out["human"] /= L
    return FleetRun(**out)


# ---------------------------------------------------------------- the exact fleet optimum, N = 2

#: Joint actions of the exact optimum (per vehicle: who is taken, who is released, how).
NONE, TAKE1_HANDOFF, TAKE1_OVERRIDE, TAKE2_HANDOFF, TAKE2_OVERRIDE = 0, 1, 2, 3, 4
RELEASE1, RELEASE1_TAKE2_HANDOFF, RELEASE1_TAKE2_OVERRIDE = 5, 6, 7
RELEASE2, RELEASE2_TAKE1_HANDOFF, RELEASE2_TAKE1_OVERRIDE = 8, 9, 10


def _release_steps(L: int) -> list[np.ndarray]:
    """Per depth d, for each node of one vehicle's tree: the last step r at which it was released
    (alpha_r = H, alpha_{r+1} = A), -1 if never; and its authority at depth d (True: H)."""
    rel, auth = [np.array([-1])], [np.array([False])]
    for d in range(L):
        size = len(rel[-1])
        parent_H = auth[-1]
        rel.append(np.concatenate([rel[-1], np.where(parent_H, d + 1, rel[-1])]))
        auth.append(np.concatenate([np.ones(size, dtype=bool), np.zeros(size, dtype=bool)]))
    return [np.stack([r, a.astype(int)]) for r, a in zip(rel, auth)]


@dataclass(frozen=True, eq=False)
class FleetOptimum:
    """The exact fleet optimum of one pair of x_1 (both under A, the person free): the value
    (the expected J of the two vehicles together) and the optimal joint action per depth."""

    value: float
    actions: list[np.ndarray]  # actions[d] (2^d, 2^d): the joint action at each joint node


def _can_take(info1: np.ndarray, info2: np.ndarray, k: int, switch: int) -> tuple[np.ndarray, np.ndarray]:
    """(2^d, 2^d) each: whether the person (free) can take vehicle 1, vehicle 2 at step k."""
    r1, r2 = info1[0][:, None], info2[0][None, :]
    last = np.maximum(r1, r2)
    ready = (last < 0) | (k >= last + switch)
    return ready | (r1 > r2), ready | (r2 > r1)


def fleet_optimum(model: TeamModel, x1: np.ndarray, x2: np.ndarray, switch: int) -> FleetOptimum:
    """The team optimum of two vehicles and one person (the person's model of
    :mod:`..flipteam.person`: at most one vehicle under H; release, then ``switch`` steps before
    another vehicle can be taken; an override exercised with p_k if the person is free), by
    dynamic programming over every pair of authority sequences. A call the person cannot answer,
    and two calls in one step, only add h: they are left out (never strictly optimal)."""
    L = model.L
    if L > MAX_FLEET_EXACT_HORIZON:
        raise ModelError(f"the exact fleet optimum handles horizons up to {MAX_FLEET_EXACT_HORIZON}, "
                         f"this model has L = {L}")
    lv1, lv2 = tree_levels(model, x1), tree_levels(model, x2)
    info = _release_steps(L)

    def forms(levels, d, M_H, M_A):
        XX = outer_flat(levels[d])
        H = info[d][1].astype(bool)
        return np.where(H, quad(M_H, XX), quad(M_A, XX))

    V = forms(lv1, L, model.G_H_terminal, model.G_A_terminal)[:, None] + \
        forms(lv2, L, model.G_H_terminal, model.G_A_terminal)[None, :]
    actions: list[np.ndarray] = [None] * L  # type: ignore[list-item]
    for d in range(L - 1, -1, -1):
        k, p, s = d + 1, model.p[d], 2 ** d
        g = forms(lv1, d, model.G_H[d], model.G_A[d])[:, None] + forms(lv2, d, model.G_H[d], model.G_A[d])[None, :]
        XX1, XX2 = outer_flat(lv1[d]), outer_flat(lv2[d])
        h1, a1 = quad(model.H[d], XX1)[:, None], quad(model.A[d], XX1)[:, None]
        h2, a2 = quad(model.H[d], XX2)[None, :], quad(model.A[d], XX2)[None, :]
        HH, HA, AH, AA = V[:s, :s], V[:s, s:], V[s:, :s], V[s:, s:]  # next (alpha^1, alpha^2)
        H1, H2 = info[d][1].astype(bool)[:, None], info[d][1].astype(bool)[None, :]
        take1, take2 = _can_take(info[d], info[d], k, switch)
        inf = np.full(g.shape, np.inf)
        same = switch == 0  # release and take in one step
        opts = np.stack([
            np.where(~H1 & ~H2, AA, np.where(H1 & ~H2, HA, np.where(~H1 & H2, AH, inf))),  # NONE
            np.where(~H1 & ~H2 & take1, h1 + a1 + HA, inf),
            np.where(~H1 & ~H2 & take1, h1 + p * HA + (1 - p) * AA, inf),
            np.where(~H1 & ~H2 & take2, h2 + a2 + AH, inf),
            np.where(~H1 & ~H2 & take2, h2 + p * AH + (1 - p) * AA, inf),
            np.where(H1 & ~H2, h1 + a1 + AA, inf),
            np.where(H1 & ~H2 & same, h1 + a1 + h2 + a2 + AH, inf),
            np.where(H1 & ~H2 & same, h1 + a1 + h2 + p * AH + (1 - p) * AA, inf),
            np.where(~H1 & H2, h2 + a2 + AA, inf),
            np.where(~H1 & H2 & same, h2 + a2 + h1 + a1 + HA, inf),
            np.where(~H1 & H2 & same, h2 + a2 + h1 + p * HA + (1 - p) * AA, inf)])
        actions[d] = opts.argmin(axis=0).astype(np.int8)  # ties: the lower code, no switch first
        V = g + opts.min(axis=0)
    return FleetOptimum(float(V[0, 0]), actions)


#: Per joint action: (vehicle 1's (pi_H, pi_A), vehicle 2's, who may be taken (0: none), whether
#: the take is a sure handoff, who is released (0: none)).
_JOINT = {NONE: ((0, 0), (0, 0), 0, False, 0),
          TAKE1_HANDOFF: ((1, 1), (0, 0), 1, True, 0), TAKE1_OVERRIDE: ((1, 0), (0, 0), 1, False, 0),
          TAKE2_HANDOFF: ((0, 0), (1, 1), 2, True, 0), TAKE2_OVERRIDE: ((0, 0), (1, 0), 2, False, 0),
          RELEASE1: ((1, 1), (0, 0), 0, False, 1), RELEASE1_TAKE2_HANDOFF: ((1, 1), (1, 1), 2, True, 1),
          RELEASE1_TAKE2_OVERRIDE: ((1, 1), (1, 0), 2, False, 1),
          RELEASE2: ((0, 0), (1, 1), 0, False, 2), RELEASE2_TAKE1_HANDOFF: ((1, 1), (1, 1), 1, True, 2),
          RELEASE2_TAKE1_OVERRIDE: ((1, 0), (1, 1), 1, False, 2)}


def simulate_fleet_optimum(model: TeamModel, draws: Draws, switch: int) -> tuple[FleetRun, np.ndarray]:
    """N = 2: the exact fleet optimum's policy on the draws (the same x_1 and override draws as the
    other policies), and the exact expected J per vehicle-episode of each episode (T,)."""
    N, n, L = 2, model.n, model.L
    X1 = draws.x1.reshape(-1, N, n)
    exercised = _exercised(model, draws, N)
    T = len(X1)
    out = {f: np.zeros((T, N)) for f in ("cost", "switches", "human", "contention", "H_count")}
    values = np.empty(T)
    for t in range(T):
        opt = fleet_optimum(model, X1[t, 0], X1[t, 1], switch)
        values[t] = opt.value / N
        levels = (tree_levels(model, X1[t, 0]), tree_levels(model, X1[t, 1]))
        node, is_H = [0, 0], [False, False]
        for d in range(L):
            pis1, pis2, take, sure, released = _JOINT[int(opt.actions[d][node[0], node[1]])]
            after = list(is_H)
            if released:
                after[released - 1] = False
            if take and (sure or exercised[t, take - 1, d]):
                after[take - 1] = True
            if sum(after) > 1:
                raise InvariantError(f"one person: the fleet optimum holds H on both vehicles at step {d + 2}")
            for j, (pi_H, pi_A) in enumerate((pis1, pis2)):
                x = levels[j][d][node[j]]
                out["cost"][t, j] += stage_cost(model, d + 1, x, is_H[j], pi_H, pi_A)
                out["human"][t, j] += is_H[j]
                out["switches"][t, j] += after[j] != is_H[j]
                node[j] += 0 if after[j] else 2 ** d
            is_H = after
            out["H_count"][t] = np.maximum(out["H_count"][t], sum(is_H))
        for j in range(N):
            out["cost"][t, j] += terminal_cost(model, levels[j][L][node[j]], is_H[j])
    out["human"] /= L
    return FleetRun(**out), values


def truncated(model: TeamModel, L: int) -> TeamModel:
    """The model's first L steps (terminal costs kept): a horizon the exact fleet optimum handles."""
    if not 1 <= L <= model.L:
        raise ModelError(f"horizon {L}: the model has {model.L} steps")
    return TeamModel.from_arrays(E=model.E[:L], B=model.B[:L], C=model.C[:L], K=model.K[:L], W=model.W[:L],
                                 G_H=model.G_H[:L], G_A=model.G_A[:L], H=model.H[:L], A=model.A[:L],
                                 p=model.p[:L], G_H_terminal=model.G_H_terminal, G_A_terminal=model.G_A_terminal)


def evaluate(model: TeamModel, policy: TablePolicy, draws: Draws, N: int, switch: int,
             optimal: bool | None = None) -> dict[str, FleetRun]:
    """The CLI's policies on one set of draws: ideal, blind, aware, and (``optimal``; default:
    where feasible, N = 2 and L <= MAX_FLEET_EXACT_HORIZON) the exact fleet optimum."""
    runs = {"ideal": ideal(model, policy, draws, N),
            "blind": simulate_fleet(model, policy, draws, N, BLIND, switch),
            "aware": simulate_fleet(model, policy, draws, N, AWARE, switch)}
    if optimal is None:
        optimal = N == 2 and model.L <= MAX_FLEET_EXACT_HORIZON
    if optimal:
        runs["optimal"], _ = simulate_fleet_optimum(model, draws, switch)
    return runs


def fleet_json(runs: dict[str, FleetRun], N: int, T: int, seed: int) -> dict:
    """``flipteam evaluate --vehicles N --people 1 --json``'s document (docs/evaluation.md)."""
    return {"policies": {name: run.summary() for name, run in runs.items()}, "vehicles": N, "people": 1,
            "trajectories": T, "seed": seed}


def fleet_table(runs: dict[str, FleetRun], conditions: str) -> str:
    """The same figures as a text table, per vehicle-episode."""
    head = f"{'policy':<8} {'J mean':>8} {'95% CI':>8} {'switches':>8} {'% human':>7} {'contention':>10}"
    lines = [conditions, head, "-" * len(head)]
    for name, run in runs.items():
        m = run.summary()
        ci = "n/a" if m["ci"] is None else "±" + format(m["ci"], ".2f")
        lines.append(f"{name:<8} {m['J']:8.2f} {ci:>8} {m['switches']:8.2f} "
                     f"{m['human_share'] * 100:6.1f}% {m['contention']:10.2f}")
    lines.append("per vehicle-episode; ideal: a person per vehicle (a lower bound); blind: today's policy, one "
                 "person; aware: the person-aware rule; optimal: the exact fleet optimum (N = 2, small L); "
                 "contention: calls that found the person busy")
    return "\n".join(lines)
