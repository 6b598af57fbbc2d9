"""Solve time of each policy over (n, L): Theorem 1's recursion and the exact optimum.

    .venv/bin/python -m bench.solve            # n in 2 5 10 20, L in 30 100 1000
    .venv/bin/python -m bench.solve --quick    # a smaller grid

Prints the median of --repeat runs and the piece counts of the optimum at k = 1. The state and
optimal policies need nothing more than these solves (their tables are composed at construction,
timed in the 'policy' column).
"""

from __future__ import annotations

import argparse

from arbiter.flipteam.optimum import solve_optimum
from arbiter.flipteam.policy import OptimalPolicy, StatePolicy
from arbiter.flipteam.recursion import theorem1
from arbiter.io.scenario_file import load
from bench.common import conditions, median_time
from bench.models import synthetic_model


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a smaller grid")
    ap.add_argument("--repeat", type=int, default=3, help="runs per solve, the median is printed (default %(default)s)")
    args = ap.parse_args(argv)
    ns, Ls = ((2, 5), (30, 100)) if args.quick else ((2, 5, 10, 20), (30, 100, 1000))
    print(f"solve times, median of {args.repeat}; {conditions()}")
    print(f"{'model':<22} {'n':>3} {'L':>5} {'theorem1 s':>11} {'optimum s':>10} {'policy s':>9} {'pieces(H,A) k=1':>16}")
    cases = [("quadrotor-altitude", load("quadrotor-altitude").model)]
    cases += [("synthetic", synthetic_model(n, L)) for n in ns for L in Ls]
    for name, m in cases:
        t_thm, sched = median_time(lambda: theorem1(m), args.repeat)
        t_opt, opt = median_time(lambda: solve_optimum(m), args.repeat)
        t_pol, _ = median_time(lambda: (StatePolicy(m, sched), OptimalPolicy(m, opt)), args.repeat)
        print(f"{name:<22} {m.n:>3} {m.L:>5} {t_thm:11.4f} {t_opt:10.3f} {t_pol:9.3f} {str(opt.piece_counts()[0]):>16}",
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
