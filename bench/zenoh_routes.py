"""CPU per Zenoh sample the arbiter receives, as the fleet grows, with and without its input keys
declared in its session (issue 17).

The arbiter subscribes, per vehicle, to the wildcards ``flipteam/<v>/operator/*`` and
``.../autonomy/*`` (so a sample on a key that carries nothing is still refused and counted). Zenoh
keeps the route of a sample only on a key declared in the receiving session; on any other key it
matches every sample against all the session's subscriptions, so the cost per sample grows with
the fleet. :class:`arbiter.io.zenoh_link.ZenohLink` declares each vehicle's input keys
(``VehicleKeys.inputs``); the ``undeclared`` side here is the same link with those declarations
undone right after it opened.

A publisher process (one declared publisher per vehicle's intent, as operator_sim's) puts
``--samples`` intents of a decision's size at ``--rate`` per second, round robin over the vehicles,
to one ZenohLink in this process; the figure is this process's CPU (all threads: Zenoh's receiving
threads, the callbacks that stamp and queue each sample, the drain) over the samples received.
Sides alternated per round, every session fresh.

    .venv/bin/python -m bench.zenoh_routes [--vehicles 1,50,200] [--rounds 3] [--samples 8000] [--rate 4000]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

from arbiter.io.zenoh_link import ZenohLink
from arbiter.io.zenoh_session import ZenohOptions
from arbiter.tools.processes import free_endpoint, stop
from bench.common import HostLoad, conditions, rounds_in_order, spawn, spread

PUBLISHER = """
import sys, time
import zenoh
from arbiter.wire import protocol as P
from arbiter.io.zenoh_session import ZenohOptions, open_session
endpoint, n, total, rate = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
s = open_session(ZenohOptions(mode="peer", connect=(endpoint,)))
keys = [P.VehicleKeys(f"v{i}") for i in range(1, n + 1)]
pubs = [s.declare_publisher(k.operator_intent, express=True, congestion_control=zenoh.CongestionControl.BLOCK)
        for k in keys]
payload = b"x" * 160
time.sleep(1.5)  # the subscriptions known
t0 = time.monotonic()
for j in range(total):
    pubs[j % n].put(payload)
    if j % 20 == 19:  # paced in bursts of 20
        time.sleep(max(0.0, t0 + (j + 1) / rate - time.monotonic()))
time.sleep(30)
"""


def one(n: int, declared: bool, total: int, rate: float) -> tuple[float, int]:
    """(CPU us of this process per sample received, samples received)."""
    endpoint = free_endpoint()
    link = ZenohLink(ZenohOptions(mode="peer", listen=(endpoint,)), [f"v{i}" for i in range(1, n + 1)])
    link.open()
    if not declared:
        for ke in link._keyexprs:  # noqa: SLF001 - the one difference between the sides
            link.session.undeclare(ke)
        link._keyexprs = []  # noqa: SLF001
    pub = spawn([sys.executable, "-c", PUBLISHER, endpoint, str(n), str(total), str(rate)])
    try:
        got, counted, c0, deadline = 0, 0, None, time.monotonic() + 60 + total / rate
        while got < total and time.monotonic() < deadline:
            batch = link.receive()
            got += len(batch)
            if c0 is None and batch:
                c0 = time.process_time()  # from the first samples on: the set-up is not counted ...
            elif c0 is not None:
                counted += len(batch)  # ... nor those first samples
            time.sleep(0.001)
        c1 = time.process_time()
    finally:
        stop(pub, timeout=3.0)
        link.close()
    return (1e6 * (c1 - c0) / counted if counted else float("nan")), got


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", default="1,50,200", help="fleet sizes (default %(default)s)")
    ap.add_argument("--rounds", type=int, default=3, help="rounds, the sides alternated (default %(default)s)")
    ap.add_argument("--samples", type=int, default=8000, help="samples per run (default %(default)s)")
    ap.add_argument("--rate", type=float, default=4000.0,
                    help="samples per second (default %(default)s: 200 vehicles' intents and setpoints at 10 Hz)")
    args = ap.parse_args(argv)
    sizes = [int(v) for v in args.vehicles.split(",")]
    print(f"conditions: {conditions()}; loopback TCP, one publisher process, {args.samples} samples of 160 B "
          f"per run at {args.rate:g}/s; CPU of the receiving process (all threads) per sample; "
          f"{args.rounds} rounds, sides alternated")
    results: dict = {}
    with HostLoad() as host:
        for r, order in rounds_in_order(args.rounds, (True, False), "reverse"):
            for n in sizes:
                for declared in order:
                    us, got = one(n, declared, args.samples, args.rate)
                    results.setdefault((n, declared), []).append(us)
                    print(f"  round {r}: {n:>4} vehicles, {'declared' if declared else 'undeclared':>10}: "
                          f"{us:6.1f} us per sample ({got} received)", flush=True)
    for n in sizes:
        d, u = results[(n, True)], results[(n, False)]
        print(f"{n:>4} vehicles: declared {spread(d, '{:.1f}', ' us')}; undeclared {spread(u, '{:.1f}', ' us')}; "
              f"declared / undeclared {statistics.median(d) / statistics.median(u):.2f}")
    print(host)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
