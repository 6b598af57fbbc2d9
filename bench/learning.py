"""The goals of issue 15 (the arbiter learns the operator), measured offline with the learner of
``flipteam learn`` (:mod:`arbiter.evaluation.learning`), each on the live run's draws of its seed:

1. override-prone, believed p in {0.2, 0.5, 0.7} x true p in {0.2, 0.5, 0.9}: the learner's mean
   cost over episodes 401-500 against the oracle's, and the cumulative regret over 500 episodes of
   the learner and of the fixed belief;
2. a drifting operator on override-prone (believed 0.7): 0.9 down to 0.3 over 500 episodes, and a
   step from 0.9 to 0.2 at episode 250: the worst 50-episode window cost / the oracle's from 50
   episodes after the change (episode 51 for the linear drift, 300 for the step);
3. the paper scenario with the paper's p: the learner's mean cost against flipteam-optimal's;
   and (``rise``) an operator 0.2 for 250 episodes then 0.9: when the learner first asks after
   the change, and from when its windows stay within 5 % of the oracle's;
4. (``--only handle``) the core's ``Arbiter.handle`` times in a closed loop without I/O
   (tests/support/pure_loop.py), learning off, learning on and the re-solving ``adaptive``
   (re-solve after every episode): p50 / p99 / max over all events and the max of the events that
   end an episode (where a re-solve would run). The grid's solve before the first event is
   timed apart;
5. (``--only fleet``) the fleet with learning on and off *at the same time*: two ``flipteam
   arbiter --fleet N`` processes side by side on the host, B with ``--learn`` (``--a-flags``,
   ``--b-flags``: any flags; the same on both is the A/A control), each with its N
   vehicles (bench/fleet.py's vehicles mode) and N operators, so that both halves see the same
   host load (alternated runs cannot: on a shared 2-core host the load moves between them). Per
   half: the arbiter's CPU per forwarded control step (CPU time from /proc over the measured
   seconds / the vehicles' answered steps), the latency p50/p99 and the drops as the vehicles
   measure them;
6. (``--only replay``) two fleet recordings (e.g. the halves of 5 with ``--record DIR`` in their
   flags) fed back to fresh cores in their live order: per forwarded step, the events, actions
   and published bytes, the core's CPU (alternated rounds) and its Python calls.

    .venv/bin/python -m bench.learning [--explore thompson,ucb,greedy] [--forgetting 0.99] [--seeds 0,1,2]
    .venv/bin/python -m bench.learning --only handle
    .venv/bin/python -m bench.learning --only fleet [--vehicles 50] [--rounds 3] [--seconds 15] [--b-flags ""]
    .venv/bin/python -m bench.learning --only replay --recordings OFF_DIR,ON_DIR [--rounds 6]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from arbiter.evaluation.learning import LearnSettings, episode_draws, run_learning
from arbiter.flipteam.names import EXPLORATIONS
from arbiter.flipteam.operator_truth import OperatorTruth
from arbiter.io.scenario_file import load
from bench.common import ROOT, conditions, median_range, percentile, rounds_in_order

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
        worst, fixed_worst = -np.inf, -np.inf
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


def rise(settings, seeds, change=250, episodes=600) -> tuple[list[str], bool]:
    """The operator 0.2 for ``change`` episodes, then 0.9 (override-prone, believed 0.7 and 0.2):
    the first episode after the change with an opportunity (the rise noticed), and the first
    window start (by 10) from which every 50-episode window is within 5 % of the oracle's."""
    sc = load(PRONE)
    L = sc.model.L
    truth = OperatorTruth(np.full(L, 0.2), OperatorTruth.parse_drift(f"step:0.9:{change + 1}"))
    lines = [f"a rise on override-prone: 0.2 for {change} episodes then 0.9, {episodes} episodes, seeds {seeds}: "
             "first opportunity after the change; first window start from which every 50-episode window is "
             "within 5 % of the oracle's"]
    ok = True
    for b in (0.7, 0.2):
        cells = []
        for s in seeds:
            r = _run(sc, b, truth, episodes, s, settings)
            after = np.flatnonzero(r.opportunities[change:])
            rel = [r.learner[s0:s0 + 50].mean() / r.oracle[s0:s0 + 50].mean() - 1
                   for s0 in range(change, episodes - 49, 10)]
            within = next((change + 1 + 10 * i for i in range(len(rel)) if max(rel[i:]) <= 0.05), None)
            ok &= within is not None
            cells.append(f"{change + 1 + after[0] if after.size else 'never'} / "
                         f"{within if within is not None else f'never (last {100 * rel[-1]:+.1f} %)'}")
        lines.append(f"  believed {b}: " + "; ".join(cells))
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
                     f"{percentile(us, 50):7.1f}  p99 {percentile(us, 99):7.1f}  max {us.max():9.1f}; "
                     f"episode-ending events max {1e6 * max(ends):9.1f}")
    return lines


def fleet_side_by_side(n: int, seconds: float, warmup: float, rounds: int,
                       halves: tuple[str, str] = ("", "--learn")) -> list[str]:
    """Two arbiters at once, vehicles v1..vN with the flags ``halves[0]`` (default: learning off)
    and v(N+1)..v2N with ``halves[1]`` (default ``--learn``); see the module docstring. The same
    flags on both halves (an A/A run) show how much the halves differ by chance."""
    import shlex
    import socket

    from arbiter.tools.processes import cpu_seconds, free_ports
    from bench.common import (HostLoad, Processes, fleet_vehicles_result, start_fleet_arbiter, start_fleet_operators,
                              start_fleet_vehicles)

    label = [h or "(none)" for h in halves]
    lines = [f"fleet side by side: two arbiter processes at the same time, {n} vehicles each, flags A {label[0]!r}, "
             f"B {label[1]!r}; paper scenario, optimal policy, 50 Hz telemetry, 10 Hz control; {seconds:g} s measured "
             f"after {warmup:g} s; CPU per step = arbiter CPU time over the measured span / answered steps; latency = "
             f"sample sent -> setpoint's arrival at the vehicle",
             f"{'round':>5} {'half':>4} {'cores':>6} {'CPU us/step':>11} {'steps':>6} {'drops':>6} {'p50 ms':>7} "
             f"{'p99 ms':>7}  host"]
    per: dict[int, list] = {0: [], 1: []}
    for r, order in rounds_in_order(rounds, (0, 1), "reverse"):  # which half starts first alternates
        arbs, vehs = {}, {}
        with Processes() as procs:
            for h in order:
                first = 1 + n * h
                base = free_ports(n)
                ep = f"tcp/127.0.0.1:{free_ports(1, socket.SOCK_STREAM)}"
                a, log = start_fleet_arbiter(n, first, base, "--listen", ep, *shlex.split(halves[h]), timeout=180)
                procs.add(a)
                procs.add(start_fleet_operators(n, ep, first=first))
                log.wait_for("operator alive", n, 120)
                arbs[h], vehs[h] = a, base
            for h in order:  # both fleets' vehicles start together
                vehs[h] = procs.add(start_fleet_vehicles(n, vehs[h], seconds, warmup))
            time.sleep(warmup)
            cpu0 = {h: cpu_seconds(arbs[h].pid) for h in order}
            t0 = time.monotonic()
            with HostLoad() as host:
                time.sleep(seconds * 0.95)
            cpu1 = {h: cpu_seconds(arbs[h].pid) for h in order}
            span = time.monotonic() - t0
            res = {h: fleet_vehicles_result(vehs[h], seconds + 60) for h in order}
        for h in (0, 1):
            rr = res[h]
            cores = (cpu1[h] - cpu0[h]) / span
            us = 1e6 * cores * seconds / max(rr["answered"], 1)  # the measured span's CPU per step answered in it
            per[h].append((us, rr["p99_ms"], rr["drops"]))
            lines.append(f"{r + 1:>5} {'AB'[h]:>4} {cores:>6.2f} {us:>11.1f} {rr['steps']:>6} {rr['drops']:>6} "
                         f"{rr['p50_ms']:>7.2f} {rr['p99_ms']:>7.2f}  {host}, load {os.getloadavg()[0]:.1f}")
    for h in (0, 1):
        us, p99, drops = zip(*per[h])
        lines.append(f"{'AB'[h]} {label[h]!r}: CPU per step median {median_range(us, '{:.1f}', ' us')}, "
                     f"p99 median {median_range(p99, '{:.2f}', ' ms')}, drops {sum(drops)} over {rounds} rounds")
    cpu = [b[0] / a[0] for a, b in zip(per[0], per[1])]
    tail = [b[1] / a[1] for a, b in zip(per[0], per[1])]
    lines.append(f"B / A in the same round: CPU per step median {median_range(cpu, '{:.3f}')}; "
                 f"p99 median {median_range(tail, '{:.2f}')}, B's p99 higher in "
                 f"{sum(t > 1 for t in tail)} of {rounds} rounds")
    return lines


def replay_side_by_side(dirs: list[str], rounds: int, events: int | None = None) -> list[str]:
    """What the cores of two fleet recordings did per forwarded step (``flipteam arbiter --fleet N
    --record DIR``, e.g. the two halves of ``--only fleet`` with ``--record`` in their flags): the
    events and actions, the published bytes, and the core's CPU and Python calls per step, each
    recording's events fed to fresh cores in their live order across the vehicles (by event time,
    as the loop fed them), the recordings alternated round by round. ``events``: feed only the
    first so many (0: build the cores and stop; run under ``valgrind --tool=callgrind`` with and
    without, the difference is the instructions of the events' handling)."""
    import cProfile
    import gc
    import pstats
    from pathlib import Path

    from arbiter.core.arbitration import Arbiter, Publish
    from arbiter.core.computed import Computations
    from arbiter.flipteam.scenario import loads
    from arbiter.io import recording

    lines = ["fleet recordings replayed in their live order (core only, no I/O): per forwarded step"]
    runs = []
    for d in dirs:
        heads, merged, counts = [], [], {}
        for i, v in enumerate(sorted(Path(d).iterdir(), key=lambda p: int(p.name[1:]))):
            h, recs, _ = recording.read(v)
            heads.append(h)
            for r in recs:
                merged.append((r.event.now, i, r.i, r.event))
                counts[type(r.event).__name__] = counts.get(type(r.event).__name__, 0) + 1
                for a in r.actions:
                    kind = a.key.rsplit("/", 1)[1] if isinstance(a, Publish) else type(a).__name__
                    counts[kind] = counts.get(kind, 0) + 1
                    counts["bytes published"] = counts.get("bytes published", 0) + (len(a.payload) if isinstance(a, Publish) else 0)
        merged.sort(key=lambda t: t[:3])
        sc = loads(heads[0].scenario_label, heads[0].scenario_text)
        # the tables (policy, the learner's grid) solved once and shared by every core built
        # below, as the service's fleet shares them (service/loop.py)
        memo: dict = {}
        runs.append((d, sc, heads, [(i, e) for _, i, _, e in merged][:events], memo, counts))
    gc.collect()
    gc.freeze()
    if events is not None:  # one pass, for an instruction count
        for run in runs:
            cs = [Arbiter(run[1], h.config, h.sender, Computations(run[4])) for h in run[2]]
            for i, e in run[3]:
                cs[i].handle(e)
            lines.append(f"  {run[0]}: {len(run[3])} events fed, {sum(c.counters['forwarded'] for c in cs)} steps")
        return lines

    def cores(run):
        _, sc, heads, _, memo, _ = run
        return [Arbiter(sc, h.config, h.sender, Computations(memo)) for h in heads]

    for d, *_, counts in runs:
        n = counts.get("Forward", 1)
        lines.append(f"  {d} (learn {runs[[r[0] for r in runs].index(d)][2][0].config.learn}): {n} steps; "
                     + ", ".join(f"{k} {v / n:.3f}" for k, v in sorted(counts.items()) if k != "Forward"))
    cpu: dict[str, list[float]] = {r[0]: [] for r in runs}
    for _, ordered in rounds_in_order(rounds, runs, "reverse"):
        for run in ordered:
            cs = cores(run)
            handles = [c.handle for c in cs]
            t0 = time.process_time()
            for i, e in run[3]:
                handles[i](e)
            dt = time.process_time() - t0
            cpu[run[0]].append(1e6 * dt / sum(c.counters["forwarded"] for c in cs))
    for run in runs:
        cs = cores(run)
        prof = cProfile.Profile()
        prof.enable()
        for i, e in run[3]:
            cs[i].handle(e)
        prof.disable()
        calls = sum(v[1] for v in pstats.Stats(prof).stats.values()) / sum(c.counters["forwarded"] for c in cs)
        v = cpu[run[0]]
        lines.append(f"  {run[0]}: core CPU per step median {np.median(v):.1f} us ({min(v):.1f}..{max(v):.1f}, "
                     f"{rounds} rounds); Python calls per step {calls:.1f}")
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--explore", default=",".join(EXPLORATIONS[:2]), help="rules to compare (default %(default)s)")
    ap.add_argument("--forgetting", type=float, default=LearnSettings().forgetting, help="gamma (default %(default)s)")
    ap.add_argument("--episode-forgetting", type=float, default=LearnSettings().episode_forgetting,
                    help="gamma_e, per episode (default %(default)s)")
    ap.add_argument("--prior-weight", type=float, default=LearnSettings().prior_weight, help="w (default %(default)s)")
    ap.add_argument("--seeds", default="0,1,2", help="seeds, the figures their mean (default %(default)s)")
    ap.add_argument("--only", choices=("matrix", "drift", "paper", "rise", "handle", "fleet", "replay"),
                    help="one part only")
    ap.add_argument("--recordings", help="--only replay: two fleet recording directories, comma-separated")
    ap.add_argument("--events", type=int, help="--only replay: feed only the first N events, once (for callgrind)")
    ap.add_argument("--vehicles", type=int, default=50, help="--only fleet: vehicles per half (default %(default)s)")
    ap.add_argument("--rounds", type=int, default=3, help="--only fleet: rounds (default %(default)s)")
    ap.add_argument("--seconds", type=float, default=15.0, help="--only fleet: measured seconds (default %(default)s)")
    ap.add_argument("--warmup", type=float, default=5.0, help="--only fleet: seconds before (default %(default)s)")
    ap.add_argument("--a-flags", default="", help="--only fleet: arbiter flags of half A (default: none)")
    ap.add_argument("--b-flags", default="--learn", help="--only fleet: arbiter flags of half B (default %(default)s)")
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    if args.only == "fleet":
        print(f"bench.learning: {conditions()}", flush=True)
        print("\n".join(fleet_side_by_side(args.vehicles, args.seconds, args.warmup, args.rounds,
                                           (args.a_flags, args.b_flags))), flush=True)
        return 0
    if args.only == "replay":
        print(f"bench.learning: {conditions()}", flush=True)
        print("\n".join(replay_side_by_side(args.recordings.split(","), args.rounds, args.events)), flush=True)
        return 0
    if args.only == "handle":
        print(f"bench.learning: {conditions()}", flush=True)
        print("\n".join(handle_times()))
        return 0
    print(f"bench.learning: {conditions()}; grid optima on {LearnSettings().n_directions} directions, "
          f"prior weight {args.prior_weight}, forgetting {args.forgetting} per opportunity and "
          f"{args.episode_forgetting} per episode", flush=True)
    for rule in args.explore.split(","):
        settings = LearnSettings(prior_weight=args.prior_weight, forgetting=args.forgetting,
                                 episode_forgetting=args.episode_forgetting, explore=rule)
        t = time.perf_counter()
        print(f"\n== exploration: {rule}", flush=True)
        verdict = []
        for name, part in (("matrix", matrix), ("drift", drift), ("paper", paper), ("rise", rise)):
            if args.only and args.only != name:
                continue
            lines, ok = part(settings, seeds)
            verdict.append(f"{name} {'met' if ok else 'MISSED'}")
            print("\n".join(lines), flush=True)
        print(f"{rule}: {', '.join(verdict)} ({time.perf_counter() - t:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
