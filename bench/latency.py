"""Latency of "telemetry sample in -> setpoint out", measured at the vehicle side over loopback.

Why at the vehicle side: that is the delay the vehicle's control loop sees, whatever sits between
it and the controller. The measuring process plays the vehicle: per sample it sends ALTITUDE,
GLOBAL_POSITION_INT and LOCAL_POSITION_NED (as plant_sim does, the last one last), with a
sequence number in time_boot_ms, stamps the LOCAL_POSITION_NED just before it goes out, and
stamps the SET_POSITION_TARGET_LOCAL_NED that comes back with the same time_boot_ms. Samples are
paced (--rate, default 200 Hz: each process sleeps between samples, as at a real telemetry
rate), one in flight at a time, so queueing never enters the figure; --rate 0 sends back to back
(hot processes, the lowest figure).

Systems under test, side by side in one run:
  direct    a pymavlink responder answering each LOCAL_POSITION_NED with a setpoint (the floor)
  mavproxy  the same responder behind MAVProxy as a plain relay (no modules, no state, headless)
  arbiter   flipteam arbiter deciding (optimal policy) and forwarding autonomy, no operator
  arbiter+operator   the same with the simulated operator answering every decision over Zenoh

Another system plugs in as one function ``system(h: Harness) -> port`` in SYSTEMS: it starts
what it needs with ``h.spawn`` (ended at exit, also on Ctrl-C or error) and returns the udpin
port the vehicle should send to. All systems run for the whole bench and are measured in
alternating blocks of samples, so a drift in the machine's background load affects each alike.

    .venv/bin/pip install -e '.[bench]'          # MAVProxy
    .venv/bin/python -m bench.latency [--samples 2000] [--rate 200] [--systems direct,mavproxy,arbiter,arbiter+operator]
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib.metadata
import json
import os
import platform
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from arbiter.io.cli import ConfigError, OneLineParser, non_negative, non_negative_int, positive, positive_int, run_command
from arbiter.tools.processes import free_endpoint, free_port
from bench.common import HostLoad, bench_command, percentile, spawn, stop
from tests.support.harness import GroundLink, mavlink  # MAVLink 2, as the vehicle speaks

PROG = "bench.latency"
K = (-1.63558709, -2.43850759)  # the paper's human LQR gain: what the responder computes


class BenchError(Exception):
    """A failure reported as one line."""


@dataclasses.dataclass
class Result:
    latencies_us: np.ndarray  # one per sample answered, in sample order
    lost: int  # samples with no setpoint within the timeout

    def percentile(self, q: float) -> float:
        return percentile(self.latencies_us, q)


class Harness:
    """The measuring vehicle and the processes of one system under test.

    A plain UDP socket (udpout, like plant_sim: replies come back to its ephemeral port); frames
    are packed by pymavlink before the clock starts, so only the system under test is timed.
    """

    def __init__(self, rate: float, warmup: int, timeout: float, startup: float, step_ms: int) -> None:
        self.rate, self.warmup = rate, warmup
        self.timeout, self.startup, self.step_ms = timeout, startup, step_ms
        self._dest = None
        self._seq = 0
        self._latencies: list[int] = []
        self._lost = 0
        self.result: Result | None = None
        self._procs: list[tuple[str, subprocess.Popen, Path]] = []
        self._tmp = tempfile.TemporaryDirectory(prefix="flipteam-latency-")
        self.tmp = Path(self._tmp.name)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1", 0))
        self._tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self._rx = mavlink.MAVLink(None)
        self._rx.robust_parsing = True

    # ------------------------------------------------------------------ processes

    def spawn(self, name: str, argv: list[str], **kwargs) -> subprocess.Popen:
        """Start a process in its own session (so its whole group can be ended), output to a log;
        from the repository root unless ``cwd`` is given."""
        log = self.tmp / f"{name}.log"
        with open(log, "wb") as out:
            p = spawn(argv, stdout=out, stderr=subprocess.STDOUT, **kwargs)
        self._procs.append((name, p, log))
        return p

    def start_responder(self) -> int:
        """The pymavlink responder on a fresh udpin port; returns the port."""
        port = free_port()
        self.spawn("responder", bench_command("latency", "--respond", str(port)))
        return port

    def check_alive(self) -> None:
        for name, p, log in self._procs:
            if p.poll() is not None:
                tail = log.read_text(errors="replace").strip().splitlines()[-1:] or ["(no output)"]
                raise BenchError(f"{name} exited with status {p.returncode}: {tail[0]}")

    def close(self) -> None:
        """SIGTERM each process group, SIGKILL what is left after 3 s; then remove the logs."""
        for _, p, _ in reversed(self._procs):
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGTERM)  # all at once: they stop in parallel
        for _, p, _ in reversed(self._procs):
            stop(p)
        self._procs.clear()
        self._sock.close()
        self._tmp.cleanup()

    def __enter__(self) -> "Harness":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ measuring

    def connect(self, port: int) -> None:
        """Aim at udpin 127.0.0.1:``port``; send samples until one is answered (the system is
        up), then ``warmup`` untimed ones."""
        self._dest = ("127.0.0.1", port)
        self._sock.sendto(self._tx.heartbeat_encode(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC, 137, 1, mavlink.MAV_STATE_ACTIVE
        ).pack(self._tx), self._dest)
        end = time.monotonic() + self.startup
        while self._sample(timeout=0.2) is None:
            if time.monotonic() > end:
                self.check_alive()
                raise BenchError(f"no setpoint came back from udp 127.0.0.1:{port} within {self.startup:g} s")
        self._paced(self.warmup, [])

    def block(self, n: int) -> None:
        """``n`` timed samples at ``rate``, added to ``result``."""
        self._paced(n, self._latencies)
        self.result = Result(np.array(self._latencies) / 1e3, self._lost)

    def _paced(self, n: int, into: list) -> None:
        period = 1.0 / self.rate if self.rate else 0.0
        start = time.monotonic()
        for i in range(n):
            delay = start + i * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            if i % 200 == 0:
                self.check_alive()
            t = self._sample(self.timeout)
            if t is not None:
                into.append(t)
            elif into is self._latencies:
                self._lost += 1

    def _sample(self, timeout: float) -> float | None:
        """One telemetry sample; ns until its setpoint came back, or None."""
        self._seq += 1
        seq, dest = self._seq, self._dest
        tbm = seq * self.step_ms
        z, vz = -10.0 - 1e-3 * (seq % 1000), -0.5
        tx = self._tx
        frames = [
            tx.altitude_encode(tbm * 1000, -z, -z, -z, -z, -z, -1.0).pack(tx),
            tx.global_position_int_encode(tbm, 473977420, 85455940, int((488 - z) * 1000), int(-z * 1000),
                                          0, 0, int(vz * 100), 65535).pack(tx),
        ]
        lpn = tx.local_position_ned_encode(tbm, 0.0, 0.0, z, 0.0, 0.0, vz).pack(tx)
        for f in frames:
            self._sock.sendto(f, dest)
        t0 = time.perf_counter_ns()
        self._sock.sendto(lpn, dest)
        end = time.monotonic() + timeout
        while (remaining := end - time.monotonic()) > 0:
            self._sock.settimeout(remaining)
            try:
                data = self._sock.recv(65535)
            except TimeoutError:
                return None
            t1 = time.perf_counter_ns()
            for m in self._rx.parse_buffer(data) or ():
                if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and m.time_boot_ms == tbm:
                    return t1 - t0
        return None


# ---------------------------------------------------------------------- systems under test


def direct(h: Harness) -> int:
    """(a) The vehicle talks to the responder itself: the floor."""
    return h.start_responder()


def mavproxy(h: Harness) -> int:
    """(b) MAVProxy between them as a plain relay: master = the vehicle, out = the responder.

    No modules (``--default-modules ''``: only its built-in link handling), no logs or state on
    disk, no stream-rate requests and no GCS heartbeats, no shell: it only forwards.
    """
    responder = h.start_responder()
    vehicle_side = free_port()
    h.spawn("mavproxy", [sys.executable, _mavproxy_script(), f"--master=udpin:127.0.0.1:{vehicle_side}",
                         f"--out=udpout:127.0.0.1:{responder}", "--daemon", "--non-interactive",
                         "--default-modules=", "--no-state", "--nowait", "--streamrate=-1",
                         "--heartbeat-rate=0"], cwd=h.tmp)  # whatever it writes goes with the logs
    return vehicle_side


def _arbiter(h: Harness, *extra: str) -> tuple[int, str]:
    vehicle_side, endpoint = free_port(), free_endpoint()
    h.spawn("arbiter", [sys.executable, "-m", "arbiter", "arbiter", "--mavlink", f"udpin:127.0.0.1:{vehicle_side}",
                        "--listen", endpoint, "--quiet", *extra])
    return vehicle_side, endpoint


def arbiter(h: Harness) -> int:
    """(c) The arbiter itself, deciding with the optimal policy at every sample (step_ms = the
    scenario's dt: every sample is a control step) and forwarding autonomy's setpoint; no
    operator connected, so nothing is waited for: the cost of the arbitration alone."""
    return _arbiter(h)[0]


def arbiter_operator(h: Harness) -> int:
    """(c') The arbiter with the simulated operator connected over Zenoh: every step also waits
    for the operator's answer to the decision (a Zenoh round trip to another process)."""
    port, endpoint = _arbiter(h, "--await-operator", "30")
    h.spawn("operator", [sys.executable, "-m", "arbiter", "operator", "--connect", endpoint, "--quiet"])
    return port


SYSTEMS = {"direct": direct, "mavproxy": mavproxy, "arbiter": arbiter, "arbiter+operator": arbiter_operator}


def _mavproxy_script() -> str:
    path = shutil.which("mavproxy.py", path=str(Path(sys.executable).parent)) or shutil.which("mavproxy.py")
    if path is None:
        raise BenchError("mavproxy.py not found: install it with  pip install -e '.[bench]'")
    return path


# ---------------------------------------------------------------------- responder process


def respond(port: int) -> int:
    """Answer each LOCAL_POSITION_NED with a setpoint of the same time_boot_ms (u = K x), as a
    pymavlink udpin endpoint of component 191 (the arbiter's place); exit when the bench is gone."""
    parent = os.getppid()
    signal.signal(signal.SIGTERM, lambda *a: sys.exit(0))
    with GroundLink(port) as link:
        while os.getppid() == parent:
            m = link.wait_type("LOCAL_POSITION_NED", 0.5)
            link.received.clear()
            if m is not None:
                link.send_setpoint(m.time_boot_ms, -(K[0] * (-m.z - 10.0) + K[1] * (-m.vz)))
    return 0


# ---------------------------------------------------------------------- report


def _version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def conditions(args) -> str:
    cpuinfo = Path("/proc/cpuinfo")
    models = [line.split(":", 1)[1].strip() for line in
              (cpuinfo.read_text().splitlines() if cpuinfo.exists() else []) if line.startswith("model name")]
    cpu = models[0] if models else platform.processor()
    return (f"machine: {platform.system()} {platform.machine()}, {os.cpu_count()} cores, {cpu}\n"
            f"python {platform.python_version()}, pymavlink {_version('pymavlink')}, "
            f"MAVProxy {_version('MAVProxy')}\n"
            f"{args.samples} samples per system after {args.warmup} warm-up, "
            f"{f'{args.rate:g} Hz' if args.rate else 'back to back'}, one in flight, "
            f"systems alternating every {args.block}, "
            f"loopback UDP; latency = LOCAL_POSITION_NED sent -> SET_POSITION_TARGET_LOCAL_NED received")


def table(results: dict[str, Result]) -> str:
    floor = results.get("direct")
    lines = [f"{'system':<16} {'p50 us':>8} {'p99 us':>8} {'lost':>5} {'p50 x':>6} {'p99 x':>6} "
             f"{'+p50 us':>8} {'+p99 us':>8}"]
    for name, r in results.items():
        p50, p99 = r.percentile(50), r.percentile(99)
        row = f"{name:<16} {p50:8.1f} {p99:8.1f} {r.lost:5d}"
        if floor is not None:
            f50, f99 = floor.percentile(50), floor.percentile(99)
            row += f" {p50 / f50:6.2f} {p99 / f99:6.2f} {p50 - f50:8.1f} {p99 - f99:8.1f}"
        lines.append(row)
    if floor is not None:
        lines.append("x: ratio to direct (the floor); +: added over direct")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog=PROG, description=__doc__.split("\n\n")[0])
    a = p.add_argument
    a("--samples", type=positive_int, default=2000, help="timed samples per system (default %(default)s)")
    a("--rate", type=non_negative, default=200.0,
      help="samples per second; 0: back to back, each sent as soon as the last is answered "
           "(default %(default)s)")
    a("--block", type=positive_int, default=200,
      help="samples per system before switching to the next one (default %(default)s)")
    a("--warmup", type=non_negative_int, default=200, help="untimed samples first (default %(default)s)")
    a("--timeout", type=positive, default=0.5, help="s to wait for a setpoint (default %(default)s)")
    a("--startup", type=positive, default=30.0,
      help="s a system may take to answer its first sample (default %(default)s)")
    a("--step-ms", type=positive_int, default=100,
      help="time_boot_ms between samples: the scenario's dt, for a lockstep peer (default %(default)s)")
    a("--systems", default=",".join(SYSTEMS), help="comma-separated, from: " + ", ".join(SYSTEMS))
    a("--json", action="store_true", help="also print the figures as one JSON line")
    a("--respond", type=int, metavar="PORT", help=argparse.SUPPRESS)  # the responder process
    return p


def main(argv: list[str] | None = None) -> int:
    # signals=False: SIGTERM/SIGHUP unwind as Ctrl-C does (below), so that every Harness closes.
    return run_command(PROG, build_parser, _main, argv, signals=False)


def _main(argv: list[str], _) -> int:
    args = build_parser().parse_args(argv)
    if args.respond is not None:
        return respond(args.respond)
    names = [s.strip() for s in args.systems.split(",") if s.strip()]
    unknown = [n for n in names if n not in SYSTEMS]
    if unknown or not names:
        raise ConfigError(f"unknown system {', '.join(unknown) or '(none)'}; choose from {', '.join(SYSTEMS)}")
    # SIGTERM and SIGHUP unwind like Ctrl-C (SIGINT too, even where a shell started us ignoring
    # it), so every Harness closes and no process is left behind.
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.default_int_handler)
    print(conditions(args), flush=True)
    name = "setup"
    try:
        if "mavproxy" in names:
            _mavproxy_script()
        with contextlib.ExitStack() as stack:
            harnesses = {}
            for name in names:
                h = harnesses[name] = stack.enter_context(
                    Harness(args.rate, args.warmup, args.timeout, args.startup, args.step_ms))
                h.connect(SYSTEMS[name](h))
            done = 0
            with HostLoad() as host:
                while done < args.samples:
                    n = min(args.block, args.samples - done)
                    for name, h in harnesses.items():
                        h.block(n)
                    done += n
            results = {name: h.result for name, h in harnesses.items()}
    except BenchError as e:
        print(f"{PROG}: error: {name}: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; processes stopped", file=sys.stderr)
        return 130
    print(table(results))
    print(f"over the measured blocks: {host}")
    if args.json:
        print(json.dumps({n: {"p50_us": r.percentile(50), "p99_us": r.percentile(99), "lost": r.lost,
                              "samples": len(r.latencies_us)} for n, r in results.items()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
