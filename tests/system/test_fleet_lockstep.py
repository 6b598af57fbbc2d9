"""One person, many vehicles, live equals offline episode by episode (issue 26): N lockstep plants,
the arbiter(s) with ``--fleet N --board N --person aware|blind`` (each step decided on the fleet's
lockstep board), the lockstep simulated person (``flipteam operator --fleet N --people 1
--lockstep``), all real processes through real Zenoh. Each fleet-episode's live cost, per vehicle,
equals :func:`arbiter.evaluation.fleet.simulate_fleet_loop`'s on the same x_1 and override draws (to
the float32 telemetry's tolerance, as the single-vehicle test_live_loop_agrees_with_the_offline_
evaluation), with the same switches and contention; authority H is never on two vehicles; every
recording replays identical (``flipteam replay``)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from arbiter.io.recording import read
from arbiter.io.scenario_file import load
from arbiter.tools.fleet_demo import compare_fleet, run_fleet
from arbiter.tools.processes import free_ports
from arbiter.wire import protocol as P
from tests.support.processes import flipteam_command

SCENARIO = "quadrotor-altitude"  # with aware and S = 0 its third fleet-episode hands back and takes again


def assert_live_equals_offline(result: dict) -> None:
    for r in result["fleet_episodes"]:
        where = f"fleet-episode {r['episode']}: {r}"
        assert r["max_abs_dJ"] < 1e-3, where  # the float32 telemetry on the wire, as one vehicle's test
        assert r["live_switches"] == r["offline_switches"], where
        assert r["live_contention"] == r["offline_contention"], where
        assert r["live_human"] == pytest.approx(r["offline_human"]), where
        assert r["failsafes"] == 0 and r["offline_H_count"] <= 1, where


def assert_one_vehicle_at_a_time(dirs: list[Path]) -> int:
    """Authority H never on two vehicles at the same step, from the arbiters' own recordings (the
    published state of step k carries alpha_k; in lockstep the step is the time: the vehicles'
    states of one step are published at different instants, a few ms apart across processes);
    the number of steps under H."""
    held: dict = {}
    for d in dirs:
        _, records, cut = read(d)
        assert cut is None
        for r in records:
            for a in r.actions:
                if type(a).__name__ == "Publish" and a.key == f"flipteam/{d.name}/state":
                    s = P.decode(a.payload)
                    if s.authority == "H":
                        held.setdefault((s.episode, s.k), []).append(d.name)
    two = {step: vs for step, vs in held.items() if len(vs) > 1}
    assert not two, f"authority H on two vehicles at (episode, k): {two}"
    assert held
    return len(held)


def assert_decided_on_whole_boards(d: Path, fleet: list[str]) -> int:
    """Each decision of the vehicle came after the requests of every other vehicle of that step."""
    _, records, _ = read(d)
    seen: set = set()
    decisions = 0
    for r in records:
        if type(r.event).__name__ == "Sample" and r.event.key.endswith("/request"):
            m = P.decode(r.event.payload)
            seen.add((m.vehicle, m.episode, m.k))
        for a in r.actions:
            if type(a).__name__ == "Publish" and a.key.endswith("/decision"):
                m = P.decode(a.payload)
                missing = [v for v in fleet if v != d.name and (v, m.episode, m.k) not in seen]
                assert not missing, f"{d.name} decided episode {m.episode} step {m.k} without {missing}'s request"
                decisions += 1
    return decisions


def episodes_of(d: Path) -> list:
    """The episodes' summaries in a vehicle's recording."""
    _, records, _ = read(d)
    return [P.decode(a.payload) for r in records for a in r.actions
            if type(a).__name__ == "Publish" and a.key == f"flipteam/{d.name}/episode"]


def replay_identical(d: Path) -> None:
    r = subprocess.run([*flipteam_command(), "replay", str(d)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "identical" in r.stdout, (r.stdout, r.stderr)


@pytest.mark.parametrize("rule,switch", [("aware", 0.0), ("blind", 0.2)])
def test_a_live_fleet_of_one_person_equals_the_offline_fleet_episode_by_episode(tmp_path, rule, switch):
    n, episodes, seed = 4, 4, 0
    live = run_fleet(n, episodes, SCENARIO, seed, rule, switch, "state", tmp_path / "rec", timeout=900)
    assert all(len(eps) == episodes for eps in live), [len(e) for e in live]
    result = compare_fleet(live, load(SCENARIO), seed, rule, switch, "state")
    assert_live_equals_offline(result)
    dirs = [tmp_path / "rec" / f"v{i}" for i in range(1, n + 1)]
    held = assert_one_vehicle_at_a_time(dirs)
    fleet = [d.name for d in dirs]
    assert all(assert_decided_on_whole_boards(d, fleet) == episodes * 30 for d in dirs)
    for d in dirs:
        replay_identical(d)
    rows = result["fleet_episodes"]
    switches, contention = sum(sum(r["live_switches"]) for r in rows), sum(sum(r["live_contention"]) for r in rows)
    if rule == "aware":
        assert switches > 2 * episodes  # a hand-back and a take elsewhere within an episode: the rule did work
    else:
        assert contention > 0  # blind calls a busy person
    print(f"\n{rule}: {n} vehicles x {episodes} fleet-episodes, max |live J - offline J| {result['max_abs_dJ']:.1e}, "
          f"{switches} switches, {contention} contention, {held} steps under H")


def test_the_board_across_two_arbiter_processes_through_a_router(tmp_path):
    """v1-v2 served by one arbiter process and v3-v4 by another (``--fleet 2 --fleet-start 3``, its
    --seed 2 so that vehicle j draws from seed + j as in one process), all Zenoh clients of a router:
    the board crosses the processes and live still equals offline."""
    from tests.support.processes import free_endpoint, start_router
    from tests.support.stack import fly_split_fleet

    n, episodes, seed, rule = 4, 3, 0, "aware"
    router_ep = free_endpoint()
    router = start_router(["--listen", router_ep, "--quiet"], router_ep)
    zenoh = ["--mode", "client", "--connect", router_ep]
    bases = [free_ports(2), free_ports(2)]
    rec = tmp_path / "rec"
    fly_split_fleet([["arbiter", "--fleet", "2", "--fleet-start", str(1 + 2 * j), "--board", str(n), "--person", rule,
                      "--switch-time", "0", "--mavlink", f"udpin:127.0.0.1:{base}", *zenoh, "--reset-vehicle",
                      "--seed", str(seed + 2 * j), "--await-operator", "30", "--episodes", str(episodes),
                      "--operator-timeout", "2", "--policy", "state", "--scenario", SCENARIO,
                      "--record", str(rec / f"p{j + 1}")] for j, base in enumerate(bases)],
                    ["operator", "--fleet", str(n), "--people", "1", "--lockstep", "--switch-time", "0",
                     "--scenario", SCENARIO, *zenoh, "--seed", str(seed), "--quiet"], bases, 2, router)
    dirs = [rec / f"p{1 + (i - 1) // 2}" / f"v{i}" for i in range(1, n + 1)]
    live = [episodes_of(d) for d in dirs]
    result = compare_fleet(live, load(SCENARIO), seed, rule, 0.0, "state")
    assert result["episodes"] == episodes
    assert_live_equals_offline(result)
    assert_one_vehicle_at_a_time(dirs)
    fleet = [d.name for d in dirs]
    for d in dirs:
        assert assert_decided_on_whole_boards(d, fleet) == episodes * 30
        replay_identical(d)
    print(f"\ntwo processes: {n} vehicles x {episodes} fleet-episodes, max |dJ| {result['max_abs_dJ']:.1e}")


def test_flipteam_demo_prints_the_live_fleet_beside_the_offline_one_and_refuses_bad_flags():
    import json

    r = subprocess.run([*flipteam_command(), "demo", "--vehicles", "2", "--people", "1", "--person", "blind",
                        "--episodes", "2", "--json"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["vehicles"] == 2 and doc["person"] == "blind" and len(doc["fleet_episodes"]) == 2
    assert_live_equals_offline(doc)
    for bad, says in ((["demo", "--vehicles", "2", "--people", "2"], "--people 2"),
                      (["demo", "--person", "aware"], "--person needs"),
                      (["demo", "--vehicles", "2", "--policy", "theorem"], "one table policy"),
                      (["demo", "--vehicles", "2", "--realtime"], "not with"),
                      (["arbiter", "--switch-time", "1"], "needs --board"),
                      (["arbiter", "--board", "2", "--fleet", "3", "--person", "aware"], "not all in v1..v2"),
                      (["arbiter", "--board", "2", "--person", "aware", "--policy", "theorem"], "table policy"),
                      (["operator", "--lockstep"], "--lockstep needs --people 1"),
                      (["operator", "--fleet", "2", "--people", "1", "--lockstep", "--response-delay", "1"],
                       "not with --response-delay")):
        r = subprocess.run([*flipteam_command(), *bad], capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and says in r.stderr and r.stderr.count("\n") == 1, (bad, r.stderr)


def test_the_acl_carries_the_board_between_the_arbiters_and_refuses_a_forged_request(tmp_path):
    """Through a router with docker/acl.py --vehicles v1,v2 --person p1: arbiter-v1 and arbiter-v2
    (one process each) exchange their requests, the person-p1 process answers, live equals offline;
    operator-v1's put of a request on flipteam/v2/request is dropped at the router and counted."""
    import secrets
    import time

    from arbiter.io.zenoh_session import ZenohOptions, close_session, open_session
    from tests.support.stack import fly_split_fleet
    from tests.system.test_security import _acl, _router, _router_stats

    n, episodes, seed, rule = 2, 2, 0, "aware"
    users = {u: f"{u}-" + secrets.token_hex(8) for u in ("arbiter-v1", "arbiter-v2", "person-p1", "operator-v1")}
    router, ep, creds = _router(tmp_path, _acl("--vehicles", "v1,v2", "--person", "p1"), users)
    forger = open_session(ZenohOptions(mode="client", connect=(ep,), auth_file=creds["operator-v1"]))
    raw, key = None, "flipteam/v2/request"
    try:
        raw = P.encode(P.StepRequest(vehicle="v2", sender="forger-1", seq=1, k=1, episode=1, stamp=time.time(),
                                     authority="A", regime="handoff", value=1e9, saving=1e9))
        forger.put(key, raw)  # before any arbiter: would be stale anyway; the router must drop it
        bases = [free_ports(1), free_ports(1)]
        rec = tmp_path / "rec"
        rc, err = fly_split_fleet([["arbiter", "--fleet", "1", "--fleet-start", str(1 + j), "--board", str(n), "--person", rule,
                          "--mavlink", f"udpin:127.0.0.1:{base}", "--mode", "client", "--connect", ep,
                          "--auth-file", creds[f"arbiter-v{j + 1}"], "--reset-vehicle", "--seed", str(seed + j),
                          "--await-operator", "30", "--episodes", str(episodes), "--operator-timeout", "2",
                          "--policy", "state", "--scenario", SCENARIO, "--record", str(rec / f"p{j + 1}")]
                         for j, base in enumerate(bases)],
                        ["operator", "--fleet", str(n), "--people", "1", "--lockstep", "--scenario", SCENARIO,
                         "--mode", "client", "--connect", ep, "--auth-file", creds["person-p1"], "--seed", str(seed),
                         "--quiet"], bases, 1, router)
    finally:
        close_session(forger)
    assert rc == 0, err
    dirs = [rec / f"p{i}" / f"v{i}" for i in range(1, n + 1)]
    live = [episodes_of(d) for d in dirs]
    assert_live_equals_offline(compare_fleet(live, load(SCENARIO), seed, rule, 0.0, "state"))
    assert_one_vehicle_at_a_time(dirs)
    assert all(assert_decided_on_whole_boards(d, ["v1", "v2"]) == episodes * 30 for d in dirs)
    assert _router_stats(err)["acl_denied_by"] == {"operator-v1 put (ingress) flipteam/v2/request": 1}, err
