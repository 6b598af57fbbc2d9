"""``flipteam console`` without a browser: bad input over its WebSocket (malformed, unknown
vehicle, out-of-range setpoint, another origin, a read-only page) is refused, counted and never
forwarded, and the console keeps serving; bad command lines are one line and exit 2."""

from __future__ import annotations

import json
import secrets
import socket
import subprocess
import sys

import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from arbiter.tools.processes import Child, free_port
from tests.support.console import ConsoleStack
from tests.support.processes import ROOT, one_line_error, stop
from tests.support.stack import Stack, forwards, published, wait_until

DEADLINE = 60.0


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    # A long page timeout: these pages are scripts that report only when the test says so.
    cs = ConsoleStack(tmp_path_factory.mktemp("console-bad"), "--page-timeout", "30")
    try:
        yield cs
    finally:
        cs.stop()


OWN = "own"


def _ws(live, origin=OWN, query=""):
    """A WebSocket to the console, with the Origin header of its own page (``origin=None``: none)."""
    return connect(live.url.replace("http://", "ws://") + "ws" + query,
                   origin=live.origin if origin == OWN else origin, open_timeout=20)


def _hello(ws):
    while True:
        m = json.loads(ws.recv(timeout=20))
        if m["type"] == "hello":
            return m


def test_bad_page_messages_are_refused_counted_and_never_forwarded(live):
    mark = len(live.records())
    with _ws(live) as ws:
        assert _hello(ws)["role"] == "pilot"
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
    for origin in ("http://evil.example", f"http://127.0.0.1:{live.port + 1}", None):
        with pytest.raises(InvalidStatus) as exc:
            _ws(live, origin=origin)
        assert exc.value.response.status_code == 403
    assert live.status()["refused"]["foreign-origin"] == before + 3
    assert not live.lane()["pilot"]  # none of them became the pilot


def test_an_unknown_vehicle_is_refused(live):
    before = live.status()["refused"]["unknown-vehicle"]
    with pytest.raises(InvalidStatus):
        _ws(live, query="?vehicle=v9")
    assert live.status()["refused"]["unknown-vehicle"] == before + 1


def test_a_second_page_is_read_only_and_its_inputs_are_refused(live):
    mark = len(live.records())
    with _ws(live) as first, _ws(live) as second:
        assert _hello(first)["role"] == "pilot"
        hello = _hello(second)
        assert hello["role"] == "viewer" and "read-only" in hello["why"]
        before = live.status()["refused"]["read-only"]
        second.send('{"type":"input","hold":true,"u":1.0}')
        wait_until(lambda: live.status()["refused"]["read-only"] == before + 1, DEADLINE, "the refusal counted")
        wait_until(lambda: len(forwards(live.records()[mark:])) >= 10, DEADLINE, "ten steps")
        assert all(f.source != "operator" for _, f in forwards(live.records()[mark:]))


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
                assert _hello(ws)["role"] == "pilot"  # nobody else holds v1's token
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
        stop(router)
