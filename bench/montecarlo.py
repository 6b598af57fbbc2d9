"""Monte Carlo throughput: vectorised numpy against a plain per-trajectory Python loop of the same
strategy, in the same run, on the paper scenario; the time of all strategies on 1000
trajectories; peak memory for 10^6 trajectories.

    .venv/bin/python bench/montecarlo.py [--loop-trajectories 50] [--big 1000000]
"""

import argparse
import os
import platform
import resource
import statistics
import subprocess
import sys
import time

from arbiter.evaluation import montecarlo, strategies
from arbiter.flipteam.scenario import load


def med(fn, repeat=5):
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def big_run(N):
    """Child process: one strategy on N trajectories, prints peak RSS (MiB)."""
    sc = load("quadrotor-altitude")
    solved = strategies.Solved(sc.model)
    d = montecarlo.draw(N, sc.model.L, sc.x1_mean, sc.x1_cov, 0)
    t = time.perf_counter()
    r = montecarlo.simulate(sc.model, strategies.policy_for("flipteam-optimal", solved), d, False)
    dt = time.perf_counter() - t
    print(f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} {dt:.2f} {r.cost.mean():.3f}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--loop-trajectories", type=int, default=50)
    ap.add_argument("--trajectories", type=int, default=1000)
    ap.add_argument("--big", type=int, default=1_000_000)
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return big_run(args.child)
    sc = load("quadrotor-altitude")
    L = sc.model.L
    t = time.perf_counter()
    solved = strategies.Solved(sc.model)
    t_solve = time.perf_counter() - t
    d = montecarlo.draw(args.trajectories, L, sc.x1_mean, sc.x1_cov, 0)
    dl = montecarlo.draw(args.loop_trajectories, L, sc.x1_mean, sc.x1_cov, 0)
    print(f"Monte Carlo on quadrotor-altitude (L = {L}); {platform.machine()}, {os.cpu_count()} cores, "
          f"python {platform.python_version()}; medians of 5 runs")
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
    print(f"all {len(strategies.STRATEGIES)} strategies on {args.trajectories} trajectories, solves included: "
          f"{t_all:.3f} s (solve alone {t_solve:.3f} s); goal < 1 s")
    out = subprocess.run([sys.executable, __file__, "--child", str(args.big)], capture_output=True, text=True,
                         check=True).stdout.split()
    print(f"flipteam-optimal on {args.big:.0e} trajectories: peak RSS {out[0]} MiB, {out[1]} s, mean J {out[2]}")


if __name__ == "__main__":
    main()
