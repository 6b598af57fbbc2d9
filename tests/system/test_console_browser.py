"""The console in a real browser (headless Debian chromium, driven by Playwright): plant_sim and
the arbiter on the wall clock, ``flipteam console`` as the vehicle's operator, a person's keys.

What the person does is checked where it lands: in the arbiter's recording, the setpoints it
forwarded to the vehicle (with their source) and its published diagnostics; never in the page's
own text alone. Missing chromium or Playwright fails each of these tests with one line saying how
to get them (``bash .ci/install-browser``), never a traceback, never a skip; Playwright is imported
only when the browser is opened (tests/support/console.py ``open_browser``), so that a failed
install stops no other module's collection (tests/system/test_console_browser_setup.py).
"""

from __future__ import annotations

import socket

import pytest

from arbiter.tools.processes import Child, free_port
from tests.support.console import ConsoleStack, NoBrowser, open_browser
from tests.support.stack import Stack, forwards, notes, published, wait_until

DEADLINE = 60.0


# A page heartbeat every 50 ms; on this shared 2-core host a page can stall for a few hundred ms
# under load, so the tests give it 1 s (the default, 0.25 s, is the arbiter's operator timeout).
PAGE_TIMEOUT = ("--page-timeout", "1")
# The arbiter's operator timeout, generous: the console answers each decision on Zenoh's thread,
# and on a loaded 2-core host the default 0.25 s races that answer (a late one is a failsafe).
# What these tests hold (authority lost with the page) goes by the token, not by this timeout.
ARBITER = ("--policy", "theorem", "--operator-timeout", "2")
# A script of the tab's own, before the page's: it keeps the WebSockets the page opens, so that a
# test can send on the tab's own socket what the page's script would not (a tampered page).
KEEP_SOCKETS = """(() => { const WS = window.WebSocket; window.__sockets = [];
  window.WebSocket = function (...a) { const s = new WS(...a); window.__sockets.push(s); return s; };
  window.WebSocket.prototype = WS.prototype; Object.assign(window.WebSocket, WS); })();"""


@pytest.fixture(scope="module")
def browser():
    """Debian's chromium; or a NoBrowser, which fails each test that uses it with one line."""
    pw, b = open_browser()
    try:
        yield b
    finally:
        if pw is not None:
            b.close()
            pw.stop()


@pytest.fixture(scope="module")
def live(tmp_path_factory, browser):
    if isinstance(browser, NoBrowser):
        yield browser  # nothing started for tests that fail at once
        return
    cs = ConsoleStack(tmp_path_factory.mktemp("console"), *PAGE_TIMEOUT, arbiter_args=ARBITER)
    try:
        yield cs
    finally:
        cs.stop()


@pytest.fixture(scope="module")
def fleet(tmp_path_factory, browser):
    """The arbiter serving v1 and v2 (--fleet 2), a plant each, one console for both."""
    if isinstance(browser, NoBrowser):
        yield browser
        return
    cs = ConsoleStack(tmp_path_factory.mktemp("console-fleet"), *PAGE_TIMEOUT, arbiter_args=ARBITER, fleet=2)
    try:
        yield cs
    finally:
        cs.stop()


@pytest.fixture
def page(live, browser):
    """The pilot's page, once the console says it flies the vehicle; closed after the test."""
    if isinstance(browser, NoBrowser):
        yield browser
        return
    ctx = browser.new_context()
    pg = ctx.new_page()
    wait_until(lambda: not live.lane()["pilot"], DEADLINE, "no pilot page left from an earlier test")
    pg.goto(live.url)
    wait_until(lambda: "you fly" in (pg.text_content("#role") or ""), DEADLINE, "the page to be the pilot")
    yield pg
    ctx.close()


def _forwards_since(live, n_records):
    return [f for _, f in forwards(live.records()[n_records:]) if not f.resend]


def _operator_steps(live, since, u=None):
    """Steps forwarded with the operator's setpoint (of value ``u`` if given) after record ``since``."""
    return [f for f in _forwards_since(live, since) if f.source == "operator" and (u is None or f.u == [u])]


def _diagnostics(live, since):
    return [m.fields for _, m in published(live.records()[since:], "diagnostics")]


def test_the_page_loads_and_the_altitude_updates(live, page):
    first = wait_until(lambda: page.text_content("#altitude") not in (None, "-") and page.text_content("#altitude"),
                       DEADLINE, "a first altitude")
    wait_until(lambda: page.text_content("#altitude") != first, DEADLINE, "the altitude to change")
    steps = [int(page.text_content("#step"))]
    wait_until(lambda: int(page.text_content("#step")) != steps[0], DEADLINE, "the step to advance")


def test_holding_space_flies_arrows_set_the_acceleration_and_letting_go_hands_back(live, page):
    mark = len(live.records())
    page.keyboard.down("Space")
    # Authority passes to the person: the vehicle receives the operator's setpoints ...
    wait_until(lambda: _operator_steps(live, mark), DEADLINE, "a setpoint of the person forwarded to the vehicle")
    # ... and the arbiter's diagnostics say so.
    wait_until(lambda: any(d["authority"] == "H" and d["selected"] == "operator" for d in _diagnostics(live, mark)),
               DEADLINE, "diagnostics with authority H, operator selected")
    for _ in range(4):
        page.keyboard.press("ArrowUp")  # +0.5 m/s^2 each
    wait_until(lambda: _operator_steps(live, mark, 2.0), DEADLINE, "u = 2.0 forwarded from the person")
    page.keyboard.press("ArrowDown")
    wait_until(lambda: _operator_steps(live, mark, 1.5), DEADLINE, "u = 1.5 forwarded from the person")
    held = len(live.records())
    page.keyboard.up("Space")
    # Letting go is a release: autonomy at the next step, noted and counted, no failsafe.
    wait_until(lambda: any("RELEASE" in t for _, t in notes(live.records()[held:])), DEADLINE, "the RELEASE note")
    wait_until(lambda: any(d.get("releases", 0) >= 1 for d in _diagnostics(live, held)), DEADLINE,
               "diagnostics counting the release")
    # The episode's summary lists the released step (the steps of one episode, 3 s at 10 Hz).
    wait_until(lambda: any(getattr(m, "release_steps", None) for _, m in published(live.records()[held:], "episode")),
               DEADLINE, "an episode summary with release_steps")
    released = len(live.records())
    wait_until(lambda: len(_forwards_since(live, released)) >= 5, DEADLINE, "five more steps")
    assert all(f.source == "autonomy" for f in _forwards_since(live, released))
    assert not any("FAILSAFE" in t for _, t in notes(live.records()[mark:]))
    page.keyboard.press("ArrowDown")  # back to 0 for the next test
    page.keyboard.press("ArrowDown")
    page.keyboard.press("ArrowDown")


def _take_over(live, page):
    page.keyboard.down("Space")
    mark = len(live.records())
    wait_until(lambda: _operator_steps(live, mark), DEADLINE, "the person flying")
    return len(live.records())


def test_a_page_losing_focus_lets_go(live, page):
    """A key held while the page loses focus never sees its key-up: the page lets go (a release)."""
    since = _take_over(live, page)
    page.evaluate("window.dispatchEvent(new Event('blur'))")
    wait_until(lambda: any("RELEASE" in t for _, t in notes(live.records()[since:])), DEADLINE, "the release")
    after = len(live.records())
    wait_until(lambda: len(_forwards_since(live, after)) >= 5, DEADLINE, "five more steps")
    assert all(f.source == "autonomy" for f in _forwards_since(live, after))
    assert live.lane()["answering"]  # the page is still there: let go, not lost
    page.keyboard.up("Space")


def _ends_authority(live, since, why):
    wait_until(lambda: any("operator lost" in t for _, t in notes(live.records()[since:])), DEADLINE,
               f"operator lost after {why}")
    after = len(live.records())
    wait_until(lambda: len(_forwards_since(live, after)) >= 5, DEADLINE, "five more steps")
    assert all(f.source == "autonomy" for f in _forwards_since(live, after))
    assert not live.lane()["answering"]


def test_closing_the_page_ends_the_persons_authority(live, page):
    since = _take_over(live, page)
    page.close()
    _ends_authority(live, since, "the page closed")


def test_a_frozen_page_ends_the_persons_authority(live, page):
    since = _take_over(live, page)
    lapses = live.status()["counters"]["pilot_lapses"]
    # The page's one thread busy for 5 s: no heartbeat, no keyup, the WebSocket still open.
    page.evaluate("setTimeout(() => { const end = Date.now() + 5000; while (Date.now() < end) {} }, 0)")
    _ends_authority(live, since, "the page froze")
    assert live.status()["counters"]["pilot_lapses"] == lapses + 1
    wait_until(lambda: "authority ended" in (page.text_content("#role") or ""), DEADLINE,
               "the thawed page saying its authority ended")
    # ... and it stays read-only until it is reloaded: its Space flies nothing, ...
    assert page.is_disabled("#hold")
    mark = len(live.records())
    page.keyboard.down("Space")
    wait_until(lambda: len(_forwards_since(live, mark)) >= 10, DEADLINE, "ten steps")
    assert not _operator_steps(live, mark) and not live.lane()["pilot"]
    page.keyboard.up("Space")
    # ... and a reload flies again.
    page.reload()
    wait_until(lambda: "you fly" in (page.text_content("#role") or ""), DEADLINE, "the reloaded page flying")
    assert live.lane()["pilot"]


def test_a_second_tab_is_read_only(live, page, browser):
    ctx = browser.new_context()
    try:
        ctx.add_init_script(KEEP_SOCKETS)
        second = ctx.new_page()
        second.goto(live.url)
        wait_until(lambda: "read-only" in (second.text_content("#role") or ""), DEADLINE, "read-only")
        assert second.is_disabled("#hold")
        refused = live.status()["refused"]["read-only"]
        mark = len(live.records())
        second.keyboard.down("Space")
        wait_until(lambda: len(_forwards_since(live, mark)) >= 10, DEADLINE, "ten steps")
        assert not _operator_steps(live, mark)  # the second tab's Space flies nothing
        assert live.status()["refused"]["read-only"] == refused  # a read-only page sends no inputs
        # The tab's own WebSocket sending inputs anyway (a tampered or stale script): refused, counted.
        for _ in range(3):
            second.evaluate("window.__sockets[0].send(JSON.stringify({type: 'input', hold: true, u: 1.0}))")
        wait_until(lambda: live.status()["refused"]["read-only"] == refused + 3, DEADLINE,
                   "the second tab's inputs refused as read-only")
        mark = len(live.records())
        wait_until(lambda: len(_forwards_since(live, mark)) >= 10, DEADLINE, "ten more steps")
        assert not _operator_steps(live, mark)
        assert live.lane()["pilot"]  # the first page still is the pilot
    finally:
        ctx.close()


def test_the_fleet_selector_turns_the_page_and_the_controls_to_another_vehicle(fleet, browser):
    cs = fleet
    ctx = browser.new_context()
    try:
        wait_until(lambda: not cs.lane("v1")["pilot"] and not cs.lane("v2")["pilot"], DEADLINE, "no pilot left")
        pg = ctx.new_page()
        pg.goto(cs.url)
        wait_until(lambda: "you fly" in (pg.text_content("#role") or ""), DEADLINE, "the pilot of v1")
        assert pg.is_visible("#vehicles") and cs.lane("v1")["pilot"]
        pg.select_option("#vehicles", "v2")
        wait_until(lambda: pg.text_content("#vehicle") == "v2" and cs.lane("v2")["pilot"], DEADLINE, "v2's pilot")
        assert not cs.lane("v1")["pilot"]  # turning away let go of v1
        first = wait_until(lambda: pg.text_content("#step") not in (None, "-") and pg.text_content("#step"),
                           DEADLINE, "v2's steps on the page")
        wait_until(lambda: pg.text_content("#step") != first, DEADLINE, "v2's step advancing")
        marks = {v: len(cs.records(v)) for v in ("v1", "v2")}
        pg.keyboard.down("Space")
        wait_until(lambda: any(f.source == "operator" for _, f in forwards(cs.records("v2")[marks["v2"]:])),
                   DEADLINE, "the person flying v2")
        pg.keyboard.up("Space")
        assert not any(f.source == "operator" for _, f in forwards(cs.records("v1")[marks["v1"]:]))
    finally:
        ctx.close()


def test_a_lapsed_page_stays_read_only_until_reloaded(fleet, browser):
    """A page that froze past --page-timeout lost its vehicle; turning it to another vehicle and
    back does not make it a pilot again (its person may have walked away); a reload does."""
    cs = fleet
    ctx = browser.new_context()
    try:
        wait_until(lambda: not cs.lane("v1")["pilot"] and not cs.lane("v2")["pilot"], DEADLINE, "no pilot left")
        pg = ctx.new_page()
        pg.goto(cs.url)
        wait_until(lambda: "you fly" in (pg.text_content("#role") or ""), DEADLINE, "the pilot of v1")
        lapses = cs.status()["counters"]["pilot_lapses"]
        pg.evaluate("setTimeout(() => { const end = Date.now() + 5000; while (Date.now() < end) {} }, 0)")
        wait_until(lambda: cs.status()["counters"]["pilot_lapses"] == lapses + 1, DEADLINE, "the page lapsed")
        wait_until(lambda: "reload" in (pg.text_content("#role") or ""), DEADLINE, "the thawed page saying reload")
        for v in ("v2", "v1"):
            pg.select_option("#vehicles", v)
            wait_until(lambda: pg.text_content("#vehicle") == v, DEADLINE, f"the page turned to {v}")
            assert "reload" in (pg.text_content("#role") or "") and pg.is_disabled("#hold")
            mark = len(cs.records(v))
            pg.keyboard.down("Space")
            wait_until(lambda: len(forwards(cs.records(v)[mark:])) >= 10, DEADLINE, f"ten steps of {v}")
            pg.keyboard.up("Space")
            assert not any(f.source == "operator" for _, f in forwards(cs.records(v)[mark:]))
            assert not cs.lane(v)["pilot"]
        pg.reload()
        wait_until(lambda: "you fly" in (pg.text_content("#role") or ""), DEADLINE, "the reloaded page flying")
        assert cs.lane("v1")["pilot"]
    finally:
        ctx.close()


def _scrub(pg, index):
    pg.eval_on_selector("#timeline", "(el, i) => { el.value = i; el.dispatchEvent(new Event('input')); }", index)


def test_a_recording_opens_scrubs_and_plays(tmp_path, browser):
    ctx = browser.new_context()  # first: without a browser, nothing is started
    st = Stack(tmp_path, "--policy", "theorem", "--episodes", "2")
    try:
        assert st.wait_arbiter() == 0
    finally:
        st.stop()
    port = free_port(socket.SOCK_STREAM)
    con = Child("console", ["console", "--recording", str(st.record), "--port", str(port)])
    try:
        wait_until(lambda: any("open http://" in ln for ln in con.lines), DEADLINE, "the console's URL")
        pg = ctx.new_page()
        pg.goto(f"http://127.0.0.1:{port}/")
        wait_until(lambda: "playback" in (pg.text_content("#role") or ""), DEADLINE, "the playback role")
        assert pg.is_disabled("#hold") and pg.is_visible("#timeline")
        n = int(pg.get_attribute("#timeline", "max")) + 1
        timeline = published(st.records(), "state")
        assert n > 2 * len(timeline)  # states, decisions, applied setpoints, ...
        _scrub(pg, n // 4)  # a quarter in: episode 1 (both episodes have as many steps)
        wait_until(lambda: pg.text_content("#episode") == "1", DEADLINE, "episode 1 shown")
        _scrub(pg, n - 1)  # the end: both episodes' results
        wait_until(lambda: len(pg.query_selector_all("#episodes tbody tr")) == 2, DEADLINE, "two episode rows")
        assert pg.text_content("#episode") == "2"
        recorded = [m for _, m in published(st.records(), "episode")]
        shown = sorted(float(r.query_selector("td:nth-child(2)").text_content())
                       for r in pg.query_selector_all("#episodes tbody tr"))
        assert shown == sorted(round(e.J, 2) for e in recorded)
        _scrub(pg, 0)
        wait_until(lambda: len(pg.query_selector_all("#episodes tbody tr")) == 0, DEADLINE, "no rows at the start")
        pg.click("#play")
        wait_until(lambda: int(pg.input_value("#timeline")) > n // 50, DEADLINE, "playing moves the timeline")
    finally:
        ctx.close()
        con.stop()
