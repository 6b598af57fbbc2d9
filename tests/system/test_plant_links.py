"""``flipteam plant --mavlink URL`` given twice (plant_sim/link.py): a vehicle with two MAVLink links, as
a PX4 has several MAVLink instances (issue 27's standby arbiter has a link of its own).

Two real pymavlink endpoints (components 191 and 192) on two UDP ports, the plant a real process:
what the vehicle says goes to both links, setpoints and commands are taken from either, an ACK
answers the asker only, both links are held to the one signing key, and the sender of every
setpoint (link, system, component) is in the vehicle's stats, its log and its .tlog.
"""

import math
import os
import select
import socket
import time

from pymavlink import mavutil

from arbiter.io.mavlink import SET_POSITION_TARGET_LOCAL_NED, TYPE_MASK_ACCELERATION, frame_spans
from tests.support.harness import MAV_CMD_SIM_RESET, GroundLink, PlantProcess, free_port, mavlink

KEY = bytes(range(32))


def _plant(ports, *args):
    urls = [a for p in ports for a in ("--mavlink", f"udpout:127.0.0.1:{p}")]
    return PlantProcess(None, *urls, *args)


def _setpoints_in(tlog) -> list[tuple[int, int]]:
    """(system, component) of every SET_POSITION_TARGET_LOCAL_NED the vehicle received, in order."""
    log = mavutil.mavlink_connection(str(tlog))
    out = []
    while (m := log.recv_match(type="SET_POSITION_TARGET_LOCAL_NED")) is not None:
        out.append((m.get_srcSystem(), m.get_srcComponent()))
    return out


def test_two_links_hear_everything_either_flies_and_each_setpoint_names_its_sender(tmp_path):
    ports = free_port(), free_port()
    tlog = tmp_path / "plant.tlog"
    with GroundLink(ports[0], source_component=191) as a, GroundLink(ports[1], source_component=192) as b, \
            _plant(ports, "--clock", "lockstep", "--tlog", str(tlog)) as plant:
        assert a.wait_heartbeat(30) is not None and b.wait_heartbeat(30) is not None  # HEARTBEAT on both
        assert b.wait_type("LOCAL_POSITION_NED", 30, time_boot_ms=0) is not None  # telemetry on both
        s = a.reset(11.0, 1.0, timeout=30)  # a command from link 0: its ACK to link 0 only
        assert s is not None
        for _ in range(3):  # link 0 flies three steps, link 1 sees each next sample and the echo
            t = s.time_boot_ms
            s = a.step(t, 0.5, timeout=30)
            assert s is not None and b.wait_type("LOCAL_POSITION_NED", 30, time_boot_ms=t + 100) is not None
            assert [m for m in b.received if m.get_type() == "POSITION_TARGET_LOCAL_NED" and m.time_boot_ms == t]
        for _ in range(2):  # then link 1: the standby took over
            s = b.step(s.time_boot_ms, -0.5, timeout=30)
            assert s is not None
        assert a.wait_type("LOCAL_POSITION_NED", 30, time_boot_ms=s.time_boot_ms) is not None
        b.conn.mav.command_long_send(1, 1, MAV_CMD_SIM_RESET, 0, 12.0, 0.0, float("nan"), float("nan"), 0, 0, 0)
        assert b.wait_type("COMMAND_ACK", 30, command=MAV_CMD_SIM_RESET) is not None
        assert a.wait_type("LOCAL_POSITION_NED", 30, time_boot_ms=0) is not None  # the reset's sample: to both
        assert len([m for m in a.received if m.get_type() == "COMMAND_ACK"]) == 1  # b's ACK went to b only
    st = plant.stats
    assert plant.returncode == 0 and st["setpoints_accepted"] == 5, plant.stderr
    assert [link["setpoints"] for link in st["links"]] == [{"1/191": 3}, {"1/192": 2}]
    assert [link["mavlink"] for link in st["links"]] == [f"udpout:127.0.0.1:{p}" for p in ports]
    changes = [line for line in plant.stderr.splitlines() if "setpoints from" in line]
    assert changes == [f"flipteam plant: setpoints from link 0 (udpout:127.0.0.1:{ports[0]}): system 1, component 191",
                       f"flipteam plant: setpoints from link 1 (udpout:127.0.0.1:{ports[1]}): system 1, component 192"]
    assert _setpoints_in(tlog) == [(1, 191)] * 3 + [(1, 192)] * 2


def test_both_links_hold_the_one_signing_key(tmp_path):
    (tmp_path / "key").write_bytes(KEY)
    os.chmod(tmp_path / "key", 0o600)
    ports = free_port(), free_port()
    with GroundLink(ports[0], key=KEY) as a, GroundLink(ports[1], source_component=192) as b, \
            _plant(ports, "--clock", "lockstep", "--signing-key", str(tmp_path / "key")) as plant:
        assert a.wait_heartbeat(30) is not None and b.wait_heartbeat(30) is not None
        s = a.reset(11.0, 1.0, timeout=30)
        assert s is not None and a.step(s.time_boot_ms, 0.5, timeout=30) is not None
        b.send_setpoint(s.time_boot_ms + 100, 0.5)  # unsigned on link 1: refused, as on link 0
        assert b.wait_text("Dropped unsigned", 30) is not None
        b.sign_with(KEY, link_id=1)
        assert b.step(s.time_boot_ms + 100, 0.5, timeout=30) is not None  # signed with the key: flown
    st = plant.stats
    assert plant.returncode == 0 and st["refused"]["unsigned"] == 1, plant.stderr
    assert [link["setpoints"] for link in st["links"]] == [{"1/191": 1}, {"1/192": 1}]


def test_an_emulated_px4_with_two_links_streams_to_both_and_answers_the_asker(tmp_path):
    ports = free_port(), free_port()
    with GroundLink(ports[0]) as a, GroundLink(ports[1], source_component=192) as b, \
            _plant(ports, "--autopilot", "px4") as plant:
        for link in (a, b):
            hb = link.wait_heartbeat(30)
            assert hb is not None and hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
            assert link.wait_type("EXTENDED_SYS_STATE", 30) is not None
        a.conn.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        b.conn.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
        assert b.wait_type("PARAM_VALUE", 30) is not None
        a.wait(lambda m: False, 1.0)
        assert not [m for m in a.received if m.get_type() == "PARAM_VALUE"]  # the answer to the asker only
    assert plant.returncode == 0 and [link["frames_received"] > 0 for link in plant.stats["links"]] == [True, True]


def _datagrams(sock, until, timeout=30.0) -> list[tuple[list[int], tuple]]:
    """The message ids of each datagram received on ``sock`` (and its source), until ``until(ids)``."""
    got, end = [], time.monotonic() + timeout
    while time.monotonic() < end:
        if select.select([sock], [], [], 0.5)[0]:
            data, addr = sock.recvfrom(65536)
            got.append(([msgid for msgid, _, _ in frame_spans(data)], addr))
            if until(got[-1][0]):
                return got
    raise AssertionError(f"waited {timeout:g} s: {[ids for ids, _ in got[-5:]]}")


def test_each_link_gets_the_lockstep_answer_as_one_datagram():
    """The echo and the next step's ALTITUDE, GLOBAL_POSITION_INT, LOCAL_POSITION_NED: one datagram
    on each link (docs/wire.md), whichever link sent the setpoint."""
    m = mavlink
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        ports = [s.getsockname()[1] for s in socks]
        answer = [m.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, m.MAVLINK_MSG_ID_ALTITUDE,
                  m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, m.MAVLINK_MSG_ID_LOCAL_POSITION_NED]
        with _plant(ports, "--clock", "lockstep") as plant:
            vehicle = [_datagrams(s, lambda ids: m.MAVLINK_MSG_ID_HEARTBEAT in ids)[-1][1] for s in socks]
            mav = m.MAVLink(None, srcSystem=1, srcComponent=191)
            socks[0].sendto(mav.command_long_encode(1, 1, MAV_CMD_SIM_RESET, 0, 11.0, 0.0, math.nan, math.nan,
                                                    0, 0, 0).pack(mav), vehicle[0])
            _datagrams(socks[0], lambda ids: m.MAVLINK_MSG_ID_COMMAND_ACK in ids)
            for k, sender in enumerate((1, 0)):
                sp = SET_POSITION_TARGET_LOCAL_NED.frame(k, 1, 191 + sender, 100 * k, 1, 1, m.MAV_FRAME_LOCAL_NED,
                                                         TYPE_MASK_ACCELERATION, 0, 0, 0, 0, 0, 0, 0.0, 0.0, -9.5, 0, 0)
                socks[sender].sendto(sp, vehicle[sender])
                for s in socks:  # the answer is one datagram, on both links (the first: the mode's STATUSTEXT first)
                    ids = _datagrams(s, lambda ids: m.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED in ids)[-1][0]
                    assert ids == ([m.MAVLINK_MSG_ID_STATUSTEXT] if k == 0 else []) + answer, ids
    finally:
        for s in socks:
            s.close()
    assert plant.returncode == 0 and plant.stats["setpoints_accepted"] == 2, plant.stderr
