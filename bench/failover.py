"""``python -m bench.failover``: kill -9 of the active arbiter, again and again, alternating between
the two arbiters of one vehicle (issue 27 §1), and what the vehicle saw.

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

    python -m bench.failover [--kills 20] [--only peers|router]
"""

from __future__ import annotations

import argparse
import os
import random
import tempfile

from arbiter.core.events import Liveliness
from bench.common import HostLoad, checkout, conditions, percentile, versions
from tests.support.failover import Pair, senders_per_step, takeovers, tlog_failsafes, tlog_setpoints
from tests.support.stack import stats_line


def run(kills: int, router: bool, seed: int = 0) -> dict:
    phases = random.Random(seed)
    with tempfile.TemporaryDirectory(prefix="failover-") as tmp, HostLoad() as load:
        pair = Pair(tmp, router=router)
        try:
            for i in range(kills):  # the kill at a random phase of the step (uniform over its 0.1 s)
                pair.cycle(under="H" if i % 2 == 0 else None, phase=phases.uniform(0.0, 0.1))
        finally:
            pair.stop()
        setpoints = tlog_setpoints(pair.tlog)
        seen = takeovers(setpoints, pair.kills)
        lost = []  # the heir's own record of the lease's loss, on the same clock
        for kill in pair.kills:
            records = pair.records_of(kill.heir_record)
            t = next((r.event.now for r in records if isinstance(r.event, Liveliness) and not r.event.alive
                      and r.event.key.endswith("/arbiter/active") and r.event.now > kill.t), None)
            lost.append(None if t is None else t - kill.t)
        two = sum(len(c) > 1 for c in senders_per_step(setpoints).values())
        plant = stats_line(pair.plant, "plant")
        failsafe_heartbeats = tlog_failsafes(pair.tlog)
    return {"kills": len(pair.kills), "seen": seen, "lost": lost, "two": two, "load": str(load),
            "failsafes": plant["failsafe_engagements"], "failsafe_heartbeats": failsafe_heartbeats,
            "under_H": sum(k.under == "H" for k in pair.kills)}


def report(name: str, r: dict) -> None:
    seen = r["seen"]
    per = [t.held + t.resent for t in seen]
    ms = [1000 * t.seconds for t in seen]
    detect = [1000 * d for d in r["lost"] if d is not None]
    after = [1000 * t.seconds - 1000 * d for t, d in zip(seen, r["lost"]) if d is not None]
    print(f"{name}: {r['kills']} kills -9 of the active arbiter ({r['under_H']} under H), alternating; {r['load']}")
    print(f"  vehicle failsafes: {r['failsafes']} (HEARTBEATs in failsafe in its tlog: {r['failsafe_heartbeats']}); "
          f"steps with two senders' setpoints: {r['two']}")
    print(f"  steps held or resent per takeover: max {max(per, default=0)}, total held {sum(t.held for t in seen)}, "
          f"resent {sum(t.resent for t in seen)} ({len(seen)} takeovers seen by the vehicle)")
    print(f"  kill -> the vehicle's first setpoint of the new sender: p50 {percentile(ms, 50):.0f} ms, "
          f"p99 {percentile(ms, 99):.0f} ms, max {max(ms, default=float('nan')):.0f} ms")
    print(f"  kill -> the standby's lease-loss event: p50 {percentile(detect, 50):.1f} ms, p99 {percentile(detect, 99):.1f} ms; "
          f"lease loss -> first setpoint: p50 {percentile(after, 50):.0f} ms, p99 {percentile(after, 99):.0f} ms")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.failover", description=__doc__.splitlines()[0])
    ap.add_argument("--kills", type=int, default=20)
    ap.add_argument("--only", choices=("peers", "router"))
    args = ap.parse_args(argv)
    print(f"bench.failover: {conditions()}; {versions('eclipse-zenoh', 'pymavlink')}; {checkout()}; "
          f"load average {os.getloadavg()[0]:.2f}")
    print("plant realtime 50 Hz, steps 0.1 s, setpoint timeout 1 s; policy theorem; operator_sim answering every "
          "decision; loopback")
    for name, router in (("peers", False), ("router", True)):
        if args.only in (None, name):
            report("Zenoh peers (each arbiter listens, connects to the other)" if not router
                   else "Zenoh clients of one flipteam router", run(args.kills, router))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
