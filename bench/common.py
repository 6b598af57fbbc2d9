"""What the benchmarks share: the repository root, statistics and their formatting, the
conditions line, the host's steal, and child processes that never outlive the bench."""

from __future__ import annotations

import os
import platform
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

from arbiter.tools.processes import die_with_parent, stat_cpu_seconds

ROOT = Path(__file__).resolve().parent.parent


# ---------------------------------------------------------------------- statistics


def percentile(values, q: float) -> float:
    """The ``q``-th percentile (0-100, numpy's linear interpolation) of ``values``; NaN if empty."""
    import numpy as np

    return float(np.percentile(values, q)) if len(values) else float("nan")


def median_time(fn, repeat: int = 5):
    """``(median seconds of repeat calls of fn(), the last call's result)``."""
    times, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def spread(values, fmt: str = "{:.0f}", unit: str = "") -> str:
    """``median M (min..max over N runs)``: a figure of several runs with how much the runs differed
    (on a shared host one run says little)."""
    v = sorted(values)
    if not v:
        return "-"
    f = fmt.format
    return f"median {f(statistics.median(v))}{unit} ({f(v[0])}..{f(v[-1])}{unit} over {len(v)} runs)"


def conditions() -> str:
    """The machine a figure was taken on: ``Linux x86_64, 2 cores, Python 3.12.3``."""
    return f"{platform.system()} {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"


# ---------------------------------------------------------------------- the host's steal


def _cpu_times() -> list[int]:
    with open("/proc/stat") as f:
        return [int(v) for v in f.readline().split()[1:]]  # user nice system idle iowait irq softirq steal ...


class HostLoad:
    """How busy the host was during a measurement: these machines are virtual and shared, and the
    same bench can run 2-3x slower when the hypervisor takes CPU time away (steal). Linux /proc/stat.

    ``with HostLoad() as h: ...`` then ``h.steal`` and ``h.busy``: the share of all CPU time,
    across all cores, that was stolen by the hypervisor and that was used (user + system + irq)."""

    steal = busy = float("nan")

    def __enter__(self) -> "HostLoad":
        try:
            self._t0 = _cpu_times()
        except OSError:
            self._t0 = None
        return self

    def __exit__(self, *exc) -> None:
        if self._t0 is None:
            return
        d = [b - a for a, b in zip(self._t0, _cpu_times())]
        total = sum(d[:8]) or 1
        self.steal = d[7] / total
        self.busy = (d[0] + d[1] + d[2] + d[5] + d[6]) / total

    def __str__(self) -> str:
        return f"host steal {100 * self.steal:.0f} %, busy {100 * self.busy:.0f} %"


def task_cpu_seconds(pid: int, tid: int | None = None) -> float | None:
    """CPU time (user + system) one thread ``tid`` of process ``pid`` (default its main thread,
    ``tid == pid``) has used so far (Linux /proc), None once it has gone. A service that runs one
    Python thread is at its limit when that thread's share nears a core, whatever its other
    threads take."""
    return stat_cpu_seconds(f"/proc/{pid}/task/{pid if tid is None else tid}/stat")


# ---------------------------------------------------------------------- child processes


def bench_command(name: str, *args: str) -> list[str]:
    """The command line of bench ``name`` (this file's siblings) as a child: ``python -m bench.NAME``
    (run from :data:`ROOT`, see :func:`spawn`), which is how a bench re-executes itself in another role."""
    return [sys.executable, "-m", f"bench.{name}", *args]


def spawn(argv: list[str], **kwargs) -> subprocess.Popen:
    """Start a child in its own session (so :func:`arbiter.tools.processes.stop` ends its whole group), from the repository
    root (so ``-m bench.X`` and ``-m arbiter`` resolve), killed if the bench dies (SIGKILL included).
    ``kwargs`` go to Popen (stdout, stderr, cwd, ...); stdin is /dev/null."""
    kwargs.setdefault("cwd", ROOT)
    return subprocess.Popen(argv, stdin=subprocess.DEVNULL, start_new_session=True,
                            preexec_fn=die_with_parent(signal.SIGKILL), **kwargs)


# ---------------------------------------------------------------------- what a figure was taken with


def versions(*dists: str) -> str:
    """``python 3.11.2, pymavlink 2.4.50, MAVProxy 1.8.75``: the interpreter and the installed
    distributions ``dists`` (``not installed`` for one that is not), for a bench's conditions line."""
    import importlib.metadata

    def version(dist: str) -> str:
        try:
            return importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            return "not installed"

    return ", ".join([f"python {platform.python_version()}", *(f"{d} {version(d)}" for d in dists)])


def session_cpu_seconds(sessions) -> float:
    """CPU seconds (user + system, with those of their reaped children) used so far by every process
    in the sessions ``sessions`` (the pids of children started by :func:`spawn`, each the leader
    of its own session), read from Linux's /proc; NaN elsewhere."""
    sessions = set(sessions)
    if not os.path.isdir("/proc/self"):
        return float("nan")
    ticks = 0
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"/proc/{entry.name}/stat") as f:
                stat = f.read()
        except OSError:  # gone meanwhile
            continue
        fields = stat[stat.rindex(")") + 2:].split()  # from field 3 (state) on: proc(5)
        if int(fields[3]) in sessions:  # field 6, session
            ticks += sum(int(v) for v in fields[11:15])  # fields 14-17: utime stime cutime cstime
    return ticks / os.sysconf("SC_CLK_TCK")


def checkout() -> str:
    """``commit 1a2b3c4`` (``-dirty`` when the working tree has changes) of the repository the
    bench runs from, or ``commit unknown`` outside a git checkout: which code a figure is of."""
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty", "--abbrev=7"], cwd=ROOT,
                             capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return "commit unknown"
    return f"commit {out.stdout.strip()}" if out.returncode == 0 and out.stdout.strip() else "commit unknown"
