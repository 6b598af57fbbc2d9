"""``flipteam learn``: the learning arbiter offline, episode after episode, beside the oracle (the
optimum for each episode's true p) and the fixed belief, on the same draws as a live run of the
same seed (:mod:`arbiter.evaluation.learning`).

Per window of W episodes: the three mean costs, the window's mean true p and p_hat (over k); then
the cumulative regret (against the oracle) of the learner and of the fixed belief. ``--json``
prints ``{"windows": [{"start", "end", "learner", "oracle", "fixed", "true_p", "p_hat"}],
"regret": {"learner", "fixed"}, "p_hat_final": [...]}`` (episodes from 1).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..flipteam.names import EPISODE_FORGETTING, EXPLORATIONS, FORGETTING
from ..io.cli import ConfigError, OneLineParser, floats, non_negative_int, positive_int, run_command

PROG = "flipteam learn"


def build_parser() -> argparse.ArgumentParser:
    ap = OneLineParser(prog=PROG, description="The learning arbiter offline against the oracle and the fixed belief.")
    ap.add_argument("--scenario", default="quadrotor-altitude", help="packaged scenario or TOML file")
    ap.add_argument("--believed", type=floats, metavar="P",
                    help="the believed propensity: a number or L values (default: the scenario's p)")
    ap.add_argument("--operator-p", type=floats, metavar="P",
                    help="the operator's true propensity at episode 1: a number or L values "
                         "(default: the scenario's [operator] p, else the belief)")
    ap.add_argument("--operator-drift", metavar="SPEC",
                    help="linear:END:EPISODE, exp:END:TAU or step:END:EPISODE (default: the scenario's [operator] drift)")
    ap.add_argument("--episodes", type=positive_int, default=500, help="episodes in sequence (default 500)")
    ap.add_argument("--seed", type=non_negative_int, default=0, help="x_1, the operator's and the learner's draws (default 0)")
    ap.add_argument("--window", type=positive_int, default=50, metavar="W", help="episodes per row (default 50)")
    ap.add_argument("--explore", choices=EXPLORATIONS, default=EXPLORATIONS[0],
                    help="the exploration rule (default %(default)s)")
    ap.add_argument("--forgetting", type=float, default=FORGETTING, metavar="G",
                    help="discount of the counts per opportunity, in (0, 1] (default %(default)s)")
    ap.add_argument("--episode-forgetting", type=float, default=EPISODE_FORGETTING, metavar="GE",
                    help="discount of the counts per episode, in (0, 1] (default %(default)s)")
    ap.add_argument("--prior-weight", type=float, default=1.0, metavar="W0",
                    help="Beta pseudo-count of the belief (default 1)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--plots", metavar="DIR", help="draw p_hat against the true p and the regret curves into DIR")
    return ap


def _profile(values, L: int, flag: str):
    from ..flipteam.model import ModelError
    from ..flipteam.scenario import operator_truth

    try:
        return operator_truth(values[0] if len(values) == 1 else list(values), None, L, flag).p
    except ModelError as exc:
        raise ConfigError(str(exc).replace(f"{flag}.p", flag)) from None


def main(argv: list[str] | None = None) -> int:
    return run_command(PROG, build_parser, _main, argv, signals=False)


def _main(argv: list[str], stop) -> int:
    import numpy as np

    from ..evaluation.learning import LearnSettings, episode_draws, learning_figures, run_learning
    from ..flipteam.model import ModelError
    from ..flipteam.operator_truth import OperatorTruth
    from ..flipteam.scenario import drift_of
    from ..io.scenario_file import load
    from ..flipteam.threshold import thresholds

    args = build_parser().parse_args(argv)
    try:
        sc = load(args.scenario)
    except ModelError as exc:
        raise ConfigError(f"--scenario: {str(exc).splitlines()[0]}") from None
    m = sc.model
    if not (0.0 < args.forgetting <= 1.0):
        raise ConfigError(f"--forgetting: must lie in (0, 1], got {args.forgetting:g}")
    if not (0.0 < args.episode_forgetting <= 1.0):
        raise ConfigError(f"--episode-forgetting: must lie in (0, 1], got {args.episode_forgetting:g}")
    if not (args.prior_weight > 0 and np.isfinite(args.prior_weight)):
        raise ConfigError(f"--prior-weight: must be a positive number, got {args.prior_weight:g}")
    believed = m if args.believed is None else m.with_p(_profile(args.believed, m.L, "--believed"))
    if args.operator_p is not None:
        p0 = _profile(args.operator_p, m.L, "--operator-p")
    else:
        p0 = sc.operator.p if sc.operator is not None else believed.p
    try:
        drift = drift_of(sc, args.operator_drift)
    except ValueError as exc:
        raise ConfigError(f"--operator-drift: {exc}") from None
    truth = OperatorTruth(p0, drift)
    plots = Path(args.plots) if args.plots else None
    if plots is not None and plots.exists() and not plots.is_dir():
        raise ConfigError(f"--plots: {plots} is a file, not a directory")
    try:
        plots is None or plots.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--plots: cannot create {plots}: {exc.strerror}") from None
    settings = LearnSettings(prior_weight=args.prior_weight, forgetting=args.forgetting,
                             episode_forgetting=args.episode_forgetting, explore=args.explore)

    def progress(what, n, total):  # long runs show progress on stderr (stdout stays the result)
        if total >= 200 and (n % (total // 10) == 0 or n == total):
            print(f"{PROG}: {what}: {n}/{total} episodes", file=sys.stderr, flush=True)

    draws = episode_draws(sc.x1_mean, sc.x1_cov, m.L, args.seed, args.episodes)
    run = run_learning(believed, truth, draws, args.seed, settings, progress=progress)
    out = run.summary(args.window)
    if plots is not None:
        lo, hi = thresholds(believed)
        learning_figures(run, lo, hi, plots)
    if args.json:
        print(json.dumps(out))
        return 0
    drift_text = "" if drift is None else f", drift {':'.join(f'{v:g}' if not isinstance(v, str) else v for v in drift)}"
    print(f"{sc.name}: believed p mean {believed.p.mean():.3g}, true p at episode 1 mean {np.mean(p0):.3g}{drift_text}; "
          f"{args.episodes} episodes, seed {args.seed}, exploration {args.explore}, forgetting {args.forgetting:g} "
          f"per opportunity and {args.episode_forgetting:g} per episode, "
          f"prior weight {args.prior_weight:g}; costs are window means on the same draws")
    head = f"{'episodes':>11} {'learner':>9} {'oracle':>9} {'fixed':>9} {'true p':>7} {'p_hat':>7}"
    print(head)
    print("-" * len(head))
    for w in out["windows"]:
        print(f"{w['start']:>5}-{w['end']:<5} {w['learner']:>9.3f} {w['oracle']:>9.3f} {w['fixed']:>9.3f} "
              f"{w['true_p']:>7.3f} {w['p_hat']:>7.3f}")
    print(f"cumulative regret over {args.episodes} episodes: learner {out['regret']['learner']:.2f}, "
          f"fixed belief {out['regret']['fixed']:.2f}")
    if plots is not None:
        print(f"figures: {plots / 'p_hat.png'}, {plots / 'regret.png'}")
    return 0
