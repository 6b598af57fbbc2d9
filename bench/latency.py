"""Latency of "telemetry sample in -> setpoint out", measured at the vehicle side over loopback.

Why at the vehicle side: that is the delay the vehicle's control loop sees, whatever sits between
it and the controller. The measuring process plays the vehicle: per sample it sends ALTITUDE,
GLOBAL_POSITION_INT and LOCAL_POSITION_NED (as plant_sim does, the last one last), with a
sequence number in time_boot_ms, and times from just before the LOCAL_POSITION_NED goes out to
the kernel's receive stamp (SO_TIMESTAMPNS) of the SET_POSITION_TARGET_LOCAL_NED that comes back
with the same time_boot_ms: the bench's own wake-up is not in the figure. It also sends a
HEARTBEAT a second, as a vehicle does. Samples are paced (--rate, default 50 Hz, a vehicle's
telemetry rate: every process sleeps between samples), one in flight at a time, so queueing
never enters the figure; every sample is a control step (time_boot_ms advances by the
scenario's dt), so each is answered.

Systems under test (issue 17's comparison):
  floor             the vehicle <-> a minimal pymavlink companion answering each sample with a setpoint
  mavproxy          the vehicle <-> MAVProxy (its default modules, headless) <-> the same companion
  mavproxy-link     the same with MAVProxy's link module only (a plain relay: a second reference)
  arbiter           flipteam arbiter deciding (optimal policy) and forwarding autonomy, no operator
  arbiter+operator  the same with the simulated operator answering every decision over Zenoh

Each round starts every system fresh (its processes, and the vehicle's socket), measures it for
--samples samples, and stops it before the next; the systems' order rotates from round to round,
so a drift in the host's load falls on each alike. The summary takes, per system, the median over
the rounds of each round's p50 and p99 (with the min..max over the rounds) and of the latency it
adds over the floor's in the same round; then issue 17's goal lines.

Another system plugs in as one function ``system(h: Harness) -> port`` in SYSTEMS: it starts
what it needs with ``h.spawn`` (ended after its round, also on Ctrl-C or error) and returns the
udpin port the vehicle should send to.

    .venv/bin/pip install -e '.[test,bench]'          # MAVProxy
    .venv/bin/python -m bench.latency [--rounds 3] [--samples 1000] [--rate 50] [--systems floor,mavproxy,arbiter] [--baseline DIR] [--json]
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import platform
import shutil
import signal
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from arbiter.io.cli import ConfigError, OneLineParser, non_negative, non_negative_int, positive, positive_int, run_command
from arbiter.tools.processes import free_endpoint, free_port
from bench.common import (HostLoad, Processes, arbiter_command, bench_command, checkout, median_range, percentile,
                          rounds_in_order, session_cpu_seconds, spawn, versions)
from tests.support.harness import GroundLink, mavlink  # MAVLink 2, as the vehicle speaks

PROG = "bench.latency"
K = (-1.63558709, -2.43850759)  # the paper's human LQR gain: what the companion computes

# Linux's SO_TIMESTAMPNS (asm-generic/socket.h; Python's socket module does not name it): each
# datagram comes with the kernel's receive time (CLOCK_REALTIME, as time.time_ns) in a control
# message of the same type. On loopback the kernel stamps it in the sender's send, so the figure
# ends when the system under test has sent its setpoint, not when the bench woke up to read it.
SO_TIMESTAMPNS = 35
KERNEL_STAMPS = sys.platform == "linux"


class BenchError(Exception):
    """A failure reported as one line."""


@dataclasses.dataclass
class Result:
    """One system's measurement in one round."""

    system: str
    round: int  # 1-based
    position: int  # 1-based place in the round's order
    latencies_us: np.ndarray  # one per sample answered, in sample order
    lost: int  # samples with no setpoint within the timeout
    steal: float  # the host's, over the measured samples (bench.common.HostLoad)
    busy: float
    load: float  # the 1-minute load average at the end
    cpu: float  # the system's own processes' CPU time over the measured samples, in cores (1.0: one core)

    def percentile(self, q: float) -> float:
        return percentile(self.latencies_us, q)

    def row(self) -> dict:
        """The raw row of --json."""
        return {"system": self.system, "round": self.round, "position": self.position,
                "samples": len(self.latencies_us), "lost": self.lost,
                **{f"p{q}_us": round(self.percentile(q), 1) for q in (50, 90, 99)},
                "max_us": round(float(self.latencies_us.max()), 1) if len(self.latencies_us) else None,
                "cpu": round(self.cpu, 4), "steal": round(self.steal, 4), "busy": round(self.busy, 4), "load": self.load}


class Harness:
    """The measuring vehicle and the processes of one system under test, for one round.

    A plain UDP socket (udpout, like plant_sim: replies come back to its ephemeral port); frames
    are packed by pymavlink before the clock starts, so only the system under test is timed.
    """

    def __init__(self, rate: float, warmup: int, timeout: float, startup: float, step_ms: int) -> None:
        self.rate, self.warmup = rate, warmup
        self.timeout, self.startup, self.step_ms = timeout, startup, step_ms
        self._dest = None
        self._seq = 0
        self._next_heartbeat = 0.0
        self._procs: list[tuple[str, subprocess.Popen, Path]] = []
        self._group = Processes(timeout=3.0)
        self._refused: list[tuple[str, str]] = []  # (process, text its output must not contain)
        self._tmp = tempfile.TemporaryDirectory(prefix="flipteam-latency-")
        self.tmp = Path(self._tmp.name)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1", 0))
        if KERNEL_STAMPS:
            self._sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        self._cmsg = socket.CMSG_SPACE(16)  # one struct timespec
        self._tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self._heartbeat = self._tx.heartbeat_encode(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC, 137, 1, mavlink.MAV_STATE_ACTIVE
        ).pack(self._tx)
        self._rx = mavlink.MAVLink(None)
        self._rx.robust_parsing = True

    # ------------------------------------------------------------------ processes

    def spawn(self, name: str, argv: list[str], **kwargs) -> subprocess.Popen:
        """Start a process in its own session (so its whole group can be ended), output to a log;
        from the repository root unless ``cwd`` is given."""
        log = self.tmp / f"{name}.log"
        with open(log, "wb") as out:
            p = self._group.add(spawn(argv, stdout=out, stderr=subprocess.STDOUT, **kwargs))
        self._procs.append((name, p, log))
        return p

    def start_companion(self) -> int:
        """The pymavlink companion on a fresh udpin port; returns the port."""
        port = free_port()
        self.spawn("companion", bench_command("latency", "--respond", str(port)))
        return port

    def cpu_seconds(self) -> float:
        """CPU seconds used so far by the system's processes (their children included)."""
        return session_cpu_seconds(p.pid for _, p, _ in self._procs)

    def refuse_output(self, name: str, text: str) -> None:
        """Fail the bench (at the next :meth:`check_alive`) if process ``name`` prints ``text``."""
        self._refused.append((name, text))

    def check_alive(self) -> None:
        """BenchError if a process has exited, or printed what :meth:`refuse_output` refuses."""
        logs = {name: log for name, _, log in self._procs}
        for name, text in self._refused:
            bad = [line for line in logs[name].read_text(errors="replace").splitlines() if text in line]
            if bad:
                raise BenchError(f"{name}: {bad[0].strip()}")
        for name, p, log in self._procs:
            if p.poll() is not None:
                tail = log.read_text(errors="replace").strip().splitlines()[-1:] or ["(no output)"]
                raise BenchError(f"{name} exited with status {p.returncode}: {tail[0]}")

    def close(self) -> None:
        """SIGTERM each process group (all at once: they stop in parallel), SIGKILL what is left after
        3 s; then remove the logs."""
        self._group.stop()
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
        end = time.monotonic() + self.startup
        while self._sample(timeout=0.2) is None:
            if time.monotonic() > end:
                self.check_alive()
                raise BenchError(f"no setpoint came back from udp 127.0.0.1:{port} within {self.startup:g} s")
        self.check_alive()
        self._paced(self.warmup)

    def measure(self, n: int) -> tuple[np.ndarray, int]:
        """``n`` timed samples at ``rate``: (the latencies in us of those answered, how many were not)."""
        latencies = self._paced(n)
        return np.array([t for t in latencies if t is not None]) / 1e3, latencies.count(None)

    def _paced(self, n: int) -> list[int | None]:
        period = 1.0 / self.rate if self.rate else 0.0
        start = time.monotonic()
        out = []
        for i in range(n):
            delay = start + i * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            if i % 200 == 0:
                self.check_alive()
            out.append(self._sample(self.timeout))
        return out

    def _sample(self, timeout: float) -> int | None:
        """One telemetry sample; ns from its send to its setpoint's receive stamp, or None."""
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
        t0 = time.time_ns()  # the kernel's stamps are CLOCK_REALTIME too
        self._sock.sendto(lpn, dest)
        end = time.monotonic() + timeout
        answer = None
        while answer is None and (remaining := end - time.monotonic()) > 0:
            self._sock.settimeout(remaining)
            try:
                data, ancdata, _, _ = self._sock.recvmsg(65535, self._cmsg)
            except TimeoutError:
                break
            t1 = next((_timespec_ns(d) for level, kind, d in ancdata
                       if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS), None) or time.time_ns()
            for m in self._rx.parse_buffer(data) or ():
                if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and m.time_boot_ms == tbm:
                    answer = t1 - t0
        if time.monotonic() >= self._next_heartbeat:  # after the answer: off the timed path
            self._sock.sendto(self._heartbeat, dest)
            self._next_heartbeat = time.monotonic() + 1.0
        return answer


def _timespec_ns(data: bytes) -> int:
    sec, nsec = struct.unpack("qq", data[:16])
    return sec * 1_000_000_000 + nsec


# ---------------------------------------------------------------------- systems under test


def floor(h: Harness) -> int:
    """The vehicle talks to the companion itself: the floor."""
    return h.start_companion()


def _mavproxy(h: Harness, *flags: str) -> int:
    """MAVProxy between the vehicle and the companion: master = the vehicle, out = the companion,
    headless (``--non-interactive``: no shell on a terminal), in the round's directory (whatever it
    writes goes with the logs)."""
    companion = h.start_companion()
    vehicle_side = free_port()
    h.spawn("mavproxy", [sys.executable, _mavproxy_script(), f"--master=udpin:127.0.0.1:{vehicle_side}",
                         f"--out=udpout:127.0.0.1:{companion}", "--non-interactive", *flags], cwd=h.tmp)
    # MAVProxy goes on without a module it could not load (one wanting a display, say), so
    # the bench checks: its modules are loaded before it relays the first setpoint.
    h.refuse_output("mavproxy", "Failed to load module")
    return vehicle_side


def mavproxy(h: Harness) -> int:
    """MAVProxy as a new user runs it, headless: its default modules (MAVProxy 1.8's
    ``--default-modules``: log, signing, wp, rally, fence, ftp, param, relay, tuneopt, arm, mode,
    calibration, rc, auxopt, misc, cmdlong, battery, terrain, output, adsb, layout), its telemetry
    log (mav.tlog), 1 Hz heartbeats and stream-rate requests to the vehicle."""
    return _mavproxy(h)


def mavproxy_link(h: Harness) -> int:
    """MAVProxy as a plain relay: only the link module it always loads (``--default-modules=``),
    no logs or state on disk, no stream-rate requests and no heartbeats of its own."""
    return _mavproxy(h, "--default-modules=", "--no-state", "--nowait", "--streamrate=-1", "--heartbeat-rate=0")


def _arbiter(h: Harness, *extra: str, tree: str | None = None) -> tuple[int, str]:
    """The arbiter of this checkout, or of the checkout ``tree`` (``--baseline``: ``python -m
    arbiter`` run there imports that tree's package first)."""
    vehicle_side, endpoint = free_port(), free_endpoint()
    h.spawn("arbiter", arbiter_command("arbiter", "--mavlink", f"udpin:127.0.0.1:{vehicle_side}",
                                       "--listen", endpoint, "--quiet", *extra), cwd=tree)
    return vehicle_side, endpoint


def arbiter(h: Harness, tree: str | None = None) -> int:
    """The arbiter itself, deciding with the optimal policy at every sample (step_ms = the
    scenario's dt: every sample is a control step) and forwarding autonomy's setpoint; no
    operator connected, so nothing is waited for: the cost of the arbitration alone."""
    return _arbiter(h, tree=tree)[0]


def arbiter_operator(h: Harness, tree: str | None = None) -> int:
    """The arbiter with the simulated operator connected over Zenoh: every step also waits for
    the operator's answer to the decision (a Zenoh round trip to another process)."""
    port, endpoint = _arbiter(h, "--await-operator", "30", tree=tree)
    h.spawn("operator", arbiter_command("operator", "--connect", endpoint, "--quiet"), cwd=tree)
    return port


SYSTEMS = {"floor": floor, "mavproxy": mavproxy, "mavproxy-link": mavproxy_link, "arbiter": arbiter,
           "arbiter+operator": arbiter_operator}


def _mavproxy_script() -> str:
    path = shutil.which("mavproxy.py", path=str(Path(sys.executable).parent)) or shutil.which("mavproxy.py")
    if path is None:
        raise BenchError("mavproxy.py not found: install it with  pip install -e '.[test,bench]'")
    return path


# ---------------------------------------------------------------------- companion process


def respond(port: int) -> int:
    """The companion: answer each LOCAL_POSITION_NED with a setpoint of the same time_boot_ms
    (u = K x), as a pymavlink udpin endpoint of component 191 (the arbiter's place); exit when
    the bench is gone."""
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


def conditions(args, names: list[str]) -> str:
    cpuinfo = Path("/proc/cpuinfo")
    models = [line.split(":", 1)[1].strip() for line in
              (cpuinfo.read_text().splitlines() if cpuinfo.exists() else []) if line.startswith("model name")]
    cpu = models[0] if models else platform.processor()
    return (f"machine: {platform.system()} {platform.machine()}, {os.cpu_count()} cores, {cpu}\n"
            f"{versions('pymavlink', 'MAVProxy', 'eclipse-zenoh')}; flipteam {checkout()}\n"
            f"{args.rounds} round{'s' * (args.rounds != 1)} of {', '.join(names)}, every process fresh per round, the order rotated "
            f"each round; {args.samples} samples per system per round after {args.warmup} warm-up, "
            f"{f'{args.rate:g} Hz' if args.rate else 'back to back'}, one in flight, loopback UDP\n"
            f"latency = LOCAL_POSITION_NED sent -> SET_POSITION_TARGET_LOCAL_NED's "
            f"{'kernel receive stamp (SO_TIMESTAMPNS)' if KERNEL_STAMPS else 'receipt by the bench'}")


class Summary:
    """The rounds' results by system, and the figures of issue 17's goals drawn from them."""

    def __init__(self, results: list[Result]) -> None:
        self.by_system: dict[str, dict[int, Result]] = {}
        for r in results:
            self.by_system.setdefault(r.system, {})[r.round] = r

    def figure(self, system: str, q: float, minus: str | None = None) -> list[float]:
        """Per round, ``system``'s q-th percentile, less ``minus``'s of the same round if given."""
        rounds = self.by_system.get(system, {})
        base = self.by_system.get(minus, {}) if minus else {}
        return [r.percentile(q) - (base[i].percentile(q) if minus else 0.0)
                for i, r in sorted(rounds.items()) if not minus or i in base]

    def table(self) -> str:
        has_floor = "floor" in self.by_system
        lines = [f"{'system':<17} {'p50 us':>17} {'p99 us':>19} {'+p50 us':>17} {'+p99 us':>19} {'lost':>5} "
                 f"{'CPU %':>15}"]
        for name, rounds in self.by_system.items():
            added = [median_range(self.figure(name, q, "floor")) if has_floor else "-" for q in (50, 99)]
            lines.append(f"{name:<17} {median_range(self.figure(name, 50)):>17} {median_range(self.figure(name, 99)):>19} "
                         f"{added[0]:>17} {added[1]:>19} {sum(r.lost for r in rounds.values()):5d} "
                         f"{median_range([100 * r.cpu for r in rounds.values()], '{:.1f}'):>15}")
        lines.append("median over the rounds (min..max); +: added over the floor in the same round; "
                     "CPU: the system's own processes (the companion's included), % of one core")
        return "\n".join(lines)

    def goals(self) -> list[str]:
        """Issue 17: the arbiter's added p50 at most half of MAVProxy's (default modules), its p99 no
        worse than MAVProxy's; the operator's round trip as a figure (no slower than now)."""
        have = self.by_system.keys()
        lines = []
        if {"floor", "mavproxy", "arbiter"} <= have:
            arb, mav = self.figure("arbiter", 50, "floor"), self.figure("mavproxy", 50, "floor")
            a, m = statistics.median(arb), statistics.median(mav)
            per_round = ", ".join(f"{x / y:.2f}" for x, y in zip(arb, mav))
            lines.append(f"arbiter added p50 / MAVProxy added p50 = {a:.0f} / {m:.0f} us = {a / m:.2f} "
                         f"(goal <= 0.5: {'met' if a / m <= 0.5 else 'not met'}; per round {per_round})")
        if {"mavproxy", "arbiter"} <= have:
            a, m = statistics.median(self.figure("arbiter", 99)), statistics.median(self.figure("mavproxy", 99))
            lines.append(f"arbiter p99 vs MAVProxy p99 = {a:.0f} vs {m:.0f} us "
                         f"(goal arbiter <= MAVProxy: {'met' if a <= m else 'not met'})")
        for tree in ("", "base:"):
            if {f"{tree}arbiter", f"{tree}arbiter+operator"} <= have:
                lines.append(f"{tree or 'this: '}operator round trip (arbiter+operator less arbiter, same round): "
                             f"p50 {median_range(self.figure(f'{tree}arbiter+operator', 50, f'{tree}arbiter'))} us, "
                             f"p99 {median_range(self.figure(f'{tree}arbiter+operator', 99, f'{tree}arbiter'))} us")
        for name in ("arbiter", "arbiter+operator"):
            if {name, f"base:{name}"} <= have:
                this, base = self.figure(name, 50), self.figure(f"base:{name}", 50)
                lines.append(f"{name} p50, this / base: {statistics.median(this):.0f} / {statistics.median(base):.0f} us = "
                             f"{statistics.median(this) / statistics.median(base):.2f} "
                             f"(per round {', '.join(f'{x / y:.2f}' for x, y in zip(this, base))})")
        return lines

    def host(self) -> str:
        rs = [r for rounds in self.by_system.values() for r in rounds.values()]
        return (f"host over the measured samples: steal {median_range([100 * r.steal for r in rs])} %, "
                f"busy {median_range([100 * r.busy for r in rs])} %, "
                f"load average {median_range([r.load for r in rs], '{:.2f}')} "
                f"(median (min..max) over the {len(rs)} measurements)")


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog=PROG, description=__doc__.split("\n\n")[0])
    a = p.add_argument
    a("--rounds", type=positive_int, default=3, help="rounds, every system started fresh in each (default %(default)s)")
    a("--samples", type=positive_int, default=1000, help="timed samples per system per round (default %(default)s)")
    a("--rate", type=non_negative, default=50.0,
      help="samples per second; 0: back to back, each sent as soon as the last is answered "
           "(default %(default)s)")
    a("--warmup", type=non_negative_int, default=100, help="untimed samples first (default %(default)s)")
    a("--timeout", type=positive, default=0.5, help="s to wait for a setpoint (default %(default)s)")
    a("--startup", type=positive, default=30.0,
      help="s a system may take to answer its first sample (default %(default)s)")
    a("--step-ms", type=positive_int, default=100,
      help="time_boot_ms between samples: the scenario's dt, every sample a control step (default %(default)s)")
    a("--systems", default=",".join(SYSTEMS), help="comma-separated, from: " + ", ".join(SYSTEMS))
    a("--baseline", metavar="DIR",
      help="another checkout: its arbiter and arbiter+operator also run in every round, as base:arbiter and "
           "base:arbiter+operator (side by side with this one's)")
    a("--json", action="store_true", help="also print the raw rows (one per system and round) as one JSON line")
    a("--respond", type=int, metavar="PORT", help=argparse.SUPPRESS)  # the companion process
    return p


def main(argv: list[str] | None = None) -> int:
    # signals=False: SIGTERM/SIGHUP unwind as Ctrl-C does (below), so that every Harness closes.
    return run_command(PROG, build_parser, _main, argv, signals=False)


def measure(name: str, system, args, rnd: int, position: int) -> Result:
    """One system in one round: started fresh, warmed up, measured, stopped."""
    with Harness(args.rate, args.warmup, args.timeout, args.startup, args.step_ms) as h:
        h.connect(system(h))
        cpu, wall = h.cpu_seconds(), time.monotonic()
        with HostLoad() as host:
            latencies, lost = h.measure(args.samples)
        cpu = (h.cpu_seconds() - cpu) / (time.monotonic() - wall)
        return Result(name, rnd, position, latencies, lost, host.steal, host.busy, os.getloadavg()[0], cpu)


def _main(argv: list[str], _) -> int:
    args = build_parser().parse_args(argv)
    if args.respond is not None:
        return respond(args.respond)
    names = [s.strip() for s in args.systems.split(",") if s.strip()]
    systems = dict(SYSTEMS)  # and, with --baseline, the other checkout's arbiters
    unknown = [n for n in names if n not in systems]
    if unknown or not names:
        raise ConfigError(f"unknown system {', '.join(unknown) or '(none)'}; choose from {', '.join(SYSTEMS)}")
    if args.baseline is not None:
        tree = str(Path(args.baseline).resolve())
        if not (Path(tree) / "arbiter" / "__main__.py").is_file():
            raise ConfigError(f"--baseline: {args.baseline} is not a flipteam checkout (no arbiter/__main__.py)")
        for name in [n for n in names if n.startswith("arbiter")]:
            systems[f"base:{name}"] = functools.partial(systems[name], tree=tree)
            names.append(f"base:{name}")
    # SIGTERM and SIGHUP unwind like Ctrl-C (SIGINT too, even where a shell started us ignoring
    # it), so every Harness closes and no process is left behind.
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.default_int_handler)
    print(conditions(args, names), flush=True)
    name, results = "setup", []
    try:
        if any(n.startswith("mavproxy") for n in names):
            _mavproxy_script()
        for rnd, order in rounds_in_order(args.rounds, names, "rotate"):
            for position, name in enumerate(order, 1):
                r = measure(name, systems[name], args, rnd + 1, position)
                results.append(r)
                print(f"round {rnd + 1} {name:<17} p50 {r.percentile(50):7.1f} us, p99 {r.percentile(99):7.1f} us, "
                      f"lost {r.lost}, CPU {100 * r.cpu:.1f} %; steal {100 * r.steal:.0f} %, busy {100 * r.busy:.0f} %, load {r.load:.2f}",
                      flush=True)
    except BenchError as e:
        print(f"{PROG}: error: {name}: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; processes stopped", file=sys.stderr)
        return 130
    summary = Summary(results)
    print(summary.table())
    for line in summary.goals():
        print(line)
    print(summary.host())
    if args.json:
        print(json.dumps([r.row() for r in results]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
