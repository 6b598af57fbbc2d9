"""Zenoh round trip between two Python processes, with subscriber callbacks run three ways: on a
Python thread of the subscriber's own (``indirect=True``, eclipse-zenoh's default), directly on
the Zenoh thread that received the sample (``indirect=False``), and so with that thread's Python
thread state kept between calls (:func:`arbiter.zenoh_session.on_zenoh_thread`, what flipteam uses).

One process echoes every ``ping`` sample on ``pong`` from its callback (as operator_sim answers a
decision); the other times put -> echo received. Each setting is run ``--repeat`` times,
alternated, and the medians are printed side by side.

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

from arbiter.zenoh_session import ZenohOptions, close_session, on_zenoh_thread, open_session  # noqa: E402

MODES = ("default", "direct", "kept")


def _callback(fn, mode: str):
    import zenoh

    if mode == "kept":
        return on_zenoh_thread(fn)
    return zenoh.handlers.Callback(fn, indirect=mode == "default")


def echo(endpoint: str, mode: str, seconds: float) -> None:
    s = open_session(ZenohOptions(mode="peer", listen=(endpoint,)))
    pub = s.declare_publisher("bench/pong", express=True)
    sub = s.declare_subscriber("bench/ping", _callback(lambda smp: pub.put(smp.payload.to_bytes()), mode))
    time.sleep(seconds)
    sub.undeclare()
    close_session(s)


def ping(endpoint: str, mode: str, n: int) -> np.ndarray:
    s = open_session(ZenohOptions(mode="peer", connect=(endpoint,)))
    got = threading.Event()
    pub = s.declare_publisher("bench/ping", express=True)
    sub = s.declare_subscriber("bench/pong", _callback(lambda smp: got.set(), mode))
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


def one(mode: str, n: int) -> np.ndarray:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = subprocess.Popen([sys.executable, __file__, "--echo", endpoint, "--cb", mode,
                             "--seconds", str(30 + n / 500)])
    try:
        time.sleep(1.0)
        return ping(endpoint, mode, n)
    finally:
        proc.terminate()
        proc.wait(10)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000, help="round trips per run (default %(default)s)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per setting, alternated (default %(default)s)")
    ap.add_argument("--echo", help=argparse.SUPPRESS)
    ap.add_argument("--cb", choices=MODES, default="default", help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, default=30, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.echo:
        echo(args.echo, args.cb, args.seconds)
        return 0
    print(f"conditions: {platform.system()} {platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}; two processes on loopback, peer to peer over TCP, express puts of "
          f"200 B; {args.n} round trips per run, {args.repeat} runs per setting, alternated")
    p50: dict = {m: [] for m in MODES}
    p99: dict = {m: [] for m in MODES}
    for i in range(args.repeat):
        for mode in MODES:
            rt = one(mode, args.n) * 1e6
            p50[mode].append(float(np.median(rt)))
            p99[mode].append(float(np.percentile(rt, 99)))
            print(f"  run {i} {mode:8}: p50 {p50[mode][-1]:6.0f} us, p99 {p99[mode][-1]:6.0f} us")
    print("median of runs: " + "; ".join(
        f"{m} p50 {np.median(p50[m]):.0f} us, p99 {np.median(p99[m]):.0f} us" for m in MODES)
        + " (default: the subscriber's own Python thread; direct: Zenoh's thread; kept: Zenoh's "
          "thread with its Python thread state kept)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
