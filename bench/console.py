"""The console's added latency and CPU: decision published -> the person's intent at the arbiter.

Two runs on loopback, the plant and the arbiter on the wall clock (10 Hz), for ``--seconds``
each, alternated ``--repeat`` times: (1) ``flipteam console`` with a headless chromium page (the
pilot) open on it, the take-over key held for the middle third of the run, and (2) ``flipteam
operator`` (operator_sim) in its place. The latency of each step is read from the arbiter's own
recording: the ``now`` of the event whose actions publish the step's decision, to the ``now`` of
the Sample event carrying the intent for that (episode, k): both the arbiter's clock, so it is
the whole path arbiter -> Zenoh -> operator -> Zenoh -> arbiter. The browser is not on that
path by design (the console answers from the person's current inputs on Zenoh's thread); it is
on the path of the person's inputs, which the console samples at every decision. Page lag:
from the arbiter's stamp of each state to the page's handling of it (same host clock). CPU: the
console process's user + system time over the run, in % of one core (the browser's apart); then
with an arbiter's fleet of ``--fleet`` vehicles, the page selecting each in turn.

``python -m bench.console [--seconds 20] [--repeat 2]`` from the repository root.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np

from arbiter.core.arbitration import Publish, Sample
from arbiter.wire import protocol as P
from bench.common import HostLoad, alternate, conditions, percentile, spread
from tests.support.console import ConsoleStack, launch_chromium
from tests.support.stack import Stack, forwards, wait_until


def latencies(records) -> np.ndarray:
    """Seconds from each decision's publication to its intent's arrival, from a recording."""
    decided: dict[tuple[int, int], float] = {}
    answered: dict[tuple[int, int], float] = {}
    for r in records:
        for a in r.actions:
            if isinstance(a, Publish) and a.key.endswith("/decision"):
                d = P.decode(a.payload)
                decided.setdefault((d.episode, d.k), r.event.now)
        ev = r.event
        if isinstance(ev, Sample) and ev.key.endswith("/operator/intent"):
            try:
                m = P.decode(ev.payload)
            except P.ProtocolError:
                continue
            answered.setdefault((m.episode, m.k), ev.now)
    return np.array([answered[s] - t for s, t in decided.items() if s in answered])


def run_console(seconds: float, playwright) -> tuple[np.ndarray, float, int, np.ndarray]:
    with tempfile.TemporaryDirectory() as tmp:
        cs = ConsoleStack(tmp)
        browser = launch_chromium(playwright)
        try:
            page = browser.new_page()
            page.goto(cs.url)
            wait_until(lambda: "you fly" in (page.text_content("#role") or ""), 60, "the pilot page")
            cpu0, t0 = cs.console.cpu_seconds(), time.monotonic()
            time.sleep(seconds / 3)
            page.keyboard.down("Space")
            time.sleep(seconds / 3)
            page.keyboard.up("Space")
            time.sleep(seconds / 3)
            cpu = (cs.console.cpu_seconds() - cpu0) / (time.monotonic() - t0)
            lag = np.array(page.evaluate("window.flipteamLag"))
            records = cs.records()
            human = sum(f.source == "operator" for _, f in forwards(records))
        finally:
            browser.close()
            cs.stop()
    return latencies(records), cpu, human, lag


def run_fleet(seconds: float, n: int, playwright) -> tuple[float, int, float]:
    """The console's CPU (% of a core) serving an arbiter's fleet of ``n`` (realtime, 10 Hz each),
    one page selecting each vehicle in turn; the selections made and the arbiter's CPU."""
    with tempfile.TemporaryDirectory() as tmp:
        cs = ConsoleStack(tmp, fleet=n)
        browser = launch_chromium(playwright)
        try:
            page = browser.new_page()
            page.goto(cs.url)
            wait_until(lambda: "you fly" in (page.text_content("#role") or ""), 60, "the pilot page")
            cpu0, a0, t0 = cs.console.cpu_seconds(), cs.stack.arbiter.cpu_seconds(), time.monotonic()
            turns = 0
            while time.monotonic() - t0 < seconds:
                turns += 1
                page.select_option("#vehicles", f"v{turns % n + 1}")
                time.sleep(seconds / (2 * n))
            dt = time.monotonic() - t0
            cpu = (cs.console.cpu_seconds() - cpu0) / dt
            arbiter = (cs.stack.arbiter.cpu_seconds() - a0) / dt
        finally:
            browser.close()
            cs.stop()
    return cpu, turns, arbiter


def run_operator(seconds: float) -> np.ndarray:
    with tempfile.TemporaryDirectory() as tmp:
        st = Stack(tmp, "--policy", "theorem", clock="realtime", operator=True, await_operator=30)
        try:
            wait_until(lambda: (st.record / "events.jsonl").exists() and forwards(st.records()), 60, "steps")
            time.sleep(seconds)
            records = st.records()
        finally:
            st.stop()
    return latencies(records)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20, help="seconds per run (default %(default)s)")
    ap.add_argument("--repeat", type=int, default=2, help="runs of each, alternated (default %(default)s)")
    ap.add_argument("--fleet", type=int, default=20, help="vehicles of the fleet run (default %(default)s; 0: none)")
    args = ap.parse_args(argv)
    from playwright.sync_api import sync_playwright

    print(f"conditions: {conditions()}; plant + arbiter realtime 10 Hz on loopback, Zenoh peer over TCP; "
          f"{args.seconds:g} s per run, {args.repeat} runs each, alternated; console with one headless "
          f"chromium page, Space held for the middle third")

    def run(side: str, i: int) -> dict:
        with HostLoad() as h:
            if side == "console":
                lat, cpu, human, lag = run_console(args.seconds, pw)
            else:
                lat = run_operator(args.seconds)
        r = {"p50": np.median(lat) * 1e3, "p99": percentile(lat, 99) * 1e3}
        if side == "console":
            r.update(cpu=100 * cpu, lag50=np.median(lag) * 1e3, lag99=percentile(lag, 99) * 1e3)
            print(f"  run {i} console : {lat.size} steps recorded, p50 {r['p50']:.2f} ms, "
                  f"p99 {r['p99']:.2f} ms; console CPU {r['cpu']:.1f} % of a core; "
                  f"{human} steps flown by the person; state on the page {r['lag50']:.1f} ms after the "
                  f"arbiter stamped it (p99 {r['lag99']:.1f} ms, {lag.size} states); {h}")
        else:
            print(f"  run {i} operator: {lat.size} steps recorded, p50 {r['p50']:.2f} ms, p99 {r['p99']:.2f} ms; {h}")
        return r

    with sync_playwright() as pw:
        res = alternate(args.repeat, ("console", "operator"), run)
    for name, rs in res.items():
        print(f"{name:8}: decision -> intent p50 {spread([r['p50'] for r in rs], '{:.2f}', ' ms')}, "
              f"p99 {spread([r['p99'] for r in rs], '{:.2f}', ' ms')}")
    print(f"console CPU at 10 Hz with one page: {spread([r['cpu'] for r in res['console']], '{:.1f}', ' %')} of one core")
    print(f"arbiter's state stamp -> the page's handler: p50 {spread([r['lag50'] for r in res['console']], '{:.1f}', ' ms')}, "
          f"p99 {spread([r['lag99'] for r in res['console']], '{:.1f}', ' ms')}")
    if args.fleet:
        with sync_playwright() as pw, HostLoad() as h:
            cpu, turns, arbiter = run_fleet(args.seconds, args.fleet, pw)
        print(f"fleet of {args.fleet} (10 Hz each), one page selecting each in turn ({turns} selections in "
              f"{args.seconds:g} s): console CPU {100 * cpu:.1f} % of one core (the arbiter's "
              f"{100 * arbiter:.1f} %); {h}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
