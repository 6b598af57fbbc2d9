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

``--layouts 1x200,2x100`` (issue 27 section 2) compares layouts the same way: P arbiter processes
x V vehicles each (``--fleet V --fleet-start s``), alternated round by round, the same vehicles
and operators code driving each; with ``--router`` every layout goes through the one router, so
that the comparison isolates the split. Each row then has every arbiter's CPU and loop thread,
the router's CPU per vehicle-second, the MAVLink datagrams and bytes per vehicle-second and the
Zenoh bytes in + out of the router (the kernel's TCP counts); the end, each layout against the
first (medians' ratio and each round's). ``--sizing N`` then computes from each layout's medians
what N vehicles need (:func:`sizing`: processes, hosts, routers, a router mesh, links, the first
bottleneck); ``--figures`` computes it from given figures without a run.

    .venv/bin/python -m bench.fleet [--vehicles 1,10,50,100,200] [--seconds 20] [--repeat 3] [--baseline DIR]
                                    [--router] [--steal 0,0.1] [--starts period,episode]
    .venv/bin/python -m bench.fleet --layouts 1x200,2x100 --router --repeat 5 --sizing 10000
    .venv/bin/python -m bench.fleet --figures arbiter_ms=3.8,loop_ms=3.2,... [--assume cores=8] [--sizing 10000]
"""

from __future__ import annotations

import argparse
import heapq
import dataclasses
import json
import math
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
                          start_fleet_vehicles, task_cpu_seconds, tcp_traffic)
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
    # the MAVLink traffic of the measured seconds, both ways (the sizing's datagrams and bytes per vehicle-second)
    tx_datagrams = tx_bytes = rx_datagrams = rx_bytes = 0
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
                    tx_datagrams += measuring
                    tx_bytes += len(heartbeat) * measuring
                v["sock"].sendto(frame, v["dest"])
                tx_datagrams += measuring
                tx_bytes += len(frame) * measuring
            except OSError:
                pass
            ticks[i] += 1
            heapq.heapreplace(heap, (t_start + offset[i] + ticks[i] * period, i))
        ready = ep.poll(max(0.0, heap[0][0] - time.monotonic()))
        counting = time.monotonic() >= t_measure
        for fd, _ in ready:
            v = by_fd[fd]
            while True:
                try:
                    data, ancillary, _, _ = v["sock"].recvmsg(65535, socket.CMSG_SPACE(_TIMESPEC.size))
                except BlockingIOError:
                    break
                t_read = time.time()
                t_arrival = _arrival(ancillary) or t_read
                rx_datagrams += counting
                rx_bytes += len(data) * counting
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
    return {"steps": steps, "drops": drops, "answered": int(lat.size), "seconds": seconds,
            "mavlink": {"tx_datagrams": tx_datagrams, "tx_bytes": tx_bytes, "rx_datagrams": rx_datagrams,
                        "rx_bytes": rx_bytes},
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
            # the Zenoh traffic, counted at the listeners: the router's (each sample in and out of it)
            # or, without one, the arbiters' (the operators' connections to them)
            listeners = [tcp] if router else [tcp + j for j in range(arbiters)]
            zenoh0 = tcp_traffic(listeners)
            cpu0 = [cpu_seconds(p.pid) for _, p in procs]
            loop0 = [task_cpu_seconds(p.pid) for p in arbs]
            t0 = time.monotonic()
            with HostLoad() as host, Hiccups() as hiccups:
                time.sleep(seconds * 0.95)
            cpu1 = [cpu_seconds(p.pid) for _, p in procs]
            loop1 = [task_cpu_seconds(p.pid) for p in arbs]
            span = time.monotonic() - t0
            zenoh1 = tcp_traffic(listeners)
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
    nan = float("nan")
    # each arbiter process's CPU (all threads) and its loop thread's, in the order of their vehicles
    res["arbiters"] = [nan if a is None or b is None else (b - a) / span
                       for (name, _), a, b in zip(procs, cpu0, cpu1) if name == "arbiter"]
    res["loops"] = [nan if a is None or b is None else (b - a) / span for a, b in zip(loop0, loop1)]
    res["loop"] = max(res["loops"], default=nan)  # the busiest arbiter's loop thread: where a process breaks
    res["share"] = share
    # CPU per vehicle-second [ms]: 1 core for 1 s is 1000 ms; the loop's per vehicle of its own process
    res["cost_ms"] = 1000.0 * res["cpu"].get("arbiter", nan) / n
    res["loop_ms"] = max((1000.0 * c / v for c, v in zip(res["loops"], share) if v), default=nan)
    res["router_ms"] = 1000.0 * res["cpu"].get("router", nan) / n
    # traffic per vehicle-second: MAVLink both ways (the vehicles' count), Zenoh in + out of the listeners
    mav, vs = res.pop("mavlink"), n * res["seconds"]
    res["mavlink_datagrams"] = (mav["tx_datagrams"] + mav["rx_datagrams"]) / vs
    res["mavlink_bytes"] = (mav["tx_bytes"] + mav["rx_bytes"]) / vs
    res["zenoh_bytes"] = (zenoh1["bytes_in"] - zenoh0["bytes_in"] + zenoh1["bytes_out"] - zenoh0["bytes_out"]) / (n * span)
    res["zenoh_segments"] = (zenoh1["segments_in"] - zenoh0["segments_in"] + zenoh1["segments_out"]
                             - zenoh0["segments_out"]) / (n * span)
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
    res["router"] = router
    res["steal"] = host.steal
    res["taken"] = min(stolen.taken, default=0.0)  # the emulated steal, its least-taken CPU
    res["hiccup_ms"] = hiccups.result.get("max_ms", float("nan"))
    return res


# ---------------------------------------------------------------------- layouts and sizing


def parse_layouts(text: str) -> list[tuple[int, int]]:
    """``1x200,2x100`` -> ``[(1, 200), (2, 100)]``: a layout is P arbiter processes x V vehicles
    each (P V vehicles in all). ValueError, one line naming the bad part, for anything else."""
    out = []
    for part in text.split(","):
        p, sep, v = part.strip().lower().partition("x")
        if not (sep and p.isdigit() and v.isdigit() and int(p) >= 1 and int(v) >= 1):
            raise ValueError(f"--layouts {text}: {part.strip()!r} is not PxV (P arbiter processes x V vehicles "
                             "each, both whole numbers >= 1, e.g. 2x100)")
        out.append((int(p), int(v)))
    if len(set(out)) < len(out):
        raise ValueError(f"--layouts {text}: a layout is given twice")
    return out


@dataclasses.dataclass(frozen=True)
class Measured:
    """The figures a sizing starts from, each per vehicle-second, as a ``bench.fleet`` run measured
    them (the medians of a layout's rounds)."""

    arbiter_ms: float  # the arbiters' CPU, all threads [ms]
    loop_ms: float  # the busiest arbiter's loop thread, per vehicle of its own process [ms]
    router_ms: float = float("nan")  # the router's CPU [ms] (NaN: not run through a router)
    mavlink_datagrams: float = float("nan")  # vehicle <-> arbiter, both ways
    mavlink_bytes: float = float("nan")
    zenoh_bytes: float = float("nan")  # in + out of the router (TCP payload)
    zenoh_segments: float = float("nan")  # their TCP data segments
    held: int = 0  # vehicles per process that held p99 < 5 ms and no drop in every round (0: none shown)


@dataclasses.dataclass(frozen=True)
class Assume:
    """What a sizing assumes of the machines, each a ``--assume`` key: not measured here."""

    cores: float = 2.0  # cores of a host (this host class: 2)
    headroom: float = 0.7  # share of each resource planned for (the rest for a slower moment of the host)
    loop_budget: float = 0.5  # cores one arbiter's loop thread may take (the fleet breaks as it nears a core)
    router_cores: float = 1.0  # cores one router may take
    link_mbps: float = 1000.0  # one network link [Mbit/s]
    max_sessions: int = 1000  # Zenoh's transport.unicast.max_sessions default: sessions one router admits
    vehicles_per_session: int = 1  # vehicles per operator session (flipteam operator: one vehicle each)


def parse_figures(text: str, kind):
    """``key=value,...`` -> ``kind(**values)`` (:class:`Measured` or :class:`Assume`; keys left out
    keep their defaults); ValueError, one line naming the bad key or value."""
    fields = {f.name: f for f in dataclasses.fields(kind)}
    values = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        key, sep, value = part.partition("=")
        if key not in fields or not sep:
            raise ValueError(f"{part!r} is not KEY=VALUE with KEY one of {', '.join(fields)}")
        try:
            values[key] = (int if fields[key].type in (int, "int") else float)(value)
        except ValueError:
            raise ValueError(f"{key}={value!r}: not a number") from None
        if not values[key] >= 0:
            raise ValueError(f"{key}={value}: must be >= 0")
    missing = [n for n, f in fields.items() if f.default is dataclasses.MISSING and n not in values]
    if missing:
        raise ValueError(f"{', '.join(missing)} missing")
    return kind(**values)


def sizing(n: int, m: Measured, a: Assume = Assume()) -> dict:
    """What ``n`` vehicles need, computed from the measured figures ``m`` under the assumptions ``a``.

    Each resource's limit is the vehicles one unit of it takes at ``a.headroom`` (``limits``,
    smallest first: the first is the first bottleneck as a fleet grows): an arbiter process's
    loop thread (``loop_budget`` cores), a host's cores (the arbiters alone), a router's CPU and
    its sessions (one per arbiter process and one per ``vehicles_per_session`` vehicles), a
    network link at an arbiter host (MAVLink) and at a router (Zenoh). A resource not measured
    (NaN) has no limit. Vehicles per process: the loop's limit, no more than a run held
    (``m.held``) nor than a host takes; processes, hosts and routers follow by ceiling."""
    h = a.headroom
    per_link = a.link_mbps * 1e6 / 8 * h  # bytes per second one link is planned for
    # on the wire, each datagram or segment carries its headers too: IPv4 + UDP 28 bytes, IPv4 + TCP
    # with the timestamps option (Linux's default) 52
    mavlink = m.mavlink_bytes + 28 * (m.mavlink_datagrams if m.mavlink_datagrams == m.mavlink_datagrams else 0)
    zenoh = m.zenoh_bytes + 52 * (m.zenoh_segments if m.zenoh_segments == m.zenoh_segments else 0)

    def limit(capacity: float, per_vehicle: float) -> float:
        return capacity / per_vehicle if per_vehicle > 0 else math.inf  # NaN compares false: no limit

    per_session = 1.0 / a.vehicles_per_session
    limits = {
        "an arbiter process's loop thread": limit(1000.0 * a.loop_budget, m.loop_ms),
        "a host's cores (arbiters)": limit(1000.0 * a.cores * h, m.arbiter_ms),
        "a router's CPU": limit(1000.0 * a.router_cores * h, m.router_ms),
        "a network link at an arbiter host (MAVLink)": limit(per_link, mavlink),
        "a network link at a router (Zenoh)": limit(per_link, zenoh),
    }
    host = min(limits["a host's cores (arbiters)"], limits["a network link at an arbiter host (MAVLink)"])
    per_process = max(1, math.floor(min(limits["an arbiter process's loop thread"], host,
                                        m.held if m.held else math.inf)))
    # a router's sessions: the operators' and, per process served, that process's own
    limits["a router's sessions"] = limit(a.max_sessions, per_session + 1.0 / per_process)
    processes = math.ceil(n / per_process)
    per_host = max(1, math.floor(host / per_process)) if math.isfinite(host) else processes
    router = min(limits["a router's CPU"], limits["a router's sessions"], limits["a network link at a router (Zenoh)"])
    routers = max(1, math.ceil(n / router) if math.isfinite(router) else 1)
    hosts = math.ceil(processes / per_host)

    def links(vehicles: float, per_vehicle: float) -> tuple[float, int | None]:
        """(Mbit/s, links) of ``vehicles`` at ``per_vehicle`` bytes per vehicle-second."""
        rate = vehicles * per_vehicle
        return rate * 8 / 1e6, (max(1, math.ceil(rate / per_link)) if math.isfinite(rate) else None)

    order = sorted(limits.items(), key=lambda kv: kv[1])
    return {
        "n": n, "per_process": per_process, "processes": processes,
        "arbiter_cores": n * m.arbiter_ms / 1000.0, "processes_per_host": per_host,
        "hosts": hosts, "router_cores": n * m.router_ms / 1000.0,
        "sessions": processes + math.ceil(n * per_session), "routers": routers,
        # routers route among themselves by link state, so a backbone need not be a full mesh:
        # a full mesh is one hop between any two; a ring survives the loss of one link
        "mesh_full": routers * (routers - 1) // 2, "mesh_ring": routers if routers > 2 else routers - 1,
        "mavlink_links": n, "mavlink_datagrams_s": n * m.mavlink_datagrams,
        # the busiest arbiter host's MAVLink and a router's Zenoh traffic, and the links each needs
        "host_traffic": links(min(n, per_host * per_process), mavlink),
        "router_traffic": links(n / routers, zenoh),
        "limits": order, "bottleneck": order[0][0] if math.isfinite(order[0][1]) else None,
    }


def sizing_text(s: dict, m: Measured, a: Assume) -> str:
    """:func:`sizing`'s answer as the lines ``--sizing`` prints."""
    def fig(v: float, fmt: str = "{:.1f}") -> str:
        return "not measured" if v != v else fmt.format(v)

    lim = "; ".join(f"{name} {'-' if not math.isfinite(v) else f'{v:,.0f}'}" for name, v in s["limits"])
    def traffic(t) -> str:
        return "not measured" if t[1] is None else f"{t[0]:.1f} Mbit/s ({t[1]} link(s) of {a.link_mbps:g} Mbit/s)"

    return "\n".join([
        f"  from, per vehicle-second: CPU arbiter {m.arbiter_ms:.2f} ms, loop {m.loop_ms:.2f} ms, router "
        f"{fig(m.router_ms, '{:.2f} ms')}; MAVLink {fig(m.mavlink_datagrams, '{:.1f} datagrams')}, "
        f"{fig(m.mavlink_bytes, '{:.0f} bytes')}; Zenoh (router in + out) {fig(m.zenoh_bytes, '{:.0f} bytes')}"
        + ("" if m.zenoh_bytes != m.zenoh_bytes else f" in {fig(m.zenoh_segments, '{:.1f} segments')}")
        + f" (payloads; the links' figures add the IP headers); held per process: "
        f"{m.held or 'none shown'}; assumed: {', '.join(f'{k} {v:g}' for k, v in dataclasses.asdict(a).items())}",
        f"  {s['n']:,} vehicles: {s['processes']:,} arbiter processes of {s['per_process']} vehicles "
        f"({s['arbiter_cores']:.1f} cores), {s['processes_per_host']} a host: {s['hosts']:,} hosts of {a.cores:g} cores; "
        f"{s['routers']} router(s) ({fig(s['router_cores'], '{:.1f} cores')}, {s['sessions']:,} sessions), a router mesh of "
        f"{s['mesh_full']} links full or {s['mesh_ring']} as a ring",
        f"  links: {s['mavlink_links']:,} MAVLink (one a vehicle; {fig(s['mavlink_datagrams_s'], '{:,.0f}')} datagrams/s "
        f"in all), {s['sessions']:,} Zenoh sessions to the routers; an arbiter host's MAVLink "
        f"{traffic(s['host_traffic'])}, a router's Zenoh {traffic(s['router_traffic'])}",
        f"  vehicles one unit takes at {100 * a.headroom:.0f} %, smallest first: {lim}",
        f"  first bottleneck: {s['bottleneck'] or 'none measured'}",
    ])


def measured_of(rs: list[dict], per_process: int) -> Measured:
    """A layout's :class:`Measured`: the medians of its rounds; ``held`` its vehicles per process if
    every round had p99 < 5 ms and no drop (issue 27's goal)."""
    def med(key: str) -> float:
        v = [r[key] for r in rs if r.get(key) is not None and r[key] == r[key]]
        return float(np.median(v)) if v else float("nan")

    held = all(r["drops"] == 0 and r["p99_ms"] is not None and r["p99_ms"] < 5.0 for r in rs)
    routed = bool(rs and rs[0].get("router"))  # without a router, the Zenoh traffic is not a router's
    return Measured(med("cost_ms"), med("loop_ms"), med("router_ms"), med("mavlink_datagrams"), med("mavlink_bytes"),
                    med("zenoh_bytes") if routed else float("nan"), med("zenoh_segments") if routed else float("nan"),
                    per_process if held else 0)


def ratio_text(rs: list[dict], base: list[dict], key: str) -> str:
    """``R (rounds r1, r2, ...)``: the ratio of the medians of ``key`` over two sides' rounds, and
    round by round (the rounds alternated, each pair met the same host)."""
    def ok(v) -> bool:
        return v is not None and v == v

    pairs = [(r[key], b[key]) for r, b in zip(rs, base) if ok(r[key]) and ok(b[key]) and b[key]]
    if not pairs:
        return "-"
    med = float(np.median([p[0] for p in pairs])) / float(np.median([p[1] for p in pairs]))
    return f"{med:.2f} (rounds {', '.join(f'{x / y:.2f}' for x, y in pairs)})"


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mode", choices=("bench", "vehicles", "operators"), default="bench", help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--first", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--base-port", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    ap.add_argument("--zenoh-mode", default="peer", help=argparse.SUPPRESS)
    ap.add_argument("--vehicles", help="fleet sizes (default 1,10,50,100,200)")
    ap.add_argument("--layouts", metavar="PxV[,PxV...]",
                    help="layouts compared side by side instead of --vehicles/--arbiters: P arbiter processes x V "
                         "vehicles each (e.g. 1x200,2x100), alternated in every round; with --router all through "
                         "the one router, so that the comparison isolates the split")
    ap.add_argument("--seconds", type=float, default=20.0, help="measured seconds per size (default %(default)s)")
    ap.add_argument("--warmup", type=float, default=5.0, help="seconds before measuring (default %(default)s)")
    ap.add_argument("--estimator-rate", choices=("telemetry", "control"), default="telemetry",
                    help="the arbiters' Kalman filter rate (default %(default)s)")
    ap.add_argument("--starts", default="period", metavar="S[,S...]",
                    help="vehicle i's first sample at i/N of: " + "; ".join(f"{k}: {v}" for k, v in STARTS.items())
                         + ". Several are run one after the other in every round (default %(default)s)")
    ap.add_argument("--aligned", action="store_true", help="the same as --starts aligned")
    ap.add_argument("--arbiters", type=int,
                    help="arbiter processes sharing the fleet (vehicles partitioned; default 1)")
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
    ap.add_argument("--sizing", type=int, metavar="N",
                    help="after the runs, what N vehicles need (processes, hosts, routers, a router mesh, links, the "
                         "first bottleneck), from each layout's measured medians (run with --router for the router's)")
    ap.add_argument("--figures", metavar="KEY=V,...",
                    help="no run: the sizing (--sizing, default 10000) from these figures per vehicle-second, keys "
                         + ", ".join(f.name for f in dataclasses.fields(Measured)))
    ap.add_argument("--assume", default="", metavar="KEY=V,...",
                    help="the sizing's assumptions, keys " + ", ".join(
                        f"{f.name} (default {f.default:g})" for f in dataclasses.fields(Assume)))
    return ap


def _fail(message: str) -> int:
    print(f"bench.fleet: {message}", file=sys.stderr)
    return 2


def _label(arbiters: int, n: int, layouts: bool) -> str:
    """A side's fleet as its row shows it: ``2x100`` with --layouts, else ``N``."""
    return f"{arbiters}x{n // arbiters}" if layouts else str(n)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.mode == "vehicles":
        print(json.dumps(run_vehicles(args.n, args.base_port, args.seconds, args.warmup, args.starts)))
        return 0
    if args.mode == "operators":
        stop = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        run_operators(args.n, args.endpoint, stop, args.zenoh_mode, args.first)
        return 0
    try:
        assume = parse_figures(args.assume, Assume)
    except ValueError as e:
        return _fail(f"--assume {args.assume}: {e}")
    try:
        figures = None if args.figures is None else parse_figures(args.figures, Measured)
    except ValueError as e:
        return _fail(f"--figures {args.figures}: {e}")
    if assume.vehicles_per_session < 1 or assume.max_sessions < 1 or not 0 < assume.headroom <= 1:
        return _fail(f"--assume {args.assume}: vehicles_per_session and max_sessions must be >= 1, headroom in (0, 1]")
    if args.sizing is not None and args.sizing < 1:
        return _fail(f"--sizing {args.sizing}: the vehicles to size for must be >= 1")
    if args.figures is not None:
        n = args.sizing or 10000
        print(f"sizing for {n:,} vehicles from --figures\n{sizing_text(sizing(n, figures, assume), figures, assume)}")
        return 0
    if args.layouts is not None:
        if args.vehicles is not None or args.arbiters is not None:
            return _fail("--layouts replaces --vehicles and --arbiters: give one or the other")
        try:
            fleets = [(p, p * v) for p, v in parse_layouts(args.layouts)]
        except ValueError as e:
            return _fail(str(e))
    else:
        arbiters = 1 if args.arbiters is None else args.arbiters
        try:
            sizes = [int(v) for v in (args.vehicles or "1,10,50,100,200").split(",")]
        except ValueError:
            return _fail(f"--vehicles {args.vehicles}: not a comma-separated list of whole numbers")
        if arbiters < 1 or any(n < arbiters for n in sizes):
            return _fail(f"--arbiters {arbiters}: at least one, and no more than the smallest fleet's vehicles")
        fleets = [(arbiters, n) for n in sizes]
    layouts = args.layouts is not None
    starts = ["aligned"] if args.aligned else args.starts.split(",")
    if not set(starts) <= set(STARTS):
        return _fail(f"--starts {args.starts}: each must be one of {', '.join(STARTS)}")
    try:
        steals = [float(v) for v in args.steal.split(",")]
    except ValueError:
        return _fail(f"--steal {args.steal!r}: not a comma-separated list of shares")
    if not all(0.0 <= f < 0.95 for f in steals):
        return _fail(f"--steal {args.steal}: each share must be in [0, 0.95)")
    if args.repeat < 1:
        return _fail(f"--repeat {args.repeat}: at least one round")
    if any(steals):
        try:
            with Steal(max(steals), DEFAULT_PERIOD_MS):  # fail now, not after the first size's start-up
                pass
        except PermissionError as e:
            return _fail(str(e))
    trees = [None] if args.baseline is None else [None, os.path.abspath(args.baseline)]
    fleet_text = (f"layouts {args.layouts} (arbiter processes x vehicles each), alternated in every round"
                  if layouts else f"{fleets[0][0]} arbiter process(es)")
    print(f"conditions: {conditions()}; loopback; per vehicle 50 Hz telemetry (one datagram of 3 frames) and a 1 Hz HEARTBEAT, "
          f"10 Hz control, optimal policy, an operator answering every decision; {args.seconds:g} s "
          f"measured after {args.warmup:g} s; vehicle i's first sample at i/N of {' then of '.join(STARTS[k] for k in starts)}; {fleet_text}{', learning on (--learn)' if args.learn else ', learning off'}, {'through a Zenoh router (all clients of it)' if args.router else 'operators connected to the arbiters as Zenoh peers'}, {' then '.join(str(Steal(f)) for f in steals)}, {'arbiter flags ' + ' '.join(args.arbiter_flag) + ', ' if args.arbiter_flag else ''}Kalman filter at the {args.estimator_rate} rate; "
          f"{args.repeat} round(s) of the sizes{'' if args.baseline is None else f', in each round this checkout (this) and {trees[1]} (base), each other round in reverse order'}; "
          "CPU in cores (arbiter: all of its threads, summed over the arbiter processes; loop: the busiest arbiter's loop thread); ms/veh-s: the arbiters' CPU per "
          "vehicle-second; latency: sample sent -> setpoint's arrival (kernel stamp), (seen): p99 as the vehicles "
          f"process read it; close: p50 of the steps that close an episode (each vehicle's every "
          f"{load_scenario(SCENARIO).model.L * DT_MS / 1000:g} s); load: the 1-minute load average at the start of the measurement; steal: the host's CPU "
          "time taken by the hypervisor during it; taken: the emulated steal's share of its least-taken CPU; hiccup: the latest wake-up of a "
          "1 ms sleeper at real-time priority during the measurement (bench/hiccups.py: the host's own stalls)"
          + ("; router: the router's CPU, r ms/veh-s: per vehicle-second" if args.router else "")
          + "; dg/veh-s, B/veh-s: MAVLink datagrams and bytes per vehicle-second, both ways; zB/veh-s: Zenoh bytes per "
            f"vehicle-second in + out of {'the router' if args.router else 'the arbiters listeners'} (TCP, the kernel's count)"
          + ("; per process: each arbiter's CPU/loop thread" if layouts or fleets[0][0] > 1 else ""))
    tree_col = f"{'tree':>5} " if args.baseline is not None else ""
    first_col = f"{'layout':>7}" if layouts else f"{'N':>4}"
    print(f"{first_col} {tree_col}{'arbiter':>8} {'loop':>5} {'ms/veh-s':>8} {'vehicles':>9} {'operators':>10} {'steps':>7} "
          f"{'drops':>6} {'p50 ms':>7} {'p99 ms':>7} {'(seen)':>7} {'close':>6} {'refused':>8} {'failsafes':>9} {'load':>5} {'steal':>6}"
          f"{'':>1}{'taken':>6} {'hiccup':>7}" + (f" {'router':>7} {'r ms/veh-s':>10}" if args.router else "")
          + f" {'dg/veh-s':>8} {'B/veh-s':>7} {'zB/veh-s':>8}" + ("  per process" if layouts or fleets[0][0] > 1 else ""))

    def run(side, _) -> dict:
        arbiters, n, start, steal, tree = side
        r = one_run(n, args.seconds, args.warmup, arbiters, args.estimator_rate, start,
                    args.learn, tree, args.router, steal, tuple(args.arbiter_flag))
        c, nan = r["cpu"], float("nan")
        name = (f"{'this' if tree is None else 'base':>5} " if args.baseline is not None else "")
        label = _label(arbiters, n, layouts)
        procs = " ".join(f"{a:.2f}/{lp:.2f}" for a, lp in zip(r["arbiters"], r["loops"]))
        print(f"{label:>{7 if layouts else 4}} {name}{c.get('arbiter', nan):>8.2f} {r['loop']:>5.2f} {r['cost_ms']:>8.2f} "
              f"{c.get('vehicles', nan):>9.2f} "
              f"{c.get('operators', nan):>10.2f} {r['steps']:>7} {r['drops']:>6} "
              f"{r['p50_ms'] or nan:>7.2f} {r['p99_ms'] or nan:>7.2f} "
              f"{r['p99_seen_ms'] or nan:>7.2f} {r['close_p50_ms'] or nan:>6.2f} {r['refused']:>8} "
              f"{r['failsafes']:>9} {r['load']:>5.2f} {100 * r['steal']:>5.0f}% {100 * r['taken']:>5.0f}% {r['hiccup_ms']:>7.1f}"
              + (f" {c.get('router', nan):>7.2f} {r['router_ms']:>10.2f}" if args.router else "")
              + f" {r['mavlink_datagrams']:>8.1f} {r['mavlink_bytes']:>7.0f} {r['zenoh_bytes']:>8.0f}"
              + (f"  {procs}" if layouts or arbiters > 1 else "")
              + (f"  starts {start}" if len(starts) > 1 else "")
              + (f"  refused: {r['reasons']}" if r["reasons"] else ""), flush=True)
        return r

    # every round: each fleet, and for each the starts, the steals and the trees in turn; every other
    # round in the reverse order, so that no side always runs first
    runs = alternate(args.repeat, [(p, n, a, f, t) for p, n in fleets for a in starts for f in steals for t in trees],
                     run, "reverse")

    def side_name(side) -> str:
        arbiters, n, start, steal, tree = side
        return (("" if args.baseline is None else (" this" if tree is None else " base"))
                + (f" starts {start}" if len(starts) > 1 else "")
                + (f" emulated steal {100 * steal:.0f} %" if any(steals) else ""))

    if args.repeat > 1:
        for side, rs in runs.items():
            arbiters, n, _, steal, _ = side
            print(f"{'' if layouts else 'N = '}{_label(arbiters, n, layouts)}{side_name(side)}: "
                  f"p99 {spread([r['p99_ms'] or float('nan') for r in rs], '{:.2f}', ' ms')}; "
                  f"p50 {spread([r['p50_ms'] or float('nan') for r in rs], '{:.2f}', ' ms')}; "
                  f"drops {spread([r['drops'] for r in rs])}; failsafes {spread([r['failsafes'] for r in rs])}; "
                  f"refused {spread([r['refused'] for r in rs])}; "
                  f"arbiter CPU {spread([r['cpu'].get('arbiter', float('nan')) for r in rs], '{:.2f}', ' cores')}, "
                  f"{spread([r['cost_ms'] for r in rs], '{:.2f}', ' ms')} per vehicle-second; "
                  f"loop thread {spread([r['loop'] for r in rs], '{:.2f}', ' cores')}; "
                  + (f"router {spread([r['router_ms'] for r in rs], '{:.2f}', ' ms')} per vehicle-second; "
                     if args.router else "")
                  + f"load {spread([r['load'] for r in rs], '{:.2f}')}; "
                  f"steal {spread([100 * r['steal'] for r in rs], '{:.0f}', ' %')}; "
                  f"hiccup {spread([r['hiccup_ms'] for r in rs], '{:.1f}', ' ms')}"
                  + (f"; emulated steal taken {spread([100 * r['taken'] for r in rs], '{:.0f}', ' %')}" if steal else ""))
    if layouts and len(fleets) > 1:
        # each layout against the first, with everything else the same: medians' ratio and each round's
        for side, rs in runs.items():
            arbiters, n, *rest = side
            if (arbiters, n) == fleets[0]:
                continue
            base = runs[(*fleets[0], *rest)]
            print(f"{_label(arbiters, n, True)} / {_label(*fleets[0], True)}{side_name(side)}: "
                  f"p99 {ratio_text(rs, base, 'p99_ms')}; p50 {ratio_text(rs, base, 'p50_ms')}; "
                  f"arbiter CPU per vehicle-second {ratio_text(rs, base, 'cost_ms')}; "
                  f"busiest loop thread {ratio_text(rs, base, 'loop')}"
                  + (f"; router CPU per vehicle-second {ratio_text(rs, base, 'router_ms')}" if args.router else "")
                  + f"; drops {sum(r['drops'] for r in rs)} against {sum(r['drops'] for r in base)}, failsafes "
                  f"{sum(r['failsafes'] for r in rs)} against {sum(r['failsafes'] for r in base)}")
    if args.sizing is not None:
        for side, rs in runs.items():
            arbiters, n = side[:2]
            m = measured_of(rs, n // arbiters)
            print(f"sizing for {args.sizing:,} vehicles from {_label(arbiters, n, layouts)}{side_name(side)} "
                  f"({len(rs)} round(s){'' if args.router else '; no router run: its CPU and traffic not measured'})\n"
                  + sizing_text(sizing(args.sizing, m, assume), m, assume))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
