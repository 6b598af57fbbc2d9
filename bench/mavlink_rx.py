"""The arbiter's MAVLink receive path per datagram, in process, on a real loopback UDP socket.

What a fleet's arbiter does ~50 times per vehicle-second: read one telemetry datagram (ALTITUDE,
GLOBAL_POSITION_INT and LOCAL_POSITION_NED, as plant_sim and bench.fleet send it) from its
vehicle's socket and make the sample's ``Telemetry`` event: ``MavlinkLink.receive(1)``, the call
the service's loop makes per socket readiness (the core is not run). Each round sends 100
datagrams to the link's socket, then times the 100 calls that read them.

``--baseline DIR`` runs the same measurement on another checkout's code (e.g. ``git worktree add
/tmp/base COMMIT``), each measurement a fresh process, this checkout's and the baseline's
alternated, so that both see the same host. ``--callgrind`` counts instructions instead
(valgrind): the difference between a run of ``--datagrams`` and one of twice as many, per
datagram, which the host's load does not change (the sender's loop and ``sendto`` call are in
it, the same for both; the stream is recorded once, before, into a file; ~90 s per run, most of
it the imports under valgrind).

    .venv/bin/python -m bench.mavlink_rx [--rounds 300] [--repeat 3] [--baseline DIR] [--callgrind]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def telemetry_datagram(seq: int, ms: int, h: float, vel: float) -> bytes:
    """One sample of the vehicle at altitude ``h`` [m, up] and velocity ``vel`` [m/s, up], boot
    time ``ms``: ALTITUDE, GLOBAL_POSITION_INT and LOCAL_POSITION_NED in one datagram, with the
    vehicle's seq numbers from ``seq`` (plant_sim's triple)."""
    from arbiter.io.mavlink import ALTITUDE, GLOBAL_POSITION_INT, LOCAL_POSITION_NED

    return (ALTITUDE.frame(seq, 1, 1, ms * 1000, h, 488 + h, h, h, h, -1.0)
            + GLOBAL_POSITION_INT.frame((seq + 1) % 256, 1, 1, ms, 473977420, 85455940,
                                        int((488 + h) * 1000), int(h * 1000), 0, 0, int(-vel * 100), 65535)
            + LOCAL_POSITION_NED.frame((seq + 2) % 256, 1, 1, ms, 0.0, 0.0, -h, 0.0, 0.0, -vel))


def record_stream(path: str, count: int) -> None:
    """``count`` datagrams of the vehicle's 50 Hz samples of a slow climb into ``path`` (each
    prefixed by its length, one byte): the stream every measurement reads, made once."""
    with open(path, "wb") as f:
        for i in range(count):
            d = telemetry_datagram((3 * i) % 256, 20 * i, 10.0 + 0.01 * i, 0.5)
            f.write(bytes((len(d),)) + d)


def _read_stream(path: str) -> list[bytes]:
    with open(path, "rb") as f:
        raw = f.read()
    out, i = [], 0
    while i < len(raw):
        out.append(raw[i + 1:i + 1 + raw[i]])
        i += 1 + raw[i]
    return out


def measure(stream: list[bytes], per_round: int = 100, timed: bool = True) -> dict:
    """The datagrams of ``stream`` into a fresh link, ``per_round`` at a time: the median time of
    one ``receive(1)`` (us), and the events made (one Telemetry per datagram, checked)."""
    from arbiter.io.mavlink_link import MavlinkLink

    link = MavlinkLink("udpin:127.0.0.1:0", 1)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind(("127.0.0.1", 0))
    dest = link.sock.getsockname()
    rounds = len(stream) // per_round
    times, telemetry = [], 0
    receive = link.receive
    try:
        for r in range(rounds):
            for d in stream[r * per_round:(r + 1) * per_round]:
                tx.sendto(d, dest)
            t = time.perf_counter()
            for _ in range(per_round):
                for ev in receive(1):
                    telemetry += type(ev).__name__ == "Telemetry"
            times.append((time.perf_counter() - t) / per_round)
    finally:
        link.close()
        tx.close()
    if telemetry != rounds * per_round:
        raise RuntimeError(f"{telemetry} Telemetry events for {rounds * per_round} datagrams")
    return {"us": statistics.median(times) * 1e6 if timed else None, "datagrams": rounds * per_round}


def _child(argv: list[str], tree: str | None, valgrind: str | None = None) -> dict:
    # this file as a script (its child role imports only ``arbiter``), run from the tree measured
    # with the tree first on the path: the code measured is the tree's, whatever is installed
    tree = tree or ROOT
    cmd = [sys.executable, os.path.abspath(__file__), "--child", *argv]
    if valgrind is not None:
        cmd = ["valgrind", "--tool=callgrind", f"--callgrind-out-file={valgrind}", *cmd]
    # a fixed hash seed: the same dict and set layouts in every run (the instruction counts vary less)
    out = subprocess.run(cmd, cwd=tree, env={**os.environ, "PYTHONPATH": tree, "PYTHONHASHSEED": "0"},
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _instructions(path: str) -> int:
    with open(path) as f:
        for line in f:
            if line.startswith("summary:") or line.startswith("totals:"):
                return int(line.split()[1])
    raise RuntimeError(f"{path}: no instruction total")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--rounds", type=int, default=300, help="rounds of 100 datagrams per measurement (default %(default)s)")
    ap.add_argument("--repeat", type=int, default=3, help="measurements per checkout, alternated (default %(default)s)")
    ap.add_argument("--baseline", metavar="DIR", help="another checkout to measure, alternated with this one")
    ap.add_argument("--callgrind", action="store_true", help="count instructions per datagram (valgrind) instead of time")
    ap.add_argument("--stream", help=argparse.SUPPRESS)
    ap.add_argument("--datagrams", type=int, default=2000, help="with --callgrind: datagrams of the shorter run (default %(default)s)")
    args = ap.parse_args(argv)
    if args.child:
        import arbiter

        stream = _read_stream(args.stream)[:100 * args.rounds]
        print(json.dumps({**measure(stream, timed=not args.callgrind), "code": os.path.dirname(arbiter.__file__)}))
        return 0
    from bench.common import HostLoad, conditions, spread

    trees = [("this", None)] + ([("base", os.path.abspath(args.baseline))] if args.baseline else [])
    what = ("instructions per datagram (callgrind: a run of 2x minus a run of 1x datagrams, over 1x)" if args.callgrind
            else f"median us per receive(1), {args.rounds} rounds of 100 datagrams per measurement")
    print(f"conditions: {conditions()}; load average {os.getloadavg()[0]:.2f}; loopback; one link, unsigned, "
          f"no tlog; datagram = ALTITUDE + GLOBAL_POSITION_INT + LOCAL_POSITION_NED (124 bytes); {what}; "
          f"{args.repeat} measurement(s) per checkout, alternated"
          + ("" if not args.baseline else f"; base = {trees[1][1]}"))
    results: dict = {name: [] for name, _ in trees}
    work = tempfile.TemporaryDirectory()
    stream = os.path.join(work.name, "stream")
    record_stream(stream, 100 * max(args.rounds, 2 * args.datagrams // 100))
    with work, HostLoad() as host:
        for _ in range(args.repeat):
            for name, tree in trees:
                if args.callgrind:
                    with tempfile.TemporaryDirectory() as d:
                        counts = []
                        for k in (1, 2):
                            per = 100
                            _child(["--rounds", str(k * args.datagrams // per), "--callgrind", "--stream", stream], tree,
                                   valgrind=os.path.join(d, f"cg.{k}"))
                            counts.append(_instructions(os.path.join(d, f"cg.{k}")))
                    value = (counts[1] - counts[0]) / args.datagrams
                else:
                    got = _child(["--rounds", str(args.rounds), "--stream", stream], tree)
                    assert got["code"] == os.path.join(tree or ROOT, "arbiter"), got["code"]
                    value = got["us"]
                results[name].append(value)
                print(f"{name}: {value:.0f} instructions per datagram" if args.callgrind
                      else f"{name}: {value:.2f} us per datagram", flush=True)
    unit, fmt = (" instructions", "{:.0f}") if args.callgrind else (" us", "{:.2f}")
    for name, values in results.items():
        print(f"{name}: {spread(values, fmt, unit)}")
    if args.baseline:
        ratio = statistics.median(results["this"]) / statistics.median(results["base"])
        print(f"this / base: {ratio:.2f} (medians); {host}")
    else:
        print(str(host))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
