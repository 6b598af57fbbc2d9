"""Zenoh round trip between two Python processes, with subscriber callbacks run the two ways
eclipse-zenoh 1.x offers: on a Python thread of the subscriber's own (``indirect=True``, the
default) or directly on the Zenoh network thread that received the sample (``indirect=False``).

One process echoes every ``ping`` sample on ``pong`` from its callback (as operator_sim answers a
decision); the other times put -> echo received. Each setting is run ``--repeat`` times,
alternated, and the medians are printed side by side, with the ratio.

    .venv/bin/python bench/zenoh_pingpong.py [--n 2000] [--repeat 3]
"""

from __future__ import annotations

import argparse
import os
import platform
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from arbiter.zenoh_session import ZenohOptions, close_session, open_session  # noqa: E402


def _callback(fn, indirect: bool):
    import zenoh

    return zenoh.handlers.Callback(fn, indirect=indirect)


def echo(endpoint: str, indirect: bool, seconds: float) -> None:
    s = open_session(ZenohOptions(mode="peer", listen=(endpoint,)))
    pub = s.declare_publisher("bench/pong", express=True)
    sub = s.declare_subscriber("bench/ping", _callback(lambda smp: pub.put(smp.payload.to_bytes()), indirect))
    time.sleep(seconds)
    sub.undeclare()
    close_session(s)


def ping(endpoint: str, indirect: bool, n: int) -> np.ndarray:
    s = open_session(ZenohOptions(mode="peer", connect=(endpoint,)))
    got = threading.Event()
    pub = s.declare_publisher("bench/ping", express=True)
    sub = s.declare_subscriber("bench/pong", _callback(lambda smp: got.set(), indirect))
    time.sleep(1.0)  # connected, subscriptions propagated
    rt = []
    payload = b"x" * 200  # about a Decision
    for _ in range(n + 100):
        got.clear()
        t = time.perf_counter()
        pub.put(payload)
        if not got.wait(2.0):
            raise RuntimeError("no echo within 2 s")
        rt.append(time.perf_counter() - t)
    sub.undeclare()
    close_session(s)
    return np.array(rt[100:])  # after a warm-up


def one(indirect: bool, n: int) -> np.ndarray:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = subprocess.Popen([sys.executable, __file__, "--echo", endpoint, "--indirect", str(int(indirect)),
                             "--seconds", str(30 + n / 500)])
    try:
        time.sleep(1.0)
        return ping(endpoint, indirect, n)
    finally:
        proc.terminate()
        proc.wait(10)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000, help="round trips per run (default %(default)s)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per setting, alternated (default %(default)s)")
    ap.add_argument("--echo", help=argparse.SUPPRESS)
    ap.add_argument("--indirect", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, default=30, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.echo:
        echo(args.echo, bool(args.indirect), args.seconds)
        return 0
    print(f"conditions: {platform.system()} {platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}; two processes on loopback, peer to peer over TCP, express puts of "
          f"200 B; {args.n} round trips per run, {args.repeat} runs per setting, alternated")
    p50 = {True: [], False: []}
    p99 = {True: [], False: []}
    for i in range(args.repeat):
        for indirect in (True, False):
            rt = one(indirect, args.n) * 1e6
            p50[indirect].append(float(np.median(rt)))
            p99[indirect].append(float(np.percentile(rt, 99)))
            print(f"  run {i} indirect={indirect!s:5}: p50 {p50[indirect][-1]:6.0f} us, p99 {p99[indirect][-1]:6.0f} us")
    med = {k: (float(np.median(p50[k])), float(np.median(p99[k]))) for k in p50}
    print(f"median of runs: callback on its own Python thread (default) p50 {med[True][0]:.0f} us, p99 "
          f"{med[True][1]:.0f} us; on Zenoh's thread p50 {med[False][0]:.0f} us, p99 {med[False][1]:.0f} us; "
          f"ratio (Zenoh's thread / own thread) p50 {med[False][0] / med[True][0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
