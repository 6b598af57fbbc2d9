"""Solve time of each policy over (n, L): Theorem 1's recursion and the exact optimum.

    .venv/bin/python bench/solve.py            # n in 2 5 10 20, L in 30 100 1000
    .venv/bin/python bench/solve.py --quick    # a smaller grid

Prints the median of --repeat runs and the piece counts of the optimum at k = 1. The state and
optimal policies need nothing more than these solves (their tables are composed at construction,
timed in the 'policy' column).
"""

import argparse
import os
import platform
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))
from models import synthetic_model  # noqa: E402

from arbiter.flipteam.optimum import solve_optimum  # noqa: E402
from arbiter.flipteam.policy import OptimalPolicy, StatePolicy  # noqa: E402
from arbiter.flipteam.recursion import theorem1  # noqa: E402
from arbiter.flipteam.scenario import load  # noqa: E402


def median_time(fn, repeat):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    ns, Ls = ((2, 5), (30, 100)) if args.quick else ((2, 5, 10, 20), (30, 100, 1000))
    print(f"solve times, median of {args.repeat}; {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, python {platform.python_version()}")
    print(f"{'model':<22} {'n':>3} {'L':>5} {'theorem1 s':>11} {'optimum s':>10} {'policy s':>9} {'pieces(H,A) k=1':>16}")
    cases = [("quadrotor-altitude", load("quadrotor-altitude").model)]
    cases += [("synthetic", synthetic_model(n, L)) for n in ns for L in Ls]
    for name, m in cases:
        t_thm, sched = median_time(lambda: theorem1(m), args.repeat)
        t_opt, opt = median_time(lambda: solve_optimum(m), args.repeat)
        t_pol, _ = median_time(lambda: (StatePolicy(m, sched), OptimalPolicy(m, opt)), args.repeat)
        print(f"{name:<22} {m.n:>3} {m.L:>5} {t_thm:11.4f} {t_opt:10.3f} {t_pol:9.3f} {str(opt.piece_counts()[0]):>16}",
              flush=True)


if __name__ == "__main__":
    main()
