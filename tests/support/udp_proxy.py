"""A loopback UDP proxy that injects link faults between a vehicle and its ground endpoint.

Why: the arbiter must survive a lossy MAVLink link (issue 5). Faults made by a real proxy on real
sockets exercise the real parsers, timers and repeat logic; nothing is mocked::

    vehicle (udpout) --> [vehicle_port]  proxy  [ephemeral] --> ground (udpin, ground_port)
            <------------------------------------------------------  replies

The proxy listens on ``vehicle_port``; the vehicle is started with ``--mavlink
udpout:127.0.0.1:<vehicle_port>``. What it receives there goes "to_ground", to
``127.0.0.1:<ground_port>``, from one ephemeral socket, so the ground sees one peer. What comes
back on that socket goes "to_vehicle", to the vehicle's address: the first that sent to
``vehicle_port``, replaced only after it has been silent for ``silence`` s (a restarted vehicle;
arbiter.io.mavlink.Peer, issue 14). A datagram from any other address (to ``vehicle_port`` while
the vehicle talks, or to the ephemeral socket from anyone but the ground) is counted as
``foreign`` and dropped, before the faults' draws: nothing of the ground's reaches a stranger.

Each direction has its own ``Faults``, applied per datagram in this order: drop (probability),
duplicate (probability: a second copy goes out right behind the first), reorder (probability:
the datagram is held back and released right after the next ``depth`` datagrams of its
direction, or after ``hold`` ms if none come), delay (``delay`` ms + uniform [0, ``jitter``] ms;
jitter alone can also reorder, as on a real network).

Reproducible: each direction draws from its own stream of ``SeedSequence(seed).spawn(2)``, and
always four numbers per datagram received, so the n-th datagram of a direction meets the same
fate in every run with the same seed, whatever the other direction or the timing did.

In process: ``with UdpProxy(vehicle_port, ground_port, to_vehicle=Faults(drop=0.2)) as p: ...``
(a thread; ``p.stats()`` gives the counters). As a process: ``python -m tests.support.udp_proxy
--help``; the counters are printed as one JSON line on stderr at exit (``udp_proxy: stats {...}``).
"""

from __future__ import annotations

import argparse
import dataclasses
import heapq
import json
import math
import select
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np

from arbiter.io.mavlink import Peer
from arbiter.io.cli import ConfigError, OneLineParser, port, positive, run_command
from arbiter.io.signals import StopRequest

PROG = "udp_proxy"
DIRECTIONS = ("to_ground", "to_vehicle")
COUNTERS = ("received", "forwarded", "dropped", "duplicated", "reordered", "delayed",
            "unroutable", "send_errors", "foreign")
_MAX_DATAGRAM = 65535
_RCVBUF = 1 << 20  # bytes asked for (the kernel caps it at net.core.rmem_max)


@dataclass(frozen=True)
class Faults:
    """The faults of one direction. Probabilities in [0, 1]; times in ms."""

    drop: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    depth: int = 1  # a reordered datagram is released after this many later ones
    hold: float = 200.0  # ... or after this long if fewer come (a lockstep peer sends nothing more)
    delay: float = 0.0
    jitter: float = 0.0

    def __post_init__(self) -> None:
        for name in ("drop", "duplicate", "reorder"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise ValueError(f"{name} must be a probability in [0, 1], got {v!r}")
        for name in ("hold", "delay", "jitter"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number of ms >= 0, got {v!r}")
        if not (isinstance(self.depth, int) and self.depth >= 1):
            raise ValueError(f"depth must be an integer >= 1, got {self.depth!r}")

    @classmethod
    def parse(cls, spec: str) -> "Faults":
        """``drop=0.2,duplicate=0.1,reorder=0.1,depth=1,hold=200,delay=5,jitter=2`` (any subset)."""
        kwargs = {}
        fields = {f.name: f.type for f in dataclasses.fields(cls)}
        for item in filter(None, (s.strip() for s in spec.split(","))):
            key, sep, value = item.partition("=")
            key = key.strip()
            if not sep or key not in fields:
                raise ValueError(f"expected KEY=VALUE with KEY one of {', '.join(fields)}, got {item!r}")
            try:
                kwargs[key] = int(value) if key == "depth" else float(value)
            except ValueError:
                raise ValueError(f"{key}: not a number: {value.strip()!r}") from None
        return cls(**kwargs)


class _Direction:
    """One direction's faults, random stream, held datagrams and counters."""

    def __init__(self, faults: Faults, rng: np.random.Generator) -> None:
        self.faults = faults
        self.rng = rng
        self.counts = dict.fromkeys(COUNTERS, 0)
        self.held: list[list] = []  # [datagrams still to pass, release deadline, data, delay]


class UdpProxy:
    """The proxy; sockets are bound on construction (so ``vehicle_port`` is known at once).

    ``vehicle_port=0`` picks a free port. Raises OSError if the port is taken (checked with a
    bind without SO_REUSEADDR, which pymavlink's udpin sockets would otherwise share silently).
    """

    def __init__(self, vehicle_port: int, ground_port: int, *, to_ground: Faults = Faults(),
                 to_vehicle: Faults = Faults(), seed: int = 0, host: str = "127.0.0.1",
                 silence: float = 1.5) -> None:
        streams = np.random.SeedSequence(seed).spawn(2)
        self._dirs = {name: _Direction(f, np.random.default_rng(s))
                      for name, f, s in zip(DIRECTIONS, (to_ground, to_vehicle), streams)}
        self.ground = (socket.gethostbyname(host), ground_port)  # as recvfrom names it
        self._peer = Peer(silence)  # the vehicle's address
        self._vsock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._gsock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._vsock.bind((host, vehicle_port))
            self._gsock.bind((host, 0))
        except OSError:
            self._close_sockets()
            raise
        for s in (self._vsock, self._gsock):
            s.setblocking(False)
            # room for a burst while this thread waits for the CPU: loss is for the faults to make
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RCVBUF)
        self.vehicle_port = self._vsock.getsockname()[1]
        self._out = {"to_ground": self._gsock, "to_vehicle": self._vsock}
        self._stop = StopRequest()
        self._heap: list[tuple] = []  # (due, tie, direction, data): the delayed datagrams
        self._tie = 0
        self._lock = threading.Lock()  # guards the counters against stats() from another thread
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ public

    def start(self) -> "UdpProxy":
        """Serve in a daemon thread."""
        self._thread = threading.Thread(target=self.run, name="udp_proxy", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving and close the sockets; datagrams still delayed or held are counted as pending."""
        self.request_stop()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        self._close_sockets()

    def request_stop(self) -> None:
        """Ask run() to return (safe from a signal handler or another thread)."""
        self._stop.request()

    def __enter__(self) -> "UdpProxy":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def stats(self) -> dict:
        """Counters per direction, plus ``pending`` (delayed or held, not yet out).

        For each direction: received + duplicated = forwarded + dropped + unroutable
        + send_errors + pending (``foreign`` datagrams are not received: dropped on arrival).
        """
        with self._lock:
            out = {name: dict(d.counts, pending=len(d.held)) for name, d in self._dirs.items()}
            for _, _, name, _ in self._heap:
                out[name]["pending"] += 1
        return out

    def run(self) -> None:
        """Serve until request_stop(): select on both sockets, sleeping until the next due datagram."""
        socks = [self._vsock, self._gsock, self._stop]
        while not self._stop.requested:
            now = time.monotonic()
            with self._lock:
                self._release_due(now)
            due = self._next_due()
            timeout = None if due is None else max(0.0, due - time.monotonic())
            ready, _, _ = select.select(socks, [], [], timeout)
            if self._stop in ready:
                self._stop.drain()
            with self._lock:
                if self._vsock in ready:
                    self._drain(self._vsock, "to_ground")
                if self._gsock in ready:
                    self._drain(self._gsock, "to_vehicle")

    # ------------------------------------------------------------------ the fault pipeline

    def _drain(self, sock: socket.socket, name: str) -> None:
        while True:
            try:
                data, addr = sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ECONNREFUSED reported by an ICMP error: not a datagram
                continue
            if name == "to_ground":
                peer, now = self._peer, time.monotonic()
                if addr == peer.address or peer.candidate(now):
                    peer.heard_from(addr, now)
                else:
                    self._dirs[name].counts["foreign"] += 1
                    continue
            elif addr != self.ground:
                self._dirs[name].counts["foreign"] += 1
                continue
            self._on_datagram(name, data)

    def _on_datagram(self, name: str, data: bytes) -> None:
        d = self._dirs[name]
        f = d.faults
        u_drop, u_dup, u_reorder, u_jitter = d.rng.random(4)  # always four: see the module doc
        d.counts["received"] += 1
        if u_drop < f.drop:
            d.counts["dropped"] += 1
            return
        copies = 1
        if u_dup < f.duplicate:
            d.counts["duplicated"] += 1
            copies = 2
        delay = (f.delay + f.jitter * u_jitter) / 1000.0
        for _ in range(copies):
            if u_reorder < f.reorder:
                d.counts["reordered"] += 1
                d.held.append([f.depth, time.monotonic() + f.hold / 1000.0, data, delay])
                u_reorder = 1.0  # a duplicate's second copy is not held too
            else:
                self._pass(name, data, delay)

    def _pass(self, name: str, data: bytes, delay: float) -> None:
        """Past the reorder stage: count down the held datagrams, then delay or send."""
        d = self._dirs[name]
        self._delay_or_send(name, data, delay)
        if d.held:
            for h in d.held:
                h[0] -= 1
            released = [h for h in d.held if h[0] <= 0]
            d.held = [h for h in d.held if h[0] > 0]
            for h in released:
                self._delay_or_send(name, h[2], h[3])

    def _delay_or_send(self, name: str, data: bytes, delay: float) -> None:
        if delay > 0:
            self._dirs[name].counts["delayed"] += 1
            self._tie += 1
            heapq.heappush(self._heap, (time.monotonic() + delay, self._tie, name, data))
        else:
            self._send(name, data)

    def _send(self, name: str, data: bytes) -> None:
        d = self._dirs[name]
        dest = self.ground if name == "to_ground" else self._peer.address
        if dest is None:
            d.counts["unroutable"] += 1
            return
        try:
            self._out[name].sendto(data, dest)
            d.counts["forwarded"] += 1
        except OSError:
            d.counts["send_errors"] += 1

    def _release_due(self, now: float) -> None:
        while self._heap and self._heap[0][0] <= now:
            _, _, name, data = heapq.heappop(self._heap)
            self._send(name, data)
        for name, d in self._dirs.items():
            expired = [h for h in d.held if h[1] <= now]
            if expired:
                d.held = [h for h in d.held if h[1] > now]
                for h in expired:
                    self._delay_or_send(name, h[2], h[3])

    def _next_due(self) -> float | None:
        dues = [h[1] for d in self._dirs.values() for h in d.held]
        if self._heap:
            dues.append(self._heap[0][0])
        return min(dues, default=None)

    def _close_sockets(self) -> None:
        for s in (self._vsock, self._gsock, getattr(self, "_stop", None)):
            if s is not None:
                s.close()


# ---------------------------------------------------------------------- command line


def _faults(text: str) -> Faults:
    try:
        return Faults.parse(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog=PROG, description=(
        "Loopback UDP proxy between a vehicle (udpout to --vehicle-port) and a ground endpoint "
        "(udpin on --ground-port) that drops, duplicates, reorders and delays datagrams, per "
        "direction, reproducibly (--seed). Counters are printed as one JSON line on stderr at exit."))
    a = p.add_argument
    a("--vehicle-port", type=port, required=True, help="port the vehicle sends to (0: pick one, printed)")
    a("--ground-port", type=port, required=True, help="the ground endpoint's udpin port")
    a("--host", default="127.0.0.1", help="address of both sides (default %(default)s)")
    spec = "SPEC: comma-separated KEY=VALUE of drop, duplicate, reorder (probabilities), depth, hold, delay, jitter (ms)"
    a("--to-ground", type=_faults, metavar="SPEC", default=Faults(),
      help=f"faults on vehicle -> ground datagrams; {spec}")
    a("--to-vehicle", type=_faults, metavar="SPEC", default=Faults(),
      help="faults on ground -> vehicle datagrams; same SPEC")
    a("--seed", type=int, default=0, help="seed of the fault streams (default %(default)s)")
    a("--duration", type=positive, metavar="S", default=None,
      help="stop after this many seconds (default: run until SIGINT/SIGTERM)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the proxy in the foreground; 0 after SIGINT/SIGTERM/--duration, 2 on a bad configuration."""
    # signals=False: the proxy's own handlers stop it (request_stop wakes its select).
    return run_command(PROG, build_parser, _main, argv, signals=False)


def _main(argv: list[str], _) -> int:
    args = build_parser().parse_args(argv)
    try:
        proxy = UdpProxy(args.vehicle_port, args.ground_port, to_ground=args.to_ground,
                         to_vehicle=args.to_vehicle, seed=args.seed, host=args.host)
    except OSError as e:
        raise ConfigError(f"cannot listen on {args.host}:{args.vehicle_port}: {e.strerror or e}") from None
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: proxy.request_stop())
    if args.duration is not None:
        timer = threading.Timer(args.duration, proxy.request_stop)
        timer.daemon = True
        timer.start()
    print(f"{PROG}: vehicle side {args.host}:{proxy.vehicle_port} -> ground {args.host}:{args.ground_port}",
          file=sys.stderr, flush=True)
    try:
        proxy.run()
    finally:
        stats = proxy.stats()
        proxy.stop()
    print(f"{PROG}: stats {json.dumps(stats, sort_keys=True)}", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
