"""Start-up of the ``flipteam`` command as a user runs it: whole processes, wall time, median of
``--repeat`` runs each, side by side with ``python -c "import numpy"`` (the floor: every numeric
command needs numpy). Goals (issue 13): the paper scenario's evaluation (1000 trajectories, every
strategy) under 0.6 s; ``flipteam --help`` and ``flipteam arbiter --help`` under 0.15 s above the
floor. The host's steal and load are printed beside the figures (a shared host moves them).

    .venv/bin/python -m bench.startup [--repeat 5]

Where the time goes: ``python -X importtime -m arbiter.cli evaluate ...`` (scipy.stats is imported
only for the Sobol directions of n >= 3, arbiter/flipteam/optimum.py).
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import time

from bench.common import ROOT, HostLoad, conditions

FLIPTEAM = [sys.executable, "-m", "arbiter.cli"]  # what the `flipteam` script runs (arbiter.cli:main)

#: (label, argv, goal in s, goal relative to the floor?)
COMMANDS = [
    ("floor: python -c 'import numpy'", [sys.executable, "-c", "import numpy"], None, False),
    ("flipteam --help", [*FLIPTEAM, "--help"], 0.15, True),
    ("flipteam arbiter --help", [*FLIPTEAM, "arbiter", "--help"], 0.15, True),
    ("flipteam evaluate --trajectories 1000", [*FLIPTEAM, "evaluate", "--trajectories", "1000", "--json"], 0.6, False),
]


def run(argv: list[str]) -> tuple[float, float]:
    """(wall s, CPU s user + system) of one whole process. The CPU time is less moved by other
    processes on the host than the wall time (not by steal, which takes the CPU away unseen)."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    subprocess.run(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
    wall = time.perf_counter() - t
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="runs of each command (default %(default)s)")
    args = ap.parse_args(argv)
    print(f"start-up, whole processes, wall time, median of {args.repeat} runs (interleaved); {conditions()}; "
          f"load average {os.getloadavg()[0]:.2f}")
    times: dict[str, list[float]] = {label: [] for label, *_ in COMMANDS}
    cpu: dict[str, list[float]] = {label: [] for label, *_ in COMMANDS}
    with HostLoad() as load:
        for _ in range(args.repeat):  # interleaved: a burst of load hits every command alike
            for label, cmd, *_ in COMMANDS:
                w, c = run(cmd)
                times[label].append(w)
                cpu[label].append(c)
    floor = statistics.median(times[COMMANDS[0][0]])
    print(f"{'command':<40} {'median s':>9} {'min..max s':>13} {'above floor':>12} {'CPU s':>6}  goal (on the wall time)")
    for label, _, goal, relative in COMMANDS:
        v = sorted(times[label])
        m = statistics.median(v)
        above = m - floor
        verdict = ""
        if goal is not None:
            ok = (above if relative else m) < goal
            verdict = f"{'<' if ok else 'NOT <'} {goal} s{' above the floor' if relative else ''}"
        print(f"{label:<40} {m:9.3f} {v[0]:6.3f}..{v[-1]:.3f} {above:12.3f} {statistics.median(cpu[label]):6.3f}  {verdict}")
    print(load)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
