"""Any bench, of this checkout and of another, side by side: rounds alternated in one run.

``python -m bench.sides --base DIR --rounds 3 [--figure NAME=REGEX ...] -- BENCH [ARGS ...]`` runs
``python -m bench.BENCH ARGS`` from this checkout and from DIR (a git worktree of the commit to
compare with: each side's bench and code, ``PYTHONPATH`` its own), every round both, which goes
first alternating (:func:`~bench.common.rounds_in_order`, ``reverse``), one process at a time. Each
``--figure`` is a regular expression whose first group is a number in a bench's output (stdout and
stderr): it is printed per side as median (min..max) over the rounds, with the ratio of the medians
this / base and the median of the rounds' own ratios (each round's two runs met the same host). For
the benches that have no ``--against``/``--baseline`` of their own.
"""

from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys

from .common import HostLoad, checkout, conditions, median_range, rounds_in_order, spawn_piped


def _figures(text: str, patterns: dict) -> dict:
    out = {}
    for name, pattern in patterns.items():
        found = re.findall(pattern, text, re.MULTILINE)
        out[name] = [float(f[0] if isinstance(f, tuple) else f) for f in found]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.sides", description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, metavar="DIR", help="the other checkout (a git worktree)")
    ap.add_argument("--this", metavar="DIR", default=None,
                    help="this side's checkout (default: the one running; a worktree of HEAD keeps others' edits out)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--figure", action="append", default=[], metavar="NAME=REGEX",
                    help="a number in the output (the regex's first group); repeatable")
    ap.add_argument("--timeout", type=float, default=1800.0, metavar="S", help="of one run (default %(default)s)")
    ap.add_argument("--quiet", action="store_true", help="print the figures only, not each run's output")
    ap.add_argument("bench", nargs=argparse.REMAINDER, help="-- BENCH [ARGS ...]")
    args = ap.parse_args(argv)
    command = args.bench[1:] if args.bench[:1] == ["--"] else args.bench
    if not command:
        ap.error("give the bench after --")
    patterns = dict(f.split("=", 1) for f in args.figure)
    trees = {"this": args.this, "base": args.base}
    got: dict = {side: [] for side in trees}
    with HostLoad() as load:
        for rnd, order in rounds_in_order(args.rounds, trees, "reverse"):
            for side in order:
                proc = spawn_piped([sys.executable, "-m", f"bench.{command[0]}", *command[1:]], trees[side])
                try:
                    out, err = proc.communicate(timeout=args.timeout)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    out, err = proc.communicate()
                text = out + err
                if not args.quiet:
                    print(f"--- round {rnd + 1}, {side} (exit {proc.returncode})\n{text.rstrip()}", flush=True)
                got[side].append(_figures(text, patterns))
    print(f"bench.sides: {' '.join(command)}; {args.rounds} rounds alternated; this: {args.this or checkout()}, "
          f"base: {args.base}; {conditions()}; {load}")
    for name in patterns:
        # a round whose run did not print the figure (it failed: its output above) is left out, and said
        per = {side: [statistics.median(r[name]) if r[name] else None for r in got[side]] for side in trees}
        ratios = [a / b for a, b in zip(per["this"], per["base"]) if a is not None and b]
        held = {side: [v for v in vs if v is not None] for side, vs in per.items()}
        m = {side: statistics.median(v) if v else float("nan") for side, v in held.items()}
        missing = {side: args.rounds - len(v) for side, v in held.items() if len(v) < args.rounds}
        print(f"  {name}: this {median_range(held['this'], '{:.4g}')}, base {median_range(held['base'], '{:.4g}')}; "
              f"this/base {m['this'] / m['base'] if m['base'] else float('nan'):.3f} (medians), "
              f"rounds' ratios {median_range(ratios, '{:.3f}')}"
              + "".join(f"; not in {k} of {side}'s rounds" for side, k in missing.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
