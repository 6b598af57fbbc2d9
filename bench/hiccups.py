"""The host's hiccups: how late a process that only sleeps wakes up, measured beside a benchmark.

A run of ``bench.fleet`` on these machines sometimes has a p99 ten times its neighbours', with a
hundred drops, and nothing in the code under test explains it. Whether the host itself stopped
(the hypervisor descheduling the virtual machine without counting steal, the kernel busy in
interrupts) or the code did is told apart here: a process at the top real-time priority
(``SCHED_FIFO``, above every ordinary process, so that no load of ours can delay it) sleeps
1 ms at a time, ``clock_nanosleep`` to an absolute time, and records how late each wake-up was.
An ordinary process's CPU demand cannot make it late; the host can. Its own CPU use is negligible
(a wake-up a millisecond).

``with Hiccups() as h: ...`` then ``h.result``: ``max_ms`` (the latest wake-up), ``p999_ms``,
``over_5ms`` (how many wake-ups were later than 5 ms), ``lost_ms`` (the time lost in wake-ups later
than 2 ms) and ``fifo`` (whether it ran at real-time priority; without ``CAP_SYS_NICE`` it runs as
an ordinary process and then also sees the CPU contention of the processes beside it).

    .venv/bin/python -m bench.hiccups --seconds 30

prints the same for a standalone run (beside any other command). Under ``bench.steal``'s takers
(the same top priority) it also sees their slices: the two are not meant to be read together.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import time

from arbiter.tools.processes import stop
from bench.common import bench_command, spawn

PERIOD_S = 0.001
_FIFO_PRIORITY = 98  # below bench.steal's takers (99), above everything else


def _meter(seconds: float | None) -> dict:
    """The meter's role (a child): sleep PERIOD_S at a time to absolute times, each wake-up's
    lateness kept; until SIGTERM or ``seconds``."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(_FIFO_PRIORITY))
        fifo = True
    except PermissionError:
        fifo = False
    running = [True]
    signal.signal(signal.SIGTERM, lambda *_: running.__setitem__(0, False))
    late: list[float] = []
    clock = time.CLOCK_MONOTONIC
    t = time.clock_gettime(clock)
    end = None if seconds is None else t + seconds
    while running[0] and (end is None or t < end):
        t += PERIOD_S
        now = time.clock_gettime(clock)
        if t > now:
            time.sleep(t - now)  # clock_nanosleep on Linux, to the ms
        now = time.clock_gettime(clock)
        late.append(now - t)
        if now - t > PERIOD_S:  # a long hiccup: go on from now, not with a burst of catch-up wake-ups
            t = now
    late.sort()
    n = len(late)
    return {"fifo": fifo, "wakeups": n,
            "max_ms": 1e3 * late[-1] if n else float("nan"),
            "p999_ms": 1e3 * late[min(n - 1, int(0.999 * n))] if n else float("nan"),
            "over_5ms": sum(x > 0.005 for x in late),
            "lost_ms": 1e3 * sum(x for x in late if x > 0.002)}


class Hiccups:
    """The meter beside a block (module docstring); ``result`` after it."""

    def __init__(self):
        self.result: dict = {}
        self._proc: subprocess.Popen | None = None

    def __enter__(self) -> "Hiccups":
        self._proc = spawn(bench_command("hiccups", "--meter"), stdout=subprocess.PIPE, text=True)
        return self

    def __exit__(self, *exc) -> None:
        stop(self._proc, timeout=5)
        out = self._proc.stdout.read().strip().splitlines() if self._proc.stdout else []
        self.result = json.loads(out[-1]) if out else {}

    def __str__(self) -> str:
        r = self.result
        if not r:
            return "hiccups: not measured"
        return (f"hiccups ({'SCHED_FIFO' if r['fifo'] else 'ordinary priority'}, 1 ms sleeps): latest wake-up "
                f"{r['max_ms']:.1f} ms late, p99.9 {r['p999_ms']:.2f} ms, {r['over_5ms']} later than 5 ms, "
                f"{r['lost_ms']:.0f} ms lost in wake-ups later than 2 ms")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="how long to measure (default %(default)s)")
    ap.add_argument("--meter", action="store_true", help=argparse.SUPPRESS)  # the child's role
    args = ap.parse_args(argv)
    if args.meter:
        print(json.dumps(_meter(None)), flush=True)
        return 0
    if not args.seconds > 0:
        ap.error(f"--seconds {args.seconds:g}: must be > 0")
    h = Hiccups()
    with h:
        try:
            time.sleep(args.seconds)
        except KeyboardInterrupt:
            pass
    print(h)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
