"""One person, many vehicles, live (issue 26): ``flipteam arbiter --fleet N --person aware|blind``, a
lockstep plant per vehicle and one simulated person (``flipteam operator --fleet N --people 1``), all
real processes through real Zenoh. The hard invariant, read from the arbiters' own recordings: never
authority H on two vehicles of the person at the same time; each decision carries the value of the
person's attention; each recording replays identically."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest

from arbiter.io.recording import read
from arbiter.service.replay import replay
from arbiter.wire import protocol as P
from arbiter.tools.processes import free_port, free_ports
from tests.support.stack import fly_fleet, fly_split_fleet

OVERRIDE_PRONE = Path(__file__).parents[1] / "scenarios" / "override-prone.toml"  # many calls: contention


def held_intervals(records, vehicle: str) -> list[tuple[float, float]]:
    """The arbiter's times [start, end) during which ``vehicle`` was under authority H: from each
    published state (alpha_k at step k, the time of its decision) to the vehicle's next state."""
    states = [(r.event.now, P.decode(a.payload)) for r in records for a in r.actions
              if type(a).__name__ == "Publish" and a.key == f"flipteam/{vehicle}/state"]
    intervals, start = [], None
    for now, s in states:
        if s.authority == "H" and start is None:
            start = now
        elif s.authority == "A" and start is not None:
            intervals.append((start, now))
            start = None
    if start is not None:
        intervals.append((start, states[-1][0]))
    return intervals


@pytest.mark.parametrize("person", ["aware", "blind"])
def test_one_person_never_holds_two_vehicles_of_a_live_fleet(tmp_path, person):
    n, episodes = 10, 4
    base = free_ports(n)
    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    rec = tmp_path / "fleet"
    _, stats = fly_fleet(["--fleet", str(n), "--mavlink", f"udpin:127.0.0.1:{base}", "--listen", endpoint,
                          "--reset-vehicle", "--await-operator", "20", "--episodes", str(episodes),
                          "--operator-timeout", "2", "--policy", "state", "--scenario", str(OVERRIDE_PRONE),
                          "--person", person, "--record", str(rec)],
                         [("person", ["operator", "--fleet", str(n), "--people", "1", "--switch-time", "0.05",
                                      "--connect", endpoint, "--seed", "3", "--quiet"])], n, base, 600)
    assert sorted(s["vehicle"] for s in stats) == sorted(f"v{i}" for i in range(1, n + 1))
    assert all(s["episodes"] == episodes for s in stats), stats
    held, attention = [], 0
    for i in range(1, n + 1):
        header, records, cut = read(rec / f"v{i}")
        assert cut is None and header.config.person == person
        decisions = [P.decode(a.payload) for r in records for a in r.actions
                     if type(a).__name__ == "Publish" and a.key == f"flipteam/v{i}/decision"]
        assert decisions and all(isinstance(d.attention, float) for d in decisions)
        attention += len(decisions)
        held += [(start, end, f"v{i}") for start, end in held_intervals(records, f"v{i}")]
        result = replay(rec / f"v{i}")
        assert result.difference is None and result.actions > 0, result
    held.sort()
    assert len({v for _, _, v in held}) >= 2, held  # the person flew several vehicles in turn
    end, last = held[0][1], held[0][2]
    for start, stop, vehicle in held[1:]:  # sorted by start: each must begin after every earlier one ended
        assert start >= end, f"authority H on {last} until {end:.3f} and on {vehicle} from {start:.3f}"
        if stop > end:
            end, last = stop, vehicle
    print(f"\n{person}: {n} vehicles x {episodes} episodes, {attention} decisions with a value, "
          f"{len(held)} holds on {len({v for _, _, v in held})} vehicles; refused "
          f"{sum(s.get('refused', {}).get('person/busy-elsewhere', 0) for s in stats)} takeovers")


def test_one_person_for_vehicles_served_by_two_arbiter_processes_through_a_router(tmp_path):
    """Issue 27 section 2 with issue 26: vehicles v1-v3 served by one arbiter process and v4-v6 by
    another (``--fleet 3 --fleet-start 4``), both Zenoh clients of a router, and one simulated person
    for all six: the person's state reaches both processes through the router, and authority H is
    never on two vehicles at once across them."""
    from tests.support.processes import free_endpoint, start_router

    n, episodes = 3, 12
    router_ep = free_endpoint()
    router = start_router(["--listen", router_ep, "--quiet"], router_ep)
    bases = [free_ports(n), free_ports(n)]
    rec = tmp_path / "fleet"
    zenoh = ["--mode", "client", "--connect", router_ep]
    fly_split_fleet([["arbiter", "--fleet", str(n), "--fleet-start", str(1 + n * j), "--mavlink", f"udpin:127.0.0.1:{base}",
                      *zenoh, "--reset-vehicle", "--await-operator", "30", "--episodes", str(episodes),
                      "--operator-timeout", "2", "--policy", "state", "--scenario", str(OVERRIDE_PRONE), "--person",
                      "aware", "--record", str(rec / f"p{j + 1}")] for j, base in enumerate(bases)],
                    ["operator", "--fleet", str(2 * n), "--people", "1", "--switch-time", "0.05", *zenoh, "--seed", "4",
                     "--quiet"], bases, n, router)
    held, elsewhere = [], [set(), set()]  # the vehicles each process's cores saw the person hold
    for j in range(2):
        for i in range(1 + n * j, 1 + n * (j + 1)):
            header, records, cut = read(rec / f"p{j + 1}" / f"v{i}")
            assert cut is None and header.config.person == "aware"
            persons = [P.decode(r.event.payload) for r in records
                       if type(r.event).__name__ == "Sample" and r.event.key == f"flipteam/v{i}/person"]
            assert persons, f"v{i}: no person's state reached its arbiter"
            elsewhere[j] |= {m.holding for m in persons if m.holding is not None} - {f"v{i}"}
            held += [(start, end, f"v{i}") for start, end in held_intervals(records, f"v{i}")]
            assert replay(rec / f"p{j + 1}" / f"v{i}").difference is None
    held.sort()
    assert held
    theirs = [{f"v{i}" for i in range(1 + n * (1 - j), 1 + n * (2 - j))} for j in range(2)]
    # the person's state crossed the router: a process's cores saw the person hold the other's vehicles
    assert elsewhere[0] & theirs[0] or elsewhere[1] & theirs[1], elsewhere
    end, last = held[0][1], held[0][2]
    for start, stop, vehicle in held[1:]:
        assert start >= end, f"authority H on {last} until {end:.3f} and on {vehicle} from {start:.3f}"
        if stop > end:
            end, last = stop, vehicle
    print(f"\ntwo processes: {2 * n} vehicles x {episodes} episodes, {len(held)} holds on "
          f"{len({v for _, _, v in held})} vehicles")
