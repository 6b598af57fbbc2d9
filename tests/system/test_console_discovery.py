"""``flipteam console --discover`` (issue 27 section 2): one console serves every vehicle of every
arbiter its Zenoh session reaches, by the liveliness of ``flipteam/*/arbiter/alive``.

Live: two real ``flipteam arbiter`` processes serving v1, v2 and v3, v4, each a Zenoh client of a
real ``flipteam router``, a plant per vehicle on the wall clock, and a console connected to the
router with ``--discover`` (started after the arbiters: their tokens come from the subscriber's
history), in headless Chromium: the page lists v1..v4, and v9 whose token the test holds with no
arbiter behind it (listed, its row without a decision), then shows a decision of each of v1..v4
(two waits: a failure says which, and prints the page, /status and the processes' stderr); tokens on
keys whose vehicle id is not the wire's are refused, counted, said once and never shown; stopping
one arbiter marks its vehicles gone (kept, not deleted); an arbiter started later (v4, v5) brings
v4 back and adds v5.
"""

from __future__ import annotations

import subprocess
import time

from arbiter.tools.console.discovery import MAX_VEHICLES, Roster, fleet_key, vehicle_of
from arbiter.tools.processes import Child, free_endpoint, free_ports
from arbiter.io.zenoh_session import ZenohOptions, session
from tests.support.console import ConsoleProcess, NoBrowser
from tests.support.processes import start_router, stop_checked
from tests.support.stack import wait_until
from tests.system.test_console_browser import browser  # noqa: F401 - the module's chromium, or a NoBrowser

DEADLINE = 60.0
BAD = ("flipteam/v.1/arbiter/alive", "flipteam/" + "x" * 65 + "/arbiter/alive", "flipteam/v 2/arbiter/alive")


# ---------------------------------------------------------------- the rule, pure


def test_the_roster_takes_the_wires_vehicle_ids_up_to_the_cap_and_keeps_the_gone():
    r = Roster()
    assert r.seen("flipteam/v1/arbiter/alive", True) == ("new", "v1")
    assert r.seen("flipteam/v1/arbiter/alive", True) is None  # known already
    assert r.seen("flipteam/v1/arbiter/alive", False) == ("gone", "v1")
    assert r.seen("flipteam/v1/arbiter/alive", False) is None
    assert r.alive == {"v1": False}  # gone, not deleted
    assert r.seen("flipteam/v1/arbiter/alive", True) == ("back", "v1")
    for key in (*BAD, "flipteam/v1/arbiter/active", "other/v1/arbiter/alive", "flipteam/v1/x/arbiter/alive"):
        assert r.seen(key, True) == "bad-key", key
        assert r.seen(key, False) is None  # a token never admitted goes unremarked
    assert vehicle_of("flipteam/" + "x" * 64 + "/arbiter/alive") == "x" * 64
    assert r.refusals["bad-key"] == 6 and list(r.alive) == ["v1"]
    for i in range(2, MAX_VEHICLES + 1):
        assert r.seen(f"flipteam/v{i}/arbiter/alive", True) == ("new", f"v{i}")
    assert r.seen("flipteam/v1025/arbiter/alive", True) == "over-cap"
    assert r.seen("flipteam/v1025/arbiter/alive", False) is None
    assert r.refusals["over-cap"] == 1 and len(r.alive) == MAX_VEHICLES
    assert r.seen("flipteam/v7/arbiter/alive", False) == ("gone", "v7")
    assert r.seen("flipteam/v7/arbiter/alive", True) == ("back", "v7")  # a known one comes back at the cap
    assert sorted(["v10", "v2", "v1", "a", "v1b"], key=fleet_key) == ["a", "v1", "v1b", "v2", "v10"]


# ---------------------------------------------------------------- live, in the browser


class Arbiter:
    """``flipteam arbiter --fleet N --fleet-start S``, a Zenoh client of ``router``, and a plant
    per vehicle on the wall clock."""

    def __init__(self, router: str, n: int, start: int):
        base = free_ports(n)
        self.vehicles = [f"v{i}" for i in range(start, start + n)]
        self.arbiter = Child(f"arbiter-v{start}", [
            "arbiter", "--mavlink", f"udpin:127.0.0.1:{base}", "--mode", "client", "--connect", router,
            "--fleet", str(n), "--fleet-start", str(start), "--policy", "theorem", "--reset-vehicle",
            "--await-operator", "0", "--operator-timeout", "2"])
        self.plants = [Child(f"plant-{v}", ["plant", "--mavlink", f"udpout:127.0.0.1:{base + i}", "--clock", "realtime"])
                       for i, v in enumerate(self.vehicles)]

    def stop(self):
        for c in (*self.plants, self.arbiter):
            c.stop()


def _rows(pg) -> dict[str, dict]:
    """The fleet table as the page shows it: per vehicle, its data attributes and calling cell."""
    return pg.evaluate("""Array.from(document.querySelectorAll('#fleet tbody tr')).map((tr) =>
        [tr.dataset.vehicle, { k: tr.dataset.k, gone: tr.dataset.gone, cell: tr.querySelector('td.calling').textContent }])
        .reduce((o, [v, r]) => { o[v] = r; return o; }, {})""")


def _options(pg) -> list[list[str]]:
    return pg.evaluate("Array.from(document.querySelectorAll('#vehicles option')).map((o) => [o.value, o.textContent])")


def _listed(pg, vehicles, gone=()):
    """The selector lists exactly ``vehicles`` (those in ``gone`` marked so), and the fleet view has
    a row for each, the gone ones marked gone (whether or not a decision of it was heard)."""
    opts, rows = _options(pg), _rows(pg)
    want = [[v, v + (" (gone)" if v in gone else "")] for v in vehicles]
    return (opts == want and sorted(rows) == sorted(vehicles)
            and all((rows[v]["gone"] == "1") == (v in gone) and (rows[v]["cell"] == "gone") == (v in gone)
                    for v in vehicles))


def _decided(pg, vehicles):
    """The fleet view's row of each of ``vehicles`` shows a decision (its step k)."""
    rows = _rows(pg)
    return all(v in rows and rows[v]["k"] for v in vehicles)


def _tell(pg, con, arbiters) -> None:
    """On a failure: what the page showed, the console's /status, and what the console and the
    arbiters said (stdout, shown by pytest with the failure)."""
    if pg is not None:
        print("page", pg.url, repr(pg.title()), "options:", _options(pg), "\npage rows:", _rows(pg))
    if con is not None and con.console.proc.poll() is None:
        try:
            st = con.status()
            print("console status:", {k: st.get(k) for k in ("discovery", "counters", "queued", "refused")},
                  {v: (lane["arbiter"], lane["zenoh_refused"]) for v, lane in st["vehicles"].items()})
        except OSError as exc:  # (an HTTPError too): said, the test's own failure not masked
            # Seen once: 404 on /status, a server on the port that is not this console's.
            listening = subprocess.run(["ss", "-ltnp", f"sport = :{con.port}"], capture_output=True, text=True)
            print(f"console status on {con.url}: {exc}; listening on port {con.port}:\n{listening.stdout}")
    for child in ([] if con is None else [con.console]) + [a.arbiter for a in arbiters]:
        print(f"--- {child.name} stderr:\n" + "\n".join(child.lines[-60:]))


def test_one_console_discovers_every_vehicle_of_every_arbiter_through_the_router(browser):
    if isinstance(browser, NoBrowser):
        browser.new_context()
    ep = free_endpoint()
    router = start_router(["--listen", ep, "--quiet"], ep)
    arbiters, con, ctx, pg = [], None, None, None
    try:
        arbiters += [Arbiter(ep, 2, 1), Arbiter(ep, 2, 3)]
        with session(ZenohOptions(mode="client", connect=(ep,))) as s:
            # Wait until both arbiters hold their tokens: the console, started after, sees them by history.
            wait_until(lambda: {str(r.ok.key_expr) for r in s.liveliness().get("flipteam/*/arbiter/alive", timeout=5)
                                if r.ok is not None} >= {f"flipteam/v{i}/arbiter/alive" for i in range(1, 5)},
                       DEADLINE, "the arbiters' tokens at the router")
            bad = [s.liveliness().declare_token(k) for k in BAD]
            # v9: an arbiter's token and nothing else (an arbiter that has not stepped yet): listed
            # all the same, with no decision.
            idle = s.liveliness().declare_token("flipteam/v9/arbiter/alive")
            con = ConsoleProcess(ep, "--mode", "client", "--discover", "--page-timeout", "30")
            ctx = browser.new_context()
            pg = ctx.new_page()
            pg.goto(con.url)
            t0 = time.monotonic()  # the waits' durations, printed (pytest shows them with a failure, or -rP)
            wait_until(lambda: _listed(pg, ["v1", "v2", "v3", "v4", "v9"]), DEADLINE, "v1..v4 and v9 listed on the page")
            print(f"listed {time.monotonic() - t0:.1f} s after the page's load")
            wait_until(lambda: _decided(pg, ["v1", "v2", "v3", "v4"]), DEADLINE, "a decision of each of v1..v4 on the page")
            print(f"decided {time.monotonic() - t0:.1f} s after the page's load")
            assert _rows(pg)["v9"]["k"] == "" and _rows(pg)["v9"]["cell"] == "silent", _rows(pg)["v9"]
            assert pg.is_visible("#fleet-view")
            st = con.status()["discovery"]
            assert st == {"vehicles": 5, "gone": [], "refused": {"bad-key": len(BAD)}}, st
            assert sum("refused (bad-key)" in ln for ln in con.console.lines) == 1, con.console.lines
            # The selector turns the page to a vehicle of the other arbiter, and its steps are shown.
            pg.select_option("#vehicles", "v3")
            wait_until(lambda: pg.text_content("#vehicle") == "v3" and con.lane("v3")["pilot"], DEADLINE, "the page on v3")
            first = pg.text_content("#step")
            wait_until(lambda: pg.text_content("#step") not in ("-", first), DEADLINE, "v3's steps on the page")

            arbiters[1].stop()  # v3, v4: their tokens go
            wait_until(lambda: _listed(pg, ["v1", "v2", "v3", "v4", "v9"], gone={"v3", "v4"}), DEADLINE,
                       "v3, v4 marked gone, kept")
            assert _decided(pg, ["v3", "v4"])  # what the page had of them is kept
            assert con.status()["discovery"]["gone"] == ["v3", "v4"]
            assert pg.text_content("#vehicle") == "v3"  # the page stays where it was

            arbiters.append(Arbiter(ep, 2, 4))  # later: v4 back, v5 new
            wait_until(lambda: _listed(pg, ["v1", "v2", "v3", "v4", "v5", "v9"], gone={"v3"}), DEADLINE,
                       "v4 back and v5 added")
            wait_until(lambda: _decided(pg, ["v5"]), DEADLINE, "a decision of v5 on the page")
            for tok in bad:
                tok.undeclare()
            opts = [v for v, _ in _options(pg)]
            assert not any(b.split("/")[1] in opts for b in BAD)
            st = con.status()["discovery"]
            assert st == {"vehicles": 6, "gone": ["v3"], "refused": {"bad-key": len(BAD)}}, st
            assert con.lane("v3")["arbiter"] is not None  # the gone vehicle's lane is kept
            print("console counters:", con.status()["counters"])
            con.stop()
            assert any(f"6 vehicles discovered (1 gone), discovery refused {{'bad-key': {len(BAD)}}}" in ln
                       for ln in con.console.lines), con.console.tail(3)
            idle.undeclare()
    except AssertionError:
        _tell(pg, con, arbiters)
        raise
    finally:
        if ctx is not None:
            ctx.close()
        if con is not None:
            con.stop()
        for a in arbiters:
            a.stop()
        stop_checked(router)


def test_a_page_opened_on_vehicles_that_publish_nothing_yet_lists_them():
    """Tokens and nothing else (arbiters that have not stepped yet): a page that joins gets the fleet
    view's rows with its hello, each vehicle without a decision, not only at the fleet's next
    decision (none comes). A real console through a real router, a real WebSocket."""
    import json

    ep = free_endpoint()
    router = start_router(["--listen", ep, "--quiet"], ep)
    con = None
    try:
        with session(ZenohOptions(mode="client", connect=(ep,))) as s:
            tokens = [s.liveliness().declare_token(f"flipteam/{v}/arbiter/alive") for v in ("v7", "v8")]
            con = ConsoleProcess(ep, "--mode", "client", "--discover")
            wait_until(lambda: con.status()["discovery"]["vehicles"] == 2, DEADLINE, "v7, v8 discovered")
            with con.ws() as w:
                def rows():
                    m = json.loads(w.recv(timeout=DEADLINE))
                    return m["type"] == "fleet" and m["rows"]
                got = wait_until(rows, DEADLINE, "the fleet view's rows on the page")
            assert {r["vehicle"]: (r["k"], r["silent"], r["gone"]) for r in got} == {
                "v7": (None, True, False), "v8": (None, True, False)}, got
            for t in tokens:
                t.undeclare()
    finally:
        if con is not None:
            con.console.stop()
        stop_checked(router)


def test_discover_with_vehicle_or_fleet_is_one_line_and_exit_2(capsys):
    from arbiter.tools.console import main

    for argv in (["--discover", "--vehicle", "v1"], ["--discover", "--fleet", "2"]):
        assert main([*argv, "--port", "0"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("flipteam console: error: --discover"), err


def test_a_lagging_page_drops_its_oldest_messages_never_the_roster():
    """The roster ("vehicles": sent once per change) waits in the page's own slot, not in its queue
    of QUEUE messages whose oldest a lagging page drops: a page that lags past the change still
    gets the latest list (Console and Page as the console runs them, without Zenoh)."""
    import asyncio
    import json
    from concurrent.futures import ThreadPoolExecutor

    from arbiter.io.scenario_file import load
    from arbiter.tools.console.bridge import QUEUE, Console, ConsoleVehicle, Page

    sc = load("quadrotor-altitude")
    con = Console([], ZenohOptions(mode="client", connect=("tcp/127.0.0.1:7447",)), model=sc.model,
                  target=sc.target_altitude, u_limit=20.0, discover=True)

    def lagging() -> None:  # on a thread of its own: the module's Playwright holds this thread's loop
        loop = asyncio.new_event_loop()
        try:
            con.loop, page = loop, Page(None, ConsoleVehicle(con, "v1"))
            con.pages.add(page)
            con._roster_changed()
            loop.run_until_complete(asyncio.sleep(0))  # the loop runs what the discovery thread handed it
            for i in range(QUEUE + 10):  # the page reads nothing meanwhile
                con._to_page(page, json.dumps({"type": "fleet", "seq": i}))
            assert con.counters["dropped"] == 10 and len(page.queue) == QUEUE
            assert all(json.loads(t)["type"] == "fleet" for t in page.queue)
            assert json.loads(page.roster)["roster"] == 1 and page.ready.is_set()
            con._roster_changed()
            loop.run_until_complete(asyncio.sleep(0))
            assert json.loads(page.roster)["roster"] == 2  # the later one replaces the one waiting
        finally:
            loop.close()

    with ThreadPoolExecutor(1) as pool:
        pool.submit(lagging).result()
