"""The arbiter service over loopback: real processes (plant_sim, operator_sim, the arbiter), real
UDP MAVLink and real Zenoh sessions. What each test reads back is the arbiter's own recording."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time

import pytest

from arbiter.wire import protocol as P
from arbiter.core.arbitration import Forward, Liveliness
from arbiter.tools.processes import Child, free_port, free_ports
from arbiter.io.recording import EVENTS
from tests.support.stack import Refusals, Stack, client, fly_fleet, published, wait_until

PY = [sys.executable, "-m", "arbiter"]


def flipteam(*argv, timeout=120):
    return subprocess.run([*PY, *argv], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """One demo run (two policies, lockstep), its JSON table and its recordings."""
    root = tmp_path_factory.mktemp("demo") / "rec"
    r = flipteam("demo", "--episodes", "30", "--policy", "theorem,optimal", "--seed", "4", "--json",
                 "--record", str(root), timeout=300)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout), root


def test_live_loop_agrees_with_the_offline_evaluation(demo):
    rows, _ = demo
    assert [r["policy"] for r in rows] == ["theorem", "optimal"]
    for r in rows:
        assert r["episodes"] == 30 and r["failsafes"] == 0
        # Same x_1 and operator draws: the same episodes, up to the float32 telemetry on the wire.
        assert r["max_abs_dJ"] < 1e-3, r
        assert r["live_switches"] == pytest.approx(r["offline_switches"])
        assert r["live_human"] == pytest.approx(r["offline_human"])
        # And the live mean lies within the confidence intervals of the fresh offline Monte Carlo.
        assert abs(r["live_J"] - r["offline_fresh_J"]) <= r["live_J_ci95"] + r["offline_fresh_ci95"], r


def test_replay_is_bit_exact_and_reports_the_first_difference(demo, tmp_path):
    _, root = demo
    r = flipteam("replay", str(root / "theorem"))
    assert r.returncode == 0, r.stderr
    assert "identical" in r.stdout
    # Tamper with one forwarded setpoint: replay names the record.
    lines = (root / "theorem" / EVENTS).read_text().splitlines()
    i = next(n for n, line in enumerate(lines) if '"type":"forward"' in line and n > 100)
    bad = tmp_path / "tampered"
    bad.mkdir()
    doc = json.loads(lines[i])
    fwd = next(a for a in doc["actions"] if a["type"] == "forward")
    fwd["u"][0] += 1e-12
    (bad / EVENTS).write_text("\n".join(lines[:i] + [json.dumps(doc)] + lines[i + 1:]) + "\n")
    r = flipteam("replay", "--no-fresh", str(bad))  # no fresh-solve notes: the difference alone
    assert r.returncode == 1
    assert f"record {i - 1} (line {i + 1}" in r.stderr and r.stderr.count("\n") == 1, r.stderr
    # A recording cut by a crash mid-line replays up to the cut.
    cut = tmp_path / "cut"
    cut.mkdir()
    (cut / EVENTS).write_text("\n".join(lines[:200]) + "\n" + lines[200][:37])
    r = flipteam("replay", str(cut))
    assert r.returncode == 0 and "incomplete" in r.stderr, r.stderr


def test_tlog_holds_both_directions(demo):
    from pymavlink import mavutil

    _, root = demo
    log = mavutil.mavlink_connection(str(root / "optimal" / "mavlink.tlog"))
    seen = {}
    while (m := log.recv_match()) is not None:
        key = (m.get_type(), m.get_srcComponent())
        seen[key] = seen.get(key, 0) + 1
    assert seen[("SET_POSITION_TARGET_LOCAL_NED", 191)] >= 30 * 30
    assert seen[("LOCAL_POSITION_NED", 1)] >= 30 * 31
    assert seen[("HEARTBEAT", 191)] >= 1 and seen[("COMMAND_ACK", 1)] == 30


def test_kill_9_of_the_operator_holding_authority_returns_it_to_autonomy(tmp_path):
    st = Stack(tmp_path, "--policy", "theorem", "--episodes", "2", clock="realtime")
    try:
        held = []
        with client(st.endpoint) as s:
            sub = s.declare_subscriber("flipteam/v1/state", lambda smp: held.append(
                P.decode(smp.payload.to_bytes()).authority == "H"))
            wait_until(lambda: held and held[-1], 120, "the operator holding authority")
            st.operator.proc.send_signal(signal.SIGKILL)
            sub.undeclare()
        assert st.wait_arbiter() == 0, st.arbiter.tail()
    finally:
        st.stop()
    records = st.records()
    death = next(r for r in records if isinstance(r.event, Liveliness) and not r.event.alive)
    after = [(r.event.now, a) for r in records[death.i:] for a in r.actions if isinstance(a, Forward)]
    assert after and all(a.source == "autonomy" for _, a in after)
    print(f"operator killed: authority back to autonomy {1e3 * (after[0][0] - death.event.now):.1f} ms after "
          f"the liveliness DELETE")
    notes = [a.text for r in records for a in r.actions if type(a).__name__ == "Note"]
    assert any("FAILSAFE" in t and "operator lost" in t for t in notes), notes
    diag = [d for _, d in published(records[death.i:], "diagnostics")]
    assert diag and diag[-1].fields["sources"]["operator"] == "lost" and diag[-1].fields["failsafes"] == 1
    assert st.stats()["failsafes"] == 1
    assert st.plant.proc.returncode == 0  # stopped by us, not crashed


def test_bad_zenoh_messages_are_refused_counted_and_never_acted_on(tmp_path):
    # No --episodes: the run goes on (and its 1 Hz diagnostics with it) until the refusals are counted.
    st = Stack(tmp_path, "--policy", "state", "--seed", "2")
    want = {"zenoh/malformed": 3, "zenoh/stale": 1, "zenoh/foreign-vehicle": 1}
    try:
        genuine = []
        with client(st.endpoint) as s, Refusals(st.endpoint) as refused:
            sub = s.declare_subscriber("flipteam/v1/operator/intent", lambda smp: genuine.append(smp.payload.to_bytes()))
            wait_until(lambda: len(genuine) >= 20, 120, "20 genuine intents")
            intruder = P.Outbox("v1", "operator-intruder")
            now = time.time()
            junk = [b"\xff\x00 not json", b'{"kind":"intent"}', b"[]",
                    P.encode(intruder.make(P.Intent, k=1, episode=1, stamp=now - 60, intent="override", pi_H=1)),
                    P.encode(P.Outbox("v2", "operator-v2").make(P.Intent, k=1, episode=1, stamp=now,
                                                                  intent="override", pi_H=1))]
            for payload in junk:
                s.put("flipteam/v1/operator/intent", payload)
            for payload in genuine[:5]:  # replayed genuine intents
                s.put("flipteam/v1/operator/intent", payload)
            refused.wait(lambda r: all(r.get(k, 0) >= n for k, n in want.items())
                         and r.get("zenoh/duplicate", 0) + r.get("zenoh/out-of-order", 0) >= 5, "the refusals",
                         arbiter=st.arbiter)
            sub.undeclare()
        st.wait_line(st.arbiter, "episode 3", 120)  # whole episodes to hold against the offline run
    finally:
        st.stop()
    assert st.arbiter.proc.returncode == 0, st.arbiter.tail()
    stats = st.stats()
    refused = stats["refused"]
    assert {k: refused.get(k, 0) for k in want} == want, refused
    assert refused.get("zenoh/duplicate", 0) + refused.get("zenoh/out-of-order", 0) == 5
    # Nothing acted on: the episodes are those of the offline evaluation on the same draws.
    from arbiter.tools.demo import Run, compare
    from arbiter.io.scenario_file import load

    eps = [e for _, e in published(st.records(), "episode")]
    row = compare(Run("state", eps, 1.0, 1, st.record), load("quadrotor-altitude"), 2)
    assert row["episodes"] == stats["episodes"] >= 3 and row["max_abs_dJ"] < 1e-3, row


def test_telemetry_loss_is_detected_and_reported(tmp_path):
    st = Stack(tmp_path, "--policy", "optimal", "--duration", "30", "--telemetry-timeout", "0.5")
    try:
        st.wait_line(st.arbiter, "episode 2", 120)
        st.plant.proc.send_signal(signal.SIGKILL)
        t_kill = time.time()
        st.wait_line(st.arbiter, "telemetry lost", 120)
        assert st.arbiter.proc.poll() is None, st.arbiter.tail(20)  # still serving
    finally:
        st.stop()
    assert st.arbiter.proc.returncode == 0
    records = st.records()
    alerts = [(t, a) for t, a in published(records, "alert") if a.reason == "telemetry-lost"]
    assert len(alerts) == 1
    print(f"telemetry loss reported {alerts[0][0] - t_kill:.2f} s after kill -9 of the vehicle (timeout 0.5 s)")
    last_fwd = max(r.event.now for r in records for a in r.actions if isinstance(a, Forward))
    assert last_fwd < alerts[0][0]  # forwarding stopped
    diag = [d for t, d in published(records, "diagnostics") if t > alerts[0][0]]
    assert all(d.fields["sources"]["telemetry"] == "lost" for d in diag)


@pytest.mark.parametrize("argv, fragment", [
    (["--policy", "nope"], "--policy: invalid choice"),
    (["--scenario", "/nonexistent.toml"], "--scenario"),
    (["--operator-timeout", "nan"], "finite"),
    (["--vehicle", "a/b"], "--vehicle"),
    (["--listen", "tcp/127.0.0.1"], "endpoint"),
    (["--mavlink", "tcp:1.2.3.4:5"], "--mavlink"),
    (["--signing-key", "/nonexistent"], "--signing-key"),
    (["--episodes", "0"], "--episodes"),
])
def test_bad_configuration_is_one_line_and_exit_2(argv, fragment):
    r = flipteam("arbiter", *argv, timeout=30)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and fragment in r.stderr and "Traceback" not in r.stderr


def test_existing_recording_is_never_overwritten(demo):
    _, root = demo
    before = (root / "theorem" / EVENTS).stat().st_size
    r = flipteam("arbiter", "--record", str(root / "theorem"), "--mavlink", f"udpin:127.0.0.1:{free_port()}", timeout=30)
    assert r.returncode == 2 and "already holds a recording" in r.stderr
    assert (root / "theorem" / EVENTS).stat().st_size == before


def _children(pid: int) -> list[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(c) for c in f.read().split()]
    except OSError:
        return []


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/status") as f:
            return "\nState:\tZ" in f.read()
    except OSError:
        return True


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL])
def test_demo_stops_everything_when_interrupted_or_killed(sig):
    """Ctrl-C: the demo stops its three processes and exits 130; kill -9: they die with it.

    The demo is started as a terminal's foreground job is, with SIGINT at its default: a suite run
    as a background job (``bash .ci/run &``) has SIGINT ignored, which every child inherits through
    exec, and a Python started so never turns SIGINT into KeyboardInterrupt; a blocked SIGINT is
    inherited too. A handler set here for the fork is reset to the default by exec, and SIGINT is
    unblocked for it."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    mask = signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    try:
        demo = Child("demo", ["demo", "--episodes", "500", "--policy", "theorem"])
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        signal.signal(signal.SIGINT, previous)
    try:
        # Mid-run: its first progress line (50 of 500 episodes), its three processes up.
        wait_until(lambda: any("theorem: 50/500 episodes" in ln for ln in demo.lines) or demo.proc.poll() is not None,
                   180, "the demo's first progress line")
        kids = _children(demo.proc.pid)
        assert demo.proc.poll() is None and len(kids) == 3, (kids, demo.tail())
        demo.proc.send_signal(sig)
        rc = demo.proc.wait(60)
        assert rc == (130 if sig == signal.SIGINT else -signal.SIGKILL), (rc, demo.tail(12))
        wait_until(lambda: all(_gone(k) for k in kids), 60, "the demo's processes gone")
    finally:
        if demo.proc.poll() is None:
            demo.proc.kill()
            demo.proc.wait()


def test_python_m_arbiter_runs_the_service():
    r = subprocess.run([*PY, "--policy", "nope"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and r.stderr.startswith("flipteam arbiter: error: ")


def test_one_arbiter_serves_a_fleet_each_vehicle_on_its_own_port_subtree_and_recording(tmp_path):
    """``--fleet 3``: three lockstep vehicles on consecutive ports and three operators, one per
    Zenoh subtree, against one arbiter process; every vehicle flies its episodes, from its own
    x_1 draws, and each recording replays identical."""
    from arbiter.io.recording import read
    from arbiter.service.replay import replay

    n, episodes = 3, 4
    base = free_ports(n)
    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    rec = tmp_path / "fleet"
    _, stats = fly_fleet(["--fleet", str(n), "--mavlink", f"udpin:127.0.0.1:{base}", "--listen", endpoint,
                          "--reset-vehicle", "--await-operator", "10", "--episodes", str(episodes),
                          "--operator-timeout", "2", "--record", str(rec)],
                         [(f"operator{i}", ["operator", "--vehicle", f"v{i}", "--connect", endpoint, "--seed", str(i),
                                            "--quiet"]) for i in range(1, n + 1)], n, base, 120)
    assert sorted(s["vehicle"] for s in stats) == ["v1", "v2", "v3"]
    assert all(s["episodes"] == episodes and s["failsafes"] == 0 for s in stats), stats
    first_x = []
    for i in range(1, n + 1):
        header, records, cut = read(rec / f"v{i}")
        assert cut is None
        # vehicle i's diagnostics come (i - 1) / n of a period after its first event, not with the
        # others' (the core's part: test_the_first_diagnostics_come_a_phase_after_the_first_event...)
        assert header.config.diagnostics_phase == (i - 1) / n
        eps = [P.decode(a.payload) for r in records for a in r.actions
               if type(a).__name__ == "Publish" and a.key == f"flipteam/v{i}/episode"]
        assert len(eps) == episodes and all(e.vehicle == f"v{i}" for e in eps)
        first_x.append(next(a.altitude for r in records for a in r.actions if type(a).__name__ == "ResetVehicle"))
        result = replay(rec / f"v{i}")
        assert result.difference is None and result.actions > 0, result
    assert len(set(first_x)) == n  # vehicle i draws from seed + i - 1: not clones

