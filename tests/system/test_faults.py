"""Process and link faults of the live system, bounded: real processes on loopback (plant_sim, the
arbiter, operator_sim, a Zenoh router, the fault-injecting UDP proxy), no mocks.

What each test asserts is logical (who flew each step after the fault, that the run went on, that
nothing was lost); how long detection and recovery took is printed, and reported as a row of
docs/faults.md when ``$FLIPTEAM_FAULT_REPORT`` is set (``bench/fault_report.py``). The times are
those of the arbiter's own recording (its events carry the unix time at which they arrived), so
the fault's time, taken with ``time.time()`` here, is on the same clock.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from arbiter.core.arbitration import Liveliness, Sample, Telemetry, VehicleHeartbeat
from arbiter.tools.processes import Child, free_port
from arbiter.io.recording import read
from tests.support.udp_proxy import Faults, UdpProxy
from tests.support.harness import GroundLink, PlantProcess
from tests.support.processes import wait_for_router
from tests.support.stack import Stack, client, forwards, notes, published, report, stats_line, wait_until

from arbiter.wire import protocol as P

L = 30  # the paper's scenario: steps per episode
#: An operator that answers 20 ms after each decision: lockstep at ~50 steps/s instead of ~500, so
#: that a fault can be placed mid-episode.
SLOW = ("--response-delay", "0.02")
TARGET = 10.0  # its target altitude [m]


def _after(items, t):
    return [x for x in items if x[0] > t]


def _decisions(endpoint, until, timeout=30.0):
    """Watch the arbiter's decisions; return the first (decision, time) for which ``until`` holds."""
    seen = []
    with client(endpoint) as s:
        sub = s.declare_subscriber("flipteam/v1/decision",
                                   lambda smp: seen.append(P.decode(smp.payload.to_bytes())))
        try:
            return wait_until(lambda: next((d for d in list(seen) if until(d)), None), timeout,
                              "a decision of the kind wanted")
        finally:
            sub.undeclare()


def _heard_after_return(records, t):
    """A Sample recorded after the operator's liveliness token came back (after unix time t)."""
    back = next((r.event.now for r in records if isinstance(r.event, Liveliness) and r.event.alive
                 and r.event.now > t), None)
    return back is not None and any(isinstance(r.event, Sample) and r.event.now > back for r in records)


def _consecutive(first, n):
    """n (episode, k) pairs of consecutive steps from ``first``."""
    out, (e, k) = [], first
    for _ in range(n):
        out.append((e, k))
        e, k = (e + 1, 1) if k == L else (e, k + 1)
    return out


def _wait_forwards(st, t, n, timeout=30.0):
    """Poll the arbiter's recording until it holds n forwards after unix time t."""
    return wait_until(lambda: len(_after(forwards(st.records()), t)) >= n, timeout, f"{n} forwards", poll=0.05)


# ---------------------------------------------------------------------------------------------
# the operator dies (kill -9) or hangs (SIGSTOP), holding authority or not


@pytest.mark.parametrize("sig, holding", [(signal.SIGSTOP, True), (signal.SIGSTOP, False), (signal.SIGKILL, False)],
                         ids=["sigstop-holding", "sigstop-not-holding", "kill9-not-holding"])
def test_operator_lost_or_hung(tmp_path, sig, holding):
    """Realtime (a step every 0.1 s), operator lease 1 s. The signal is sent right after a decision
    that fixes who holds authority at the next step: under H anything but the handoff (1, 1) keeps
    H; under A, pi_H = 0 keeps A. (kill -9 while holding: test_arbiter_live.py.)"""
    st = Stack(tmp_path, "--policy", "theorem", "--lease-ms", "1000", clock="realtime")
    try:
        if holding:
            d = _decisions(st.endpoint, lambda d: d.authority == "H" and (d.pi_H, d.pi_A) != (1, 1))
        else:
            d = _decisions(st.endpoint, lambda d: d.authority == "A" and d.pi_H == 0 and d.k >= 2)
        t_sig = time.time()
        os.kill(st.operator.proc.pid, sig)
        i = st.wait_line(st.arbiter, "operator lost (liveliness token gone)", timeout=30)
        _wait_forwards(st, time.time(), 5)  # and steps go on without it
        t_cont = time.time()
        if sig == signal.SIGSTOP:
            os.kill(st.operator.proc.pid, signal.SIGCONT)  # the hung operator wakes up again ...
            st.wait_line(st.arbiter, "operator alive", timeout=60, after=i)  # ... and reconnects
            # ... and is heard again: a sample of it recorded after its token came back.
            wait_until(lambda: _heard_after_return(st.records(), t_cont), 60,
                       "a sample of the operator after its return", poll=0.05)
            back = "it reconnected"
    finally:
        st.stop()
    assert st.arbiter.proc.returncode == 0 and st.plant.proc.returncode == 0, st.arbiter.tail()
    records = st.records()
    gone = next(r.event.now for r in records if isinstance(r.event, Liveliness) and not r.event.alive)
    assert gone > t_sig
    during = [x for x in _after(forwards(records), t_sig) if x[0] < t_cont]
    fails = [x for x in _after(notes(records), t_sig) if "FAILSAFE" in x[1] and x[0] < t_cont]
    detected = fails[0][0] if fails else gone
    # Every step after the fault was flown by autonomy; holding, one answer sent just before the
    # signal may still land (step k, the one decided before it), never one after the failsafe.
    by_operator = [(t, f) for t, f in during if f.source == "operator"]
    if holding:
        assert len(fails) == 1 and ("operator timeout" in fails[0][1] or "operator lost" in fails[0][1]), fails
        assert all(t < detected for t, _ in by_operator) and len(by_operator) <= 1, by_operator
        assert all(f.k == d.k for _, f in by_operator)
    else:
        assert not fails and not by_operator, (fails, by_operator)
    assert [f for t, f in during if t > detected and f.source != "autonomy"] == []
    # ... and the steps went on without it, none missed: from step k of the decision the signal
    # followed (forwarded before the signal, if this process was slow to send it, or after).
    ks = [(f.episode, f.k) for t, f in forwards(records)
          if t < t_cont and not f.resend and (f.episode, f.k) >= (d.episode, d.k)]
    assert ks[0] == (d.episode, d.k) and ks == _consecutive(ks[0], len(ks)), ks
    assert len([x for x in during if not x[1].resend]) >= 5, during
    what = {signal.SIGSTOP: "SIGSTOP (hung)", signal.SIGKILL: "kill -9"}[sig]
    line = (f"operator {what} {'holding' if holding else 'not holding'} authority: liveliness gone "
            f"{gone - t_sig:.2f} s after the signal (lease 1 s)")
    if holding:
        line += f"; authority to autonomy {detected - t_sig:.2f} s after it ({fails[0][1].split(': ', 1)[1]})"
    refused = st.stats()["refused"]
    if sig == signal.SIGSTOP:
        alive = [r.event.now for r in records if isinstance(r.event, Liveliness) and r.event.alive and r.event.now > t_cont]
        line += f"; after SIGCONT {back}" + (f" {alive[0] - t_cont:.2f} s later" if alive else "")
        line += f"; its late answers refused: {refused}"
    print(line)
    report(f"operator-{what.split()[0].lower()}-{'holding' if holding else 'not-holding'}",
           f"operator {what}, {'holding' if holding else 'not holding'} authority",
           ("failsafe: authority to autonomy at the next step" if holding else "autonomy keeps flying; no failsafe")
           + "; the arbiter stops waiting for it once the liveliness token goes",
           f"authority {detected - t_sig:.2f} s, liveliness {gone - t_sig:.2f} s" if holding
           else f"liveliness {gone - t_sig:.2f} s",
           "nothing (every step forwarded)" + (f"; {back} after SIGCONT" if sig == signal.SIGSTOP else ""),
           detection_s=round(detected - t_sig, 3), liveliness_s=round(gone - t_sig, 3), refused=refused)


# ---------------------------------------------------------------------------------------------
# the arbiter dies mid-episode and is restarted


def test_arbiter_kill_9_then_restart(tmp_path):
    """Lockstep. kill -9 of the arbiter mid-episode: the vehicle's setpoint timeout (1 s) engages
    its failsafe (HEARTBEAT custom_mode 2); the recording up to the crash reads and replays. The
    new arbiter runs WITHOUT --reset-vehicle: a real vehicle cannot be reset, so it must take the
    vehicle where it is, from telemetry (the failsafe keeps sending it), and its first setpoint
    ends the failsafe."""
    st = Stack(tmp_path, "--policy", "optimal", "--seed", "3", operator_args=SLOW)
    rec2 = tmp_path / "rec2"
    try:
        st.wait_line(st.arbiter, "episode 1:", timeout=60)
        _wait_forwards(st, time.time(), 7)  # mid-episode 2
        t_kill = time.time()
        st.arbiter.proc.send_signal(signal.SIGKILL)
        st.arbiter.proc.wait(10)
        # Meanwhile, on the arbiter's port: what the vehicle says.
        with GroundLink(st.udp) as ground:
            text = ground.wait_text("FAILSAFE", timeout=10)
            t_failsafe = time.time()
            hb = ground.wait_type("HEARTBEAT", timeout=5)
        assert text and hb.custom_mode == 2, (text, hb)
        st.start_arbiter(rec2, ["--policy", "optimal", "--episodes", "2", "--await-operator", "10"])
        assert st.wait_arbiter(timeout=60) == 0, st.arbiter.tail()
    finally:
        st.stop()
    assert st.plant.proc.returncode == 0 and st.operator.proc.returncode == 0
    # The recording up to the crash: complete (its last event came just before the kill) and readable.
    _, rec1, cut = read(st.tmp_path / "rec")
    assert rec1 and rec1[-1].event.now < t_kill  # (nothing lost from it: the setpoint count below)
    r = subprocess.run([sys.executable, "-m", "arbiter", "replay", str(st.tmp_path / "rec")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "identical" in r.stdout, r.stdout + r.stderr
    # The restarted arbiter found the vehicle in failsafe, took it from its telemetry, released it.
    rec2_records = st.records(rec2)
    modes = [(r.event.now, r.event.mode) for r in rec2_records if isinstance(r.event, VehicleHeartbeat)]
    fwd2 = forwards(rec2_records)
    assert all(m == 2 for t, m in modes if t < fwd2[0][0])  # still in failsafe when it came back
    assert any("failsafe released" in ln for ln in st.plant.lines)  # offboard again
    first = next(r for r in rec2_records if any(a.key.endswith("/state") for a in r.actions
                                                if hasattr(a, "key")))
    assert isinstance(first.event, Telemetry) and first.event.time_boot_ms > 0  # not reset: its clock went on
    x0 = published([first], "state")[0][1]  # the Kalman estimate, started from the samples
    assert np.allclose(x0.x_hat, [first.event.altitude - TARGET, first.event.velocity], atol=0.05)
    assert st.stats()["episodes"] == 2
    # Nothing lost: every setpoint the vehicle received is in one of the two recordings (each is
    # recorded before it is sent; the kill may fall between the two).
    plant = stats_line(st.plant, "plant")
    sent = len(forwards(rec1)) + len(fwd2)
    assert sent - 1 <= plant["setpoints_received"] <= sent, (plant, sent)
    assert plant["failsafe_engagements"] == 1 and plant["failsafe_releases"] == 1
    recovery = fwd2[0][0] - t_kill
    print(f"arbiter kill -9: vehicle failsafe within {t_failsafe - t_kill:.2f} s (setpoint timeout 1 s), "
          f"restarted arbiter's first setpoint {recovery:.2f} s after the kill (incl. its start-up); "
          f"recording: {len(rec1)} records{', last line cut' if cut else ''}, replay identical")
    report("arbiter-kill9-restart", "arbiter kill -9 mid-episode, restarted (no --reset-vehicle)",
           "vehicle failsafe (mode 2) holds; the new arbiter starts a new episode from the vehicle's telemetry "
           "and its first setpoint releases the failsafe; the crashed episode is not finished",
           f"failsafe {t_failsafe - t_kill:.2f} s; control back {recovery:.2f} s (process start-up)",
           f"the rest of the crashed episode; no setpoint unrecorded: {plant['setpoints_received']} setpoints received, "
           f"{sent} recorded; recording readable{' (last line cut)' if cut else ''}, replay identical",
           failsafe_s=round(t_failsafe - t_kill, 3), recovery_s=round(recovery, 3), records=len(rec1))


# ---------------------------------------------------------------------------------------------
# the Zenoh router restarts under the arbiter and the operator


def test_router_restart(tmp_path):
    port = free_port(socket.SOCK_STREAM)
    ep = f"tcp/127.0.0.1:{port}"
    router = Child("router", ["router", "--listen", ep])
    st = None
    try:
        wait_for_router(ep, router.proc)
        st = Stack(tmp_path, "--policy", "theorem", "--lease-ms", "1000", router=ep)
        st.wait_line(st.arbiter, "episode 2:", timeout=60)
        t_down = time.time()
        router.proc.send_signal(signal.SIGKILL)
        router.proc.wait(10)
        i = st.wait_line(st.arbiter, "operator lost", timeout=15)
        router = Child("router", ["router", "--listen", ep])
        t_up = time.time()
        st.wait_line(st.arbiter, "operator alive", timeout=30, after=i)
        j = len(st.arbiter.lines)
        st.wait_line(st.arbiter, "episode ", timeout=30, after=j)
        st.wait_line(st.arbiter, "episode ", timeout=30, after=len(st.arbiter.lines))
    finally:
        if st is not None:
            st.stop()
        router.stop()
    assert st.arbiter.proc.returncode == 0 and st.operator.proc.returncode == 0, st.arbiter.tail()
    records = st.records()
    lost = next(r.event.now for r in records if isinstance(r.event, Liveliness) and not r.event.alive)
    back = next(r.event.now for r in records if isinstance(r.event, Liveliness) and r.event.alive and r.event.now > t_up)
    fwd = forwards(records)
    # While the router was down the vehicle flew on autonomy; after it, the operator is heard again.
    assert all(f.source == "autonomy" for t, f in fwd if lost < t < back)
    answers = [r for r in records if isinstance(r.event, Sample) and r.event.now > back]
    assert answers and any(f.source == "operator" for t, f in fwd if t > back)
    ks = [(f.episode, f.k) for t, f in fwd if not f.resend]
    assert ks == _consecutive(ks[0], len(ks))  # no step missed, across the outage
    print(f"router kill -9: operator lost {lost - t_down:.2f} s after, reconnected {back - t_up:.2f} s after "
          f"the new router started; {sum(1 for t, f in fwd if lost < t < back)} steps on autonomy meanwhile")
    report("router-restart", "Zenoh router kill -9, restarted on the same port (arbiter and operator clients)",
           "operator seen lost; autonomy flies meanwhile; both sessions reconnect, operator answers again",
           f"lost after {lost - t_down:.2f} s; reconnected {back - t_up:.2f} s after the router restarted",
           "nothing: no step missed", lost_s=round(lost - t_down, 3), reconnect_s=round(back - t_up, 3))


# ---------------------------------------------------------------------------------------------
# the vehicle restarts


def test_vehicle_restart(tmp_path):
    st = Stack(tmp_path, "--policy", "optimal", "--episodes", "6", operator_args=SLOW)
    try:
        st.wait_line(st.arbiter, "episode 1/", timeout=60)
        _wait_forwards(st, time.time(), 5)
        t_kill = time.time()
        st.plant.proc.send_signal(signal.SIGKILL)
        st.plant.proc.wait(10)
        st.start_plant()
        assert st.wait_arbiter(timeout=90) == 0, st.arbiter.tail()
    finally:
        st.stop()
    records = st.records()
    texts = [t for _, t in _after(notes(records), t_kill)]
    noticed = next((t for t, text in _after(notes(records), t_kill)
                    if "vehicle restarted" in text or "telemetry lost" in text), None)
    assert noticed is not None, texts
    resumed = next(t for t, f in _after(forwards(records), noticed))
    stats = st.stats()
    assert stats["episodes"] == 6 and stats["counters"]["episodes_aborted"] == 1
    new = stats_line(st.plants[-1], "plant")
    assert new["steps"] >= 2 * L and new["resets_accepted"] >= 2
    how = "clock went back" if any("vehicle restarted" in t for t in texts) else "telemetry lost"
    print(f"vehicle kill -9 + restart: noticed ({how}) {noticed - t_kill:.2f} s after the kill, "
          f"control resumed {resumed - t_kill:.2f} s after it")
    report("vehicle-restart", "vehicle (plant) kill -9, a new one started on the same port",
           f"noticed ({how}); the interrupted episode aborted and counted; the new vehicle reset and flown",
           f"noticed {noticed - t_kill:.2f} s, control {resumed - t_kill:.2f} s (vehicle start-up)",
           "the interrupted episode (counted in episodes_aborted)",
           noticed_s=round(noticed - t_kill, 3), resumed_s=round(resumed - t_kill, 3))


# ---------------------------------------------------------------------------------------------
# a lossy MAVLink link: the fault-injecting proxy between the vehicle and the arbiter

LINK_FAULTS = {
    "drop-delay": Faults(drop=0.1, delay=5, jitter=10),
    "duplicate-reorder": Faults(duplicate=0.3, reorder=0.2),
}


@pytest.mark.parametrize("name", list(LINK_FAULTS))
def test_lossy_mavlink_link(tmp_path, name):
    """Lockstep through the proxy, the same faults both ways. Every step is taken exactly once by
    the vehicle (duplicated or late setpoints are stale to it), duplicated and late samples are
    not steps to the arbiter, lost ones are recovered by its resend (0.2 s) and the vehicle's
    1 Hz repeat. The plant is noise-free, so each sample is the true state: the estimate is
    compared with it."""
    faults, episodes = LINK_FAULTS[name], 2
    udp = free_port()
    with UdpProxy(0, udp, to_ground=faults, to_vehicle=faults, seed=7) as proxy:
        st = Stack(tmp_path, "--policy", "state", "--episodes", str(episodes), udp=udp,
                   mavlink_port=proxy.vehicle_port, operator=False, await_operator=0)
        t0 = time.time()
        try:
            assert st.wait_arbiter(timeout=120) == 0, st.arbiter.tail()
        finally:
            st.stop()
        link = proxy.stats()
    seconds = time.time() - t0
    stats, plant = st.stats(), stats_line(st.plant, "plant")
    c = stats["counters"]
    # The proxy did inject every fault asked for, both ways (a proxy that passed everything
    # through would pass the rest of this test) ...
    faults_made = {d: {k: v for k, v in link[d].items() if k in ("dropped", "duplicated", "reordered", "delayed") and v}
                   for d in link}
    asked = {k: v for k, v in (("dropped", faults.drop), ("duplicated", faults.duplicate),
                               ("reordered", faults.reorder), ("delayed", faults.delay)) if v}
    for d in ("to_ground", "to_vehicle"):
        assert set(faults_made[d]) == set(asked), (d, faults_made)
    # ... and each was met where it lands: lost datagrams by the arbiter's resends, duplicated
    # setpoints as stale at the vehicle, duplicated samples as repeats at the arbiter.
    if faults.drop:
        assert c["resent"] > 0, c
    if faults.duplicate:
        assert plant["setpoints_stale"] > 0 and c["telemetry_repeats"] > 0, (plant, c)
    # No forwarded step lost: every episode flown in full, each step forwarded once in order and
    # taken once by the vehicle (duplicated or late setpoints are stale to it), none aborted.
    assert stats["episodes"] == episodes and c["episodes_aborted"] == 0, c
    records = st.records()
    by_episode: dict[int, list[int]] = {}
    for _, f in forwards(records):
        if not f.resend:
            by_episode.setdefault(f.episode, []).append(f.k)
    assert by_episode == {e: list(range(1, L + 1)) for e in range(1, episodes + 1)}, by_episode
    assert c["steps"] == episodes * L and plant["setpoints_accepted"] == c["steps"], (plant, c)
    assert plant["failsafe_engagements"] == 0 and plant["steps"] == c["steps"], plant
    assert c["resent"] <= 3 * c["steps"], c  # copies answer losses, not each other (no ping-pong)
    # The plant is noise-free, so each sample is the true state and the estimate must be it, to
    # the float32 resolution of the wire (MAVLink carries z and vz as float32: 2**-20 ~ 9.5e-7
    # at 10 m): a lost, duplicated or reordered sample taken into the filter would show here.
    err = [np.subtract(m.x_hat, [r.event.altitude - TARGET, r.event.velocity]) for r in records
           if isinstance(r.event, Telemetry) for m in [m for _, m in published([r], "state")]]
    worst = float(np.max(np.abs(err)))
    assert len(err) == c["steps"] and worst < 2.0**-20, worst
    print(f"link {name}: {c['steps']} steps in {seconds:.1f} s, resent {c['resent']}, vehicle repeats "
          f"{c['telemetry_repeats']}, refused {stats['refused']}, vehicle stale setpoints "
          f"{plant['setpoints_stale']}, max |x_hat - x| {worst:.2e}; proxy {faults_made}")
    report(f"link-{name}", f"MAVLink link both ways: {', '.join(f'{k} {v:g}' for k, v in vars(faults).items() if v and k not in ('depth', 'hold'))}",
           "lost datagrams recovered by resend / 1 Hz repeat; duplicates and late copies ignored (vehicle: stale; "
           "arbiter: repeats)", f"{seconds:.1f} s for {c['steps']} steps ({c['resent']} resends)",
           f"no forwarded step lost ({c['steps']} arbiter steps, {plant['steps']} vehicle steps, no episode aborted); "
           f"max estimation error {worst:.1e} (float32 on the wire)",
           steps=c["steps"], resent=c["resent"], repeats=c["telemetry_repeats"], refused=stats["refused"],
           stale=plant["setpoints_stale"], max_error=worst, seconds=round(seconds, 1), proxy=faults_made)


def test_a_resent_setpoint_brings_back_a_lost_sample():
    """The arbiter's answer to a missing sample is to resend its setpoint after 0.2 s (it cannot
    tell a lost setpoint from a lost sample). The vehicle took the first copy; it should answer the
    copy with the current step's telemetry again, at once, not only with its next HEARTBEAT."""
    port = free_port()
    with GroundLink(port) as ground, PlantProcess(port, "--clock", "lockstep"):
        s1 = ground.wait_type("LOCAL_POSITION_NED", 15, time_boot_ms=0)
        assert s1 is not None
        ground.wait_heartbeat(5)  # just after a heartbeat: the next is ~1 s away
        assert ground.step(0, 0.0) is not None  # step 1 taken; pretend this sample was lost:
        ground.send_setpoint(0, 0.0)  # the resend
        m = ground.wait(lambda m: m.get_type() in ("LOCAL_POSITION_NED", "HEARTBEAT"), timeout=3)
        assert m is not None and m.get_type() == "LOCAL_POSITION_NED" and m.time_boot_ms == 100, m


def test_a_late_copy_of_a_sample_is_stale_not_a_vehicle_restart():
    """What the duplicate-reorder link above does to the core, without I/O: the sample of step 1
    arrives once more after that of step 2. It should be refused as stale and the episode go on."""
    from arbiter.core.arbitration import Arbiter, ArbiterConfig, Forward as Fwd
    from arbiter.io.scenario_file import load

    core = Arbiter(load("quadrotor-altitude"), ArbiterConfig(), "arbiter-test")
    now, out = 1.0e9, []
    for ms in (0, 100, 0, 200):  # the third is the late copy
        now += 0.01
        out += [a for a in core.handle(Telemetry(now=now, time_boot_ms=ms, altitude=TARGET + 0.5, velocity=0.0))
                if isinstance(a, Fwd)]
    assert core.counters["episodes_aborted"] == 0, core.diagnostics(now)["refused"]
    assert [(f.episode, f.k, f.time_boot_ms) for f in out] == [(1, 1, 0), (1, 2, 100), (1, 3, 200)]
