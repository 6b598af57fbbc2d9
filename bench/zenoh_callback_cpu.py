"""Process CPU per Zenoh sample received, for the three ways of running a subscriber callback
(see bench.zenoh_pingpong): two sessions in this process, connected over loopback TCP, so the
callback runs on the receiving session's threads; 5000 express puts of 200 B in bursts of 50.

    .venv/bin/python -m bench.zenoh_callback_cpu [--n 5000] [--repeat 2]
"""

from __future__ import annotations

import argparse
import threading
import time

from arbiter.io.zenoh_session import ZenohOptions, close_session, open_session
from arbiter.tools.processes import free_endpoint
from bench.common import conditions
from bench.zenoh_pingpong import MODES, _callback


def one(mode: str, n: int) -> tuple[float, int]:
    """(CPU us per sample, samples received)."""
    import zenoh

    ep = free_endpoint()
    a = open_session(ZenohOptions(mode="peer", listen=(ep,)))
    b = open_session(ZenohOptions(mode="peer", connect=(ep,)))
    got = [0]
    done = threading.Event()

    def fn(sample):
        got[0] += 1
        if got[0] == n:
            done.set()

    sub = b.declare_subscriber("bench/cpu", _callback(fn, mode))
    pub = a.declare_publisher("bench/cpu", express=True, congestion_control=zenoh.CongestionControl.BLOCK)
    time.sleep(1.0)
    c0 = time.process_time()
    for i in range(n):
        pub.put(b"x" * 200)
        if i % 50 == 49:
            time.sleep(0.001)  # the receiver goes idle between bursts, as between control steps
    done.wait(30)
    cpu = time.process_time() - c0
    sub.undeclare()
    close_session(b)
    close_session(a)
    return 1e6 * cpu / max(got[0], 1), got[0]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=5000)
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args(argv)
    print(f"conditions: {conditions()}; {args.n} samples per run, {args.repeat} runs per setting, alternated; CPU of both sessions")
    for i in range(args.repeat):
        print("  run %d: " % i + "; ".join(
            "%s %.1f us (%d received)" % ((m,) + one(m, args.n)) for m in MODES))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
