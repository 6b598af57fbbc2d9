"""Python bytecodes executed on the hot paths, counted (``sys.settrace`` opcode events): a figure the
host's load does not move, for a shared host where timings of a few percent are noise. Work done in C
(numpy, struct, socket calls, float formatting) is not counted: pair it with a timed bench.

- ``receive``: the arbiter's ``MavlinkLink.receive(1)`` of one telemetry datagram (bench.mavlink_rx's);
- ``plant``: the generic vehicle reading one lockstep setpoint and sending the echo and the next sample;
- ``decide``: ``Policy.decide`` of the theorem, state and optimal policies (mean of three states);
- ``handle``: ``Arbiter.handle`` per event kind over recordings (``--recording DIR``, repeatable),
  and ``next_deadline`` (the loop asks it after every event) per event; the recordings are replayed
  once uncounted first, so that the process-wide caches are warm (a fleet's, after its first seconds);
- ``feed``: the service loop's own bytecodes per event around the core (``Service.feed`` on a real lane,
  the core's own left out).

``--baseline DIR`` counts the same in another checkout (each tree in a child process of its own)::

    .venv/bin/python -m bench.opcodes [--recording DIR ...] [--baseline DIR]
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import select
import socket
import subprocess
import sys
import time

from bench.common import ROOT


class Count:
    """``with Count() as c: f()``: the opcodes executed inside, by function (``c.by``) and in all (``c.total``)."""

    def __enter__(self) -> "Count":
        self.by = collections.Counter()
        self.files = collections.Counter()  # by the file of the code

        def tracer(frame, event, arg):
            frame.f_trace_opcodes = True
            if event == "opcode":
                self.by[frame.f_code.co_qualname] += 1
                self.files[frame.f_code.co_filename] += 1
            return tracer

        sys.settrace(tracer)
        return self

    def __exit__(self, *exc) -> None:
        sys.settrace(None)

    @property
    def total(self) -> int:
        return sum(self.by.values())


def receive() -> int:
    from arbiter.io.mavlink_link import MavlinkLink
    from bench.mavlink_rx import telemetry_datagram

    link = MavlinkLink("udpin:127.0.0.1:0", 1)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind(("127.0.0.1", 0))
    try:
        for i in range(5):  # the first ones adopt the peer; the last is counted
            tx.sendto(telemetry_datagram(3 * i % 256, 20 * i, 10.0 + 0.01 * i, 0.5), link.sock.getsockname())
            select.select([link.sock], [], [], 5.0)
            with Count() as c:
                events = link.receive(1)
            assert [type(e).__name__ for e in events] == ["Telemetry"], events
        return c.total
    finally:
        link.close()
        tx.close()


def plant() -> int:
    from arbiter.io.mavlink import SET_POSITION_TARGET_LOCAL_NED, TYPE_MASK_ACCELERATION
    from plant_sim.config import VehicleConfig
    from plant_sim.vehicle import Vehicle

    arbiter = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    arbiter.bind(("127.0.0.1", 0))
    v = Vehicle(VehicleConfig(mavlink=f"udpout:127.0.0.1:{arbiter.getsockname()[1]}", clock="lockstep"))
    v.open()
    try:
        links = getattr(v, "links", None)
        drain, port = (links[0].drain, links[0].port) if links else (v._drain, v._conn.port)
        v._send(v.autopilot.start(time.monotonic()))
        for k in range(6):  # the first starts the offboard mode; the last is counted
            arbiter.sendto(SET_POSITION_TARGET_LOCAL_NED.frame(k, 255, 190, 100 * k, 1, 1, 1, TYPE_MASK_ACCELERATION,
                                                               0, 0, 0, 0, 0, 0, 0.0, 0.0, -9.0, 0, 0),
                           port.getsockname())
            select.select([port], [], [], 5.0)
            with Count() as c:
                drain()
        assert v.stats()["setpoints_accepted"] == 6
        return c.total
    finally:
        v.close()
        arbiter.close()


def decide() -> dict:
    import numpy as np

    from arbiter.evaluation.strategies import Solved, policy_for
    try:
        from arbiter.io.scenario_file import load
    except ImportError:  # before issue 24
        from arbiter.flipteam.scenario import load

    solved, out = Solved(load("quadrotor-altitude").model), {}
    for name in ("flipteam-theorem", "flipteam-state", "flipteam-optimal"):
        pol, x = policy_for(name, solved), np.array([0.7, -0.3])
        pol.decide(5, x, "A")
        with Count() as c:
            for k, a in ((5, "A"), (12, "H"), (20, "A")):
                pol.decide(k, x, a)
        out[name] = c.total // 3
    return out


def handle(directories: list[str]) -> dict:
    from arbiter.core.computed import Recorded
    from arbiter.io.recording import read
    try:
        from arbiter.service.replay import build_core
    except ImportError:  # before issue 24
        from arbiter.io.recording import build_core

    counts, events = collections.Counter(), collections.Counter()
    for counted in (False, True):  # first uncounted: the process-wide caches warm, as a fleet's are
        for d in directories:  # after its first seconds (the covariance chain, core/estimation.py)
            header, records, _ = read(d)
            compute = Recorded()
            core = build_core(header, compute)
            for rec in records:
                compute.load(rec.computed)
                if not counted:
                    core.handle(rec.event)
                    continue
                kind = _kind(rec)
                with Count() as c:
                    core.handle(rec.event)
                counts[kind] += c.total
                events[kind] += 1
                with Count() as c:  # what the service's loop asks after every event
                    core.next_deadline()
                counts["next_deadline"] += c.total
                events["next_deadline"] += 1
    return {k: round(counts[k] / events[k]) for k in events}


def feed(directories: list[str]) -> dict:
    """The service loop's own bytecodes per event around the core (``Service.feed``: timing, the
    actions carried out, the deadline heap; the setpoint's packing and sendto to a real socket), the
    core's (arbiter/core, flipteam, wire) left out: the recordings' events fed to a real Service lane."""
    import socket as _socket

    from arbiter.core.computed import Recorded
    from arbiter.io.mavlink_link import MavlinkLink
    from arbiter.io.recording import read
    from arbiter.service.loop import Lane, Service
    from arbiter.service.replay import build_core

    sink = _socket.socket(_socket.AF_INET, _socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    core_files = tuple(os.path.join("arbiter", d) + os.sep for d in ("core", "flipteam", "wire"))
    counts, events = collections.Counter(), collections.Counter()
    try:
        for counted in (False, True):
            for d in directories:
                header, records, _ = read(d)
                compute = Recorded()
                mav = MavlinkLink(f"udpout:127.0.0.1:{sink.getsockname()[1]}", 1)
                service = Service([Lane(build_core(header, compute), mav)], zen=None, progress=False)
                for rec in records:
                    compute.load(rec.computed)
                    with Count() as c:
                        service.feed(service.lanes[0], rec.event)
                    service.outgoing.clear()
                    if counted:
                        kind = _kind(rec)
                        counts[kind] += sum(v for f, v in c.files.items() if not any(p in f for p in core_files))
                        events[kind] += 1
                mav.close()
    finally:
        sink.close()
    return {k: round(counts[k] / events[k]) for k in events}


def _kind(rec) -> str:
    tag = rec.event.__struct_config__.tag
    keys = [getattr(a, "key", "") for a in rec.actions]
    if tag == "telemetry" and any(k.endswith("/episode") for k in keys):
        return "episode close"
    if tag == "telemetry" and any(k.endswith("/decision") for k in keys):
        return "control step"
    return tag


def measure(recordings: list[str]) -> dict:
    out = {"receive(1)": receive(), "plant setpoint": plant()}
    out.update({f"decide {k}": v for k, v in decide().items()})
    if recordings:
        out.update({f"handle {k}": v for k, v in handle(recordings).items()})
        try:
            out.update({f"feed {k}": v for k, v in feed(recordings).items()})
        except ImportError:  # a tree without the service's Lane
            pass
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recording", action="append", default=[], metavar="DIR", help="recordings for handle")
    ap.add_argument("--baseline", metavar="DIR", help="another checkout, counted the same")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(measure(args.recording)))
        return 0
    sides = {"this": str(ROOT)} | ({"base": os.path.abspath(args.baseline)} if args.baseline else {})
    got = {}
    for side, tree in sides.items():  # the tree's code first on the path; this file from this checkout
        cmd = [sys.executable, os.path.abspath(__file__), "--child", *(f"--recording={r}" for r in args.recording)]
        out = subprocess.run(cmd, cwd=tree, env={**os.environ, "PYTHONPATH": tree, "PYTHONHASHSEED": "0"},
                             capture_output=True, text=True)
        if out.returncode != 0:
            print(f"bench.opcodes: {side} ({tree}) failed: {(out.stderr.strip().splitlines() or ['?'])[-1]}")
            return 1
        got[side] = json.loads(out.stdout.strip().splitlines()[-1])
    print(f"Python opcodes executed per call ({', '.join(f'{s}: {t}' for s, t in sides.items())})")
    for k in got["this"]:
        row = f"  {k:<26} this {got['this'][k]:>7}"
        if "base" in got and k in got["base"]:
            row += f"   base {got['base'][k]:>7}   this / base {got['this'][k] / got['base'][k]:.3f}"
        print(row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
