"""The ``flipteam`` command: one entry point, a subcommand per job.

Every user error (bad flag, bad model file, impossible request) ends in one line on stderr that
names the problem and exit status 2; never a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from .io.cli import ConfigError, OneLineParser, floats, non_negative, non_negative_int, positive_int, run_command

# Subcommands served by another module's own main(): ``flipteam plant ARGS`` == ``python -m plant_sim ARGS``.
# name -> (module, one line of help). numpy is imported only by the subcommands that need it, so
# that ``flipteam health`` starts as fast as ``python -m arbiter.tools.health``.
DELEGATED = {
    "arbiter": ("arbiter.service.command", "the arbitration service for one vehicle or a fleet"),
    "demo": ("arbiter.tools.demo", "vehicle, operator and arbiter on loopback, live beside offline"),
    "learn": ("arbiter.tools.learn", "the learning arbiter offline against the oracle and the fixed belief"),
    "replay": ("arbiter.service.replay", "replay a recording through the core, bit for bit"),
    "plant": ("plant_sim.cli", "the simulated MAVLink vehicle"),
    "operator": ("operator_sim.cli", "the simulated operator"),
    "router": ("arbiter.tools.router", "a Zenoh router"),
    "health": ("arbiter.tools.health", "a health probe over Zenoh (container healthchecks)"),
    "console": ("arbiter.tools.console", "the operator console in the browser: a person on the loop"),
}


def _vector(text: str):
    import numpy as np

    return np.array(floats(text))


def _load(args):
    from .io.scenario_file import load

    return load(args.model)


def _state_arg(model, x, flag):
    if x is not None and x.shape != (model.n,):
        raise ConfigError(f"{flag}: expected {model.n} comma-separated values, got {x.shape[0]}")
    return x


def cmd_solve(args) -> int:
    import numpy as np

    from .flipteam.recursion import theorem1

    sc = _load(args)
    sched = theorem1(sc.model)
    if args.json:
        print(json.dumps(sched.to_json()))
        return 0
    print(f"{sc.name}: n = {sc.model.n}, L = {sc.model.L}; Theorem 1 regimes by step k")
    print(f"{'k':>3} {'p_k':>5} {'alpha=H':>8} {'alpha=A':>9} {'tr P^H_k':>10} {'tr P^A_k':>10}")
    for i in range(sc.model.L):
        print(f"{i + 1:>3} {sc.model.p[i]:5.2f} {sched.regime_H[i]:>8} {sched.regime_A[i]:>9} "
              f"{np.trace(sched.P_H[i]):10.4f} {np.trace(sched.P_A[i]):10.4f}")
    return 0


def cmd_threshold(args) -> int:
    from .flipteam import threshold

    sc = _load(args)
    lo, hi = threshold.thresholds(sc.model)
    out = {"p_lower": lo.tolist(), "p_upper": hi.tolist()}
    x = _state_arg(sc.model, args.x, "--x")
    if x is not None:
        out["p_star"] = threshold.p_star_profile(sc.model, x).tolist()
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"{'k':>3} {'p_k':>5} {'p_lower':>8} {'p_upper':>8}" + (f" {'p*(x)':>8}" if x is not None else ""))
    for i in range(sc.model.L):
        extra = f" {out['p_star'][i]:8.4f}" if x is not None else ""
        print(f"{i + 1:>3} {sc.model.p[i]:5.2f} {lo[i]:8.4f} {hi[i]:8.4f}{extra}")
    return 0


class _Progress:
    """A one-line progress bar on stderr (only when stderr is a terminal)."""

    def __init__(self, total: int, enabled: bool):
        self.total, self.done, self.enabled, self.t0 = total, 0, enabled, time.perf_counter()

    def __call__(self, label: str) -> None:
        self.done += 1
        if self.enabled:
            bar = "#" * (20 * self.done // self.total)
            sys.stderr.write(f"\r[{bar:<20}] {self.done}/{self.total} {label:<24} "
                             f"{time.perf_counter() - self.t0:5.1f} s")
            if self.done == self.total:
                sys.stderr.write("\n")
            sys.stderr.flush()


def cmd_evaluate(args) -> int:
    from .evaluation import exact, report, strategies
    from .evaluation.montecarlo import draw

    sc = _load(args)
    if args.vehicles is not None or args.people is not None or args.switch_time is not None:
        return _evaluate_fleet(args, sc)
    model = sc.model
    names = args.strategies or list(strategies.STRATEGIES)
    for name in names:
        if name not in strategies.STRATEGIES:
            raise ConfigError(f"--strategies: unknown strategy {name!r} (known: {', '.join(strategies.STRATEGIES)})")
    solved = strategies.Solved(model)
    if args.exact:
        x1 = _state_arg(model, args.x1 if args.x1 is not None else sc.x1_mean, "--x1")
        start = args.alpha1 == "H"
        costs = {}
        for name in names:
            if name == "flipteam-adaptive":
                continue  # it learns across episodes: no single-start expectation
            start_H = strategies.START_H.get(name, False) if args.alpha1 is None else start
            costs[name] = exact.exhaustive_cost(model, strategies.policy_for(name, solved), x1, start_H)
        alpha = args.alpha1 or "A"
        opt = exact.exhaustive_optimum(model, x1, alpha == "H")
        out = {"x1": x1.tolist(), "alpha1": alpha, "strategies": costs, "optimum": opt}
        if args.json:
            print(json.dumps(out))
        else:
            print(f"exact expected cost from x1 = {x1.tolist()}, alpha1 = {alpha} (Flip-Team) "
                  f"over every override outcome")
            for name, c in costs.items():
                print(f"  {name:<22} {c:10.4f}")
            print(f"  {'team optimum':<22} {opt:10.4f}")
        return 0
    if args.x1 is not None or args.alpha1 is not None:
        raise ConfigError("--x1 and --alpha1 go with --exact")
    draws = draw(args.trajectories, model.L, sc.x1_mean, sc.x1_cov, args.seed)
    progress = _Progress(len(names), sys.stderr.isatty() and not args.json)
    t0 = time.perf_counter()
    results = strategies.run_all(model, draws, names, solved=solved, progress=progress)
    elapsed = time.perf_counter() - t0
    exact_costs = {}
    for name in names:
        if name in ("always-autonomous", "always-human"):
            M = exact.fixed_authority_matrix(model, human=name == "always-human")
            exact_costs[name] = exact.gaussian_quadratic(M, sc.x1_mean, sc.x1_cov)
        elif name == "flipteam-theorem":
            exact_costs[name] = exact.gaussian_quadratic(solved.schedule.P_A[0], sc.x1_mean, sc.x1_cov)
    if args.plots:
        from .evaluation import plots

        out = Path(args.plots)
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"--plots: cannot create {out}: {exc.strerror}") from None
        plots.policy_timeline(solved.schedule, results.get("flipteam-optimal"), out / "policy_timeline.png")
        plots.cost_to_go(results, out / "cost_to_go.png")
    if args.json:
        print(json.dumps(report.metrics_json(results, exact_costs)))
    else:
        cond = (f"{sc.name}: {args.trajectories} trajectories, x1 ~ N({sc.x1_mean.tolist()}, cov), "
                f"seed {args.seed}, L = {model.L}; Monte Carlo {elapsed:.2f} s")
        print(report.table(results, exact_costs, cond))
        if args.plots:
            print(f"figures: {Path(args.plots) / 'policy_timeline.png'}, {Path(args.plots) / 'cost_to_go.png'}")
    return 0


def _evaluate_fleet(args, sc) -> int:
    """``evaluate --vehicles N --people 1``: one person for a fleet (issue 26; docs/evaluation.md)."""
    if args.vehicles is None:
        raise ConfigError("--people and --switch-time go with --vehicles")
    if args.people is not None and args.people != 1:
        raise ConfigError(f"--people: one person is modelled, got {args.people}")
    for flag, given in (("--exact", args.exact), ("--strategies", args.strategies), ("--plots", args.plots),
                        ("--x1", args.x1 is not None), ("--alpha1", args.alpha1)):
        if given:
            raise ConfigError(f"{flag} does not go with --vehicles")
    from .evaluation import fleet
    from .flipteam.person import DEFAULT_SWITCH_TIME, switch_steps
    from .flipteam.strategies import Solved, policy_for

    model, N, T = sc.model, args.vehicles, args.trajectories
    seconds = DEFAULT_SWITCH_TIME if args.switch_time is None else args.switch_time
    S = switch_steps(seconds, sc.dt or 1.0)
    draws = fleet.fleet_draws(T, N, model.L, sc.x1_mean, sc.x1_cov, args.seed)
    t0 = time.perf_counter()
    runs = fleet.evaluate(model, policy_for("flipteam-optimal", Solved(model)), draws, N, S)
    if args.json:
        print(json.dumps(fleet.fleet_json(runs, N, T, args.seed)))
    else:
        print(fleet.fleet_table(runs, f"{sc.name}: {N} vehicles, 1 person, switch time {seconds:g} s = {S} steps, "
                                      f"{T} fleet episodes, seed {args.seed}, L = {model.L}, flipteam-optimal per "
                                      f"vehicle; {time.perf_counter() - t0:.2f} s"))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="flipteam", description="Flip-Team authority arbitration: the mathematics, the evaluation and the simulators.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)

    def model_arg(p, flag="--model"):
        p.add_argument(flag, "--scenario", dest="model", default="quadrotor-altitude",
                       help="packaged scenario name or model TOML file (default: quadrotor-altitude)")

    p = sub.add_parser("solve", help="Theorem 1: P^H_k, P^A_k and the regimes")
    model_arg(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_solve)

    p = sub.add_parser("threshold", help="Theorem 2: p_lower, p_upper per k and p*(x)")
    model_arg(p)
    p.add_argument("--x", type=_vector, help="state for p*(x), comma-separated")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_threshold)

    p = sub.add_parser("evaluate", help="the paper's evaluation: Monte Carlo table and figures, or --exact")
    model_arg(p)
    p.add_argument("--trajectories", type=positive_int, default=1000)
    p.add_argument("--seed", type=non_negative_int, default=0)
    p.add_argument("--strategies", type=lambda s: s.split(","), help="comma-separated subset")
    p.add_argument("--json", action="store_true")
    p.add_argument("--plots", metavar="DIR", help="write the paper's two figures as PNG into DIR")
    p.add_argument("--exact", action="store_true", help="exact expected cost from --x1 over every override outcome")
    p.add_argument("--x1", type=_vector, help="initial state for --exact (default: the scenario mean)")
    p.add_argument("--alpha1", choices=("H", "A"), help="initial authority for --exact (default: each strategy's own)")
    p.add_argument("--vehicles", type=positive_int, metavar="N", help="a fleet of N vehicles and one person (issue 26)")
    p.add_argument("--people", type=positive_int, help="people of the fleet (1: the one supported)")
    p.add_argument("--switch-time", type=non_negative, metavar="SECONDS",
                   help="the person's attention switch between vehicles (default 0.5 s)")
    p.set_defaults(func=cmd_evaluate)

    for name, (module, text) in DELEGATED.items():
        sub.add_parser(name, help=f"{text} (see 'flipteam {name} --help')", add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in DELEGATED:
        import importlib

        return importlib.import_module(DELEGATED[argv[0]][0]).main(argv[1:])
    # One BLAS thread for solve, threshold and evaluate, unless the user chose (read when numpy is
    # first imported, which is after this line): their products are small (pieces x directions,
    # trajectories x n^2), and OpenBLAS's threads cost more than they give there; on this 2-core
    # host `evaluate --trajectories 1000` took 0.5 s of CPU with one thread against 0.8-1.0 s with
    # two, and as much wall time or less at 10^5 trajectories, the output byte-identical
    # (bench/startup.py, docs/measurements.md "Start-up").
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    # build_parser=None: "flipteam solve --help" is the subcommand's help, printed by its parser.
    return run_command("flipteam", None, _main, argv, signals=False)


def _main(argv: list[str], stop) -> int:
    args = build_parser().parse_args(argv)
    # Imported after parsing: flipteam.model imports numpy, which `flipteam --help` does not need
    # (bench/startup.py). A ModelError is reported as the one-line ConfigError it would have been.
    from .flipteam.model import ModelError

    try:
        return args.func(args)
    except ModelError as exc:
        raise ConfigError(str(exc)) from None


if __name__ == "__main__":
    sys.exit(main())
