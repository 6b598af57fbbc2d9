"""CPU cost of one Zenoh put from Python, by publisher option (express, congestion control), with
a subscriber in another process on loopback; 5000 puts of a 300-byte payload (a decision's size).

    .venv/bin/python bench/zenoh_put.py
"""

import socket
import subprocess
import sys
import time
from pathlib import Path

import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from arbiter.tools.demo import free_port  # noqa: E402
from arbiter.io.zenoh_session import ZenohOptions, close_session, open_session  # noqa: E402

SUBSCRIBER = """
import sys, time
from arbiter.io.zenoh_session import ZenohOptions, open_session
s = open_session(ZenohOptions(mode="peer", connect=(sys.argv[1],)))
sub = s.declare_subscriber("bench/**", lambda sample: None)
time.sleep(float(sys.argv[2]))
"""


def main() -> int:
    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    s = open_session(ZenohOptions(mode="peer", listen=(endpoint,)))
    sub = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, endpoint, "10"], cwd=Path(__file__).resolve().parent.parent)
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
    sub.wait()
    close_session(s)
    return 0


if __name__ == "__main__":
    sys.exit(main())
