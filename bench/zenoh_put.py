"""CPU cost of one Zenoh put from Python, by publisher option (express, congestion control), with
a subscriber in another process on loopback; 5000 puts of a 300-byte payload (a decision's size).

    .venv/bin/python -m bench.zenoh_put
"""

from __future__ import annotations

import argparse
import sys
import time

import zenoh

from arbiter.io.zenoh_session import ZenohOptions, close_session, open_session
from arbiter.tools.processes import free_endpoint, stop
from bench.common import spawn

SUBSCRIBER = """
import sys, time
from arbiter.io.zenoh_session import ZenohOptions, open_session
s = open_session(ZenohOptions(mode="peer", connect=(sys.argv[1],)))
sub = s.declare_subscriber("bench/**", lambda sample: None)
time.sleep(float(sys.argv[2]))
"""


def main(argv: list[str] | None = None) -> int:
    argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args(argv)  # --help
    endpoint = free_endpoint()
    s = open_session(ZenohOptions(mode="peer", listen=(endpoint,)))
    sub = spawn([sys.executable, "-c", SUBSCRIBER, endpoint, "600"])
    time.sleep(3)  # the subscriber is connected and declared
    payload, n = b"x" * 300, 5000
    print(f"{n} puts of {len(payload)} B to a subscriber in another process, loopback")
    print(f"{'express':>8} {'congestion':>11} {'CPU us/put':>11} {'wall us/put':>12}")
    for express in (True, False):
        for cc in (zenoh.CongestionControl.BLOCK, zenoh.CongestionControl.DROP):
            pub = s.declare_publisher("bench/put", congestion_control=cc, express=express)
            c0, w0 = time.process_time(), time.perf_counter()
            for _ in range(n):
                pub.put(payload)
            c1, w1 = time.process_time(), time.perf_counter()
            print(f"{str(express):>8} {cc.name if hasattr(cc, 'name') else str(cc).split('.')[-1]:>11} "
                  f"{1e6 * (c1 - c0) / n:>11.1f} {1e6 * (w1 - w0) / n:>12.1f}")
            pub.undeclare()
    # Ended, not waited for: the subscriber's interpreter did not always exit after its sleep
    # (a hang in zenoh's shutdown), which left this bench waiting for ever.
    stop(sub, timeout=3.0)
    close_session(s)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
