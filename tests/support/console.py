"""The live system with a person's console: plant_sim and the arbiter on the wall clock (10 Hz),
``flipteam console`` as the operator, and headless Chromium (Debian's, driven by Playwright); or
the console alone before a simulated arbiter (a Zenoh session of the test's own) where a test
must publish what no arbiter would."""

from __future__ import annotations

import base64
import json
import os
import re
import socket
import threading
import time
import urllib.request
from pathlib import Path

import msgspec
from websockets.sync.client import connect

from arbiter.wire import protocol as P
from arbiter.io.zenoh_session import ZenohOptions, close_session, open_session
from arbiter.tools.processes import Child, free_port, free_ports

from .stack import RecordTail, Stack, forwards, wait_until

# FLIPTEAM_CHROMIUM: another browser binary (tests/system/test_console_browser_setup.py names a
# missing one to see the browser tests fail with their one line).
CHROMIUM = os.environ.get("FLIPTEAM_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
INSTALL = "run `bash .ci/install-browser` (apt-get install chromium)"

OWN = "own"  # ws(origin=OWN): the Origin header of the console's own page


class ConsoleProcess:
    """``flipteam console`` connected to ``endpoint`` on a fresh loopback HTTP port, once it
    prints its URL; its /status, and WebSockets to it as a page would open them."""

    def __init__(self, endpoint: str, *console_args):
        # --port 0: the console binds a port the kernel picks and prints it. A port picked free here
        # and bound later by the console can be taken in between by another process of a busy host
        # (a page served by someone else: /status answering 404).
        self.console = Child("console", ["console", "--connect", endpoint, "--port", "0", *console_args])
        line = wait_until(lambda: next((ln for ln in self.console.lines if "open http://" in ln), None)
                          if self.console.proc.poll() is None else self._died(), 60, "the console's URL")
        self.url = re.search(r"http://\S+", line).group(0)
        self.port = int(re.search(r":(\d+)/", self.url).group(1))
        self.origin = self.url.rstrip("/")

    def _died(self):
        raise AssertionError(f"console exited {self.console.proc.returncode}: {self.console.tail(5)}")

    def status(self) -> dict:
        with urllib.request.urlopen(self.url + "status", timeout=10) as r:
            return json.loads(r.read())

    def lane(self, vehicle: str = "v1") -> dict:
        """The console's status of one vehicle: pilot, answering, answers, intents."""
        return self.status()["vehicles"][vehicle]

    def ws(self, origin=OWN, query="", **kwargs):
        """A WebSocket to the console, with the Origin header of its own page (``origin=None``: none)."""
        return connect(self.url.replace("http://", "ws://") + "ws" + query,
                       origin=self.origin if origin == OWN else origin, open_timeout=20, **kwargs)

    def deaf_page(self, query: str = "") -> socket.socket:
        """A page that never reads: a TCP socket with the kernel's smallest receive buffer (no
        autotuning), the WebSocket handshake done by hand, then not one byte read. (A WebSocket
        client's reader thread, even with max_queue=1, lets the kernel's autotuned buffers take
        megabytes first.) The caller closes it."""
        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        s.settimeout(20)
        s.connect(("127.0.0.1", self.port))
        key = base64.b64encode(os.urandom(16)).decode()
        s.sendall((f"GET /ws{query} HTTP/1.1\r\nHost: 127.0.0.1:{self.port}\r\nUpgrade: websocket\r\n"
                   f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                   f"Origin: {self.origin}\r\n\r\n").encode())
        head = b""
        while b"\r\n\r\n" not in head:
            head += s.recv(1)  # byte by byte: nothing past the response's head is read
        assert head.startswith(b"HTTP/1.1 101 "), head
        return s

    def stop(self):
        self.console.stop()


def hello(ws, timeout: float = 20) -> dict:
    """The next ``hello`` the console sends the page (its role, and why)."""
    while True:
        m = json.loads(ws.recv(timeout=timeout))
        if m["type"] == "hello":
            return m


class ConsoleStack(ConsoleProcess):
    """plant + arbiter (realtime, episodes for ever) + console on fresh loopback ports."""

    def __init__(self, tmp_path, *console_args, arbiter_args=("--policy", "theorem"), fleet: int | None = None):
        """``fleet``: the arbiter serves v1..vN (--fleet N), one plant each, and so does the console."""
        self.fleet = fleet
        fleet_args = () if fleet is None else ("--fleet", str(fleet))
        self.stack = st = Stack(tmp_path, *arbiter_args, *fleet_args, clock="realtime", operator=False,
                                await_operator=0, udp=free_port() if fleet is None else free_ports(fleet))
        for i in range(1, fleet or 1):  # vehicle i + 1 on the arbiter's MAVLink port + i
            st.plant = Child(f"plant{i + 1}", ["plant", "--mavlink", f"udpout:127.0.0.1:{st.udp + i}",
                                               *st.plant_args])
            st.plants.append(st.plant)
        super().__init__(self.stack.endpoint, *fleet_args, *console_args)
        self.keys = P.VehicleKeys("v1")
        # Each vehicle's recording read incrementally; a header still being written reads as no
        # records yet (not as an empty recording: the arbiter creates the file, then writes it).
        self._tails = {v: RecordTail(self._record(v)) for v in self.vehicles}
        for v in self.vehicles:
            wait_until(lambda: (self._record(v) / "events.jsonl").exists() and forwards(self.records(v)), 60,
                       f"the arbiter forwarding setpoints to {v}")

    @property
    def vehicles(self) -> list[str]:
        return [f"v{i}" for i in range(1, (self.fleet or 1) + 1)]

    def _record(self, vehicle: str) -> Path:
        return self.stack.record if self.fleet is None else self.stack.record / vehicle

    def records(self, vehicle: str = "v1"):
        return self._tails[vehicle].records()

    def stop(self):
        self.console.stop()
        self.stack.stop()


class SimArbiter:
    """What the console sees of an arbiter, published by the test: a Zenoh peer session listening
    on a fresh loopback port, to which the console connects. ``sender(role)``: an Outbox of a new
    sender id (the first of the arbiter's role the console hears is the one it shows)."""

    def __init__(self):
        self.endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
        self.session = open_session(ZenohOptions(mode="peer", listen=(self.endpoint,)))

    @staticmethod
    def sender(vehicle: str = "v1", role: str = "arbiter") -> P.Outbox:
        return P.Outbox(vehicle, P.new_sender_id(role))

    def put(self, outbox: P.Outbox, kind, **fields) -> P.Message:
        """Publish a new message of ``outbox``'s, stamped now, on its key; returns it."""
        msg = outbox.make(kind, stamp=time.time(), **fields)
        self.session.put(outbox.key_of(msg), P.encode(msg))
        return msg

    def state(self, outbox: P.Outbox, k: int, episode: int = 1, x_hat=(0.0, 0.0)) -> P.Message:
        return self.put(outbox, P.State, k=k, episode=episode, authority="A", x_hat=list(x_hat), t=0.1 * k)

    def decision(self, outbox: P.Outbox, k: int, episode: int = 1, x_hat=(0.0, 0.0)) -> P.Message:
        return self.put(outbox, P.Decision, k=k, episode=episode, pi_H=0, pi_A=0, regime="retain",
                        authority="A", x_hat=list(x_hat))

    def close(self):
        close_session(self.session)


class Reader:
    """Every message the console sends one page, read on a thread of its own into ``messages``
    (the decoded JSON, in order), so that a test can poll what the page was shown."""

    def __init__(self, ws):
        self.ws = ws
        self.messages: list[dict] = []
        self.closed = None  # the ConnectionClosed that ended the reading, if any
        self._thread = threading.Thread(target=self._read, name="page-reader", daemon=True)
        self._thread.start()

    def _read(self):
        from websockets.exceptions import ConnectionClosed

        try:
            for raw in self.ws:
                self.messages.append(json.loads(raw))
        except ConnectionClosed as exc:
            self.closed = exc

    def of(self, kind: str) -> list[dict]:
        return [m for m in list(self.messages) if m["type"] == kind]

    def hellos(self) -> list[dict]:
        return self.of("hello")


class NoBrowser:
    """Stands for the browser, a context or a page when chromium or Playwright is missing: the
    first use fails the test with one line saying how to get it (never a traceback, never a skip)."""

    def __init__(self, why: str):
        self.why = why

    def __getattr__(self, name):
        import pytest

        pytest.fail(self.why, pytrace=False)


def open_browser():
    """``(playwright, browser)``: Debian's chromium driven by Playwright (imported here, not at a
    test module's top, so that a failed Playwright install stops no other test's collection); or
    ``(None, NoBrowser)`` saying what is missing and :data:`INSTALL`."""
    if not Path(CHROMIUM).exists():
        return None, NoBrowser(f"no chromium at {CHROMIUM}: {INSTALL}")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError as exc:
        return None, NoBrowser(f"Playwright is missing ({exc}): pip install -e '.[test]', then {INSTALL}")
    pw = sync_playwright().start()
    try:
        return pw, pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
    except Exception as exc:  # noqa: BLE001 - whatever Playwright raises, the test says it in one line
        pw.stop()
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        return None, NoBrowser(f"chromium at {CHROMIUM} does not start under Playwright ({first}): {INSTALL}")


def launch_chromium(playwright):
    """Debian's chromium through ``playwright`` (bench/: a script, not a test)."""
    assert Path(CHROMIUM).exists(), f"{CHROMIUM} is missing: {INSTALL}"
    return playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)


# The fleet view (tests/system/test_console_triage.py). A script of the tab's own, before the
# page's: a MutationObserver that snapshots what the fleet table and the pending line show after
# every change of the DOM (nodes, texts, attributes) (every rendering: one per WebSocket message, a task each), read from
# the DOM, not from the page's script: [[vehicle, episode, k, attention text, silent] per row],
# and the pending line's (person sender, seq, vehicles).
TRIAGE_SNAPSHOTS = """(() => { window.__snaps = [];
  const snap = () => {
    const body = document.querySelector('#fleet tbody'), pend = document.getElementById('pending');
    if (!body || !body.rows.length) return;
    const rows = Array.from(body.rows).map((tr) => [tr.dataset.vehicle, tr.dataset.episode, tr.dataset.k,
      tr.querySelector('td.attention').textContent, tr.dataset.silent === '1']);
    const s = { rows, pending: [pend.dataset.sender || '', pend.dataset.seq || '', pend.dataset.vehicles || ''] };
    const text = JSON.stringify(s);
    if (text !== window.__last) { window.__last = text; window.__snaps.push(s); }  // other parts of the page change too
  };
  new MutationObserver(snap).observe(document, { childList: true, subtree: true, characterData: true, attributes: true }); })();"""
DASH = "\u2014"


def triage_order(values: dict[str, float | None], fleet: list[str]) -> list[str]:
    """The order the fleet view must show, written apart from the console's (triage.rank): the
    vehicles with a value, largest first, then those without; ties in the fleet's order."""
    valued = [v for v in fleet if values.get(v) is not None]
    valued.sort(key=lambda v: values[v], reverse=True)  # stable: equal values keep the fleet's order
    return valued + [v for v in fleet if values.get(v) is None]


class FleetWatch:
    """The decisions and the person's states of a fleet as a Zenoh session of the test's own
    receives them (each validated by its vehicle's Inbox): ``decisions[(vehicle, episode, k)]``
    is the published attention (None when absent), ``persons[(sender, seq)]`` the pending vehicles."""

    def __init__(self, session, fleet: list[str], max_age: float = 2.0):
        self.fleet = fleet
        self.inbox = {v: P.Inbox(v, max_age=max_age, kinds=(P.Decision, P.Person)) for v in fleet}
        self.decisions: dict[tuple[str, int, int], float | None] = {}
        self.calling: set[tuple[str, int, int]] = set()
        self.persons: dict[tuple[str, int], list[str]] = {}
        self.refused: list = []
        self._lock = threading.Lock()
        keys = [k for v in fleet for k in (P.VehicleKeys(v).decision, P.VehicleKeys(v).person)]
        self._subs = [session.declare_subscriber(k, self._on) for k in keys]

    def _on(self, sample):
        vehicle = P.parse_key(str(sample.key_expr))[0]
        with self._lock:
            msg = self.inbox[vehicle].receive(sample.payload.to_bytes(), str(sample.key_expr), time.time())
            if isinstance(msg, P.Refusal):
                self.refused.append((msg, self.inbox[vehicle].last_detail))
            elif isinstance(msg, P.Decision):
                a = msg.attention
                self.decisions[(vehicle, msg.episode, msg.k)] = None if a is msgspec.UNSET else a
                if msg.authority == "A" and msg.regime in ("override", "handoff"):
                    self.calling.add((vehicle, msg.episode, msg.k))
            else:
                self.persons[(msg.sender, msg.seq)] = [r.vehicle for r in msg.pending]

    def close(self):
        for s in self._subs:
            s.undeclare()


def fleet_snapshots(messages: list[dict]) -> list[dict]:
    """The ``fleet`` messages a page received (a :class:`Reader`'s), as :data:`TRIAGE_SNAPSHOTS`'s
    snapshots: what each would show."""
    out = []
    for m in messages:
        rows = [[r["vehicle"], "" if r["episode"] is None else str(r["episode"]), "" if r["k"] is None else str(r["k"]),
                 DASH if r["attention"] is None else f"{r['attention']:.2f}", r["silent"]] for r in m["rows"]]
        p = m["person"]
        pending = ["", "", ""] if p is None else [p["sender"], str(p["seq"]), ",".join(q["vehicle"] for q in p["pending"])]
        out.append({"rows": rows, "pending": pending})
    return out


def triage_mismatches(snaps: list[dict], watch: FleetWatch, one_at_a_time: bool = False) -> list[str]:
    """What the page showed that the published values contradict, per snapshot: a row for a
    decision nobody published, an attention shown other than the published one (or a dash for a
    value), an order other than :func:`triage_order`'s of the published values, a pending line
    other than the person's state it names; with ``one_at_a_time`` (the messages, sent at every
    decision) two decisions new in one. Empty when every snapshot is right."""
    bad = []
    seen: dict[str, tuple] = {}
    for i, snap in enumerate(snaps):
        now = {r[0]: (r[1], r[2]) for r in snap["rows"]}
        new = sorted(v for v, ek in now.items() if v in seen and seen[v] != ek)
        if one_at_a_time and len(new) > 1:
            bad.append(f"snapshot {i}: decisions of {new} new in one rendering")
        seen = now
        values = {}
        for vehicle, episode, k, text, silent in snap["rows"]:
            if episode == "":
                values[vehicle] = None
                continue
            key = (vehicle, int(episode), int(k))
            if key not in watch.decisions:
                bad.append(f"snapshot {i}: {key} shown, never published")
                continue
            a = watch.decisions[key]
            values[vehicle] = None if silent else a
            if a is None or silent:
                if text != DASH:
                    bad.append(f"snapshot {i}: {key} shows {text!r}, published none")
            elif text == DASH or abs(float(text) - a) > 0.005 + 1e-9:
                bad.append(f"snapshot {i}: {key} shows {text!r}, published {a!r}")
        shown = [r[0] for r in snap["rows"]]
        if shown != triage_order(values, watch.fleet):
            bad.append(f"snapshot {i}: order {shown}, published values {values} give {triage_order(values, watch.fleet)}")
        sender, seq, pending = snap["pending"]
        if sender:
            want = watch.persons.get((sender, int(seq)))
            if want is None or ",".join(want) != pending:
                bad.append(f"snapshot {i}: pending {pending!r} for the person's {sender} #{seq}: {want}")
    return bad
