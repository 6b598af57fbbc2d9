"""``python -m bench.failover``: kill -9 of the active arbiter, again and again, alternating between
the two arbiters of one vehicle (issue 27 §1), and what the vehicle saw. ``--hang``: SIGSTOP instead
(a hung process keeps its lease), the standby's takeover on the active's silence (``--silence``, 0.5 s
of the vehicle's time), then SIGCONT: the woken one steps back and is the standby of the next.

The stack is tests/support/failover.py's: plant_sim realtime at 50 Hz (steps 0.1 s, setpoint
timeout 1 s) with a MAVLink link to each arbiter, a primary and a standby, operator_sim answering
every decision; each kill -9 is followed by the standby's takeover, and the killed arbiter is
started again as a primary (it finds the lease held and follows). Two topologies: the arbiters as
Zenoh peers that connect to each other (the operator connected to both), and all three as
clients of a ``flipteam router``. Half the kills are placed when the last state said authority H;
each falls at a random phase of the 0.1 s step (uniform, seeded).

Per topology, from the vehicle's .tlog: its failsafes (goal 0), the steps held (no setpoint for
it from anyone) and resent (the new sender's setpoint for a step the old had sent) per takeover
(goal <= 2), the takeover time from the kill to the vehicle's first setpoint of the new sender,
and from the standby's own record of the lease's loss (its Liveliness event) to that setpoint;
p50 and p99 over the kills.

With ``--hang`` the detection is the standby's FAILOVER (its own record: the silence judged on a
sample), and the woken arbiter's setpoints between its stop and its own next takeover are counted
(goal 0).

    python -m bench.failover [--kills 20] [--only peers|router] [--hang]
"""

from __future__ import annotations

import argparse
import os
import random
import tempfile

from arbiter.core.events import Liveliness, Note
from bench.common import HostLoad, checkout, conditions, percentile, versions
from tests.support.failover import COMPONENTS, Pair, senders_per_step, takeovers, tlog_failsafes, tlog_setpoints
from tests.support.stack import stats_line


def _detected(record, hang: bool) -> bool:
    """The heir's record of the active's loss: the lease's (a Liveliness), or its silence (the FAILOVER)."""
    if hang:
        return any(isinstance(a, Note) and a.text.startswith("FAILOVER") for a in record.actions)
    ev = record.event
    return isinstance(ev, Liveliness) and not ev.alive and ev.key.endswith("/arbiter/active")


def run(kills: int, router: bool, seed: int = 0, hang: bool = False) -> dict:
    phases = random.Random(seed)
    with tempfile.TemporaryDirectory(prefix="failover-") as tmp, HostLoad() as load:
        pair = Pair(tmp, router=router)
        try:
            for i in range(kills):  # the kill at a random phase of the step (uniform over its 0.1 s)
                pair.cycle(under="H" if i % 2 == 0 else None, phase=phases.uniform(0.0, 0.1), hang=hang)
        finally:
            pair.stop()
        setpoints = tlog_setpoints(pair.tlog)
        seen = takeovers(setpoints, pair.kills)
        lost = []  # the heir's own record of the lease's loss (or of the silence), on the same clock
        for kill in pair.kills:
            records = pair.records_of(kill.heir_record)
            t = next((r.event.now for r in records if r.event.now > kill.t and _detected(r, hang)), None)
            lost.append(None if t is None else t - kill.t)
        ends = [k.t for k in pair.kills[1:]] + [float("inf")]  # a woken one's setpoints before its own takeover
        woken = [0, 0]  # the stopped one's setpoints received before its SIGCONT (in flight), and after it
        for k, end in zip(pair.kills, ends):
            for t, _, c in setpoints if hang else ():
                if c == COMPONENTS[k.victim] and k.t < t < end:
                    woken[t > k.woken] += 1
        two = sum(len(c) > 1 for c in senders_per_step(setpoints).values())
        plant = stats_line(pair.plant, "plant")
        failsafe_heartbeats = tlog_failsafes(pair.tlog)
    return {"kills": len(pair.kills), "seen": seen, "lost": lost, "two": two, "load": str(load), "hang": hang,
            "woken": woken,
            "failsafes": plant["failsafe_engagements"], "failsafe_heartbeats": failsafe_heartbeats,
            "under_H": sum(k.under == "H" for k in pair.kills)}


def report(name: str, r: dict) -> None:
    seen = r["seen"]
    per = [t.held + t.resent for t in seen]
    ms = [1000 * t.seconds for t in seen]
    detect = [1000 * d for d in r["lost"] if d is not None]
    after = [1000 * t.seconds - 1000 * d for t, d in zip(seen, r["lost"]) if d is not None]
    what, signal = ("hangs (SIGSTOP, SIGCONT after the takeover)", "stop") if r["hang"] else ("kills -9", "kill")
    print(f"{name}: {r['kills']} {what} of the active arbiter ({r['under_H']} under H), alternating; {r['load']}")
    print(f"  vehicle failsafes: {r['failsafes']} (HEARTBEATs in failsafe in its tlog: {r['failsafe_heartbeats']}); "
          f"steps with two senders' setpoints: {r['two']}"
          + (f"; setpoints of the stopped arbiter received between its SIGSTOP and SIGCONT: {r['woken'][0]}, "
             f"after its SIGCONT before its own takeover: {r['woken'][1]}" if r["hang"] else ""))
    print(f"  steps held or resent per takeover: max {max(per, default=0)}, total held {sum(t.held for t in seen)}, "
          f"resent {sum(t.resent for t in seen)} ({len(seen)} takeovers seen by the vehicle)")
    loss = "silence judged (its FAILOVER)" if r["hang"] else "lease-loss event"
    print(f"  {signal} -> the vehicle's first setpoint of the new sender: p50 {percentile(ms, 50):.0f} ms, "
          f"p99 {percentile(ms, 99):.0f} ms, max {max(ms, default=float('nan')):.0f} ms")
    print(f"  {signal} -> the standby's {loss}: p50 {percentile(detect, 50):.1f} ms, p99 {percentile(detect, 99):.1f} ms; "
          f"-> first setpoint: p50 {percentile(after, 50):.0f} ms, p99 {percentile(after, 99):.0f} ms")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.failover", description=__doc__.splitlines()[0])
    ap.add_argument("--kills", type=int, default=20)
    ap.add_argument("--only", choices=("peers", "router"))
    ap.add_argument("--hang", action="store_true", help="SIGSTOP the active (then SIGCONT) instead of kill -9")
    args = ap.parse_args(argv)
    print(f"bench.failover: {conditions()}; {versions('eclipse-zenoh', 'pymavlink')}; {checkout()}; "
          f"load average {os.getloadavg()[0]:.2f}")
    print("plant realtime 50 Hz, steps 0.1 s, setpoint timeout 1 s; policy theorem; operator_sim answering every "
          "decision; loopback")
    for name, router in (("peers", False), ("router", True)):
        if args.only in (None, name):
            report("Zenoh peers (each arbiter listens, connects to the other)" if not router
                   else "Zenoh clients of one flipteam router", run(args.kills, router, hang=args.hang))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
