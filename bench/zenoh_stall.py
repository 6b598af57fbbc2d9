"""How long a put blocks when the subscriber hangs, on Zenoh's two unicast transports.

A subscriber process is stopped (SIGSTOP) and the publisher keeps putting 250 B samples with
BLOCK congestion control (as the arbiter puts its decisions) for ``--seconds``, about 1300 puts
a second (a fleet's worth). The longest put and the puts made are printed for the low-latency
transport (flipteam's default) and the default batched one. What it shows: whether a hung
operator can freeze the arbiter's loop, which is the thread that puts.

    .venv/bin/python -m bench.zenoh_stall [--seconds 20]
"""

from __future__ import annotations

import argparse
import signal
import time

from arbiter.io.zenoh_session import ZenohOptions, close_session, open_session
from arbiter.tools.processes import free_endpoint, stop
from bench.common import bench_command, conditions, spawn


def subscriber(endpoint: str, lowlatency: bool) -> None:
    s = open_session(ZenohOptions(mode="peer", connect=(endpoint,), lowlatency=lowlatency))
    s.declare_subscriber("bench/stall", lambda sample: None)
    time.sleep(600)


def publisher(lowlatency: bool, seconds: float) -> tuple[int, float]:
    import zenoh

    endpoint = free_endpoint()
    s = open_session(ZenohOptions(mode="peer", listen=(endpoint,), lowlatency=lowlatency))
    proc = spawn(bench_command("zenoh_stall", "--subscriber", endpoint, *(() if lowlatency else ("--no-lowlatency",))))
    try:
        time.sleep(2.0)  # connected, subscription propagated
        pub = s.declare_publisher("bench/stall", congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        proc.send_signal(signal.SIGSTOP)
        payload, puts, worst = b"x" * 250, 0, 0.0
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            t = time.monotonic()
            pub.put(payload)
            worst = max(worst, time.monotonic() - t)
            puts += 1
            time.sleep(0.0005)
        return puts, worst
    finally:
        proc.send_signal(signal.SIGCONT)
        stop(proc, sig=signal.SIGKILL, timeout=3.0)
        close_session(s)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="seconds of puts per transport (default %(default)s)")
    ap.add_argument("--subscriber", help=argparse.SUPPRESS)
    ap.add_argument("--no-lowlatency", dest="lowlatency", action="store_false", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.subscriber:
        subscriber(args.subscriber, args.lowlatency)
        return 0
    print(f"conditions: {conditions()}; loopback TCP, peer to peer, default lease (10 s); the subscriber "
          f"stopped (SIGSTOP) for {args.seconds:g} s of 250 B puts with BLOCK congestion control")
    for lowlatency, name in ((True, "lowlatency"), (False, "batched")):
        puts, worst = publisher(lowlatency, args.seconds)
        print(f"  {name:10}: {puts} puts, the longest {worst * 1e3:.1f} ms", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
