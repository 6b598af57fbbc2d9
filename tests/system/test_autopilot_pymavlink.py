"""pymavlink's own decoding (``mavutil``'s ``flightmode``, ``set_mode``) on ``flipteam plant --autopilot
px4|ardupilot`` (issue 25 §1), the safety pilot on the ``--gcs`` link, and the new flags' refusals.

Two pymavlink endpoints listen: the companion (``--mavlink``) and the ground station (``--gcs``). Waits
poll on the messages received, with generous deadlines; a companion's setpoint stream and the pilot's
MANUAL_CONTROL are sent at 20 Hz while waiting. No timing assertion.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.support.harness import GroundLink, PlantProcess, free_port, mavlink

REPO = Path(__file__).resolve().parents[2]
DEADLINE = 20.0  # s
PERIOD = 0.05  # s: 20 Hz, MAVSDK's and MAVROS's setpoint rate


class Endpoint(GroundLink):
    """A GroundLink that keeps sending its ``stream`` at 20 Hz while any endpoint waits (one thread:
    the companion's setpoints go on while the test waits on the ground station, and the other way)."""

    live: list = []  # every open endpoint

    def __init__(self, port: int, source_component: int) -> None:
        super().__init__(port, source_component=source_component)
        self.stream = None  # called every PERIOD while waiting
        self._next = 0.0
        Endpoint.live.append(self)

    def close(self) -> None:
        if self in Endpoint.live:
            Endpoint.live.remove(self)
        super().close()

    def pump(self) -> None:
        if self.stream is not None and time.monotonic() >= self._next:
            self._next = time.monotonic() + PERIOD
            self.stream()

    def wait(self, predicate, timeout: float = DEADLINE):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for e in Endpoint.live:
                e.pump()
            m = super().wait(predicate, timeout=min(PERIOD, max(0.0, end - time.monotonic())))
            if m is not None:
                return m
        return None

    def drain(self) -> None:
        """Read what is queued (what was sent while nobody read this endpoint)."""
        while (m := self.conn.recv_msg()) is not None:
            self.received.append(m)

    def wait_mode(self, name: str, armed: bool | None = None):
        """The first HEARTBEAT pymavlink names ``name`` (and armed, if asked); its flightmode."""
        def ok(m):
            return (m.get_type() == "HEARTBEAT" and self.conn.flightmode == name
                    and (armed is None or bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED) == armed))
        m = self.wait(ok)
        assert m is not None, f"no HEARTBEAT in {name} (last: {self.conn.flightmode})"
        return self.conn.flightmode

    def setpoints(self, afz: float) -> None:
        def send():
            self.conn.mav.set_position_target_local_ned_send(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 3135,
                                                             0, 0, 0, 0, 0, 0, 0.0, 0.0, afz, 0, 0)
        self.stream = send

    def arm(self) -> None:
        self.conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        ack = self.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
        assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED, ack


@pytest.fixture
def plant(request):
    """(plant, companion, gcs): the plant with the test's flags, its --mavlink and --gcs listeners."""
    port, gcs_port = free_port(), free_port()
    companion, gcs = Endpoint(port, 191), Endpoint(gcs_port, 190)
    proc = PlantProcess(port, *request.param, "--gcs", f"udpout:127.0.0.1:{gcs_port}").start()
    try:
        companion.wait_heartbeat(DEADLINE)
        gcs.wait_heartbeat(DEADLINE)
        yield proc, companion, gcs
    finally:
        proc.stop()
        companion.close()
        gcs.close()


PX4_TAKEOVER = ("--autopilot", "px4", "--start", "airborne:10", "--param", "COM_RC_OVERRIDE=2")


@pytest.mark.parametrize("plant", [PX4_TAKEOVER], indirect=True)
def test_px4_offboard_then_the_pilots_sticks_give_posctl(plant):
    proc, companion, gcs = plant
    assert companion.conn.flightmode == "POSCTL"
    companion.setpoints(0.0)
    companion.wait_type("HEARTBEAT", DEADLINE)  # a second of stream at least
    companion.wait_type("HEARTBEAT", DEADLINE)
    deadline = time.monotonic() + DEADLINE
    while companion.conn.flightmode != "OFFBOARD" and time.monotonic() < deadline:
        companion.conn.set_mode("OFFBOARD")  # pymavlink's set_mode_px4: DO_SET_MODE (1, 6, 0)
        companion.wait(lambda m: m.get_type() == "COMMAND_ACK", 2.0)
        companion.wait(lambda m: m.get_type() == "HEARTBEAT", 2.0)
    assert companion.wait_mode("OFFBOARD", armed=True) == "OFFBOARD"
    sticks = iter([(0, 0, 500, 0)] * 5 + [(800, 0, 500, 0)] * 1000)
    gcs.stream = lambda: gcs.conn.mav.manual_control_send(1, *next(sticks), 0)
    assert gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and m.text == "Pilot took over using sticks")
    gcs.stream = None
    assert companion.wait_text("Pilot took over using sticks", DEADLINE)
    assert companion.wait_mode("POSCTL") == "POSCTL"
    proc.stop()
    assert proc.stats["mode"] == "POSCTL" and proc.stats["manual_control"] > 0


@pytest.mark.parametrize("plant", [("--autopilot", "px4", "--start", "airborne:10")], indirect=True)
def test_px4_sticks_do_not_take_over_by_default_but_the_mode_switch_does(plant):
    proc, companion, gcs = plant
    companion.setpoints(0.0)
    deadline = time.monotonic() + DEADLINE
    while companion.conn.flightmode != "OFFBOARD" and time.monotonic() < deadline:
        companion.conn.set_mode("OFFBOARD")
        companion.wait(lambda m: m.get_type() == "HEARTBEAT", 2.0)
    assert companion.wait_mode("OFFBOARD") == "OFFBOARD"
    sticks = iter([(0, 0, 500, 0)] * 5 + [(800, 0, 500, 0)] * 1000)
    gcs.stream = lambda: gcs.conn.mav.manual_control_send(1, *next(sticks), 0)
    gcs.drain()
    for _ in range(3):  # COM_RC_OVERRIDE = 1 (its default): offboard is not overridden by the sticks
        assert gcs.wait_type("HEARTBEAT", DEADLINE) and gcs.conn.flightmode == "OFFBOARD"
    gcs.stream = None
    gcs.conn.set_mode("POSCTL")  # on --gcs: the RC mode switch
    assert companion.wait_mode("POSCTL") == "POSCTL"
    assert "Pilot took over using sticks" not in companion.texts()


@pytest.mark.parametrize("plant", [("--autopilot", "ardupilot", "--start", "airborne:8",
                                    "--param", "GUID_TIMEOUT=0.5")], indirect=True)
def test_ardupilot_guided_loiter_rc_channels_and_guid_timeout(plant):
    proc, companion, gcs = plant
    assert companion.conn.flightmode == "LOITER"
    rc = gcs.wait_type("RC_CHANNELS", DEADLINE)
    assert rc is not None and rc.chancount == 8 and 1000 <= rc.chan5_raw <= 2000
    assert companion.wait_type("RC_CHANNELS", DEADLINE) is not None
    companion.conn.set_mode("GUIDED")  # pymavlink's set_mode_apm
    assert companion.wait_mode("GUIDED", armed=True) == "GUIDED"
    companion.setpoints(-1.0)  # 1 m/s^2 up
    climbing = companion.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.vz < -0.5)
    assert climbing is not None
    assert companion.wait_type("POSITION_TARGET_LOCAL_NED", DEADLINE) is not None  # applied: echoed
    companion.stream = None  # the setpoints stop: GUID_TIMEOUT, then decelerate and hold
    still = companion.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED" and abs(m.vz) < 0.05)
    assert still is not None
    for _ in range(2):
        assert companion.wait_type("HEARTBEAT", DEADLINE) and companion.conn.flightmode == "GUIDED"
    gcs.conn.set_mode("LOITER")  # the pilot's mode switch
    assert companion.wait_mode("LOITER") == "LOITER"


@pytest.mark.parametrize("plant", [("--autopilot", "ardupilot")], indirect=True)
def test_ardupilot_drops_setpoints_unless_guided(plant):
    proc, companion, gcs = plant
    assert companion.conn.flightmode == "STABILIZE"
    companion.arm()
    companion.setpoints(-2.0)
    for _ in range(2):
        assert companion.wait_type("HEARTBEAT", DEADLINE)
    companion.stream = None
    proc.stop()
    assert proc.stats["setpoints_received"] > 0 and proc.stats["setpoints_applied"] == 0
    assert proc.stats["altitude"] == 0.0


def run_plant(*args):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-m", "plant_sim", *args], capture_output=True, text=True, timeout=60,
                          env=env, stdin=subprocess.DEVNULL)


@pytest.mark.parametrize("argv, fragment", [
    (["--autopilot", "px4", "--clock", "lockstep"], "not lockstep"),
    (["--autopilot", "ardupilot", "--clock", "lockstep"], "not lockstep"),
    (["--autopilot", "apm"], "--autopilot"),
    (["--autopilot", "px4", "--param", "NOPE=1"], "unknown parameter 'NOPE'"),
    (["--autopilot", "px4", "--param", "COM_OBL_RC_ACT=9"], "COM_OBL_RC_ACT must be in [0, 7]"),
    (["--autopilot", "px4", "--param", "COM_OBL_RC_ACT"], "expected NAME=VALUE"),
    (["--autopilot", "ardupilot", "--param", "COM_OF_LOSS_T=2"], "unknown parameter"),
    (["--autopilot", "px4", "--start", "airborne:-3"], "--start"),
    (["--autopilot", "px4", "--start", "hovering"], "--start"),
    (["--autopilot", "px4", "--gcs", "tcp:1.2.3.4"], "--gcs 'tcp:1.2.3.4'"),
    (["--gcs", "udpout:127.0.0.1:14550"], "--gcs needs --autopilot px4 or ardupilot"),
    (["--param", "COM_OF_LOSS_T=2"], "--param needs --autopilot"),
    (["--start", "landed"], "--start needs --autopilot"),
])
def test_bad_flags_are_one_line_and_exit_2(argv, fragment):
    r = run_plant(*argv)
    assert r.returncode == 2, r
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("flipteam plant: error: ") and fragment in lines[0], r.stderr


def test_accelerated_clock_runs():
    port = free_port()
    with Endpoint(port, 191) as link, PlantProcess(port, "--autopilot", "px4", "--clock", "accelerated",
                                                   "--speed", "5") as proc:
        first = link.wait_type("LOCAL_POSITION_NED", DEADLINE)
        later = link.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.time_boot_ms >= first.time_boot_ms + 5000)
        assert later is not None
        proc.stop()
        assert proc.returncode == 0 and proc.stats["clock"] == "accelerated"
