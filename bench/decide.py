"""In-process decision time of one ``Policy.decide`` (the live service's per-step call) on the
paper scenario, per policy: median and p99 over many calls at random states.

    .venv/bin/python -m bench.decide [--calls 20000]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from arbiter.evaluation.strategies import STRATEGIES, Solved, policy_for
from arbiter.io.scenario_file import load
from bench.common import conditions, percentile


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=20000)
    args = ap.parse_args(argv)
    sc = load("quadrotor-altitude")
    solved = Solved(sc.model)
    rng = np.random.default_rng(0)
    X = rng.normal(1, 1, (args.calls, sc.model.n))
    ks = rng.integers(1, sc.model.L + 1, args.calls)
    alphas = rng.choice(["H", "A"], args.calls)
    print(f"decide() on quadrotor-altitude, {args.calls} calls at random (k, x, alpha); {conditions()}")
    print(f"{'policy':<22} {'p50 us':>8} {'p99 us':>8}")
    for name in STRATEGIES:
        if name == "flipteam-adaptive":
            continue
        pol = policy_for(name, solved)
        t = np.empty(args.calls)
        for j in range(args.calls):
            t0 = time.perf_counter_ns()
            pol.decide(int(ks[j]), X[j], alphas[j])
            t[j] = time.perf_counter_ns() - t0
        print(f"{name:<22} {percentile(t, 50) / 1e3:8.1f} {percentile(t, 99) / 1e3:8.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
