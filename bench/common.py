"""What the benchmarks share: the repository root, statistics and their formatting, the
conditions line, the host's steal, rounds alternated between the sides compared, and child
processes that never outlive the bench: the stack (arbiter, operator, plant) on fresh loopback
ports, a fleet's arbiter and vehicles, and groups of children stopped together."""

from __future__ import annotations

import contextlib
import json
import os
import platform
import signal
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

from arbiter.tools.processes import Child, die_with_parent, free_endpoint, free_port, stat_cpu_seconds, stop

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
    if not len(values):
        return "-"
    return f"median {median_range(values, fmt, unit, unit)[:-1]} over {len(values)} runs)"


def median_range(values, fmt: str = "{:.0f}", unit: str = "", max_unit: str = "") -> str:
    """``M (min..max)`` (``unit`` after the median, ``max_unit`` after the max): one figure over the
    rounds, ``-`` if none."""
    v = sorted(values)
    if not v:
        return "-"
    f = fmt.format
    return f"{f(statistics.median(v))}{unit} ({f(v[0])}..{f(v[-1])}{max_unit})"


def conditions() -> str:
    """The machine a figure was taken on: ``Linux x86_64, 2 cores, Python 3.12.3``."""
    return f"{platform.system()} {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"


# ---------------------------------------------------------------------- rounds


def rounds_in_order(rounds: int, sides, order: str = "same"):
    """``(round, [the sides in that round's order])`` for round 0 .. ``rounds - 1``: every side once a
    round, so that the sides compared meet the same host. ``order``: ``same`` (A B, A B, ...),
    ``reverse`` (A B, B A, ...: which goes first alternates) or ``rotate`` (A B C, B C A, C A B, ...:
    each side takes each place in turn, so that a drift in the host's load falls on each alike)."""
    sides = list(sides)
    for rnd in range(rounds):
        if order == "same":
            yield rnd, list(sides)
        elif order == "reverse":
            yield rnd, sides[::-1] if rnd % 2 else list(sides)
        elif order == "rotate":
            shift = rnd % len(sides)
            yield rnd, sides[shift:] + sides[:shift]
        else:
            raise ValueError(f"order {order!r}: same, reverse or rotate")


def alternate(rounds: int, sides, run, order: str = "same") -> dict:
    """``run(side, round)`` for every side in every round (:func:`rounds_in_order`), and each side's
    results in round order: ``{side: [result of round 0, of round 1, ...]}`` (the sides hashable,
    the dict in the order of ``sides``)."""
    out: dict = {side: [] for side in sides}
    for rnd, ordered in rounds_in_order(rounds, sides, order):
        for side in ordered:
            out[side].append(run(side, rnd))
    return out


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


def tcp_traffic(ports) -> dict:
    """What the established TCP connections whose local port is one of ``ports`` (listeners: a
    Zenoh router's, or the arbiters' own) have carried so far, summed: ``bytes_in``/``bytes_out``
    (received / sent by the listening side) and ``segments_in``/``segments_out`` (their data
    segments), from the kernel's per-socket counters (``ss -ti``, Linux); NaN each where ``ss``
    is not there. A connection closed between two readings takes its counts with it."""
    out = dict.fromkeys(("bytes_in", "bytes_out", "segments_in", "segments_out"), 0)
    ports = sorted(set(ports))
    if not ports:
        return out
    where = "( " + " or ".join(f"sport = :{p}" for p in ports) + " )"
    try:
        text = subprocess.run(["ss", "-tinHn", "state", "established", where], capture_output=True, text=True,
                              timeout=10).stdout
    except (OSError, subprocess.TimeoutExpired):
        return dict.fromkeys(out, float("nan"))
    names = {"bytes_received": "bytes_in", "bytes_sent": "bytes_out", "data_segs_in": "segments_in",
             "data_segs_out": "segments_out"}
    for field in text.split():
        key, _, value = field.partition(":")
        if key in names and value.isdigit():
            out[names[key]] += int(value)
    return out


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


def arbiter_command(*args: str) -> list[str]:
    """The command line of ``flipteam ARGS`` as a child: ``python -m arbiter ARGS`` (run from a
    checkout, see :func:`spawn`'s ``tree``, it is that checkout's)."""
    return [sys.executable, "-m", "arbiter", *args]


def spawn_piped(argv: list[str], tree: str | None = None) -> subprocess.Popen:
    """:func:`spawn` with stdout and stderr pipes (text); ``tree``: a child of that other checkout
    (run from it, its packages first on ``PYTHONPATH``)."""
    kw = {} if tree is None else {"cwd": tree, "env": {**os.environ, "PYTHONPATH": tree}}
    return spawn(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


class Lines:
    """A process's stderr pipe, read on a thread (so the pipe never fills), searchable."""

    def __init__(self, proc: subprocess.Popen):
        self.lines: list[str] = []
        self._t = threading.Thread(target=lambda: self.lines.extend(ln.rstrip() for ln in proc.stderr), daemon=True)
        self._t.start()

    def wait_for(self, fragment: str, count: int, timeout: float) -> None:
        """Until ``count`` lines contain ``fragment``; RuntimeError after ``timeout`` s."""
        end = time.monotonic() + timeout
        while sum(fragment in ln for ln in list(self.lines)) < count:
            if time.monotonic() > end:
                raise RuntimeError(f"waited {timeout:g} s for {count} x {fragment!r}: {self.lines[-3:]}")
            time.sleep(0.05)

    def join(self) -> list[str]:
        """Every line, once the pipe has closed (at most 10 s)."""
        self._t.join(10)
        return self.lines


class Processes:
    """Children of :func:`spawn` (or any Popen) stopped together, also on error: ``with Processes()
    as ps: p = ps.add(spawn(...))``. :meth:`stop` sends SIGTERM to every one still running at once
    (they stop in parallel), then :func:`arbiter.tools.processes.stop` each, the last started first
    (``timeout`` s, then SIGKILL)."""

    def __init__(self, timeout: float = 3.0):
        self.timeout = timeout
        self.procs: list[subprocess.Popen] = []

    def add(self, proc: subprocess.Popen) -> subprocess.Popen:
        self.procs.append(proc)
        return proc

    def stop(self) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    if os.getpgid(p.pid) == p.pid:  # a session of its own (spawn): its whole group
                        os.killpg(p.pid, signal.SIGTERM)
                    else:
                        p.terminate()
        for p in reversed(self.procs):
            stop(p, timeout=self.timeout)
        self.procs.clear()

    def __enter__(self) -> "Processes":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def start_fleet_arbiter(n: int, first: int, port: int, *flags: str, tree: str | None = None,
                        timeout: float = 120.0) -> tuple[subprocess.Popen, Lines]:
    """``flipteam arbiter --fleet N --fleet-start FIRST`` (vehicles v<first>..v<first + n - 1> on
    udpin ports ``port``.., ``flags`` after: the Zenoh ones among them), of this checkout or of
    ``tree``, and its stderr; returns once it has said it serves them (``timeout`` s)."""
    proc = spawn_piped(arbiter_command("arbiter", "--fleet", str(n), "--fleet-start", str(first),
                                       "--mavlink", f"udpin:127.0.0.1:{port}", *flags), tree)
    lines = Lines(proc)
    try:
        lines.wait_for(f"{n} vehicles v{first}..v{first + n - 1}:", 1, timeout)
    except RuntimeError:
        stop(proc, timeout=3.0)
        raise
    return proc, lines


def start_fleet_vehicles(n: int, base_port: int, seconds: float, warmup: float, *flags: str) -> subprocess.Popen:
    """bench/fleet.py's vehicles mode: ``n`` simulated vehicles sending to udp ports ``base_port``..,
    measuring for ``seconds`` after ``warmup``; :func:`fleet_vehicles_result` reads what they measured."""
    return spawn_piped(bench_command("fleet", "--mode", "vehicles", "--n", str(n), "--base-port", str(base_port),
                                     "--seconds", str(seconds), "--warmup", str(warmup), *flags))


def fleet_vehicles_result(proc: subprocess.Popen, timeout: float) -> dict:
    """The JSON the vehicles of :func:`start_fleet_vehicles` print when done (RuntimeError if they failed)."""
    out, err = proc.communicate(timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"vehicles exited {proc.returncode}: {err.strip().splitlines()[-1:]}")
    return json.loads(out.strip().splitlines()[-1])


def start_fleet_operators(n: int, endpoints: str, mode: str = "peer", first: int = 1) -> subprocess.Popen:
    """bench/fleet.py's operators mode: ``n`` simulated operators of vehicles v<first>.. in one
    Zenoh session (``mode``, connected to the comma-separated ``endpoints``), until SIGTERM."""
    return spawn(bench_command("fleet", "--mode", "operators", "--n", str(n), "--first", str(first),
                               "--endpoint", endpoints, "--zenoh-mode", mode),
                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


class Stack:
    """The arbiter, and with :meth:`operator` and :meth:`plant` the simulated operator and vehicle,
    as ``flipteam`` subcommands (:class:`arbiter.tools.processes.Child`: stderr kept in ``.lines``)
    on fresh loopback ports: the arbiter's MAVLink udpin ``udp`` and Zenoh listener ``endpoint``.
    ``with Stack(...) as st:`` stops them all at the end (:meth:`stop`)."""

    def __init__(self, *arbiter_args: str):
        self.udp, self.endpoint = free_port(), free_endpoint()
        self.children: list[Child] = []
        self.arbiter = self._start("arbiter", "--mavlink", f"udpin:127.0.0.1:{self.udp}", "--listen", self.endpoint,
                                   *arbiter_args)

    def _start(self, name: str, *argv: str) -> Child:
        self.children.append(Child(name, [name, *argv]))
        return self.children[-1]

    def operator(self, *args: str) -> Child:
        """``flipteam operator`` connected to the arbiter, ``args`` after."""
        return self._start("operator", "--connect", self.endpoint, *args)

    def plant(self, *args: str) -> Child:
        """``flipteam plant`` sending to the arbiter's udp port, ``args`` after."""
        return self._start("plant", "--mavlink", f"udpout:127.0.0.1:{self.udp}", *args)

    def stop(self) -> None:
        """Each child, the last started first (SIGTERM, SIGKILL after 10 s); one already stopped is
        left as it is (so that a bench may stop one first, e.g. the arbiter)."""
        for child in reversed(self.children):
            child.stop()

    def __enter__(self) -> "Stack":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def stats(lines: list[str], prog: str) -> dict:
    """The JSON of the last ``flipteam PROG: stats {...}`` line (a process prints it at exit), {} if none."""
    head = f"flipteam {prog}: stats "
    line = next((ln for ln in reversed(lines) if ln.startswith(head)), None)
    return json.loads(line[len(head):]) if line else {}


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
