"""The console's fleet view (issue 26 section 3): the vehicles ranked by the value of the person's
attention each arbiter publishes with its decisions, the pending calls, and one key to turn to the
top vehicle.

The order is computed in one place (arbiter/tools/console/triage.py ``rank``, held here to its
rule); what the page shows is read from its DOM after every rendering (a MutationObserver of the
test's own, tests/support/console.py ``TRIAGE_SNAPSHOTS``) and compared with the values a Zenoh
session of the test's own received (``FleetWatch``), with the order written apart from the
console's (``triage_order``): in the real browser before a simulated arbiter publishing values
(ties, negative values, a vehicle without), and before real arbiters, plants and
``flipteam operator --fleet 3 --people 1``, at every decision of the run.
"""

from __future__ import annotations

import random
import socket
import time
from contextlib import ExitStack

import pytest

from arbiter.io.zenoh_session import ZenohOptions, session
from arbiter.tools.console.triage import SILENT, Triage, rank
from arbiter.tools.processes import Child, free_port
from arbiter.wire import protocol as P
from tests.support.console import (DASH, TRIAGE_SNAPSHOTS, ConsoleProcess, ConsoleStack, FleetWatch, NoBrowser,
                                   Reader, SimArbiter, fleet_snapshots, triage_mismatches, triage_order)
from tests.support.stack import wait_until
from tests.system.test_console_browser import browser  # noqa: F401 - the module's chromium, or a NoBrowser

DEADLINE = 60.0
# The top row when a key goes down, read by a listener of the test's own registered before the
# page's (the page turns to the row it shows, and the order moves at every decision).
KEYS = """(() => { window.__keys = []; document.addEventListener('keydown', (e) => {
  window.__keys.push({ key: e.key, rows: Array.from(document.querySelectorAll('#fleet tbody tr')).map((r) => r.dataset.vehicle) });
}, true); })();"""


# ---------------------------------------------------------------- the rule, pure


def test_rank_puts_the_largest_value_first_then_the_vehicles_without_ties_by_the_fleets_order():
    fleet = ["v1", "v2", "v3", "v10"]
    assert rank({"v1": 1.0, "v2": None, "v3": 5.0, "v10": 1.0}, fleet) == ["v3", "v1", "v10", "v2"]
    assert rank({"v1": -2.0, "v2": 0.0, "v3": None, "v10": -1.0}, fleet) == ["v2", "v10", "v1", "v3"]
    assert rank({}, fleet) == fleet  # no value anywhere (an arbiter that publishes none): the fleet's order
    assert rank({"v10": 0.5}, fleet) == ["v10", "v1", "v2", "v3"]  # v10 after v3 by place, not by string
    rng = random.Random(7)
    for _ in range(500):
        values = {v: rng.choice([None, -1.0, 0.0, 0.5, 2.0, rng.uniform(-3, 3)]) for v in fleet}
        assert rank(values, fleet) == triage_order(values, fleet)


def _decision(out: P.Outbox, k: int, *, regime="retain", authority="A", attention=None, stamp=100.0):
    pi = {"retain": (0, 0), "override": (1, 0), "handoff": (1, 1)}[regime]
    extra = {} if attention is None else {"attention": attention}
    return out.make(P.Decision, k=k, episode=1, stamp=stamp, pi_H=pi[0], pi_A=pi[1], regime=regime,
                    authority=authority, x_hat=[0.0, 0.0], **extra)


def test_triage_rows_calls_the_persons_queue_and_a_silent_arbiter():
    sent = []
    t = Triage(["v1", "v2", "v3"], sent.append)
    out = {v: P.Outbox(v, P.new_sender_id("arbiter")) for v in ("v1", "v2", "v3")}
    t.decision(_decision(out["v1"], 1, attention=1.0), 100.0)
    t.decision(_decision(out["v2"], 1, regime="override", attention=3.0, stamp=100.0), 100.0)
    t.decision(_decision(out["v2"], 2, regime="override", attention=2.5, stamp=100.1), 100.1)
    m = sent[-1]
    assert [r["vehicle"] for r in m["rows"]] == ["v2", "v1", "v3"]
    v2 = m["rows"][0]
    assert v2["calling"] and v2["since"] == 100.0 and v2["k"] == 2 and v2["attention"] == 2.5
    assert m["rows"][2]["episode"] is None and m["person"] is None  # no decision, no person yet
    # Under H an override regime is no call; a handoff under H neither.
    t.decision(_decision(out["v2"], 3, regime="handoff", authority="H", attention=2.5), 100.2)
    assert not sent[-1]["rows"][0]["calling"] and sent[-1]["rows"][0]["since"] is None
    pe = P.Outbox("v1", P.new_sender_id("person-p1"))
    person = pe.make(P.Person, k=1, episode=1, stamp=100.2, person="p1", fleet=["v1", "v2", "v3"],
                     activity="flying", holding="v1", attending="v1",
                     pending=[P.Request(vehicle="v3", since=99.5, value=None)])
    n = len(sent)
    t.person_state(person, 100.2)
    t.person_state(person, 100.25)  # another copy, nothing changed: not sent again
    assert len(sent) == n + 1
    rows = {r["vehicle"]: r for r in sent[-1]["rows"]}
    assert rows["v1"]["person"] == "flying" and rows["v3"]["pending"] == 1 and rows["v3"]["since"] == 99.5
    out_state = out["v3"].make(P.State, k=1, episode=1, stamp=100.2, authority="H", x_hat=[0.0, 0.0], t=0.1,
                               source="pilot")
    t.state(out_state)  # the safety pilot holds v3: shown at the next message
    # v1's arbiter silent for longer than SILENT: its value no longer ranks it.
    t.decision(_decision(out["v2"], 4, attention=0.5), 100.2 + SILENT + 0.1)
    m = sent[-1]
    assert [r["vehicle"] for r in m["rows"]] == ["v2", "v1", "v3"] and m["rows"][1]["silent"]
    assert m["rows"][1]["attention"] is None and m["person"] is None  # the person too is not heard
    assert m["rows"][2]["pilot"] and not m["rows"][0]["pilot"]


# ---------------------------------------------------------------- in the browser


def _page(browser, url):
    ctx = browser.new_context()
    ctx.add_init_script(TRIAGE_SNAPSHOTS)
    ctx.add_init_script(KEYS)
    pg = ctx.new_page()
    pg.goto(url)
    return ctx, pg


def _snaps(pg) -> list[dict]:
    return pg.evaluate("window.__snaps")


def _decisions_of(snaps: list[dict]) -> set:
    return {(v, int(e), int(k)) for sn in snaps for v, e, k, _, _ in sn["rows"] if e != ""}


def _checked(snaps: list[dict], reader: Reader, watch: FleetWatch) -> set:
    """The page's renderings and the fleet messages a page received, each held to the published
    values (the messages one decision at a time: one is sent at every decision); the decisions
    the messages showed."""
    messages = fleet_snapshots(reader.of("fleet"))
    bad = triage_mismatches(messages, watch, one_at_a_time=True) + triage_mismatches(snaps, watch)
    assert not bad, bad[:5]
    return _decisions_of(messages)


def _press(pg, key: str) -> list[str]:
    """Press ``key``; the rows as the page showed them when it went down."""
    n = pg.evaluate("window.__keys.length")
    pg.keyboard.press(key)
    return wait_until(lambda: pg.evaluate(f"window.__keys.length > {n} && window.__keys[{n}].rows"), DEADLINE,
                      f"the {key} key seen")


def _published_person(out: dict[str, P.Outbox], sim: SimArbiter, fleet, pending, holding=None):
    """The person's state on every vehicle's key (a sender per copy, as flipteam operator does)."""
    for v in fleet:
        msg = out[v].make(P.Person, k=0, episode=0, stamp=time.time(), person="p1", fleet=list(fleet),
                          activity="flying" if holding else "free", holding=holding, attending=holding,
                          pending=[P.Request(vehicle=w, since=s, value=a) for w, s, a in pending])
        sim.session.put(out[v].key_of(msg), P.encode(msg))


def test_the_fleet_view_shows_the_published_order_and_enter_turns_to_the_top(browser):
    """A simulated arbiter per vehicle of a 4-vehicle fleet publishes 40 rounds of decisions with
    values drawn from a few (ties), negative ones, v4 never one, some calling, and a person's state
    with its queue: every rendering shows the order of the published values and the person's
    queue; Enter turns the page to the top row's vehicle (its pilot), 3 to the third row's."""
    if isinstance(browser, NoBrowser):
        browser.new_context()  # fails with its one line
    fleet = ["v1", "v2", "v3", "v4"]
    sim = SimArbiter()
    con = ConsoleProcess(sim.endpoint, "--fleet", "4", "--page-timeout", "30")
    ctx = None
    try:
        with session(ZenohOptions(mode="peer", connect=(sim.endpoint,))) as s, ExitStack() as pages:
            watch = FleetWatch(s, fleet)
            ctx, pg = _page(browser, con.url)
            wait_until(lambda: pg.text_content("#vehicle") == "v1" and pg.is_visible("#fleet-view"), DEADLINE,
                       "the fleet view")
            reader = Reader(pages.enter_context(con.ws()))  # a second page, read-only: every message it gets
            wait_until(reader.hellos, DEADLINE, "the second page's hello")
            arb = {v: sim.sender(v) for v in fleet}
            person = {v: sim.sender(v, "person-p1") for v in fleet}
            rng = random.Random(26)
            last = {}
            for r in range(1, 41):
                calling = []
                for v in fleet:
                    a = None if v == "v4" else rng.choice([-1.0, 0.0, 1.25, 1.25, 3.5, rng.uniform(-2, 4)])
                    if r == 40:  # the last round: a tie at the top, below it v1, then v4 without a value
                        a = {"v1": 1.0, "v2": 2.0, "v3": 2.0, "v4": None}[v]
                    regime = rng.choice(["retain", "override", "handoff"])
                    extra = {} if a is None else {"attention": a}
                    pi = {"retain": (0, 0), "override": (1, 0), "handoff": (1, 1)}[regime]
                    sim.put(arb[v], P.Decision, k=r, episode=1, pi_H=pi[0], pi_A=pi[1], regime=regime,
                            authority="A", x_hat=[0.0, 0.0], **extra)
                    last[v] = a
                    if regime != "retain":
                        calling.append((v, time.time() - r * 0.01, a))
                    time.sleep(0.01)
                _published_person(person, sim, fleet, sorted(calling, key=lambda c: (c[2] is None, -(c[2] or 0))))
                time.sleep(0.02)
            wait_until(lambda: len(watch.decisions) == 4 * 40 and len(watch.persons) == 4 * 40, DEADLINE,
                       "every message at the test's own session")
            final = triage_order(last, fleet)
            wait_until(lambda: [r[0] for r in (_snaps(pg) or [{"rows": []}])[-1]["rows"]] == final
                       and all(r[2] == "40" for r in _snaps(pg)[-1]["rows"]), DEADLINE, "the last round shown")
            wait_until(lambda: len(reader.of("fleet")) >= 4 * 40, DEADLINE, "the second page's messages")
            assert not watch.refused
            snaps = _snaps(pg)
            shown = _checked(snaps, reader, watch)
            assert shown == set(watch.decisions)  # a message at every decision, none skipped
            assert snaps[-1] == fleet_snapshots(reader.of("fleet"))[-1:][0]  # the page shows the latest
            assert any(sn["pending"][2] for sn in snaps)  # the person's queue was shown
            assert pg.text_content("#fleet tbody tr:nth-child(4) td.attention") == DASH  # v4: none published
            # The one-key switch: Enter turns to the top row's vehicle (the page's attention switch).
            assert final == ["v2", "v3", "v1", "v4"], final
            rows = _press(pg, "Enter")
            assert rows == final
            wait_until(lambda: pg.text_content("#vehicle") == final[0] and con.lane(final[0])["pilot"], DEADLINE,
                       f"the page on {final[0]}, its pilot")
            assert not con.lane("v1")["pilot"]
            rows = _press(pg, "3")
            wait_until(lambda: pg.text_content("#vehicle") == rows[2] and con.lane(rows[2])["pilot"], DEADLINE,
                       f"the page on {rows[2]}")
            pg.click("#fleet tbody tr:nth-child(1)")
            wait_until(lambda: pg.text_content("#vehicle") == final[0], DEADLINE, "the click on the first row")
            watch.close()
    finally:
        if ctx is not None:
            ctx.close()
        con.stop()
        sim.close()


def test_the_persons_state_from_zenoh_is_validated_counted_and_said_once(browser):
    """A person's state from another sender while the person is heard, and a malformed one, on
    v2's person key: refused, counted (/status ``person_refused``), one log line per reason, and
    never shown."""
    if isinstance(browser, NoBrowser):
        browser.new_context()
    fleet = ["v1", "v2"]
    sim = SimArbiter()
    con = ConsoleProcess(sim.endpoint, "--fleet", "2", "--page-timeout", "30")
    ctx = None
    try:
        ctx, pg = _page(browser, con.url)
        wait_until(lambda: pg.is_visible("#fleet-view"), DEADLINE, "the fleet view")
        arb, person = sim.sender("v2"), {v: sim.sender(v, "person-p1") for v in fleet}
        forger = sim.sender("v2", "person-p9")

        def shown():
            sim.put(arb, P.Decision, k=1, episode=1, pi_H=1, pi_A=0, regime="override", authority="A",
                    x_hat=[0.0, 0.0], attention=1.0)
            _published_person(person, sim, fleet, [("v2", time.time(), 1.0)])
            return pg.get_attribute("#pending", "data-vehicles") == "v2"

        wait_until(shown, DEADLINE, "the person's queue shown")
        for _ in range(3):
            msg = forger.make(P.Person, k=0, episode=0, stamp=time.time(), person="p9", fleet=fleet,
                              activity="free", pending=[P.Request(vehicle="v1", since=time.time(), value=9.0)])
            sim.session.put(forger.key_of(msg), P.encode(msg))
            sim.session.put(P.VehicleKeys("v2").person, b'{"kind":"person","schema":1}')
        wait_until(lambda: con.lane("v2")["person_refused"] == {"foreign-sender": 3, "malformed": 3}, DEADLINE,
                   "the refusals counted")
        assert pg.get_attribute("#pending", "data-vehicles") == "v2"  # the forger's queue never shown
        for why in ("person foreign-sender", "person malformed"):
            assert sum(f"refused ({why})" in ln for ln in con.console.lines) == 1, con.console.lines
    finally:
        if ctx is not None:
            ctx.close()
        con.stop()
        sim.close()


# The theorem policy publishes no value of attention (no tables): the view ranks by the fleet's
# order; the optimal policy with the person aware (arbiter/core/attention.py) publishes one at every step.
LIVE = {"no-attention": ("--policy", "theorem", "--person", "none"),
        "attention": ("--policy", "optimal", "--person", "aware")}


@pytest.mark.parametrize("arbiter", list(LIVE))
def test_live_the_fleet_views_order_matches_the_published_values_at_every_decision(tmp_path, browser, arbiter):
    """``flipteam arbiter --fleet 3``, a plant each on the wall clock, and ``flipteam operator
    --fleet 3 --people 1`` answering: over 200 decisions of each vehicle the page's order is, at
    every decision, the order of the values the arbiters published (the fleet's order where they
    publish none), each row's attention the published one, the pending calls the person's queue;
    Enter turns the page to the top row's vehicle."""
    if isinstance(browser, NoBrowser):
        browser.new_context()
    print(live_run(tmp_path, browser, LIVE[arbiter], values=arbiter == "attention"))


def live_run(tmp_path, browser, arbiter_args, *, values: bool, n: int = 3, per_vehicle: int = 200,
             max_age: float = 2.0) -> str:
    """The live run of n vehicles and one simulated person, held as the test says; its account.
    ``max_age``: the test's own Inbox's (the console's is 2 s)."""
    fleet = [f"v{i}" for i in range(1, n + 1)]
    # Peers connected to the arbiter's listener do not route to each other (docs/console.md): the
    # console and the test's session listen too, and the person connects to all three.
    mine, console = (f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}" for _ in range(2))
    cs = ConsoleStack(tmp_path, "--page-timeout", "1", "--listen", console, fleet=n,
                      arbiter_args=(*arbiter_args, "--operator-timeout", "2"))
    op = ctx = None
    try:
        with session(ZenohOptions(mode="peer", connect=(cs.stack.endpoint,), listen=(mine,))) as s, ExitStack() as pages:
            watch = FleetWatch(s, fleet, max_age)
            op = Child("operator", ["operator", "--fleet", str(n), "--people", "1", "--switch-time", "0.5",
                                    "--lease-ms", "1000", *(a for ep in (cs.stack.endpoint, mine, console)
                                                            for a in ("--connect", ep))])
            wait_until(lambda: watch.persons or (op.proc.poll() is not None and op.tail(5)), DEADLINE,
                       "the person's state")
            assert op.proc.poll() is None, op.tail(5)
            ctx, pg = _page(browser, cs.url)
            wait_until(lambda: "another operator" in (pg.text_content("#role") or ""), DEADLINE,
                       "the page read-only: the simulated person flies")
            ws = pages.enter_context(cs.ws())
            reader = Reader(ws)  # a second page: every message it gets

            def run_long_enough():
                fl = reader.of("fleet")
                per = {v: {(r["episode"], r["k"]) for m in fl for r in m["rows"] if r["vehicle"] == v} for v in fleet}
                return (all(len(p) >= per_vehicle for p in per.values())
                        and any(sn["pending"][2] for sn in _snaps(pg)))
            wait_until(run_long_enough, 4 * DEADLINE, f"{per_vehicle} decisions of each vehicle and a pending call shown",
                       poll=1.0)
            ws.close()
            shown = {(r["vehicle"], r["episode"], r["k"]) for m in reader.of("fleet") for r in m["rows"]
                     if r["episode"] is not None}
            wait_until(lambda: shown <= set(watch.decisions), DEADLINE, "the decisions shown at the test's session")
            got = []  # the renderings until now, once the test's session has their decisions
            wait_until(lambda: got.append(_snaps(pg)) or _decisions_of(got[-1]) <= set(watch.decisions), DEADLINE,
                       "the decisions the page showed at the test's session")
            watch.close()  # what it holds stays as it is from here
            assert not watch.refused, watch.refused[:3]
            snaps = got[-1]
            shown = _checked(snaps, reader, watch)
            # At every decision: each vehicle's decisions between the first and the last shown were shown.
            for v in fleet:
                its = sorted((e, k) for w, e, k in shown if w == v)
                published = {(e, k) for w, e, k in watch.decisions if w == v and its[0] <= (e, k) <= its[-1]}
                assert published == set(its), (v, sorted(published - set(its))[:5])
            attention = sum(a is not None for a in watch.decisions.values())
            if values:  # values published, and an order they changed shown
                assert attention == len(watch.decisions), (attention, len(watch.decisions))
                assert any([r[0] for r in sn["rows"]] != fleet for sn in snaps)
            else:
                assert attention == 0
            rows = _press(pg, "Enter")
            wait_until(lambda: pg.text_content("#vehicle") == rows[0], DEADLINE, f"the page on {rows[0]}")
            return (f"{n} vehicles: {len(snaps)} renderings, {len(shown)} decisions sent, {attention} published "
                    f"with a value, {sum(bool(sn['pending'][2]) for sn in snaps)} renderings with a pending call, "
                    f"{sum([r[0] for r in sn['rows']] != fleet for sn in snaps)} in another order than the fleet's")
    finally:
        if ctx is not None:
            ctx.close()
        if op is not None:
            op.stop()
        cs.stop()
