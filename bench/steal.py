"""CPU taken away from everything else, the way a hypervisor's steal takes it: for the runs the
host does not give.

These machines are virtual; on a busy host the hypervisor deschedules a virtual CPU for a few
milliseconds at a time, and nothing in the guest runs on it meanwhile (the guest's /proc/stat
counts that time as *steal*). The steal cannot be ordered when a benchmark needs it (a quiet hour
shows 0 %), so :class:`Steal` makes the same thing inside the guest: on each CPU a process pinned
there (``sched_setaffinity``) at the top real-time priority (``SCHED_FIFO`` 99, above every
ordinary process and above the kernel's ordinary threads) spins for ``fraction * period`` of every
``period`` and sleeps for the rest. While it spins no other process can run on that CPU, as while
the hypervisor runs another guest. The CPUs' turns are staggered over the period (CPU k at k/n of
it), as independent virtual CPUs are, so the guest as a whole never stops.

What it is not: the guest's own steal counter stays at 0 (``HostLoad.steal`` reports the host's,
which a bench prints beside this), and the kernel's real-time throttle caps a CPU's real-time share
at 95 % (``/proc/sys/kernel/sched_rt_runtime_us``). It needs ``CAP_SYS_NICE`` (root): without it
:class:`Steal` raises ``PermissionError`` before anything starts.

    .venv/bin/python -m bench.steal --fraction 0.2 [--period-ms 20] [--seconds 30]

runs it standalone (beside any other command) and prints what it took, per CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time

from arbiter.tools.processes import stop
from bench.common import bench_command, spawn

DEFAULT_PERIOD_MS = 20.0  # a hypervisor's slices are milliseconds: a few ms taken every tens of ms


def _spin(cpu: int, fraction: float, period_s: float, phase: float, seconds: float | None) -> dict:
    """The taker on one CPU (the child's role): pinned, SCHED_FIFO 99, ``fraction`` of each period
    spent spinning from ``phase`` (share of the period) on; returns the CPU time it took."""
    os.sched_setaffinity(0, {cpu})
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(os.sched_get_priority_max(os.SCHED_FIFO)))
    running = [True]
    signal.signal(signal.SIGTERM, lambda *_: running.__setitem__(0, False))
    busy = fraction * period_s
    t0 = time.monotonic()
    start = t0 + phase * period_s
    end = None if seconds is None else t0 + seconds
    cpu0 = time.process_time()
    k = 0
    while running[0]:
        t = start + k * period_s
        if end is not None and t >= end:
            break
        now = time.monotonic()
        if t > now:
            time.sleep(t - now)
        until = t + busy
        while time.monotonic() < until:  # spin: nothing else runs on this CPU meanwhile
            pass
        k += 1
    span = time.monotonic() - t0
    return {"cpu": cpu, "taken": (time.process_time() - cpu0) / span if span > 0 else 0.0}


class Steal:
    """``with Steal(0.2): ...``: ``fraction`` of every CPU taken in slices of ``fraction * period_ms``
    (module docstring). ``fraction`` 0 starts nothing. After the block, ``taken`` is the share of
    each CPU the takers actually used (their CPU time over the block's wall time), a list per CPU."""

    def __init__(self, fraction: float, period_ms: float = DEFAULT_PERIOD_MS):
        if not 0.0 <= fraction < 0.95:
            raise ValueError(f"steal fraction {fraction:g}: must be in [0, 0.95) (the kernel's real-time cap)")
        self.fraction, self.period_ms = fraction, period_ms
        self.taken: list[float] = []
        self._procs: list[subprocess.Popen] = []

    def __enter__(self) -> "Steal":
        if self.fraction == 0:
            return self
        if not _may_use_fifo():
            raise PermissionError("emulated steal needs SCHED_FIFO (CAP_SYS_NICE: run as root)")
        cpus = sorted(os.sched_getaffinity(0))
        try:
            for k, cpu in enumerate(cpus):
                self._procs.append(spawn(
                    bench_command("steal", "--cpu", str(cpu), "--fraction", str(self.fraction),
                                  "--period-ms", str(self.period_ms), "--phase", str(k / len(cpus))),
                    stdout=subprocess.PIPE, text=True))
        except BaseException:  # no taker left spinning when the block never starts
            for p in self._procs:
                stop(p, timeout=5)
            raise
        return self

    def __exit__(self, *exc) -> None:
        for p in self._procs:
            stop(p, timeout=5)
        for p in self._procs:
            out = p.stdout.read().strip().splitlines() if p.stdout else []
            self.taken.append(json.loads(out[-1])["taken"] if out else float("nan"))

    def __str__(self) -> str:
        if self.fraction == 0:
            return "no emulated steal"
        taken = ", ".join(f"{100 * t:.0f} %" for t in self.taken)
        return (f"emulated steal {100 * self.fraction:.0f} % of each CPU in {self.fraction * self.period_ms:g} ms "
                f"slices every {self.period_ms:g} ms" + (f" (taken: {taken})" if taken else ""))


def _may_use_fifo() -> bool:
    """Whether this process may make a child SCHED_FIFO (checked in a throwaway child, so that this
    process's own scheduling is never touched)."""
    probe = ("import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))")
    return subprocess.run([sys.executable, "-c", probe], capture_output=True).returncode == 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fraction", type=float, required=True, help="share of each CPU to take, in [0, 0.95)")
    ap.add_argument("--period-ms", type=float, default=DEFAULT_PERIOD_MS,
                    help="one slice taken every this many ms (default %(default)s)")
    ap.add_argument("--seconds", type=float, help="stop after this long (default: until SIGTERM/SIGINT)")
    ap.add_argument("--cpu", type=int, help=argparse.SUPPRESS)  # the taker's role: one CPU
    ap.add_argument("--phase", type=float, default=0.0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if not 0.0 <= args.fraction < 0.95:
        ap.error(f"--fraction {args.fraction:g}: must be in [0, 0.95)")
    if args.cpu is not None:
        print(json.dumps(_spin(args.cpu, args.fraction, args.period_ms / 1e3, args.phase, args.seconds)), flush=True)
        return 0
    steal = Steal(args.fraction, args.period_ms)
    try:
        with steal:
            signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt))
            try:
                time.sleep(args.seconds if args.seconds is not None else 1e9)
            except KeyboardInterrupt:
                pass
    except PermissionError as e:
        print(f"bench.steal: {e}", file=sys.stderr)
        return 2
    print(steal)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
