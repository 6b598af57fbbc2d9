"""Start-up of the ``flipteam`` command as a user runs it: whole processes, wall time, median of
``--repeat`` runs each, side by side with ``python -c "import numpy"`` (the floor: every numeric
command needs numpy). Goals (issue 13): the paper scenario's evaluation (1000 trajectories, every
strategy) under 0.6 s; ``flipteam --help`` and ``flipteam arbiter --help`` under 0.15 s above the
floor. The host's steal and load are printed beside the figures (a shared host moves them).

    .venv/bin/python -m bench.startup [--repeat 5] [--baseline DIR] [--instructions]

``--baseline DIR``: another checkout of the repository (``git worktree add DIR COMMIT``) whose
commands run beside this one's, alternated run by run with the same interpreter (the working
directory decides which ``arbiter`` is imported), so that a burst of load hits both alike; the
ratio this / baseline is printed per command. ``--instructions``: also the instructions each
command executes (one run under ``valgrind --tool=callgrind``), which the host's load does not move.

Where the time goes: ``python -X importtime -m arbiter.cli evaluate ...`` (numpy, then
scipy.linalg for the scenario's LQR gains, ``flipteam.lqr``).
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.common import ROOT, HostLoad, conditions

FLIPTEAM = [sys.executable, "-m", "arbiter.cli"]  # what the `flipteam` script runs (arbiter.cli:main)

#: (label, argv, goal in s, goal relative to the floor?)
COMMANDS = [
    ("floor: python -c 'import numpy'", [sys.executable, "-c", "import numpy"], None, False),
    # What the evaluation pays for its LQR gains (scipy.linalg.solve_discrete_are) before computing.
    ("floor + import scipy.linalg", [sys.executable, "-c", "import numpy, scipy.linalg"], None, False),
    ("flipteam --help", [*FLIPTEAM, "--help"], 0.15, True),
    ("flipteam arbiter --help", [*FLIPTEAM, "arbiter", "--help"], 0.15, True),
    ("flipteam evaluate --trajectories 1000", [*FLIPTEAM, "evaluate", "--trajectories", "1000", "--json"], 0.6, False),
]


def run(argv: list[str], cwd: Path) -> tuple[float, float]:
    """(wall s, CPU s user + system) of one whole process. The CPU time is less moved by other
    processes on the host than the wall time (not by steal, which takes the CPU away unseen)."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    subprocess.run(argv, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
    wall = time.perf_counter() - t
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def instructions(argv: list[str], cwd: Path) -> int:
    """Instructions executed by one run of ``argv`` (callgrind's "Collected"), the whole process."""
    with tempfile.TemporaryDirectory() as tmp:
        r = subprocess.run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={tmp}/out", *argv], cwd=cwd,
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, check=True)
    return int(re.search(r"Collected : (\d+)", r.stderr).group(1))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="runs of each command (default %(default)s)")
    ap.add_argument("--baseline", type=Path, metavar="DIR", help="a checkout to run beside this one, alternated")
    ap.add_argument("--instructions", action="store_true", help="also count instructions (valgrind callgrind)")
    args = ap.parse_args(argv)
    if args.baseline is not None and not (args.baseline / "arbiter" / "cli.py").is_file():
        print(f"startup: --baseline: {args.baseline} is not a checkout of this repository", file=sys.stderr)
        return 2
    if args.instructions and shutil.which("valgrind") is None:
        print("startup: --instructions needs valgrind (apt-get install valgrind)", file=sys.stderr)
        return 2
    trees = {"this": ROOT} | ({"baseline": args.baseline.resolve()} if args.baseline else {})
    print(f"start-up, whole processes, wall time, median of {args.repeat} runs (interleaved"
          f"{', alternated with the baseline ' + str(args.baseline) if args.baseline else ''}); "
          f"{conditions()}; load average {os.getloadavg()[0]:.2f}")
    # The floor (and scipy's import) import no code of a tree: run once per round, in this one.
    runs = [(label, cmd, tree, cwd) for label, cmd, *_ in COMMANDS for tree, cwd in trees.items()
            if tree == "this" or cmd[0] != sys.executable or cmd[1] != "-c"]
    times: dict[tuple[str, str], list[float]] = {(tree, label): [] for label, _, tree, _ in runs}
    cpu: dict[tuple[str, str], list[float]] = {key: [] for key in times}
    with HostLoad() as load:
        for _ in range(args.repeat):  # interleaved: a burst of load hits every command alike
            for label, cmd, tree, cwd in runs:
                w, c = run(cmd, cwd)
                times[tree, label].append(w)
                cpu[tree, label].append(c)
    counts = {(tree, label): instructions(cmd, cwd) for label, cmd, tree, cwd in runs} if args.instructions else {}
    head = f"{'command':<40} {'tree':<9} {'median s':>9} {'min..max s':>13} {'above floor':>12} {'CPU s':>6}"
    print(head + (f" {'instructions':>13}" if counts else "") + "  goal (on the wall time)")
    floor = statistics.median(times["this", COMMANDS[0][0]])
    for label, _, goal, relative in COMMANDS:
        for tree in [t for t in trees if (t, label) in times]:
            v = sorted(times[tree, label])
            m = statistics.median(v)
            above = m - floor
            verdict = ""
            if goal is not None:
                ok = (above if relative else m) < goal
                verdict = f"{'<' if ok else 'NOT <'} {goal} s{' above the floor' if relative else ''}"
            ir = f" {counts[tree, label] / 1e6:12.0f}M" if counts else ""
            print(f"{label:<40} {tree:<9} {m:9.3f} {v[0]:6.3f}..{v[-1]:.3f} {above:12.3f} "
                  f"{statistics.median(cpu[tree, label]):6.3f}{ir}  {verdict}")
        if args.baseline and ("baseline", label) in times:
            ratio = statistics.median(times["this", label]) / statistics.median(times["baseline", label])
            cpu_ratio = statistics.median(cpu["this", label]) / statistics.median(cpu["baseline", label])
            ir = f", instructions {counts['this', label] / counts['baseline', label]:.2f}" if counts else ""
            print(f"{'':<40} this / baseline: wall {ratio:.2f}, CPU {cpu_ratio:.2f}{ir}")
    print(load)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
