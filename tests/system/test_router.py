"""``flipteam router`` as a real process: clients meet through it, routers chain with --connect,
--users/--acl admit and filter, and bad configurations end in one line and exit 2."""

import json
import queue
import socket
import time

import pytest

from arbiter.tools.router import main
from arbiter.io.zenoh_session import ZenohOptions, ZenohSetupError, open_session, session
from tests.support.processes import free_endpoint, one_line_error, start, start_router, stop_checked


def put_until_received(sender, receiver, key, timeout=60.0) -> bytes:
    """Put on ``key`` from ``sender`` every 50 ms until ``receiver`` (subscribed to ``key``) has it:
    a subscription takes a moment to reach the other side of a router."""
    got: queue.Queue = queue.Queue()
    sub = receiver.declare_subscriber(key, lambda s: got.put(s.payload.to_bytes()))
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            sender.put(key, b"hello")
            try:
                return got.get(timeout=0.05)
            except queue.Empty:
                pass
        raise AssertionError(f"no sample on {key} within {timeout} s")
    finally:
        sub.undeclare()


def test_put_crosses_the_router_and_sigterm_exits_0():
    ep = free_endpoint()
    router = start_router(["--listen", ep], ep)
    try:
        opts = ZenohOptions(mode="client", connect=(ep,))
        with session(opts) as a, session(opts) as b:
            assert put_until_received(a, b, "flipteam/v1/state") == b"hello"
    finally:
        rc, err = stop_checked(router)
    assert rc == 0, err
    assert f"listening on {ep}" in err and "stopped after" in err and "Traceback" not in err


def test_routers_chain_with_connect():
    """Two machines' routers: B --connect A; a client of B reaches a client of A."""
    ep_a, ep_b = (free_endpoint() for _ in range(2))
    a = start_router(["--listen", ep_a, "--quiet"], ep_a)
    try:
        b = start_router(["--listen", ep_b, "--connect", ep_a, "--quiet"], ep_b)
    except BaseException:
        stop_checked(a)
        raise
    try:
        with session(ZenohOptions(mode="client", connect=(ep_a,))) as on_a, \
                session(ZenohOptions(mode="client", connect=(ep_b,))) as on_b:
            put_until_received(on_b, on_a, "flipteam/v7/operator/intent")
    finally:
        results = [stop_checked(b), stop_checked(a)]
    assert [rc for rc, _ in results] == [0, 0] and all(err == "" for _, err in results), results


ACL = {
    "enabled": True,
    "default_permission": "deny",
    "rules": [
        {"id": "operator-puts", "messages": ["put"], "flows": ["ingress", "egress"], "permission": "allow",
         "key_exprs": ["flipteam/*/operator/**"]},
        {"id": "subscribe", "messages": ["declare_subscriber"], "flows": ["ingress", "egress"],
         "permission": "allow", "key_exprs": ["flipteam/**"]},
    ],
    "subjects": [{"id": "operators", "usernames": ["op"]}, {"id": "viewers", "usernames": ["viewer"]}],
    "policies": [{"rules": ["operator-puts"], "subjects": ["operators"]},
                 {"rules": ["operator-puts", "subscribe"], "subjects": ["viewers"]}],
}


def test_users_and_acl(tmp_path):
    """--users refuses a wrong password; --acl passes a permitted put and drops a forbidden one."""
    (tmp_path / "users").write_text("op:secret\nviewer:seen\n")
    (tmp_path / "acl.json").write_text(json.dumps(ACL))
    for name, cred in [("op", "op:secret"), ("viewer", "viewer:seen"), ("bad", "op:wrong")]:
        (tmp_path / name).write_text(cred + "\n")
    ep = free_endpoint()
    # Up once the right credentials are admitted.
    router = start_router(["--listen", ep, "--users", str(tmp_path / "users"), "--acl", str(tmp_path / "acl.json")],
                          ep, auth_file=str(tmp_path / "op"))
    try:
        def client(name):
            return session(ZenohOptions(mode="client", connect=(ep,), auth_file=str(tmp_path / name)))

        with pytest.raises(ZenohSetupError, match="credentials were refused"):
            open_session(ZenohOptions(mode="client", connect=(ep,), auth_file=str(tmp_path / "bad")))
        with client("op") as op, client("viewer") as viewer:
            seen: queue.Queue = queue.Queue()
            sub = viewer.declare_subscriber("flipteam/**", lambda s: seen.put(str(s.key_expr)))
            put_until_received(op, viewer, "flipteam/v1/operator/intent")
            op.put("flipteam/v1/decision", b"forged")  # not an operator key: dropped by the router
            # A fence: the same session's next put, on one transport and one priority, so it comes
            # after the forged one would have.
            op.put("flipteam/v1/operator/setpoint", b"after")
            keys = set()
            while "flipteam/v1/operator/setpoint" not in keys:
                keys.add(seen.get(timeout=60))
            sub.undeclare()
        assert "flipteam/v1/decision" not in keys, keys
    finally:
        rc, err = stop_checked(router)
    assert rc == 0 and "(authenticated)" in err, err
    # ... and it was dropped at the router, which counted it.
    stats = json.loads(next(ln for ln in err.splitlines() if ln.startswith("flipteam router: stats "))
                       .split(" stats ", 1)[1])
    assert stats["acl_denied_by"] == {"op put (ingress) flipteam/v1/decision": 1}, stats


def test_duration_and_quiet():
    proc = start(["router", "--listen", free_endpoint(), "--duration", "0.2", "--quiet"])
    out, err = proc.communicate(timeout=120)  # a hang fails here; how long it takes is not the claim
    assert (proc.returncode, out, err) == (0, "", "")


def test_busy_port_subprocess():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
        proc = start(["router", "--listen", ep])
        _, err = proc.communicate(timeout=20)
    line = one_line_error(proc.returncode, err, "flipteam router")
    assert ep in line and "in use" in line


def _write(tmp_path, name, text):
    (tmp_path / name).write_text(text)
    return str(tmp_path / name)


BAD = [
    (["--frobnicate"], "unrecognized arguments"),
    (["--listen", "nonsense"], "bad listen endpoint"),
    (["--listen", "tcp/127.0.0.1:99999"], "bad listen endpoint"),
    (["--connect", "tcp/127.0.0.1"], "bad connect endpoint"),
    (["--users", "/nonexistent/users"], "auth dictionary file"),
    (["--acl", "/nonexistent/acl.json"], "cannot read"),
    (["--acl", "{tmp}/notjson"], "not JSON"),
    (["--acl", "{tmp}/list.json"], "expected a JSON object"),
    (["--lease-ms", "0"], "--lease-ms"),
    (["--lease-ms", "soon"], "not an integer"),
    (["--duration", "-1"], "--duration"),
    (["--duration", "nan"], "--duration"),
]


@pytest.mark.parametrize("args,needle", BAD)
def test_bad_config_one_line_exit_2(args, needle, tmp_path, capsys):
    _write(tmp_path, "notjson", "{rules: [")
    _write(tmp_path, "list.json", "[]")
    assert main([a.replace("{tmp}", str(tmp_path)) for a in args]) == 2
    err = capsys.readouterr().err
    one_line_error(2, err, "flipteam router")
    assert needle in err, err
