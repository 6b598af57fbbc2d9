"""Fleet scale: one arbiter process serving N vehicles, at 50 Hz telemetry and 10 Hz control.

Three processes, whatever N:

- ``arbiter``: ``flipteam arbiter --fleet N`` (vehicles v1..vN, one MAVLink udpin port each, one
  embedded Zenoh session for all), optimal policy, internal autonomy;
- ``vehicles``: this script in vehicle mode: N simulated vehicles in one process (the double
  integrator of eq. 26 in real time, 50 Hz; each sample is one datagram of ALTITUDE,
  GLOBAL_POSITION_INT and LOCAL_POSITION_NED, as plant_sim sends it), each on its own UDP socket
  and applying the latest setpoint (zero-order hold). It measures the decision latency the way a
  vehicle sees it: from sending the sample of a control step (every fifth sample) to receiving
  the setpoint for that step; a control step with no setpoint before the next one is a drop;
- ``operators``: this script in operator mode: N operator_sim human models (``OperatorNode``)
  attached to one Zenoh session, each answering its vehicle's decisions.

With ``--router`` a fourth, ``flipteam router``, sits between them, the arbiter and the operators
its clients, as deployed (docker/compose.yaml); without it the operators connect to the arbiter as
peers. ``--steal F`` takes F of each CPU away from all of them the way a hypervisor's steal does
(bench/steal.py), for the runs a quiet host does not give.

For each N the run lasts ``--seconds`` after a warm-up; the table gives the CPU of each process
(share of one core), of the arbiter's loop thread (the one Python thread that does all the
MAVLink and core work: the fleet breaks when it nears a core), the arbiter's cost per
vehicle-second (its CPU, all threads, over N), the latency p50/p99, drops, and the arbiter's own
counts. ``--repeat R`` runs the sizes R times, round after round (each process fresh), and ends
with the median and spread of each size's runs; ``--baseline DIR`` runs, in every round, the
arbiter of another checkout (e.g. ``git worktree add /tmp/base COMMIT``) beside this one's, which
goes first alternating from round to round (the whole round's order reversed: a seat after a busy
run, or a load that falls over the run, falls on each alike), the same vehicles and operators
driving both: side by side in one run, on the same host.

    .venv/bin/python -m bench.fleet [--vehicles 1,10,50,100,200] [--seconds 20] [--repeat 3] [--baseline DIR]
                                    [--router] [--steal 0,0.1] [--starts period,episode]
"""

from __future__ import annotations

import argparse
import heapq
import json
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import threading
import time

import numpy as np

from arbiter.io.scenario_file import load as load_scenario
from arbiter.tools.processes import cpu_seconds, free_ports, stop
from bench.common import (HostLoad, Processes, alternate, arbiter_command, conditions, fleet_vehicles_result,
                          percentile, spawn_piped, spread, start_fleet_arbiter, start_fleet_operators,
                          start_fleet_vehicles, task_cpu_seconds)
from bench.hiccups import Hiccups
from bench.steal import DEFAULT_PERIOD_MS, Steal

RATE_HZ = 50.0
DT_MS = 100  # the scenario's control step
SCENARIO = "quadrotor-altitude"  # the arbiters' default, the operators' model


# ---------------------------------------------------------------------- vehicles mode


SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux: the kernel stamps each datagram's arrival
_TIMESPEC = struct.Struct("qq")


def _arrival(ancillary) -> float | None:
    """The kernel's arrival time (unix s) of a datagram, from its SO_TIMESTAMPNS ancillary data."""
    for level, kind, data in ancillary:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
            sec, nsec = _TIMESPEC.unpack(data[:_TIMESPEC.size])
            return sec + nsec * 1e-9
    return None


#: how the vehicles' first samples are placed (``--starts``): vehicle i's at i / n of ...
STARTS = {
    "period": "the control period (their control steps spread over the 100 ms)",
    "aligned": "the sample period (every control step in the same 20 ms: a burst each control period)",
    "episode": "the control period, and (i mod L) control periods later (the steps that close their "
               "episodes spread over an episode too)",
}


def run_vehicles(n: int, base_port: int, seconds: float, warmup: float, starts: str = "period") -> dict:
    """N simulated vehicles in one process (module docstring). A setpoint's latency is taken from
    the sample's send to the setpoint's arrival as the kernel stamped it (SO_TIMESTAMPNS), so that
    this process's own delay in getting to it (its other vehicles' work: N real vehicles would
    each have their own CPU) is not counted against the arbiter; the latency as this process saw
    it is kept too (``p99_seen_ms``). The telemetry frames are packed with
    :class:`arbiter.io.mavlink.FrameCodec`, the setpoints read with it (pymavlink's own
    packing made this load generator take 0.38 cores at 100 vehicles)."""
    from arbiter.io.mavlink import SET_POSITION_TARGET_LOCAL_NED, mavlink, parse_datagram, split_frames
    from bench.mavlink_rx import telemetry_datagram

    # the generic vehicle's 1 Hz HEARTBEAT (offboard, active), its own datagram as plant_sim sends it: an
    # arbiter on --autopilot auto (the default since issue 25) steps only once it has heard one
    tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    heartbeat = tx.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC, 137, 1,
                                    mavlink.MAV_STATE_ACTIVE).pack(tx)
    ep = select.epoll()
    vehicles, by_fd = [], {}
    for i in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        v = {"sock": s, "dest": ("127.0.0.1", base_port + i), "h": 11.0, "vel": 0.5, "u": 0.0, "seq": 0,
             "rx": mavlink.MAVLink(None), "sent": {}, "answered": set()}
        vehicles.append(v)
        by_fd[s.fileno()] = v
        ep.register(s.fileno(), select.EPOLLIN)
    period = dt = 1.0 / RATE_HZ
    per_step = int(round(DT_MS / 1000.0 / period))  # samples per control step (5)
    t_start = time.monotonic()
    t_measure = t_start + warmup
    t_end = t_measure + seconds
    # Vehicle i starts at i / n of the control period (STARTS): independent vehicles' control steps
    # fall anywhere in the 100 ms, not in the same 20 ms; ``episode``: also (i mod L) control
    # periods later, so that their episodes do not all close within the same control period.
    L = load_scenario(SCENARIO).model.L
    # Each arbiter core begins its first episode at its vehicle's first sample (ms 0) and, with no
    # reset, the next at the sample that closes one: the closing steps are those at ms = j L dt.
    episode_ms = DT_MS * L
    spread = period if starts == "aligned" else per_step * period
    offset = [spread * i / n + (DT_MS / 1000.0 * (i % L) if starts == "episode" else 0.0) for i in range(n)]
    ticks = [0] * n
    latencies: list[float] = []  # sent -> arrival (kernel stamp)
    closing: list[float] = []  # the same, of the steps that close an episode (and open the next)
    seen: list[float] = []  # sent -> read by this process
    steps = drops = 0
    heap = [(t_start + offset[i], i) for i in range(n)]  # (due time of the next sample, vehicle)
    heapq.heapify(heap)

    def setpoints(rx, data: bytes) -> list:
        frames = split_frames(data)
        if frames is not None:
            read = [SET_POSITION_TARGET_LOCAL_NED.read(f) for _, f in frames]
            if all(r is not None for r in read):
                return [r[2] for r in read]
        return [m for m in parse_datagram(rx, data)[0] if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]

    while True:
        now = time.monotonic()
        if now >= t_end:
            break
        # Every sample due by now, then one look at the sockets (a look per sample cost this
        # process an epoll_wait per datagram sent).
        while now >= heap[0][0]:
            nxt = heap[0][1]
            v, i = vehicles[nxt], nxt
            ms = ticks[i] * int(period * 1000)
            measuring = now >= t_measure
            if ms % DT_MS == 0 and measuring and ms - DT_MS in v["sent"]:
                steps += 1
                drops += (ms - DT_MS) not in v["answered"]
            # the double integrator of eq. 26, one 20 ms zero-order-hold step
            h, vel, u = v["h"], v["vel"], v["u"]
            h, vel = h + dt * vel + dt * dt / 2 * u, vel + dt * u
            v["h"], v["vel"] = h, vel
            seq = v["seq"]
            frame = telemetry_datagram(seq, ms, h, vel)
            v["seq"] = (seq + 3) % 256
            if ms % DT_MS == 0:
                v["sent"] = {k: t for k, t in v["sent"].items() if k >= ms - 5 * DT_MS}
                v["answered"] = {k for k in v["answered"] if k in v["sent"]}
                v["sent"][ms] = (time.time(), measuring)
            try:
                if ms % 1000 == 0:  # before the sample: the first one is then step 1 (ms 0, the bench's grid)
                    v["sock"].sendto(heartbeat, v["dest"])
                v["sock"].sendto(frame, v["dest"])
            except OSError:
                pass
            ticks[i] += 1
            heapq.heapreplace(heap, (t_start + offset[i] + ticks[i] * period, i))
        for fd, _ in ep.poll(max(0.0, heap[0][0] - time.monotonic())):
            v = by_fd[fd]
            while True:
                try:
                    data, ancillary, _, _ = v["sock"].recvmsg(65535, socket.CMSG_SPACE(_TIMESPEC.size))
                except BlockingIOError:
                    break
                t_read = time.time()
                t_arrival = _arrival(ancillary) or t_read
                for m in setpoints(v["rx"], data):
                    v["u"] = -float(m.afz)
                    sent = v["sent"].get(m.time_boot_ms)
                    if sent is not None and m.time_boot_ms not in v["answered"]:
                        v["answered"].add(m.time_boot_ms)
                        if sent[1]:
                            latencies.append(t_arrival - sent[0])
                            if m.time_boot_ms % episode_ms == 0:
                                closing.append(t_arrival - sent[0])
                            seen.append(t_read - sent[0])
    ep.close()
    lat, saw, close = np.array(latencies) * 1e3, np.array(seen) * 1e3, np.array(closing) * 1e3
    return {"steps": steps, "drops": drops, "answered": int(lat.size),
            "close_p50_ms": percentile(close, 50) if close.size else None,
            "p50_ms": percentile(lat, 50) if lat.size else None,
            "p99_ms": percentile(lat, 99) if lat.size else None,
            "p99_seen_ms": percentile(saw, 99) if saw.size else None}


# ---------------------------------------------------------------------- operators mode


def run_operators(n: int, endpoint: str, stop: threading.Event, mode: str = "peer", first: int = 1) -> None:
    from arbiter.io.zenoh_session import ZenohOptions, close_session, open_session
    from operator_sim.human import HumanModel
    from operator_sim.operator import OperatorNode

    model = load_scenario(SCENARIO).model
    opts = ZenohOptions(mode=mode, connect=tuple(endpoint.split(",")))
    s = open_session(opts)
    nodes = [OperatorNode(HumanModel(model.p, model.K, seed=i), f"v{i}", opts) for i in range(first, first + n)]
    try:
        for node in nodes:
            node.attach(s)
        stop.wait()
        for node in nodes:
            node.detach()
    finally:
        close_session(s)


# ---------------------------------------------------------------------- orchestration


def _wait_listening(port: int, proc: subprocess.Popen, timeout: float) -> None:
    """Until something accepts TCP connections on 127.0.0.1:``port`` (the router is up)."""
    end = time.monotonic() + timeout
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"router exited {proc.returncode}: {proc.stderr.read().strip()[-300:]}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        if time.monotonic() > end:
            raise RuntimeError(f"router not listening on {port} after {timeout:g} s")
        time.sleep(0.05)


def one_run(n: int, seconds: float, warmup: float, arbiters: int = 1, estimator_rate: str = "telemetry",
            start_at: str = "period", learn: bool = False, tree: str | None = None, router: bool = False,
            steal: float = 0.0, extra: tuple[str, ...] = ()) -> dict:
    base = free_ports(n)
    share = [n // arbiters + (j < n % arbiters) for j in range(arbiters)]  # vehicles per arbiter
    starts = [1 + sum(share[:j]) for j in range(arbiters)]
    tcp = free_ports(arbiters, socket.SOCK_STREAM)
    endpoints = [f"tcp/127.0.0.1:{tcp + j}" for j in range(arbiters)]
    arbs, logs = [], []
    rtr = None
    stolen = Steal(steal)
    group = Processes(timeout=60)  # the arbiters print their stats at exit
    try:
        if router:
            # the deployment's shape (docker/compose.yaml): a router, the arbiters and the operators
            # its clients; the router is this checkout's whichever arbiter runs
            rtr = spawn_piped(arbiter_command("router", "--listen", endpoints[0], "--quiet"))
            _wait_listening(tcp, rtr, 60)
            zenoh = [("--mode", "client", "--connect", endpoints[0])] * arbiters
            ops_endpoints, ops_mode = endpoints[0], "client"
        else:
            zenoh = [("--listen", ep) for ep in endpoints]
            ops_endpoints, ops_mode = ",".join(endpoints), "peer"
        for j in range(arbiters):
            a, log = start_fleet_arbiter(share[j], starts[j], base + starts[j] - 1, *zenoh[j], "--estimator-rate",
                                         estimator_rate, *(("--learn",) if learn else ()), *extra, tree=tree)
            arbs.append(group.add(a))
            logs.append(log)
        ops = group.add(start_fleet_operators(n, ops_endpoints, ops_mode))
        for j, log in enumerate(logs):
            log.wait_for("operator alive", share[j], 120)
        veh = group.add(start_fleet_vehicles(n, base, seconds, warmup, "--starts", start_at))
        with stolen:  # from the warm-up on, so that the measured seconds start in its steady state
            time.sleep(warmup)
            procs = ([("arbiter", p) for p in arbs] + [("vehicles", veh), ("operators", ops)]
                     + ([("router", rtr)] if rtr is not None else []))
            load = os.getloadavg()[0]
            cpu0 = [cpu_seconds(p.pid) for _, p in procs]
            loop0 = [task_cpu_seconds(p.pid) for p in arbs]
            t0 = time.monotonic()
            with HostLoad() as host, Hiccups() as hiccups:
                time.sleep(seconds * 0.95)
            cpu1 = [cpu_seconds(p.pid) for _, p in procs]
            loop1 = [task_cpu_seconds(p.pid) for p in arbs]
            span = time.monotonic() - t0
            res = fleet_vehicles_result(veh, seconds + 60)
    finally:
        group.stop()
        if rtr is not None:
            stop(rtr, timeout=10)
    arb_err = "\n".join(line for log in logs for line in log.join())
    stats = [json.loads(line.split("stats ", 1)[1]) for line in arb_err.splitlines() if " stats " in line]
    res["cpu"] = {}
    for (name, _), a, b in zip(procs, cpu0, cpu1):
        if a is not None and b is not None:
            res["cpu"][name] = res["cpu"].get(name, 0.0) + (b - a) / span
    # the busiest arbiter's loop thread (one per arbiter process)
    res["loop"] = max(((b - a) / span for a, b in zip(loop0, loop1) if a is not None and b is not None),
                      default=float("nan"))
    # the arbiters' CPU per vehicle-second [ms]: 1 core for 1 s is 1000 ms
    res["cost_ms"] = 1000.0 * res["cpu"].get("arbiter", float("nan")) / n
    res["load"] = load
    res["refused"] = sum(sum(s["refused"].values()) for s in stats)
    reasons: dict = {}
    for st in stats:
        for k, v in st["refused"].items():
            reasons[k] = reasons.get(k, 0) + v
    res["reasons"] = reasons
    res["failsafes"] = sum(s["failsafes"] for s in stats)
    res["forwarded"] = sum(s["counters"]["forwarded"] for s in stats)
    res["n"] = n
    res["steal"] = host.steal
    res["taken"] = min(stolen.taken, default=0.0)  # the emulated steal, its least-taken CPU
    res["hiccup_ms"] = hiccups.result.get("max_ms", float("nan"))
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mode", choices=("bench", "vehicles", "operators"), default="bench", help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--first", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--base-port", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    ap.add_argument("--zenoh-mode", default="peer", help=argparse.SUPPRESS)
    ap.add_argument("--vehicles", default="1,10,50,100,200", help="fleet sizes (default %(default)s)")
    ap.add_argument("--seconds", type=float, default=20.0, help="measured seconds per size (default %(default)s)")
    ap.add_argument("--warmup", type=float, default=5.0, help="seconds before measuring (default %(default)s)")
    ap.add_argument("--estimator-rate", choices=("telemetry", "control"), default="telemetry",
                    help="the arbiters' Kalman filter rate (default %(default)s)")
    ap.add_argument("--starts", default="period", metavar="S[,S...]",
                    help="vehicle i's first sample at i/N of: " + "; ".join(f"{k}: {v}" for k, v in STARTS.items())
                         + ". Several are run one after the other in every round (default %(default)s)")
    ap.add_argument("--aligned", action="store_true", help="the same as --starts aligned")
    ap.add_argument("--arbiters", type=int, default=1,
                    help="arbiter processes sharing the fleet (vehicles partitioned; default %(default)s)")
    ap.add_argument("--learn", action="store_true",
                    help="the arbiters learn the operator (--learn: a policy per episode from the grid solved at start)")
    ap.add_argument("--router", action="store_true",
                    help="through a Zenoh router (flipteam router), the arbiters and operators its clients, as "
                         "deployed (docker/compose.yaml); default: the operators connect to the arbiters as peers")
    ap.add_argument("--steal", default="0", metavar="F[,F...]",
                    help="emulated steal (bench/steal.py): this share of each CPU taken by a SCHED_FIFO process "
                         f"in slices every {DEFAULT_PERIOD_MS:g} ms, from the warm-up on (needs root); several "
                         "shares are run one after the other in every round (default: none)")
    ap.add_argument("--arbiter-flag", action="append", default=[], metavar="FLAG",
                    help="a further flag for every arbiter (repeatable; e.g. --arbiter-flag=--no-lowlatency)")
    ap.add_argument("--repeat", type=int, default=1,
                    help="rounds of the sizes, each process fresh; with more than one, the median of each size's runs")
    ap.add_argument("--baseline", metavar="DIR",
                    help="another checkout whose arbiter runs beside this one's in every round, which goes first alternating")
    args = ap.parse_args(argv)
    if args.mode == "vehicles":
        print(json.dumps(run_vehicles(args.n, args.base_port, args.seconds, args.warmup, args.starts)))
        return 0
    if args.mode == "operators":
        stop = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        run_operators(args.n, args.endpoint, stop, args.zenoh_mode, args.first)
        return 0
    starts = ["aligned"] if args.aligned else args.starts.split(",")
    if not set(starts) <= set(STARTS):
        ap.error(f"--starts {args.starts}: each must be one of {', '.join(STARTS)}")
    try:
        steals = [float(v) for v in args.steal.split(",")]
    except ValueError:
        ap.error(f"--steal {args.steal!r}: not a comma-separated list of shares")
    if not all(0.0 <= f < 0.95 for f in steals):
        ap.error(f"--steal {args.steal}: each share must be in [0, 0.95)")
    if any(steals):
        try:
            with Steal(max(steals), DEFAULT_PERIOD_MS):  # fail now, not after the first size's start-up
                pass
        except PermissionError as e:
            print(f"bench.fleet: {e}", file=sys.stderr)
            return 2
    sizes = [int(v) for v in args.vehicles.split(",")]
    trees = [None] if args.baseline is None else [None, os.path.abspath(args.baseline)]
    print(f"conditions: {conditions()}; loopback; per vehicle 50 Hz telemetry (one datagram of 3 frames) and a 1 Hz HEARTBEAT, "
          f"10 Hz control, optimal policy, an operator answering every decision; {args.seconds:g} s "
          f"measured after {args.warmup:g} s; vehicle i's first sample at i/N of {' then of '.join(STARTS[k] for k in starts)}; {args.arbiters} arbiter process(es){', learning on (--learn)' if args.learn else ', learning off'}, {'through a Zenoh router (all clients of it)' if args.router else 'operators connected to the arbiters as Zenoh peers'}, {' then '.join(str(Steal(f)) for f in steals)}, {'arbiter flags ' + ' '.join(args.arbiter_flag) + ', ' if args.arbiter_flag else ''}Kalman filter at the {args.estimator_rate} rate; "
          f"{args.repeat} round(s) of the sizes{'' if args.baseline is None else f', in each round this checkout (this) and {trees[1]} (base), each other round in reverse order'}; "
          "CPU in cores (arbiter: all of its threads; loop: the arbiter's loop thread); ms/veh-s: the arbiter's CPU per "
          "vehicle-second; latency: sample sent -> setpoint's arrival (kernel stamp), (seen): p99 as the vehicles "
          f"process read it; close: p50 of the steps that close an episode (each vehicle's every "
          f"{load_scenario(SCENARIO).model.L * DT_MS / 1000:g} s); load: the 1-minute load average at the start of the measurement; steal: the host's CPU "
          "time taken by the hypervisor during it; taken: the emulated steal's share of its least-taken CPU; hiccup: the latest wake-up of a "
          "1 ms sleeper at real-time priority during the measurement (bench/hiccups.py: the host's own stalls)"
          + ("; router: the router's CPU" if args.router else ""))
    tree_col = f"{'tree':>5} " if args.baseline is not None else ""
    print(f"{'N':>4} {tree_col}{'arbiter':>8} {'loop':>5} {'ms/veh-s':>8} {'vehicles':>9} {'operators':>10} {'steps':>7} "
          f"{'drops':>6} {'p50 ms':>7} {'p99 ms':>7} {'(seen)':>7} {'close':>6} {'refused':>8} {'failsafes':>9} {'load':>5} {'steal':>6}"
          f"{'':>1}{'taken':>6} {'hiccup':>7}" + (f" {'router':>7}" if args.router else ""))

    def run(side, _) -> dict:
        n, start, steal, tree = side
        r = one_run(n, args.seconds, args.warmup, args.arbiters, args.estimator_rate, start,
                    args.learn, tree, args.router, steal, tuple(args.arbiter_flag))
        c = r["cpu"]
        name = (f"{'this' if tree is None else 'base':>5} " if args.baseline is not None else "")
        print(f"{n:>4} {name}{c.get('arbiter', float('nan')):>8.2f} {r['loop']:>5.2f} {r['cost_ms']:>8.2f} "
              f"{c.get('vehicles', float('nan')):>9.2f} "
              f"{c.get('operators', float('nan')):>10.2f} {r['steps']:>7} {r['drops']:>6} "
              f"{r['p50_ms'] or float('nan'):>7.2f} {r['p99_ms'] or float('nan'):>7.2f} "
              f"{r['p99_seen_ms'] or float('nan'):>7.2f} {r['close_p50_ms'] or float('nan'):>6.2f} {r['refused']:>8} "
              f"{r['failsafes']:>9} {r['load']:>5.2f} {100 * r['steal']:>5.0f}% {100 * r['taken']:>5.0f}% {r['hiccup_ms']:>7.1f}"
              + (f" {c.get('router', float('nan')):>7.2f}" if args.router else "")
              + (f"  starts {start}" if len(starts) > 1 else "")
              + (f"  refused: {r['reasons']}" if r["reasons"] else ""), flush=True)
        return r

    # every round: each size, and for each the starts, the steals and the trees in turn; every other
    # round in the reverse order, so that this tree does not always run first
    runs = alternate(args.repeat, [(n, a, f, t) for n in sizes for a in starts for f in steals for t in trees], run,
                     "reverse")
    if args.repeat > 1:
        for (n, start, steal, tree), rs in runs.items():
            name = ("" if args.baseline is None else (" this" if tree is None else " base")) + \
                   (f" starts {start}" if len(starts) > 1 else "") + \
                   (f" emulated steal {100 * steal:.0f} %" if any(steals) else "")
            print(f"N = {n}{name}: p99 {spread([r['p99_ms'] or float('nan') for r in rs], '{:.2f}', ' ms')}; "
                  f"drops {spread([r['drops'] for r in rs])}; "
                  f"{spread([r['cost_ms'] for r in rs], '{:.2f}', ' ms')} of arbiter CPU per vehicle-second; "
                  f"loop thread {spread([r['loop'] for r in rs], '{:.2f}', ' cores')}; "
                  f"steal {spread([100 * r['steal'] for r in rs], '{:.0f}', ' %')}; "
                  f"hiccup {spread([r['hiccup_ms'] for r in rs], '{:.1f}', ' ms')}"
                  + (f"; emulated steal taken {spread([100 * r['taken'] for r in rs], '{:.0f}', ' %')}" if steal else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
