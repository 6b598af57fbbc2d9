"""flipteam operator: bad configuration gives one clear line on stderr and exit 2."""

import os
import socket
import subprocess
import sys
import time

import pytest

from arbiter.io.zenoh_session import ZenohOptions, ZenohSetupError, check_endpoint, open_session, read_auth_file
from operator_sim.cli import main

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(*args, timeout=20):
    return subprocess.run([sys.executable, "-m", "operator_sim", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


def one_line_error(res):
    assert res.returncode == 2, (res.returncode, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("flipteam operator: error: ")
    assert "Traceback" not in res.stderr
    return lines[0]


def test_unreachable_endpoint_in_client_mode():
    port = free_port()
    line = one_line_error(run("--mode", "client", "--connect", f"tcp/127.0.0.1:{port}"))
    assert f"tcp/127.0.0.1:{port}" in line and "cannot connect" in line


def test_busy_listen_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        line = one_line_error(run("--listen", f"tcp/127.0.0.1:{port}"))
        assert f"tcp/127.0.0.1:{port}" in line and "in use" in line


BAD = [
    (["--scenario", "no-such-scenario"], "no-such-scenario"),
    (["--profile", "0.3,0.3"], "horizon"),
    (["--profile", ",".join(["0.3"] * 29 + ["1.0"])], "outside (0, 1)"),
    (["--profile", "a,b"], "--profile"),
    (["--propensity", "0"], "outside (0, 1)"),
    (["--propensity", "nan"], "outside (0, 1)"),
    (["--connect", "tcp/127.0.0.1"], "bad connect endpoint"),
    (["--connect", "nonsense"], "bad connect endpoint"),
    (["--listen", "tcp/127.0.0.1:99999"], "bad listen endpoint"),
    (["--mode", "router"], "invalid choice"),
    (["--vehicle", "a/b"], "invalid vehicle id"),
    (["--vehicle", "*"], "invalid vehicle id"),
    (["--spontaneous-rate", "1.5"], "spontaneous"),
    (["--response-delay", "-1"], "--response-delay"),
    (["--auth-file", "/nonexistent/auth"], "auth file"),
    (["--lease-ms", "0"], "--lease-ms"),
    (["--frobnicate"], "unrecognized"),
]


@pytest.mark.parametrize("args,needle", BAD)
def test_bad_config_in_process(args, needle, capsys):
    assert main(args) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and needle in err, err


def test_bad_config_subprocess():
    line = one_line_error(run("--scenario", "no-such-scenario"))
    assert "no-such-scenario" in line


def test_bad_scenario_file(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text("E = [[1.0]]\n")
    assert "s.toml" in one_line_error(run("--scenario", str(f)))


def test_help_exits_zero(capsys):
    assert main(["--help"]) == 0
    assert "flipteam operator" in capsys.readouterr().out


def test_check_endpoint():
    for ok in ["tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tcp/localhost:0", "udp/10.0.0.1:1?rel=0",
               "unixsock-stream/tmp/z.sock"]:
        check_endpoint(ok, role="listen")
    for bad in ["", "tcp/127.0.0.1", "127.0.0.1:7447", "foo/bar:1", "tcp/127.0.0.1:70000", "tcp/a b:1"]:
        with pytest.raises(ZenohSetupError):
            check_endpoint(bad)
    with pytest.raises(ZenohSetupError):
        check_endpoint("tcp/127.0.0.1:0", role="connect")


def test_auth_file(tmp_path):
    f = tmp_path / "auth"
    f.write_text("# comment\n\noperator:s3cret:with-colon\n")
    assert read_auth_file(f) == ("operator", "s3cret:with-colon")
    for bad in ("s3cret\n", "op:\n", ":s3cret\n", "\n# only a comment\n"):
        f.write_text(bad)
        with pytest.raises(ZenohSetupError) as e:
            read_auth_file(f)
        assert "s3cret" not in str(e.value) and "user:password" in str(e.value)


def test_auth_against_router(tmp_path):
    """A router with a dictionary file admits the right password and refuses a wrong one."""
    (tmp_path / "dict").write_text("op:secret\n")
    (tmp_path / "good").write_text("op:secret\n")
    (tmp_path / "bad").write_text("op:wrong\n")
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(ZenohOptions(mode="router", listen=(ep,), auth_dictionary_file=str(tmp_path / "dict")))
    try:
        s = open_session(ZenohOptions(mode="client", connect=(ep,), auth_file=str(tmp_path / "good")))
        s.close()
        with pytest.raises(ZenohSetupError) as e:
            open_session(ZenohOptions(mode="client", connect=(ep,), auth_file=str(tmp_path / "bad")))
        assert ep in str(e.value) and "wrong" not in str(e.value)
    finally:
        router.close()


def test_peer_connect_timeout():
    ep = f"tcp/127.0.0.1:{free_port()}"
    s = open_session(ZenohOptions(mode="peer", connect=(ep,)))  # peer: silent, retries in background
    s.close()
    with pytest.raises(ZenohSetupError) as e:
        open_session(ZenohOptions(mode="peer", connect=(ep,), connect_timeout_ms=200))
    assert ep in str(e.value) and "timed out" in str(e.value)


def test_lowlatency_transport_is_configured_and_meets_the_default_one():
    """flipteam's sessions ask for zenoh's low-latency transport (with QoS off, which it needs);
    ``lowlatency=False`` leaves zenoh's defaults. A session of either kind still exchanges
    samples with one of the other kind: the transport is negotiated per link."""
    import json
    import threading

    from arbiter.io.zenoh_session import LOWLATENCY, make_config

    ep = f"tcp/127.0.0.1:{free_port()}"
    on = make_config(ZenohOptions(mode="peer", listen=(ep,)))
    off = make_config(ZenohOptions(mode="peer", listen=(ep,), lowlatency=False))
    for key, value in LOWLATENCY.items():
        assert json.loads(on.get_json(key)) == value
        assert json.loads(off.get_json(key)) != value
    for listener_ll, connector_ll in ((True, False), (False, True), (True, True)):
        ep = f"tcp/127.0.0.1:{free_port()}"
        got = threading.Event()
        a = open_session(ZenohOptions(mode="peer", listen=(ep,), lowlatency=listener_ll))
        b = None
        try:
            sub = a.declare_subscriber("flipteam-test/ll", lambda s: got.set())
            b = open_session(ZenohOptions(mode="peer", connect=(ep,), lowlatency=connector_ll))
            deadline = time.monotonic() + 10
            while not got.is_set() and time.monotonic() < deadline:
                b.put("flipteam-test/ll", b"x")
                got.wait(0.1)
            assert got.is_set(), (listener_ll, connector_ll)
            sub.undeclare()
        finally:
            if b is not None:
                b.close()
            a.close()
