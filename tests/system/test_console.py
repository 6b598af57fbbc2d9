"""``flipteam console`` without a browser: bad input over its WebSocket (malformed, oversize,
unknown vehicle, out-of-range setpoint, another origin, a read-only page, another operator on
the vehicle) is refused, counted and never forwarded, and the console keeps serving; bad command
lines are one line and exit 2."""

from __future__ import annotations

import json
import secrets
import socket
import subprocess
import sys
import time
from contextlib import contextmanager

import pytest
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from arbiter.core.config import ArbiterConfig
from arbiter.tools.processes import Child, free_port
from tests.support.console import ConsoleProcess, ConsoleStack, hello
from tests.support.processes import ROOT, one_line_error, stop_checked
from tests.support.stack import Stack, forwards, published, wait_until

DEADLINE = 60.0
# The arbiter's operator timeout, generous: these tests are not about it, and on a loaded 2-core
# host the default 0.25 s races the console's answer.
ARBITER = ("--policy", "theorem", "--operator-timeout", "2")


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    # A long page timeout: these pages are scripts that report only when the test says so.
    cs = ConsoleStack(tmp_path_factory.mktemp("console-bad"), "--page-timeout", "30", arbiter_args=ARBITER)
    try:
        yield cs
    finally:
        cs.stop()


@contextmanager
def _pilot(live, **kwargs):
    """A WebSocket of the vehicle's pilot page, once no page of an earlier test is left."""
    wait_until(lambda: not live.lane()["pilot"], DEADLINE, "no pilot page left from an earlier test")
    with live.ws(**kwargs) as ws:
        assert hello(ws)["role"] == "pilot"
        yield ws


def test_bad_page_messages_are_refused_counted_and_never_forwarded(live):
    mark = len(live.records())
    with _pilot(live) as ws:
        bad = ["not json", "[]", '{"type":"input","hold":true}', '{"type":"input","hold":"yes","u":0}',
               '{"type":"input","hold":true,"u":0,"extra":1}', '{"type":"fly"}', '{"type":"input","hold":true,"u":NaN}',
               b"\xff\xfe\x00binary", "x" * 5000]
        for raw in bad:
            ws.send(raw)
        ws.send('{"type":"input","hold":true,"u":1e9}')  # out of range: not clipped, refused
        ws.send('{"type":"input","hold":true,"u":-20.5}')
        ws.send('{"type":"select","vehicle":"nope"}')
        wait_until(lambda: sum(live.status()["refused"].values()) >= len(bad) + 3, DEADLINE, "the refusals counted")
        st = live.status()
        assert st["refused"]["malformed"] == len(bad)
        assert st["refused"]["out-of-range"] == 2 and st["refused"]["unknown-vehicle"] == 1
        # None of it reached the arbiter: the person never held authority, nothing over the limit.
        wait_until(lambda: len(forwards(live.records()[mark:])) >= 10, DEADLINE, "ten steps")
        fw = [f for _, f in forwards(live.records()[mark:])]
        assert all(f.source != "operator" for f in fw) and all(abs(f.u[0]) <= 20 for f in fw)
        refused = [d.fields["refused"] for _, d in published(live.records()[mark:], "diagnostics")]
        assert refused and not any("step/over-limit" in r for r in refused)
        # ... and the console still serves: a good message after the bad ones flies.
        ws.send('{"type":"input","hold":true,"u":0.5}')
        wait_until(lambda: any(f.source == "operator" and f.u == [0.5] for _, f in forwards(live.records()[mark:])),
                   DEADLINE, "the good input flying")
        ws.send('{"type":"input","hold":false,"u":0}')


def test_a_page_of_another_origin_is_refused(live):
    before = live.status()["refused"]["foreign-origin"]
    # "null": the Origin of a sandboxed iframe, a data: or file: page
    origins = ("http://evil.example", f"http://127.0.0.1:{live.port + 1}", "null", None)
    for origin in origins:
        with pytest.raises(InvalidStatus) as exc:
            live.ws(origin=origin)
        assert exc.value.response.status_code == 403
    assert live.status()["refused"]["foreign-origin"] == before + len(origins)
    assert not live.lane()["pilot"]  # none of them became the pilot


def test_an_unknown_vehicle_is_refused(live):
    before = live.status()["refused"]["unknown-vehicle"]
    with pytest.raises(InvalidStatus):
        live.ws(query="?vehicle=v9")
    assert live.status()["refused"]["unknown-vehicle"] == before + 1


def test_a_second_page_is_read_only_and_its_inputs_are_refused(live):
    mark = len(live.records())
    with _pilot(live) as first, live.ws() as second:
        h = hello(second)
        assert h["role"] == "viewer" and "another tab" in h["why"]
        before = live.status()["refused"]["read-only"]
        second.send('{"type":"input","hold":true,"u":1.0}')
        wait_until(lambda: live.status()["refused"]["read-only"] == before + 1, DEADLINE, "the refusal counted")
        wait_until(lambda: len(forwards(live.records()[mark:])) >= 10, DEADLINE, "ten steps")
        assert all(f.source != "operator" for _, f in forwards(live.records()[mark:]))


def test_a_valid_message_over_4_kib_is_malformed(live):
    """Exactly a message the page sends (an input holding the key), valid JSON, padded past
    MAX_MESSAGE (4 KiB) with whitespace: refused as malformed, never flown."""
    mark = len(live.records())
    big = '{"type":"input","hold":true,"u":0.5' + " " * 4096 + "}"
    assert json.loads(big) == {"type": "input", "hold": True, "u": 0.5} and len(big) > 4096
    with _pilot(live) as ws:
        before = live.status()["refused"]
        ws.send(big)
        ws.send(big.encode())  # a binary frame of the same
        ws.send('{"type":"input","hold":false,"u":1e9}')  # the marker after them: out-of-range
        wait_until(lambda: live.status()["refused"]["out-of-range"] == before["out-of-range"] + 1, DEADLINE,
                   "the marker refused")
        assert live.status()["refused"]["malformed"] == before["malformed"] + 2
        wait_until(lambda: len(forwards(live.records()[mark:])) >= 10, DEADLINE, "ten steps")
        assert all(f.source != "operator" for _, f in forwards(live.records()[mark:]))


def test_a_frame_over_64_kib_closes_the_socket_and_is_counted(live):
    """A frame up to 64 KiB (16 * MAX_MESSAGE) is read and refused as malformed; one byte more
    and the console closes the WebSocket (1009, message too big) and counts it ``oversize``."""
    with _pilot(live) as ws:
        before = live.status()["refused"]
        ws.send("x" * (64 * 1024))
        wait_until(lambda: live.status()["refused"]["malformed"] == before["malformed"] + 1, DEADLINE,
                   "64 KiB read and refused")
        ws.send("x" * (64 * 1024 + 1))
        closed, end = None, time.monotonic() + DEADLINE
        while closed is None and time.monotonic() < end:  # the page's messages, then the close
            try:
                ws.recv(timeout=DEADLINE)
            except ConnectionClosed as exc:
                closed = exc
        assert closed is not None and closed.rcvd is not None and closed.rcvd.code == 1009, closed
    wait_until(lambda: live.status()["refused"]["oversize"] == before["oversize"] + 1, DEADLINE, "oversize counted")
    assert live.status()["refused"]["malformed"] == before["malformed"] + 1
    with _pilot(live):  # the console still serves: its pilot page went with the socket
        pass


def test_a_second_console_is_read_only(live):
    """Two operators on one vehicle: while this console's page flies v1 (its node holds the
    vehicle's operator token), a second console's page is read-only and its inputs refused."""
    mark = len(live.records())
    other = ConsoleProcess(live.stack.endpoint, "--page-timeout", "30", "--mode", "client")
    try:
        with _pilot(live) as ws:
            wait_until(lambda: live.lane()["answering"], DEADLINE, "the pilot's node answering")
            with other.ws() as second:
                h = hello(second)
                assert h["role"] == "viewer" and "another operator" in h["why"], h
                second.send('{"type":"input","hold":true,"u":1.0}')
                wait_until(lambda: other.status()["refused"]["read-only"] == 1, DEADLINE, "the refusal counted")
                assert not other.lane()["pilot"] and not other.lane()["answering"]
            ws.send('{"type":"input","hold":false,"u":0}')
            wait_until(lambda: len(forwards(live.records()[mark:])) >= 10, DEADLINE, "ten steps")
            assert all(f.source != "operator" for _, f in forwards(live.records()[mark:]))
    finally:
        other.stop()


def _console(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "arbiter", "console", *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.parametrize("args, fragment", [
    (["--vehicle", "a/b"], "--vehicle"),
    (["--port", "70000"], "--port"),
    (["--scenario", "no-such-scenario"], "--scenario"),
    (["--connect", "tcp/nowhere"], "endpoint"),
    (["--recording", "/nonexistent/recording"], "--recording"),
    (["--fleet", "2", "--vehicle", "v1"], "--fleet"),
    (["--u-limit", "0"], "--u-limit"),
    (["--u-limit", "-1"], "--u-limit"),
    (["--u-limit", "nan"], "--u-limit"),
    (["--u-limit", "inf"], "--u-limit"),
    (["--u-limit", f"{ArbiterConfig().u_limit * 1.25:g}"], "above the arbiter's limit"),
    (["--page-timeout", "0"], "--page-timeout"),
    (["--page-timeout", "nan"], "--page-timeout"),
    (["--page-timeout", "inf"], "--page-timeout"),
])
def test_bad_command_lines_are_one_line(args, fragment):
    r = _console(*args)
    assert r.returncode == 2
    assert fragment in one_line_error(r.returncode, r.stderr, "flipteam console")


def test_a_busy_port_is_one_line():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = _console("--port", str(port), "--duration", "0")
        assert r.returncode == 2 and "cannot listen" in one_line_error(r.returncode, r.stderr, "flipteam console")


def test_another_address_than_loopback_warns(tmp_path):
    r = _console("--host", "0.0.0.0", "--port", "0", "--duration", "0", "--connect", "tcp/127.0.0.1:1",
                 "--mode", "peer")
    assert r.returncode == 0, r.stderr
    assert "warning: serving on 0.0.0.0" in r.stderr


def test_with_the_routers_access_control_only_the_operator_role_flies(tmp_path):
    """Through a router with docs/security.md's ACL: a console with the monitor's credentials
    shows the vehicle but cannot fly it (its token and intents are dropped at the router); one
    with operator-v1's credentials flies."""
    from tests.system.test_security import _router  # the router with users and ACL of those tests

    users = {u: f"{u}-" + secrets.token_hex(8) for u in ("arbiter-v1", "operator-v1", "monitor")}
    acl = json.loads((ROOT / "docker" / "acl.json").read_text())
    router, ep, creds = _router(tmp_path, acl, users)
    st = Stack(tmp_path, "--policy", "theorem", "--auth-file", creds["arbiter-v1"], clock="realtime",
               operator=False, router=ep, await_operator=0)
    consoles = []
    try:
        wait_until(lambda: (st.record / "events.jsonl").exists() and forwards(st.records()), DEADLINE, "steps")
        for user in ("monitor", "operator-v1"):
            port = free_port(socket.SOCK_STREAM)
            consoles.append((user, port, Child(f"console-{user}", [
                "console", "--mode", "client", "--connect", ep, "--auth-file", creds[user], "--port", str(port),
                "--page-timeout", "30"])))
        for user, port, con in consoles:
            wait_until(lambda: any("open http://" in ln for ln in con.lines), DEADLINE, f"{user}'s console")
            url = f"ws://127.0.0.1:{port}/ws"
            with connect(url, origin=f"http://127.0.0.1:{port}", open_timeout=20) as ws:
                assert hello(ws)["role"] == "pilot"  # nobody else holds v1's token
                mark = len(st.records())
                ws.send('{"type":"input","hold":true,"u":0.5}')
                if user == "monitor":
                    wait_until(lambda: len(forwards(st.records()[mark:])) >= 20, DEADLINE, "twenty steps")
                    assert all(f.source != "operator" for _, f in forwards(st.records()[mark:]))
                else:
                    wait_until(lambda: any(f.source == "operator" and f.u == [0.5]
                                           for _, f in forwards(st.records()[mark:])), DEADLINE, "operator-v1 flying")
                ws.send('{"type":"input","hold":false,"u":0}')
    finally:
        for _, _, con in consoles:
            con.stop()
        st.stop()
        stop_checked(router)
