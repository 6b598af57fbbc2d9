"""Monte Carlo throughput: vectorised numpy against a plain per-trajectory Python loop of the same
strategy, in the same run, on the paper scenario; the time of all strategies on 1000
trajectories; peak memory for 10^6 trajectories.

    .venv/bin/python -m bench.montecarlo [--loop-trajectories 50] [--big 1000000]
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import time

from arbiter.evaluation import montecarlo, strategies
from arbiter.io.scenario_file import load
from bench.common import ROOT, bench_command, conditions, median_time


def med(fn, repeat=5) -> float:
    return median_time(fn, repeat)[0]


def big_run(N):
    """Child process: one strategy on N trajectories, prints peak RSS (MiB)."""
    sc = load("quadrotor-altitude")
    solved = strategies.Solved(sc.model)
    d = montecarlo.draw(N, sc.model.L, sc.x1_mean, sc.x1_cov, 0)
    t = time.perf_counter()
    r = montecarlo.simulate(sc.model, strategies.policy_for("flipteam-optimal", solved), d, False)
    dt = time.perf_counter() - t
    print(f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} {dt:.2f} {r.cost.mean():.3f}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--loop-trajectories", type=int, default=50, help="trajectories of the Python loop (default %(default)s)")
    ap.add_argument("--trajectories", type=int, default=1000, help="trajectories vectorised (default %(default)s)")
    ap.add_argument("--big", type=int, default=1_000_000, help="trajectories of the memory run (default %(default)s)")
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        big_run(args.child)
        return 0
    sc = load("quadrotor-altitude")
    L = sc.model.L

    def solve() -> strategies.Solved:  # Solved is lazy: ask for what the strategies use
        s = strategies.Solved(sc.model)
        s.schedule, s.optimum
        return s

    # The first solve of the process (cold: first use of BLAS, caches) is reported apart; the figure
    # beside "all strategies" is timed as that one is: warm, median of the same number of runs.
    t = time.perf_counter()
    solved = solve()
    t_cold = time.perf_counter() - t
    d = montecarlo.draw(args.trajectories, L, sc.x1_mean, sc.x1_cov, 0)
    dl = montecarlo.draw(args.loop_trajectories, L, sc.x1_mean, sc.x1_cov, 0)
    print(f"Monte Carlo on quadrotor-altitude (L = {L}); {conditions()}; medians of 5 runs")
    print(f"{'strategy':<22} {'vectorised steps/s':>19} {'loop steps/s':>13} {'ratio':>7}")
    for name in strategies.STRATEGIES:
        if name == "flipteam-adaptive":
            continue
        pol = strategies.policy_for(name, solved)
        start = strategies.START_H.get(name, False)
        tv = med(lambda: montecarlo.simulate(sc.model, pol, d, start))
        tl = med(lambda: montecarlo.simulate_loop(sc.model, pol, dl, start), repeat=3)
        v, lo = args.trajectories * L / tv, args.loop_trajectories * L / tl
        print(f"{name:<22} {v:19.3g} {lo:13.3g} {v / lo:6.0f}x", flush=True)
    t_all = med(lambda: strategies.run_all(sc.model, d, solved=strategies.Solved(sc.model)), repeat=3)
    t_solve = med(solve, repeat=3)
    print(f"all {len(strategies.STRATEGIES)} strategies on {args.trajectories} trajectories, solves included: "
          f"{t_all:.3f} s, of which the solves (Theorem 1 and the optimum) {t_solve:.3f} s (both warm, "
          f"medians of 3); goal < 1 s. First solve of the process (cold): {t_cold:.3f} s")
    # a child of its own, so that its peak RSS is the big run's alone
    out = subprocess.run(bench_command("montecarlo", "--child", str(args.big)), cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout.split()
    print(f"flipteam-optimal on {args.big:.0e} trajectories: peak RSS {out[0]} MiB, {out[1]} s, mean J {out[2]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
