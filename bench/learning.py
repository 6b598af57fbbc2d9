"""The goals of issue 15 (the arbiter learns the operator), measured offline with the learner of
``flipteam learn`` (:mod:`arbiter.evaluation.learning`), each on the live run's draws of its seed:

1. override-prone, believed p in {0.2, 0.5, 0.7} x true p in {0.2, 0.5, 0.9}: the learner's mean
   cost over episodes 401-500 against the oracle's, and the cumulative regret over 500 episodes of
   the learner and of the fixed belief;
2. a drifting operator on override-prone (believed 0.7): 0.9 down to 0.3 over 500 episodes, and a
   step from 0.9 to 0.2 at episode 250: the worst 50-episode window cost / the oracle's from 50
   episodes after the change (episode 51 for the linear drift, 300 for the step);
3. the paper scenario with the paper's p: the learner's mean cost against flipteam-optimal's;
4. (``--only handle``) the core's ``Arbiter.handle`` times in a closed loop without I/O
   (tests/support/pure_loop.py), learning off, learning on and the re-solving ``adaptive``
   (re-solve after every episode): p50 / p99 / max over all events and the max of the events that
   end an episode (where a re-solve would run). The grid's solve before the first event is
   timed apart.

    .venv/bin/python -m bench.learning [--explore thompson,ucb,greedy] [--forgetting 0.99] [--seeds 0,1,2]
    .venv/bin/python -m bench.learning --only handle
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from arbiter.evaluation.learning import LearnSettings, episode_draws, run_learning
from arbiter.flipteam.propensity import EXPLORATIONS, OperatorTruth
from arbiter.flipteam.scenario import load
from bench.common import ROOT, conditions

PRONE = str(ROOT / "tests" / "scenarios" / "override-prone.toml")
BELIEVED, TRUE = (0.2, 0.5, 0.7), (0.2, 0.5, 0.9)


def _run(scenario, believed, truth, episodes, seed, settings):
    m = scenario.model
    model = m if believed is None else m.with_p(np.full(m.L, believed))
    d = episode_draws(scenario.x1_mean, scenario.x1_cov, m.L, seed, episodes)
    return run_learning(model, truth, d, seed, settings)


def matrix(settings, seeds, episodes=500) -> tuple[list[str], bool]:
    sc = load(PRONE)
    L = sc.model.L
    lines = [f"override-prone, {episodes} episodes, seeds {seeds}: last-100 cost vs oracle (goal <= +3 %), "
             f"cumulative regret learner / fixed (goal <= 1/3; fixed = 0 where belief = truth)",
             f"{'believed':>8} {'true':>5} {'learner':>8} {'oracle':>8} {'fixed':>8} {'last100':>8} "
             f"{'regret L':>9} {'regret F':>9} {'ratio':>6}"]
    ok = True
    for b in BELIEVED:
        for t in TRUE:
            runs = [_run(sc, b, OperatorTruth(np.full(L, t)), episodes, s, settings) for s in seeds]
            last_l = np.mean([r.learner[400:].mean() for r in runs])
            last_o = np.mean([r.oracle[400:].mean() for r in runs])
            last_f = np.mean([r.fixed[400:].mean() for r in runs])
            rl = np.mean([r.regret()[0][-1] for r in runs])
            rf = np.mean([r.regret()[1][-1] for r in runs])
            rel = last_l / last_o - 1
            ratio = rl / rf if rf > 0 else float("inf")
            good = rel <= 0.03 and (rf == 0 or ratio <= 1 / 3)
            ok &= good
            lines.append(f"{b:>8} {t:>5} {last_l:>8.2f} {last_o:>8.2f} {last_f:>8.2f} {100 * rel:>+7.2f}% "
                         f"{rl:>9.1f} {rf:>9.1f} {ratio if rf > 0 else float('nan'):>6.2f}{'' if good else '  MISSED'}")
    return lines, ok


def drift(settings, seeds, episodes=500) -> tuple[list[str], bool]:
    sc = load(PRONE)
    L = sc.model.L
    lines = [f"drift on override-prone, believed 0.7, {episodes} episodes, seeds {seeds}: worst 50-episode "
             "window (sliding by 10) of learner/oracle - 1 from 50 episodes after the change (goal <= +5 %)"]
    ok = True
    for spec, after in (("linear:0.3:500", 51), ("step:0.2:250", 300)):
        truth = OperatorTruth(np.full(L, 0.9), OperatorTruth.parse_drift(spec))
        runs = [_run(sc, 0.7, truth, episodes, s, settings) for s in seeds]
        worst, fixed_worst, regret = -np.inf, -np.inf, []
        for s0 in range(after - 1, episodes - 49, 10):
            sl = slice(s0, s0 + 50)
            lr = np.mean([r.learner[sl].mean() for r in runs]) / np.mean([r.oracle[sl].mean() for r in runs]) - 1
            fr = np.mean([r.fixed[sl].mean() for r in runs]) / np.mean([r.oracle[sl].mean() for r in runs]) - 1
            worst, fixed_worst = max(worst, lr), max(fixed_worst, fr)
        rl = np.mean([r.regret()[0][-1] for r in runs])
        rf = np.mean([r.regret()[1][-1] for r in runs])
        good = worst <= 0.05
        ok &= good
        lines.append(f"  {spec:<15} from episode {after}: learner worst {100 * worst:+.2f}% (fixed belief worst "
                     f"{100 * fixed_worst:+.2f}%), regret learner {rl:.1f} fixed {rf:.1f}{'' if good else '  MISSED'}")
    return lines, ok


def paper(settings, seeds, episodes=500) -> tuple[list[str], bool]:
    sc = load("quadrotor-altitude")
    runs = [_run(sc, None, OperatorTruth(sc.model.p), episodes, s, settings) for s in seeds]
    learner = np.mean([r.learner.mean() for r in runs])
    fixed = np.mean([r.fixed.mean() for r in runs])
    rel = learner / fixed - 1
    good = rel <= 0.01
    return [f"paper scenario (quadrotor-altitude), the paper's p, {episodes} episodes, seeds {seeds}: learner "
            f"{learner:.3f} vs flipteam-optimal {fixed:.3f}: {100 * rel:+.2f}% (goal <= +1 %)"
            f"{'' if good else '  MISSED'}"], good


def handle_times(episodes: int = 20) -> list[str]:
    from arbiter.core.arbitration import ArbiterConfig, Publish
    from tests.support.pure_loop import PureLoop

    lines = [f"Arbiter.handle on {PRONE.rsplit('/', 1)[1]}, {episodes} episodes, optimal policy, operator p 0.9 "
             "(belief 0.7), pure loop (no I/O): per-event times in microseconds"]
    for label, extra in (("learning off", {}), ("learning on", {"learn": True}),
                         ("adaptive (re-solve every episode)", {"adaptive": True, "adapt_every": 1})):
        t = time.perf_counter()
        loop = PureLoop(ArbiterConfig(policy="optimal", episodes=episodes, reset_vehicle=True, seed=1, **extra),
                        scenario=PRONE, human_seed=1, p_true=np.full(30, 0.9))
        built = time.perf_counter() - t
        times, ends = [], []
        handle = loop.core.handle

        def timed(ev):
            t0 = time.perf_counter()
            out = handle(ev)
            dt = time.perf_counter() - t0
            times.append(dt)
            if any(isinstance(a, Publish) and a.key.endswith("/episode") for a in out):
                ends.append(dt)
            return out

        loop.core.handle = timed
        loop.run()
        us = np.array(times) * 1e6
        lines.append(f"  {label:<34} core built (grid solved) in {built:6.2f} s; {len(us)} events: p50 "
                     f"{np.percentile(us, 50):7.1f}  p99 {np.percentile(us, 99):7.1f}  max {us.max():9.1f}; "
                     f"episode-ending events max {1e6 * max(ends):9.1f}")
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--explore", default=",".join(EXPLORATIONS[:2]), help="rules to compare (default %(default)s)")
    ap.add_argument("--forgetting", type=float, default=LearnSettings().forgetting, help="gamma (default %(default)s)")
    ap.add_argument("--prior-weight", type=float, default=LearnSettings().prior_weight, help="w (default %(default)s)")
    ap.add_argument("--seeds", default="0,1,2", help="seeds, the figures their mean (default %(default)s)")
    ap.add_argument("--only", choices=("matrix", "drift", "paper", "handle"), help="one part only")
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    if args.only == "handle":
        print(f"bench.learning: {conditions()}", flush=True)
        print("\n".join(handle_times()))
        return 0
    print(f"bench.learning: {conditions()}; grid optima on {LearnSettings().n_directions} directions, "
          f"prior weight {args.prior_weight}, forgetting {args.forgetting} per opportunity", flush=True)
    for rule in args.explore.split(","):
        settings = LearnSettings(prior_weight=args.prior_weight, forgetting=args.forgetting, explore=rule)
        t = time.perf_counter()
        print(f"\n== exploration: {rule}", flush=True)
        verdict = []
        for name, part in (("matrix", matrix), ("drift", drift), ("paper", paper)):
            if args.only and args.only != name:
                continue
            lines, ok = part(settings, seeds)
            verdict.append(f"{name} {'met' if ok else 'MISSED'}")
            print("\n".join(lines), flush=True)
        print(f"{rule}: {', '.join(verdict)} ({time.perf_counter() - t:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
