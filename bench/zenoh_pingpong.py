"""Zenoh round trip between two Python processes, with subscriber callbacks run three ways: on a
Python thread of the subscriber's own (``indirect=True``, eclipse-zenoh's default), directly on
the Zenoh thread that received the sample (``indirect=False``), and so with that thread's Python
thread state kept between calls (:func:`arbiter.io.zenoh_session.on_zenoh_thread`, what flipteam uses).

Both sessions use Zenoh's low-latency transport, as flipteam's do; ``--transport-ab`` runs the
kept setting on both transports instead (low-latency, and the default batched one).

One process echoes every ``ping`` sample on ``pong`` from its callback (as operator_sim answers a
decision); the other times put -> echo received. Each setting is run ``--repeat`` times,
alternated, and the medians are printed side by side.

    .venv/bin/python -m bench.zenoh_pingpong [--n 2000] [--repeat 3] [--transport-ab]
"""

from __future__ import annotations

import argparse
import threading
import time

import numpy as np

from arbiter.io.zenoh_session import ZenohOptions, close_session, on_zenoh_thread, open_session
from arbiter.tools.processes import free_endpoint, stop
from bench.common import bench_command, conditions, percentile, spawn, spread

MODES = ("default", "direct", "kept")


def _callback(fn, mode: str):
    import zenoh

    if mode == "kept":
        return on_zenoh_thread(fn)
    return zenoh.handlers.Callback(fn, indirect=mode == "default")


def echo(endpoint: str, mode: str, seconds: float, lowlatency: bool) -> None:
    s = open_session(ZenohOptions(mode="peer", listen=(endpoint,), lowlatency=lowlatency))
    pub = s.declare_publisher("bench/pong", express=True)
    sub = s.declare_subscriber("bench/ping", _callback(lambda smp: pub.put(smp.payload.to_bytes()), mode))
    time.sleep(seconds)
    sub.undeclare()
    close_session(s)


def ping(endpoint: str, mode: str, n: int, lowlatency: bool) -> np.ndarray:
    s = open_session(ZenohOptions(mode="peer", connect=(endpoint,), lowlatency=lowlatency))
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


def one(mode: str, n: int, lowlatency: bool = True) -> np.ndarray:
    endpoint = free_endpoint()
    proc = spawn(bench_command("zenoh_pingpong", "--echo", endpoint, "--cb", mode, "--seconds", str(30 + n / 500),
                               *(() if lowlatency else ("--no-lowlatency",))))
    try:
        time.sleep(1.0)
        return ping(endpoint, mode, n, lowlatency)
    finally:
        stop(proc, timeout=10.0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000, help="round trips per run (default %(default)s)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per setting, alternated (default %(default)s)")
    ap.add_argument("--echo", help=argparse.SUPPRESS)
    ap.add_argument("--cb", choices=MODES, default="default", help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, default=30, help=argparse.SUPPRESS)
    ap.add_argument("--no-lowlatency", dest="lowlatency", action="store_false", help=argparse.SUPPRESS)
    ap.add_argument("--transport-ab", action="store_true",
                    help="the kept setting on the low-latency and on the batched transport, alternated")
    args = ap.parse_args(argv)
    if args.echo:
        echo(args.echo, args.cb, args.seconds, args.lowlatency)
        return 0
    settings = ({"kept/lowlatency": ("kept", True), "kept/batched": ("kept", False)} if args.transport_ab
                else {m: (m, True) for m in MODES})
    print(f"conditions: {conditions()}; two processes on loopback, peer to peer over TCP, express puts of "
          f"200 B; {'both transports' if args.transport_ab else 'low-latency transport'}; {args.n} round trips per run, {args.repeat} runs per setting, alternated")
    p50: dict = {m: [] for m in settings}
    p99: dict = {m: [] for m in settings}
    for i in range(args.repeat):
        for mode, (cb, lowlatency) in settings.items():
            rt = one(cb, args.n, lowlatency) * 1e6
            p50[mode].append(float(np.median(rt)))
            p99[mode].append(percentile(rt, 99))
            print(f"  run {i} {mode:16}: p50 {p50[mode][-1]:6.0f} us, p99 {p99[mode][-1]:6.0f} us")
    print("over the runs: " + "; ".join(
        f"{m} p50 {spread(p50[m], unit=' us')}, p99 {spread(p99[m], unit=' us')}" for m in settings)
        + " (default: the subscriber's own Python thread; direct: Zenoh's thread; kept: Zenoh's "
          "thread with its Python thread state kept)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
