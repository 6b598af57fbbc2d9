"""The command line: a bad configuration is one clear line and exit status 2, never a traceback."""

import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from plant_sim import cli
from tests.support.harness import GroundLink, PlantProcess, free_port

REPO = Path(__file__).resolve().parents[2]


def run_plant(*args, timeout=30):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-m", "plant_sim", *args], capture_output=True, text=True,
                          timeout=timeout, env=env, stdin=subprocess.DEVNULL)


def assert_one_line_error(result, fragment):
    assert result.returncode == 2, result
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("flipteam plant: error: ") and fragment in lines[0], lines[0]
    assert "Traceback" not in result.stderr


def test_unknown_scenario_process():
    assert_one_line_error(run_plant("--scenario", "no-such-scenario"), "no-such-scenario")


def test_busy_port_process():
    # held the way pymavlink's udpin holds it (SO_REUSEADDR), which would otherwise share the port
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        assert_one_line_error(run_plant("--mavlink", f"udpin:127.0.0.1:{port}"), "address already in use")


def test_unreadable_key_process(tmp_path):
    assert_one_line_error(run_plant("--signing-key", str(tmp_path / "missing.key")), "cannot read signing key")
    short = tmp_path / "short.key"
    short.write_bytes(b"\x00" * 16)
    assert_one_line_error(run_plant("--signing-key", str(short)), "expected 32 raw bytes or 64 hex")


@pytest.mark.parametrize("argv, fragment", [
    (["--rate", "abc"], "--rate"),
    (["--rate", "-5"], "must be > 0"),
    (["--rate", "5000"], "at most 1000"),
    (["--accel-limit", "nan"], "must be finite"),
    (["--setpoint-timeout", "0"], "must be > 0"),
    (["--clock", "warp"], "--clock"),
    (["--speed", "3"], "--speed needs --clock accelerated"),
    (["--seed", "-1"], "must be >= 0"),
    (["--measurement-noise", "0.1,0.2,0.3"], "SIGMA_ALT"),
    (["--mavlink", "tcp:127.0.0.1:5760"], "expected udpin:HOST:PORT"),
    (["--mavlink", "udpout:127.0.0.1:99999"], "port must be 1..65535"),
    (["--mavlink", "udpout:127.0.0.1"], "udpout:HOST:PORT"),
    (["--mavlink", "udpout:no-such-host.invalid:14540"], "cannot resolve host"),
    (["--mavlink", "udpin:10.255.255.1:14540"], "cannot listen"),
    (["--initial-altitude", "1e9"], "initial altitude"),
    (["--no-such-option"], "unrecognized arguments"),
], ids=lambda v: " ".join(v) if isinstance(v, list) else None)
def test_bad_options_in_process(argv, fragment, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("flipteam plant: error: ") and fragment in err[0], err


def test_bad_scenario_file_and_dt(tmp_path, capsys):
    broken = tmp_path / "broken.toml"
    broken.write_text("dt = [")
    assert cli.main(["--scenario", str(broken)]) == 2
    ms = tmp_path / "fractional-ms.toml"
    ms.write_text((REPO / "arbiter/scenarios/quadrotor-altitude.toml").read_text()
                  .replace("dt = 0.1", "dt = 0.0005"))
    assert cli.main(["--scenario", str(ms), "--clock", "lockstep"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "whole number of milliseconds" in err[1], err


def test_unwritable_tlog(tmp_path, capsys):
    assert cli.main(["--tlog", str(tmp_path / "no" / "such" / "dir.tlog")]) == 2
    assert "cannot write" in capsys.readouterr().err


def test_help_exits_zero(capsys):
    assert cli.main(["--help"]) == 0
    assert "flipteam plant" in capsys.readouterr().out


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signals_stop_cleanly(sig):
    port = free_port()
    with GroundLink(port) as link:
        plant = PlantProcess(port).start()
        try:
            assert link.wait_heartbeat(15) is not None
        finally:
            rc = plant.stop(sig)
    assert rc == 0 and "Traceback" not in plant.stderr and plant.stats is not None


def test_duration_ends_the_run_and_udpin_serves_a_client_that_sends_first():
    port = free_port()
    plant = PlantProcess(None, "--clock", "lockstep", "--duration", "2.5", url=f"udpin:127.0.0.1:{port}").start()
    try:
        from arbiter.io.mavlink import MAV_CMD_SIM_RESET
        from tests.support.harness import mavlink, mavutil
        client = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=191)
        try:
            ack = None
            for _ in range(40):  # until the vehicle is up: it learns our address from what we send
                client.mav.command_long_send(1, 1, MAV_CMD_SIM_RESET, 0, 11, 0, float("nan"),
                                             float("nan"), 0, 0, 0)
                ack = client.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.25)
                if ack is not None:
                    break
            assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
        finally:
            client.close()
        plant.proc.wait(15)
    finally:
        rc = plant.stop()
    assert rc == 0 and plant.stats["resets_accepted"] >= 1
