"""The offline goals of issue 26 (one person, many vehicles), measured with arbiter/evaluation/fleet.py:

1. the gap between blind (today's policy, one person) and ideal (a person per vehicle) at N = 2,
   4, 10 on the paper's scenario and on override-prone, and, where it is >= 5 % of ideal, the share
   of it aware recovers (goal: at least half); aware-keep (no hand-back) beside it;
2. N = 2: aware against the exact fleet optimum (goal: within 2 %), the scenarios cut to a horizon
   the exhaustive evaluation handles, the optimum's policy run on the same draws; and the share of
   the gap the optimum itself recovers (what any one-person policy can recover there);
3. the invariant (never H on two vehicles of the person) over 10^4 fleet episodes per scenario,
   rule and switch time (the fleet Monte Carlo checks it at every step, InvariantError).

Each on two seeds (no figure is tuned to one), at the default switch time (0.5 s = 5 steps) and at 0.

    .venv/bin/python -m bench.people [--trajectories 1000] [--seeds 0,1] [--only gap,optimum,invariant]
    .venv/bin/python -m bench.people --only optimum --horizons 10 --optimum-trajectories 200
    .venv/bin/python -m bench.people --only gap --bound    # with the Lagrangian lower bound (fleet_bound.py)
"""

from __future__ import annotations

import argparse
import time

from arbiter.evaluation import fleet, fleet_bound
from arbiter.flipteam.person import AWARE, AWARE_KEEP, BLIND, DEFAULT_SWITCH_TIME, RULES, switch_steps
from arbiter.flipteam.strategies import Solved, policy_for
from arbiter.io.scenario_file import load
from bench.common import ROOT, conditions

SCENARIOS = {"paper": "quadrotor-altitude", "override-prone": str(ROOT / "tests" / "scenarios" / "override-prone.toml")}


def _setup(name: str, L: int | None = None):
    sc = load(SCENARIOS[name])
    model = sc.model if L is None else fleet.truncated(sc.model, L)
    return sc, model, policy_for("flipteam-optimal", Solved(model))


def _bound(model, draws, N: int, target: float) -> float:
    """The Lagrangian lower bound of the one-person fleet optimum on these episodes' x_1 (any S)."""
    return fleet_bound.lagrangian_bound(model, draws.x1.reshape(-1, N, model.n), target).value


def gap(trajectories: int, seeds: list[int], switches: list[int], with_bound: bool = False) -> list[str]:
    lines = [f"1. blind vs ideal, {trajectories} fleet episodes per cell, flipteam-optimal per vehicle; "
             f"J per vehicle-episode (ideal +- its 95 % half-width); recovered = (blind - rule) / (blind - ideal); "
             f"goal: aware recovers >= 50 % where the gap >= 5 % of ideal; bound: the Lagrangian lower bound of "
             f"the one-person optimum (fleet_bound.py, the same x_1, any S), max = (blind - bound) / (blind - ideal): "
             f"no one-person policy recovers more in expectation",
             f"{'scenario':<15} {'N':>3} {'S':>2} {'seed':>4} {'ideal':>14} {'blind':>8} {'gap':>7} {'aware':>8} "
             f"{'recov.':>7} {'keep':>8} {'recov.':>7} {'contention':>10} {'bound':>8} {'max':>7} goal"]
    for name in SCENARIOS:
        sc, model, policy = _setup(name)
        for N in (2, 4, 10):
            bounds: dict[int, float] = {}
            for S in switches:
                for seed in seeds:
                    draws = fleet.fleet_draws(trajectories, N, model.L, sc.x1_mean, sc.x1_cov, seed)
                    ideal = fleet.ideal(model, policy, draws, N).summary()
                    J = {rule: fleet.simulate_fleet(model, policy, draws, N, rule, S).summary()
                         for rule in (BLIND, AWARE, AWARE_KEEP)}
                    blind, g = J[BLIND]["J"], J[BLIND]["J"] - ideal["J"]
                    share = {rule: (blind - J[rule]["J"]) / g for rule in (AWARE, AWARE_KEEP)}
                    goal = "-" if g < 0.05 * ideal["J"] else ("met" if share[AWARE] >= 0.5 else "MISSED")
                    if with_bound and seed not in bounds:
                        bounds[seed] = _bound(model, draws, N, J[AWARE]["J"])
                    b = bounds.get(seed, float("nan"))
                    lines.append(f"{name:<15} {N:>3} {S:>2} {seed:>4} {ideal['J']:8.2f} +-{ideal['ci']:4.2f} "
                                 f"{blind:8.2f} {100 * g / ideal['J']:6.1f}% {J[AWARE]['J']:8.2f} "
                                 f"{100 * share[AWARE]:6.1f}% {J[AWARE_KEEP]['J']:8.2f} {100 * share[AWARE_KEEP]:6.1f}% "
                                 f"{J[BLIND]['contention']:10.2f} {b:8.2f} {100 * (blind - b) / g:6.1f}% {goal}")
    return lines


def optimum(trajectories: int, seeds: list[int], switches: list[int], horizons: list[int]) -> list[str]:
    lines = [f"2. N = 2, aware against the exact fleet optimum, {trajectories} fleet episodes per cell (the same "
             f"x_1 and override draws); the scenarios cut to L steps; opt E[J]: the optimum's exact expectation "
             f"over the override outcomes, averaged over the episodes' x_1; goal: aware within 2 % of the optimum",
             f"{'scenario':<15} {'L':>3} {'S':>2} {'seed':>4} {'ideal':>8} {'blind':>8} {'aware':>8} {'optimal':>8} "
             f"{'opt E[J]':>8} {'bound':>8} {'aware/opt':>9} {'opt recov.':>10} {'aware recov.':>12} goal  time"]
    for name in SCENARIOS:
        for L in horizons:
            sc, model, policy = _setup(name, L)
            for S in switches:
                for seed in seeds:
                    draws = fleet.fleet_draws(trajectories, 2, model.L, sc.x1_mean, sc.x1_cov, seed)
                    t0 = time.perf_counter()
                    runs = fleet.evaluate(model, policy, draws, 2, S, optimal=False)
                    opt_run, values = fleet.simulate_fleet_optimum(model, draws, S)
                    J = {k: v.summary()["J"] for k, v in runs.items()}
                    opt = opt_run.summary()["J"]
                    g = J["blind"] - J["ideal"]
                    ratio = J["aware"] / opt - 1
                    bound = fleet_bound.lagrangian_bound(model, draws.x1.reshape(-1, 2, model.n), J["aware"])
                    if (bound.per_episode > values + 1e-9 * values).any():
                        raise AssertionError(f"{name} L = {L}: the Lagrangian bound above the exact optimum")
                    lines.append(f"{name:<15} {L:>3} {S:>2} {seed:>4} {J['ideal']:8.2f} {J['blind']:8.2f} "
                                 f"{J['aware']:8.2f} {opt:8.2f} {values.mean():8.2f} {bound.value:8.2f} {100 * ratio:+8.2f}% "
                                 f"{100 * (J['blind'] - opt) / g:9.1f}% {100 * (J['blind'] - J['aware']) / g:11.1f}% "
                                 f"{'met' if ratio <= 0.02 else 'MISSED':<5} {time.perf_counter() - t0:5.1f} s")
    return lines


def invariant(episodes: int, switches: list[int]) -> list[str]:
    lines = [f"3. the invariant over {episodes} fleet episodes of N = 10 per scenario, rule and S (checked at "
             f"every step by the Monte Carlo; the most vehicles under H at any step must be 1)",
             f"{'scenario':<15} {'rule':<10} {'S':>2} {'max H':>5} {'person-steps':>12} time"]
    for name in SCENARIOS:
        sc, model, policy = _setup(name)
        draws = fleet.fleet_draws(episodes, 10, model.L, sc.x1_mean, sc.x1_cov, 0)
        for rule in RULES:
            for S in switches:
                t0 = time.perf_counter()
                run = fleet.simulate_fleet(model, policy, draws, 10, rule, S)
                lines.append(f"{name:<15} {rule:<10} {S:>2} {int(run.H_count.max()):>5} "
                             f"{run.human.sum() * model.L:12.0f} {time.perf_counter() - t0:4.1f} s")
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trajectories", type=int, default=1000)
    ap.add_argument("--optimum-trajectories", type=int, default=1000)
    ap.add_argument("--horizons", default="8", help="horizons of the exact fleet optimum (N = 2; 10 takes ~0.2 s an episode)")
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--episodes", type=int, default=10_000, help="fleet episodes of the invariant")
    ap.add_argument("--only", default="gap,optimum,invariant")
    ap.add_argument("--bound", action="store_true", help="the Lagrangian bound column of 1 (~1 min a cell)")
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    switches = [switch_steps(DEFAULT_SWITCH_TIME, 0.1), 0]
    print(f"bench.people: {conditions()}; dt = 0.1 s, switch time S in steps ({DEFAULT_SWITCH_TIME} s = "
          f"{switches[0]} steps, and 0)")
    parts = args.only.split(",")
    if "gap" in parts:
        print("\n".join(gap(args.trajectories, seeds, switches, args.bound)))
    if "optimum" in parts:
        print("\n".join(optimum(args.optimum_trajectories, seeds, switches, [int(h) for h in args.horizons.split(",")])))
    if "invariant" in parts:
        print("\n".join(invariant(args.episodes, switches)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
