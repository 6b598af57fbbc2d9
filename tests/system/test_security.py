"""Who may command the vehicle (docs/security.md), with real processes on loopback:

- MAVLink 2 signing between arbiter and vehicle: forged setpoints to the vehicle and forged
  telemetry to the arbiter, unsigned or signed with another key, are dropped and counted; the run
  is the offline evaluation's; the key shows up in no log, no recording and no argv;
- Zenoh authentication and access control at a router: only ``operator-v1`` may publish the
  operator's keys of v1, only ``arbiter-v1`` the arbiter's; an impostor with valid credentials of
  another user is dropped at the router (and counted there), a wrong password is refused at
  connect, and a replay by the operator identity itself is refused by the arbiter's Inbox.
"""

from __future__ import annotations

import base64
import json
import os
import queue
import secrets
import socket
import subprocess
import sys
import time
from dataclasses import fields
from pathlib import Path

import pytest

from arbiter.wire import protocol as P
from arbiter.core.arbitration import Sample
from arbiter.tools.demo import Run, compare
from arbiter.tools.health import probe
from arbiter.io.scenario_file import load
from arbiter.io.mavlink import TYPE_MASK_ACCELERATION, mavlink
from arbiter.io.zenoh_session import ZenohOptions, ZenohSetupError, close_session, open_session
from tests.support.processes import ROOT, free_endpoint, free_port, start_router, stop_checked
from tests.support.spoof import spoofed
from tests.support.stack import Refusals, Stack, published, stats_line, wait_until

SCENARIO = str(ROOT / "tests" / "scenarios" / "override-prone.toml")
SEED = "2"
ACL_SCRIPT = ROOT / "docker" / "acl.py"


def _offline_check(st: Stack, episodes: int) -> list:
    """The run's episodes are the offline evaluation's on the same draws: nothing forged acted."""
    eps = [e for _, e in published(st.records(), "episode")]
    known = {"policy": "state", "episodes": eps, "seconds": 1.0, "steps": 1, "record": st.record}
    run = Run(**{f.name: known.get(f.name, {}) for f in fields(Run)})  # fields added since: empty
    row = compare(run, load(SCENARIO), int(SEED))
    assert row["episodes"] == episodes and row["max_abs_dJ"] < 1e-3, row
    return eps


def _secret_file(tmp_path: Path, name: str, data: bytes | str, mode: int = 0o600) -> str:
    path = tmp_path / name
    path.write_bytes(data if isinstance(data, bytes) else data.encode())
    os.chmod(path, mode)
    return str(path)


# ------------------------------------------------------------------------------------- signing


def _udp_port(pid: int) -> int | None:
    """The local port of the UDP socket of process ``pid`` (from /proc), None before it exists."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if link.startswith("socket:["):
            inodes.add(link[8:-1])
    with open("/proc/net/udp") as f:
        for line in f.readlines()[1:]:
            parts = line.split()
            if parts[9] in inodes:
                return int(parts[1].split(":")[1], 16)
    return None


#: The link id both genuine ends sign with: pymavlink's ``setup_signing`` numbers a process's links
#: from 0, and each end opens one. The test checks it in the recording's .tlog.
GENUINE_LINK = 0
FAR_FUTURE = 2**46  # 10 us units since 2015: ~22 years ahead


def _encoder(component: int, key: bytes | None, timestamp: int | None = None, link_id: int = GENUINE_LINK):
    """A third party's MAVLink 2 encoder as system 1, component ``component``: unsigned, or
    signing with ``key`` on ``link_id`` (by default the genuine stream's: the forger poses as the
    genuine sender, so a replay timestamp it plants would shut that sender out)."""
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=component)
    if key is not None:
        enc.signing.secret_key = key
        enc.signing.sign_outgoing = True
        enc.signing.link_id = link_id
        enc.signing.timestamp = timestamp or int((time.time() - 1420070400) * 1e5)
    return enc


def _signed_streams(tlog: Path) -> set[tuple[int, int, int]]:
    """``(link id, system, component)`` of every signed frame in a .tlog (both directions)."""
    rx = mavlink.MAVLink(None)
    rx.robust_parsing = True
    data, out, i = tlog.read_bytes(), set(), 0
    while i < len(data):
        i += 8  # the record's time stamp
        m = None
        while m is None and i < len(data):
            m = rx.parse_char(data[i:i + 1])
            i += 1
        if m is not None and m.get_type() != "BAD_DATA" and m.get_header().incompat_flags & mavlink.MAVLINK_IFLAG_SIGNED:
            out.add((m.get_msgbuf()[-13], m.get_srcSystem(), m.get_srcComponent()))
    return out


def test_signed_link_runs_and_forgeries_are_dropped_and_counted(tmp_path):
    """Forged frames on both ends' genuine stream (link id 0, the genuine system and component),
    one of them with a far-future timestamp: without ``guard_stream_timestamps`` it would become
    the stream's replay floor and every genuine frame after it a "replay", and the run would stall.

    Order, not timing, makes each forgery land before genuine frames it could poison: the
    arbiter's are in its socket's buffer before the plant starts (a loopback datagram is queued
    when ``sendto`` returns, and a socket is read in order), the plant's before the operator
    joins, and the arbiter sends no setpoint before that (``--await-operator``). The counts are
    read from the processes' exit stats, not from the 1 Hz diagnostics (which a fast host's
    25-episode run may end before: issue 13, item 12)."""
    key = secrets.token_bytes(32)
    key_file = _secret_file(tmp_path, "mavlink.key", key.hex() + "\n")
    st = Stack(tmp_path, "--policy", "state", "--episodes", "25", "--seed", SEED, "--scenario", SCENARIO,
               "--signing-key", key_file, operator_args=["--seed", SEED, "--scenario", SCENARIO],
               plant_args=["--scenario", SCENARIO, "--signing-key", key_file], await_operator=600, start=False)
    forged = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    wrong = secrets.token_bytes(32)
    try:
        st.start_arbiter()
        wait_until(lambda: st.arbiter.proc.poll() is None and _udp_port(st.arbiter.proc.pid) == st.udp, 60,
                   "the arbiter's UDP port")
        to_arbiter = [*[(_encoder(1, None), -50.0)] * 3, (_encoder(1, wrong, FAR_FUTURE), -50.0),
                      *[(_encoder(1, wrong), -50.0)] * 2,
                      (_encoder(1, key, link_id=9), float("nan"))]  # the control: signed, so checked (non-finite)
        for enc, z in to_arbiter:
            forged.sendto(enc.local_position_ned_encode(0, 0, 0, z, 0, 0, 0).pack(enc), ("127.0.0.1", st.udp))
        st.start_plant()
        plant_port = wait_until(lambda: st.plant.proc.poll() is None and _udp_port(st.plant.proc.pid), 60,
                                "the plant's UDP port")
        to_plant = [  # SET_POSITION_TARGET_LOCAL_NED, acceleration only, afz = -5, as the arbiter (191)
            *[(_encoder(191, None), TYPE_MASK_ACCELERATION)] * 3, (_encoder(191, wrong, FAR_FUTURE), TYPE_MASK_ACCELERATION),
            *[(_encoder(191, wrong), TYPE_MASK_ACCELERATION)] * 2,
            (_encoder(191, key, link_id=9), 0)]  # the control: signed with the key, so checked (rejected: type_mask)
        for enc, mask in to_plant:
            # from the arbiter's own address: the plant answers its arbiter only, and refuses anyone
            # else's datagrams unread (issue 14, tests/system/test_foreign_source.py)
            spoofed(enc.set_position_target_local_ned_encode(0, 1, 1, 1, mask, 0, 0, 0, 0, 0, 0, 0, 0, -5.0, 0, 0)
                    .pack(enc), ("127.0.0.1", st.udp), ("127.0.0.1", plant_port))
        st.start_operator()
        st.wait_line(st.arbiter, "episode 1", 120)
        argv = subprocess.run(["ps", "-eww", "-o", "pid,args"], capture_output=True, text=True, check=True).stdout
        ours = [ln for ln in argv.splitlines() if key_file in ln]
        assert len(ours) == 2, ours  # the plant's and the arbiter's command lines name the file ...
        assert key.hex() not in argv.lower()  # ... never the key
        assert st.wait_arbiter(300) == 0, st.arbiter.tail()
    finally:
        forged.close()
        st.stop()
    plant, arbiter = stats_line(st.plant, "plant"), st.stats()
    assert plant["refused"]["unsigned"] == 3 and plant["refused"]["bad-signature"] == 3, plant
    assert plant["setpoints_rejected"]["type_mask"] == 1, plant
    assert plant["setpoints_accepted"] == arbiter["counters"]["steps"], (plant, arbiter)
    assert arbiter["refused"]["mavlink/unsigned"] == 3 and arbiter["refused"]["mavlink/bad-signature"] == 3, arbiter
    assert arbiter["refused"]["mavlink/non-finite"] == 1, arbiter
    _offline_check(st, 25)
    # The forgeries were on the genuine streams: both ends signed on link 0 (beside them, only the
    # arbiter's control frame, decoded and so recorded, on its own link 9).
    assert _signed_streams(st.record / "mavlink.tlog") == {(GENUINE_LINK, 1, 1), (GENUINE_LINK, 1, 191), (9, 1, 1)}
    # The key is in no log line, not in the recording's events (hex, base64, raw) nor in the tlog.
    logs = "\n".join(st.plant.lines + st.arbiter.lines + st.operator.lines)
    assert "signing on" in logs
    events = (st.record / "events.jsonl").read_bytes()
    assert key_file.encode() in events  # the header's argv names the file
    tlog = (st.record / "mavlink.tlog").read_bytes()
    for text in (logs.encode(), events, tlog):
        for form in (key, key.hex().encode(), key.hex().upper().encode(), base64.b64encode(key),
                     base64.urlsafe_b64encode(key), base64.b64encode(key).rstrip(b"=")):
            assert form not in text


@pytest.mark.parametrize("role", ["arbiter", "plant"])
def test_key_file_readable_by_others_is_warned_once(tmp_path, role):
    key = secrets.token_bytes(32)
    port = free_port()
    argv = {"arbiter": ["arbiter", "--mavlink", f"udpin:127.0.0.1:{port}", "--listen",
                        free_endpoint(), "--duration", "0.3"],
            "plant": ["plant", "--mavlink", f"udpout:127.0.0.1:{port}", "--duration", "0.3"]}[role]
    out = {}
    for mode in (0o644, 0o600):
        f = _secret_file(tmp_path, f"key-{mode:o}", key.hex(), mode)
        r = subprocess.run([sys.executable, "-m", "arbiter", *argv, "--signing-key", f], capture_output=True,
                           text=True, timeout=60, cwd=ROOT)
        assert r.returncode == 0, r.stderr
        assert key.hex() not in r.stderr + r.stdout
        out[mode] = [ln for ln in r.stderr.splitlines() if "warning" in ln]
    assert len(out[0o644]) == 1 and "readable by others" in out[0o644][0], out
    assert out[0o600] == []


# ----------------------------------------------------------------------------- Zenoh ACL


def _acl(*argv: str) -> dict:
    """docker/acl.py's output for ``argv``."""
    r = subprocess.run([sys.executable, str(ACL_SCRIPT), *argv], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def _router(tmp_path: Path, acl: dict, users: dict[str, str]):
    """A ``flipteam router --users --acl`` on a fresh port; credentials files by user name."""
    ep = free_endpoint()
    users_file = _secret_file(tmp_path, "users", "".join(f"{u}:{p}\n" for u, p in users.items()))
    acl_file = tmp_path / "acl.json"
    acl_file.write_text(json.dumps(acl))
    creds = {u: _secret_file(tmp_path, f"auth-{u}", f"{u}:{p}\n") for u, p in users.items()}
    router = start_router(["--listen", ep, "--users", users_file, "--acl", str(acl_file)], ep,
                          auth_file=next(iter(creds.values())))
    return router, ep, creds


def _router_stats(err: str) -> dict:
    line = next(ln for ln in err.splitlines() if ln.startswith("flipteam router: stats "))
    return json.loads(line[len("flipteam router: stats "):])


def test_acl_file_for_one_vehicle_is_the_generators():
    assert json.loads((ROOT / "docker" / "acl.json").read_text()) == _acl("1")
    two = _acl("--vehicles", "v1,v2")
    assert two["default_permission"] == "deny" and two["enabled"] is True
    users = {u for s in two["subjects"] for u in s["usernames"]}
    assert users == {"monitor", *(f"{r}-{v}" for r in ("arbiter", "operator", "autonomy") for v in ("v1", "v2"))}
    rules = {r["id"]: r for r in two["rules"]}
    for p in two["policies"]:  # a vehicle's identities get only rules about their own subtree
        if p["id"] != "monitor":
            v = p["id"].rsplit("-", 1)[1]
            assert all(k.startswith(f"flipteam/{v}/") for r in p["rules"] for k in rules[r]["key_exprs"]), p


def test_vehicles_are_apart_and_wrong_passwords_refused(tmp_path):
    users = {"monitor": "m-" + secrets.token_hex(8), "operator-v1": "o1-" + secrets.token_hex(8),
             "operator-v2": "o2-" + secrets.token_hex(8)}
    router, ep, creds = _router(tmp_path, _acl("--vehicles", "v1,v2"), users)
    try:
        bad = _secret_file(tmp_path, "bad", "operator-v1:" + users["operator-v2"] + "\n")
        stranger = _secret_file(tmp_path, "stranger", "mallory:" + users["operator-v1"] + "\n")
        for f in (bad, stranger):
            with pytest.raises(ZenohSetupError, match="credentials were refused"):
                open_session(ZenohOptions(mode="client", connect=(ep,), auth_file=f))
        sessions = {u: open_session(ZenohOptions(mode="client", connect=(ep,), auth_file=creds[u])) for u in users}
        try:
            seen: queue.Queue = queue.Queue()
            sub = sessions["monitor"].declare_subscriber(
                "flipteam/**", lambda smp: seen.put((str(smp.key_expr), smp.payload.to_bytes())))
            got = set()

            def put_until_seen(user, key, payload):
                end = time.monotonic() + 60
                while (key, payload) not in got:
                    assert time.monotonic() < end, f"{user}'s put on {key} never arrived"
                    sessions[user].put(key, payload)
                    try:
                        got.add(seen.get(timeout=0.05))
                    except queue.Empty:
                        pass
                    while not seen.empty():
                        got.add(seen.get())

            put_until_seen("operator-v2", "flipteam/v2/operator/intent", b"v2 by operator-v2")  # permitted
            sessions["operator-v2"].put("flipteam/v1/operator/intent", b"v1 by operator-v2")  # forbidden
            sessions["operator-v1"].put("flipteam/v1/operator/intent", b"v1 by operator-v1")
            put_until_seen("operator-v1", "flipteam/v1/operator/intent", b"v1 by operator-v1 again")
            # A fence for the forbidden put: the same session's next put (one transport, one
            # priority) reaches the monitor after it would have.
            put_until_seen("operator-v2", "flipteam/v2/operator/intent", b"v2 by operator-v2: fence")
            sub.undeclare()
        finally:
            for s in sessions.values():
                close_session(s)
    finally:
        rc, err = stop_checked(router)
    assert rc == 0, err
    # Dropped at the router, and counted there (not merely late).
    assert _router_stats(err)["acl_denied_by"] == {"operator-v2 put (ingress) flipteam/v1/operator/intent": 1}, err
    assert ("flipteam/v1/operator/intent", b"v1 by operator-v1") in got
    assert ("flipteam/v1/operator/intent", b"v1 by operator-v2") not in got


def test_only_the_operator_identity_commands_and_replays_are_refused(tmp_path):
    users = {u: f"{u}-" + secrets.token_hex(8) for u in ("arbiter-v1", "operator-v1", "monitor")}
    router, ep, creds = _router(tmp_path, json.loads((ROOT / "docker" / "acl.json").read_text()), users)
    st = None
    try:
        # No --episodes: the run goes on (and the diagnostics with it) until the replays are counted.
        st = Stack(tmp_path, "--policy", "state", "--seed", SEED, "--scenario", SCENARIO,
                   "--auth-file", creds["arbiter-v1"], router=ep,
                   operator_args=["--seed", SEED, "--scenario", SCENARIO, "--auth-file", creds["operator-v1"]])
        op = open_session(ZenohOptions(mode="client", connect=(ep,), auth_file=creds["operator-v1"]))
        try:
            with Refusals(ep, creds["monitor"]) as refused:
                mon = refused.session
                genuine: list[bytes] = []
                decisions: list[bytes] = []
                subs = [mon.declare_subscriber("flipteam/v1/operator/intent", lambda s: genuine.append(s.payload.to_bytes())),
                        mon.declare_subscriber("flipteam/v1/decision", lambda s: decisions.append(s.payload.to_bytes()))]
                wait_until(lambda: len(genuine) >= 10, 60, "10 genuine intents")
                # The healthchecks' identity sees both tokens and the state (docker/README.md).
                assert probe([ep], alive=["flipteam/v1/arbiter/alive", "flipteam/v1/operator/alive"],
                             sample=["flipteam/v1/state"], within=60, auth_file=creds["monitor"]) is None
                captured = genuine[:3]
                last = P.decode(genuine[-1])
                impostor = P.Outbox("v1", "operator-impostor")
                # The monitor identity (valid credentials, may subscribe only): a fresh override, a setpoint,
                # and replays of captured genuine intents. Dropped by the router.
                for _ in range(3):
                    mon.put("flipteam/v1/operator/intent", P.encode(impostor.make(
                        P.Intent, k=last.k, episode=last.episode, stamp=time.time(), intent="override", pi_H=1)))
                mon.put("flipteam/v1/operator/setpoint", P.encode(impostor.make(
                    P.Setpoint, k=last.k, episode=last.episode, stamp=time.time(), u=[5.0], source="operator")))
                for raw in captured:
                    mon.put("flipteam/v1/operator/intent", raw)
                # The operator identity may not publish what the arbiter publishes ...
                op.put("flipteam/v1/decision", b"forged decision")
                # ... and what it may publish, a replay, gets through the router to the Inbox, which refuses it.
                for raw in captured:
                    op.put("flipteam/v1/operator/intent", raw)
                refused.wait(lambda r: r.get("zenoh/duplicate", 0) + r.get("zenoh/out-of-order", 0) >= 3,
                             "the replays refused by the arbiter", arbiter=st.arbiter)
                st.wait_line(st.arbiter, "episode 3", 120)  # a few whole episodes to hold against the offline run
                for s in subs:
                    s.undeclare()
        finally:
            close_session(op)
    finally:
        if st is not None:
            st.stop()
        rc, err = stop_checked(router)
    assert st.arbiter.proc.returncode == 0, st.arbiter.tail()
    assert rc == 0, err
    assert not any(b"forged" in d for d in decisions)
    # Counted at the router: exactly the 7 puts of the monitor and the operator's forged decision;
    # the genuine run itself met no denial.
    counts = _router_stats(err)
    assert counts == {"acl_denied": 8, "acl_denied_by": {
        "monitor put (ingress) flipteam/v1/operator/intent": 6,
        "monitor put (ingress) flipteam/v1/operator/setpoint": 1,
        "operator-v1 put (ingress) flipteam/v1/decision": 1}}, counts
    assert "flipteam router: ACL denied monitor put (ingress) flipteam/v1/operator/intent" in err
    # Never reached the arbiter: no impostor sample in its recording; each captured intent arrived
    # twice (the operator's original and its replay), never a third time (the monitor's replay).
    samples = [r.event.payload for r in st.records() if isinstance(r.event, Sample)]
    assert not any(b"operator-impostor" in p for p in samples)
    assert [samples.count(raw) for raw in captured] == [2, 2, 2]
    stats = st.stats()["refused"]
    assert stats.get("zenoh/duplicate", 0) + stats.get("zenoh/out-of-order", 0) == 3, stats
    eps = _offline_check(st, st.stats()["episodes"])
    assert sum(len(e.override_steps) for e in eps) > 0  # the operator's overrides went through the router
