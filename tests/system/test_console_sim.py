"""``flipteam console`` before a simulated arbiter: a Zenoh session of the test's own (listening
on loopback, the console connected to it) publishes what no arbiter would, or as fast as none
would. Forged senders and an x_hat of the wrong length are refused on the Zenoh side and counted;
another operator's token makes the page read-only; a flood of selects runs one Zenoh query at a
time; a page that never reads has its messages dropped at QUEUE and counted; a lapsed page stays
read-only when it turns to another vehicle and back."""

from __future__ import annotations

import itertools

import pytest

from arbiter.wire import protocol as P
from arbiter.tools.console.bridge import QUEUE
from tests.support.console import ConsoleProcess, Reader, SimArbiter, hello
from tests.support.stack import wait_until

DEADLINE = 60.0
FLEET = ("--fleet", "2")
_episodes = itertools.count(100)  # each test its own episode numbers: nothing carries over


@pytest.fixture(scope="module")
def sim():
    s = SimArbiter()
    s.arbiters = {v: s.sender(v) for v in ("v1", "v2")}  # the one arbiter the console pins, per vehicle
    try:
        yield s
    finally:
        s.close()


@pytest.fixture(scope="module")
def con(sim):
    # A long page timeout: these pages are scripts that report only when the test says so.
    c = ConsoleProcess(sim.endpoint, *FLEET, "--page-timeout", "30")
    try:
        yield c
    finally:
        c.stop()


def _shown(sim, con, reader, vehicle="v1", episode=None):
    """Publish the vehicle's arbiter's states until the page shows one (the console's session is
    connected, the arbiter pinned and heard just now); returns the episode used."""
    episode = next(_episodes) if episode is None else episode
    arb = sim.arbiters[vehicle]
    wait_until(lambda: sim.state(arb, k=1, episode=episode) and any(
        m["data"]["episode"] == episode and m["data"]["sender"] == arb.sender for m in reader.of("state")),
        DEADLINE, f"{vehicle}'s states on the page")
    return episode


def _refused(con, vehicle, why):
    return con.lane(vehicle)["zenoh_refused"].get(why, 0)


def _no_pilot(con):
    wait_until(lambda: not any(con.lane(v)["pilot"] for v in ("v1", "v2")), DEADLINE, "no pilot left")


def test_forged_samples_are_refused_and_counted(sim, con):
    _no_pilot(con)
    with con.ws() as ws:
        page = Reader(ws)
        e = _shown(sim, con, page)
        before = _refused(con, "v1", "foreign-sender")
        # Another arbiter's id (the pinned one is heard), and peers of other roles.
        forgers = [sim.sender("v1", role) for role in ("arbiter", "operator", "monitor")]
        for f in forgers:
            sim.decision(f, k=2, episode=e, x_hat=(9.0, 9.0))
            sim.state(f, k=2, episode=e, x_hat=(9.0, 9.0))
        wait_until(lambda: _refused(con, "v1", "foreign-sender") == before + 2 * len(forgers), DEADLINE,
                   "the forgeries counted")
        sim.state(sim.arbiters["v1"], k=3, episode=e)
        wait_until(lambda: any(m["data"]["k"] == 3 and m["data"]["episode"] == e for m in page.of("state")),
                   DEADLINE, "the arbiter's next state shown")
        forged = {f.sender for f in forgers}
        assert not [m for m in page.messages if m.get("data", {}).get("sender") in forged]
        assert con.lane("v1")["arbiter"] == sim.arbiters["v1"].sender


def test_an_x_hat_of_the_wrong_length_is_refused_and_the_next_state_shown(sim, con):
    """A schema-valid Decision and State with an x_hat of 3 (the scenario's is 2): refused and
    counted; the state after them, whose applied setpoint looks that decision up, is shown."""
    _no_pilot(con)
    with con.ws() as ws:
        page = Reader(ws)
        e = _shown(sim, con, page)
        arb = sim.arbiters["v1"]
        before = _refused(con, "v1", "x_hat-length")
        sim.decision(arb, k=2, episode=e, x_hat=(1.0, 2.0, 3.0))
        sim.state(arb, k=2, episode=e, x_hat=(1.0, 2.0, 3.0))
        wait_until(lambda: _refused(con, "v1", "x_hat-length") == before + 2, DEADLINE, "the bad x_hat counted")
        sim.state(arb, k=3, episode=e, x_hat=(0.5, 0.0))
        wait_until(lambda: any(m["data"]["k"] == 3 and m["data"]["episode"] == e for m in page.of("state")),
                   DEADLINE, "the good state after the bad ones shown")
        assert not [m for m in page.of("state") + page.of("decision") if len(m["data"]["x_hat"]) != 2]
        # The state and its "applied" are two WebSocket messages: the page reads the second after the first.
        applied = wait_until(lambda: [m for m in page.of("applied") if m["episode"] == e and m["k"] == 2],
                             DEADLINE, "the applied setpoint of step 2 shown")
        assert applied[0]["u"] is None  # the bad decision was never kept


def test_another_operators_token_makes_the_page_read_only(sim, con):
    """A Zenoh session of the test's own declares v2's operator liveliness token (docs/wire.md),
    as a second console or operator_sim would: the console's page on v2 is read-only, says why,
    and its inputs are refused and counted; once the token goes, a page flies v2."""
    _no_pilot(con)
    with con.ws(query="?vehicle=v2") as ws:  # the console's session connected to the test's
        _shown(sim, con, Reader(ws), "v2")
    _no_pilot(con)
    token = sim.session.liveliness().declare_token(P.VehicleKeys("v2").operator_alive)
    try:
        with con.ws(query="?vehicle=v2") as ws:
            h = hello(ws)
            assert h["role"] == "viewer" and "another operator" in h["why"], h
            before = con.status()["refused"]["read-only"]
            ws.send('{"type":"input","hold":true,"u":1.0}')
            wait_until(lambda: con.status()["refused"]["read-only"] == before + 1, DEADLINE, "the refusal counted")
            assert not con.lane("v2")["pilot"] and not con.lane("v2")["answering"]
    finally:
        token.undeclare()

    def flies():
        _no_pilot(con)
        with con.ws(query="?vehicle=v2") as ws:
            return hello(ws)["role"] == "pilot"

    wait_until(flies, DEADLINE, "a page flying v2 once the other operator's token went")


def test_a_flood_of_selects_runs_one_query_at_a_time_and_the_latest_wins(sim):
    """400 selects at once, v2 and v1 in turn, then v2: one Zenoh query at a time (the console's
    own, fresh: its peak of queries in flight is this page's), the selects replaced while one
    is answered counted ``superseded``, and the page ends on the vehicle chosen last."""
    c = ConsoleProcess(sim.endpoint, *FLEET, "--page-timeout", "30")
    try:
        with c.ws() as ws:
            assert hello(ws)["role"] == "pilot"
            before = c.status()
            n = 400
            for i in range(n):
                ws.send(f'{{"type":"select","vehicle":"{"v2" if i % 2 == 0 else "v1"}"}}')
            ws.send('{"type":"select","vehicle":"v2"}')
            ws.send("the marker after them")  # malformed: counted once the receive loop read them all
            wait_until(lambda: c.status()["refused"]["malformed"] == 1, DEADLINE, "the selects read")
            wait_until(lambda: c.status()["queries"]["in_flight"] == 0 and c.lane("v2")["pilot"], DEADLINE,
                       "the page on v2, no query left")
            st = c.status()
            assert st["queries"]["peak"] == 1
            assert st["refused"]["superseded"] >= 1
            turns = st["counters"]["selections"] - before["counters"]["selections"]
            assert 1 <= turns < n // 2
            assert not c.lane("v1")["pilot"]
            page = Reader(ws)
            sim.state(sim.arbiters["v2"], k=1, episode=next(_episodes))  # the page is there, on v2
            wait_until(lambda: page.hellos() or page.of("state"), DEADLINE, "the page still served")
    finally:
        c.stop()


def test_a_page_that_never_reads_has_its_messages_dropped_and_counted(sim, con):
    """A page that reads nothing: once the socket's buffers are full the console queues at most
    QUEUE messages for it, drops the oldest beyond and counts them; another page is served
    meanwhile."""
    _no_pilot(con)
    with con.ws() as ws:
        e = _shown(sim, con, Reader(ws))  # the console's session hears v1's arbiter
    before = con.status()["counters"]["dropped"]
    deaf = con.deaf_page()
    try:
        with con.ws(query="?vehicle=v2") as ws:
            page = Reader(ws)
            arb = sim.arbiters["v1"]

            def flood():
                for _ in range(1000):
                    sim.state(arb, k=1, episode=e)
                return con.status()["counters"]["dropped"] > before

            wait_until(flood, 2 * DEADLINE, "page messages dropped", poll=0)
            assert con.status()["queued"] == QUEUE  # the deaf page's queue: full, not longer
            _shown(sim, con, page, "v2")  # the other page is served meanwhile
    finally:
        deaf.close()


def test_a_lapsed_page_stays_read_only_when_it_turns(sim):
    """A pilot page silent for --page-timeout lapses; turning it to v2 and back to v1 does not
    make it a pilot again (its person may have walked away): a new page (a reload) flies."""
    c = ConsoleProcess(sim.endpoint, *FLEET, "--page-timeout", "0.5")
    try:
        with c.ws() as ws:
            page = Reader(ws)
            wait_until(lambda: page.hellos(), DEADLINE, "the hello")
            assert page.hellos()[0]["role"] == "pilot"
            # It never reports: it lapses.
            wait_until(lambda: any(h["role"] == "lapsed" for h in page.hellos()), DEADLINE, "the page lapsed")
            for v in ("v2", "v1"):
                ws.send(f'{{"type":"select","vehicle":"{v}"}}')
                wait_until(lambda: page.hellos()[-1]["vehicle"] == v, DEADLINE, f"the page turned to {v}")
                h = page.hellos()[-1]
                assert h["role"] == "lapsed" and "reload" in h["why"], h
                assert not c.lane(v)["pilot"]
            with c.ws() as reloaded:
                assert hello(reloaded)["role"] == "pilot"
    finally:
        c.stop()
