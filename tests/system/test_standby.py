"""The standby arbiter (issue 27 §1) with real processes: plant_sim realtime at 50 Hz with a MAVLink
link to each arbiter, a primary and a standby arbiter (peers on Zenoh, each listening and
connected to the other), operator_sim connected to both; kill -9 of the active arbiter, again
and again, alternating between the two (the killed one comes back as a primary, finds the lease
held and follows). What is asserted is logical, from the vehicle's own .tlog and the arbiters'
recordings; how long a takeover took is bench/failover.py's."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

from tests.support.failover import (COMPONENTS, Pair, senders_per_step, takeovers, tlog_failsafes, tlog_heartbeats,
                                    tlog_setpoints)
from arbiter.tools.processes import Child
from tests.support.stack import forwards, notes, published, stats_line, wait_until

KILLS = 4
FAILOVER = re.compile(r"continuing episode (\d+) at step (\d+), authority ([HA])")


def _expected(records):
    """What the killed arbiter left: (episode, k, authority) of the step after its last setpoint,
    or of the step it had decided and not yet sent."""
    last = forwards(records)[-1][1]
    decisions = [m for _, m in published(records, "decision")]
    if decisions and (decisions[-1].episode, decisions[-1].k) == (last.episode, last.k + 1):
        return last.episode, last.k + 1, decisions[-1].authority
    return last.episode, last.k + 1, "H" if last.source == "operator" else "A"


def _alternate(pair, n: int, hang: bool) -> list:
    """``n`` kills -9 (or hangs) of the active, alternating, an operator holding H at every other and
    each at another phase of the step; then 10 steps, the pair stopped. What the vehicle saw: 0
    failsafes (its stats, and no HEARTBEAT of it in failsafe mode in its .tlog), never two senders'
    setpoints for one step, and both arbiters sent (the tlog's component ids). Its setpoints."""
    try:
        for i in range(n):
            pair.cycle(under="H" if i % 2 == 0 else None, phase=0.025 * i, hang=hang)
        rec = pair.record_of[pair.active]
        count = len(forwards(pair.records_of(rec)))
        wait_until(lambda: len(forwards(pair.records_of(rec))) >= count + 10, 60, "10 steps after the last takeover")
    finally:
        pair.stop()
    plant = stats_line(pair.plant, "plant")
    setpoints = tlog_setpoints(pair.tlog)
    assert plant["failsafe_engagements"] == 0 and tlog_failsafes(pair.tlog) == 0, plant
    by_step = senders_per_step(setpoints)
    assert all(len(c) == 1 for c in by_step.values()), {ms: c for ms, c in by_step.items() if len(c) > 1}
    assert {c for cs in by_step.values() for c in cs} == {191, 192}
    return setpoints


def test_kill_9_of_the_active_arbiter_alternating(tmp_path):
    pair = Pair(tmp_path)
    try:
        pair.wait_line("b", "standby: following")
        health = [sys.executable, "-m", "arbiter", "health", "--connect", pair.endpoints["a"], "--failover", "v1"]
        # the pair's health: an arbiter holds v1's lease, a standby is ready (flipteam health --failover)
        wait_until(lambda: subprocess.run(health, capture_output=True, timeout=60).returncode == 0, 60,
                   "flipteam health --failover v1")
        setpoints = _alternate(pair, KILLS, hang=False)
    finally:
        pair.stop()
    # a standby sends the vehicle nothing, not even a HEARTBEAT: b's first frame came after the first kill
    assert pair.kills[0].heir == "b" and min(tlog_heartbeats(pair.tlog, 192)) > pair.kills[0].t
    # at most 2 steps resent or held per takeover (what the vehicle received)
    seen = takeovers(setpoints, pair.kills)
    assert len(seen) == KILLS and all(t.held + t.resent <= 2 for t in seen), seen
    # the episode's k continues, with the authority the killed arbiter left
    under = []
    for kill in pair.kills:
        victim, heir = pair.records_of(kill.victim_record), pair.records_of(kill.heir_record)
        text = next(t for _, t in notes(heir) if t.startswith("FAILOVER"))
        got = FAILOVER.search(text).groups()
        assert (int(got[0]), int(got[1]), got[2]) == _expected(victim), (text, _expected(victim))
        under.append(got[2])
    assert "H" in under, under
    # each killed arbiter came back as a primary, found the lease held and followed (no split brain)
    assert all("the lease is held by an active arbiter" in k.back for k in pair.kills), [k.back for k in pair.kills]
    # each recording replays identical, and together they are one episode stream: each step sent once
    r = subprocess.run([sys.executable, "-m", "arbiter", "replay", "--no-fresh", *map(str, pair.records)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.count("identical") == len(pair.records), r.stdout + r.stderr
    assert f"{KILLS} takeovers" in r.stdout and "one episode stream" in r.stdout, r.stdout
    # ... which the join can refuse: one recording given twice is every step sent by two arbiters
    first = str(pair.records[0])
    r = subprocess.run([sys.executable, "-m", "arbiter", "replay", "--no-fresh", "--quiet", first, first],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 1 and "NOT ONE STREAM: step 1 of episode 1 sent by" in r.stderr, r.stdout + r.stderr


def test_the_standby_behind_the_routers_access_control(tmp_path):
    """Both arbiters clients of a router with docker/acl.py's access control (default deny), as the
    one identity arbiter-v1: the standby follows (it may subscribe to the active's stream and watch
    the lease), takes over when the active is killed (it may hold the lease), and the one that comes
    back finds the lease held; the vehicle has no failsafe and one sender per step."""
    acl = subprocess.run([sys.executable, "docker/acl.py", "1"], capture_output=True, text=True, timeout=30,
                         check=True, cwd=Path(__file__).parents[2]).stdout
    pair = Pair(tmp_path, router=True, acl=json.loads(acl))
    try:
        for _ in range(2):
            pair.cycle()
        rec = pair.record_of[pair.active]
        n = len(forwards(pair.records_of(rec)))
        wait_until(lambda: len(forwards(pair.records_of(rec))) >= n + 5, 60, "5 steps after the last takeover")
    finally:
        pair.stop()
    setpoints = tlog_setpoints(pair.tlog)
    assert stats_line(pair.plant, "plant")["failsafe_engagements"] == 0
    assert all(len(c) == 1 for c in senders_per_step(setpoints).values())
    assert {c for _, _, c in setpoints} == {191, 192}
    assert all("the lease is held by an active arbiter" in k.back for k in pair.kills)


def test_a_router_restart_is_not_the_lease_s_loss(tmp_path):
    """Both arbiters clients of one router, which is killed and started again: every token goes at
    once for the standby, the lease's too, while the active arbiter flies on over MAVLink. The
    standby does not take over (it was cut off, not the active); once the router is back it follows
    again, and a kill -9 of the active is then taken over as before. One sender per step throughout."""
    pair = Pair(tmp_path, router=True)
    try:
        pair.wait_line("b", "standby: following")
        pair.wait_line("b", "operator alive")
        pair.hub.proc.kill()
        pair.hub.proc.wait(10)
        wait_until(lambda: any("operator lost" in ln for ln in pair.children["b"].lines), 30, "b cut off")
        pair.hub = Child("router", ["router", "--listen", pair.hub_endpoint])
        mark = len(pair.children["b"].lines)
        pair.wait_line("b", "operator alive", after=mark)
        kill = pair.cycle()
    finally:
        pair.stop()
    setpoints = tlog_setpoints(pair.tlog)
    assert all(len(c) == 1 for c in senders_per_step(setpoints).values())
    took = [ln for ln in pair.children["b"].lines if "FAILOVER" in ln]
    assert len(took) == 1 and kill.heir == "b", took  # the kill's, not the router's
    assert stats_line(pair.plant, "plant")["failsafe_engagements"] == 0


HANGS = 4


def test_sigstop_of_the_active_arbiter_alternating(tmp_path):
    """A hung active arbiter (SIGSTOP): its process and its Zenoh session stay, so its lease stays held
    (zenoh's 10 s), past the vehicle's 1 s setpoint timeout. The standby takes over on the active's
    silence (--silence 0.5 s of the vehicle's time with no decision), in the same episode at the next
    step with the authority it left; SIGCONT: the old one wakes, steps back before it sends a setpoint,
    and is the standby of the next hang. From the vehicle's tlog: 0 failsafes, one sender per step."""
    pair = Pair(tmp_path)
    try:
        pair.wait_line("b", "standby: following")
        setpoints = _alternate(pair, HANGS, hang=True)
    finally:
        pair.stop()
    ends = [k.t for k in pair.kills[1:]] + [float("inf")]
    under = []
    for kill, end in zip(pair.kills, ends):
        # woken, it stepped back: no setpoint of it from its SIGCONT until its own takeover at the next hang
        sent = [t for t, _, c in setpoints if c == COMPONENTS[kill.victim] and kill.woken < t < end]
        assert sent == [], (kill, sent)
        assert "silent for" in kill.back and "its standby takes over" in kill.back, kill.back
        victim, heir = pair.records_of(kill.victim_record), pair.records_of(kill.heir_record)
        text = next(t for now, t in notes(heir) if t.startswith("FAILOVER") and now > kill.t)
        assert "failover: silent:" in text, text
        got = FAILOVER.search(text).groups()
        before = [r for r in victim if r.event.now < kill.t]
        decided = [m for _, m in published(before, "decision")][-1]
        assert (int(got[0]), int(got[1])) == (decided.episode, decided.k + 1), (text, decided)
        last = forwards(before)[-1][1]
        if (last.episode, last.k) == (decided.episode, decided.k):  # it sent the step: the authority it gave
            assert got[2] == ("H" if last.source == "operator" else "A"), (text, last)
        under.append(got[2])
    assert "H" in under, under
    r = subprocess.run([sys.executable, "-m", "arbiter", "replay", "--no-fresh", *map(str, pair.records)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.count("identical") == len(pair.records), r.stdout + r.stderr
    assert f"{HANGS} takeovers" in r.stdout and "one episode stream" in r.stdout, r.stdout
