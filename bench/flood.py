"""A flood of strangers on the arbiter's MAVLink port (issue 14): its CPU and the vehicle's setpoints.

A realtime plant (10 Hz) and the arbiter (udpin, ``--reset-vehicle``, autonomy) run on loopback.
Rounds of ``--seconds`` alternate: quiet, then a flood of ``--rate`` datagrams/s from 50,000
distinct source addresses of 127.0.0.0/8 (each datagram from a fresh socket bound to 127.10.c.d,
unprivileged on Linux), half garbage, half well-formed LOCAL_POSITION_NED frames of the vehicle's
system id. Per round: the arbiter's CPU (share of one core, /proc), the longest gap between two
setpoints received by the vehicle (its .tlog), and the frames the arbiter sent to any stranger
(every 100th flood socket is kept open and read). Before issue 14 each stranger joined pymavlink's
client list and received every frame sent: ~38,000 of them took the arbiter to 0.97 of a core.
Since the kernel filters strangers (arbiter.io.mavlink.StrangerFilter) they are counted at 1 Hz,
read or dropped by the kernel: "uncounted" is the flood's datagrams the arbiter did not refuse.

    .venv/bin/python -m bench.flood [--rounds 3] [--seconds 20] [--rate 2500]
"""

from __future__ import annotations

import argparse
import socket
import threading
import time
from pathlib import Path
import tempfile

from arbiter.io.mavlink import mavlink
from bench.common import HostLoad, Stack, conditions, rounds_in_order, spread, stats

SOURCES = 50_000
SETPOINT = mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED


def _address(i: int) -> str:
    return f"127.10.{1 + (i // 250) % 250}.{1 + i % 250}"


class Flood(threading.Thread):
    """``rate`` datagrams/s to ``dst`` from addresses 0..SOURCES-1 in turn, while ``on`` is set."""

    def __init__(self, dst, rate: int):
        super().__init__(daemon=True)
        enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.payloads = (b"\x00garbage", enc.local_position_ned_encode(0, 0, 0, -10.0, 0, 0, 0).pack(enc))
        self.dst, self.rate = dst, rate
        self.on, self.quit = threading.Event(), threading.Event()
        self.sent, self.next = 0, 0
        self.watch: list[socket.socket] = []  # every 100th source stays open: does it hear anything?

    def run(self) -> None:
        tick = 0.01
        per_tick = max(1, round(self.rate * tick))
        t = time.monotonic()
        while not self.quit.is_set():
            if not self.on.wait(0.1):
                t = time.monotonic()
                continue
            for _ in range(per_tick):
                i = self.next % SOURCES
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.bind((_address(i), 0))
                try:
                    s.sendto(self.payloads[i % 2], self.dst)
                    self.sent += 1
                except OSError:
                    pass
                if i % 100 == 0 and self.next < SOURCES:
                    s.setblocking(False)
                    self.watch.append(s)
                else:
                    s.close()
                self.next += 1
            t += tick
            time.sleep(max(0.0, t - time.monotonic()))

    def heard(self) -> int:
        n = 0
        for s in self.watch:
            while True:
                try:
                    s.recv(65536)
                    n += 1
                except BlockingIOError:
                    break
        return n


def _setpoint_times(tlog: Path) -> list[float]:
    data, i, out = tlog.read_bytes(), 0, []
    while i + 18 <= len(data):
        j = i + 8
        length = 12 + data[j + 1] + (13 if data[j + 2] & 0x01 else 0)
        if data[j] != 0xFD or j + length > len(data):
            break
        if data[j + 7] | data[j + 8] << 8 | data[j + 9] << 16 == SETPOINT:
            out.append(int.from_bytes(data[i:j], "big") / 1e6)
        i = j + length
    return out


def _rcvbuf_errors() -> int | None:
    """The host's UDP datagrams dropped for a full receive buffer so far (Linux /proc/net/snmp)."""
    try:
        with open("/proc/net/snmp") as f:
            rows = [ln.split() for ln in f if ln.startswith("Udp:")]
        return int(rows[1][rows[0].index("RcvbufErrors")])
    except (OSError, ValueError, IndexError):
        return None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench.flood", description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3, help="rounds of each kind (default 3)")
    ap.add_argument("--seconds", type=float, default=20.0, help="length of a round (default 20)")
    ap.add_argument("--rate", type=int, default=2500, help="flood datagrams per second (default 2500)")
    args = ap.parse_args(argv)
    tlog = Path(tempfile.mkdtemp(prefix="flood-")) / "plant.tlog"
    stack = Stack("--reset-vehicle")
    arbiter = stack.arbiter
    stack.plant("--clock", "realtime", "--tlog", str(tlog))
    flood = Flood(("127.0.0.1", stack.udp), args.rate)
    flood.start()
    rows = {"quiet": [], "flood": []}
    drops0 = _rcvbuf_errors()
    try:
        end = time.monotonic() + 30
        while not any("vehicle at" in ln for ln in arbiter.lines):
            if time.monotonic() > end:
                print("bench.flood: the arbiter never heard the vehicle: " + arbiter.tail())
                return 1
            time.sleep(0.1)
        time.sleep(3.0)  # reset done, setpoints flowing
        kinds = [k for _, order in rounds_in_order(args.rounds, ("quiet", "flood")) for k in order]
        for r, kind in enumerate(kinds):
            heard_before = flood.heard()  # the quiet time before (late frames of the last round)
            if kind == "flood":
                flood.on.set()
            t0, c0 = time.time(), arbiter.cpu_seconds()
            with HostLoad() as host:
                time.sleep(args.seconds)
            t1, c1 = time.time(), arbiter.cpu_seconds()
            flood.on.clear()
            times = [t for t in _setpoint_times(tlog) if t0 <= t <= t1]
            gap = max(b - a for a, b in zip(times, times[1:])) if len(times) > 1 else float("nan")
            rows[kind].append({"cpu": (c1 - c0) / (t1 - t0), "gap": gap, "setpoints": len(times),
                               "stray": heard_before + flood.heard(), "steal": host.steal})
            print(f"round {r + 1} {kind}: arbiter CPU {100 * rows[kind][-1]['cpu']:.1f} % of a core, "
                  f"longest setpoint gap {1000 * gap:.0f} ms, {len(times)} setpoints, {host}")
            time.sleep(1.0)
    finally:
        flood.quit.set()
        flood.on.set()
        flood.join()
        stack.stop()
    drops = None if drops0 is None else _rcvbuf_errors() - drops0
    refused = stats(arbiter.lines, "arbiter").get("refused", {})
    stray = flood.heard() + sum(r["stray"] for r in rows["flood"])
    print(f"conditions: {conditions()}; rounds of {args.seconds:g} s, flood {args.rate}/s from {SOURCES} "
          f"addresses of 127.10.0.0/16 (half garbage, half LOCAL_POSITION_NED of system 1)")
    for kind in ("quiet", "flood"):
        v = rows[kind]
        print(f"{kind}: arbiter CPU {spread([100 * x['cpu'] for x in v], '{:.1f}', ' %')}; longest setpoint gap "
              f"{spread([1000 * x['gap'] for x in v], '{:.0f}', ' ms')}; host steal "
              f"{spread([100 * x['steal'] for x in v], '{:.0f}', ' %')}")
    foreign = refused.get('mavlink/foreign-source', 0)
    print(f"flood: {flood.sent} datagrams from {min(flood.next, SOURCES)} distinct addresses; arbiter refused "
          f"{foreign} as mavlink/foreign-source ({flood.sent - foreign} uncounted), other MAVLink refusals "
          f"{ {k: n for k, n in refused.items() if k.startswith('mavlink/') and k != 'mavlink/foreign-source'} }; "
          f"frames received by the {len(flood.watch)} watched strangers: {stray}; UDP receive-buffer drops "
          f"on the host meanwhile (all sockets): {drops}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
