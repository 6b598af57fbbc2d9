"""The one MAVLink frame reader (arbiter/io/mavlink_reader.py, issue 24) at both ends: the
arbiter's MavlinkLink and plant_sim's Vehicle give it their tables and get the same verdicts,
under the same names. In process: each end's reader is fed datagrams directly (its socket is
opened, never read)."""

from __future__ import annotations

import ast
import time
from pathlib import Path

import pytest

from arbiter.core.events import MavlinkRefused, Telemetry
from arbiter.io import mavlink_reader as R
from arbiter.io.mavlink import TYPE_MASK_ACCELERATION, mavlink
from arbiter.io.mavlink_link import MavlinkLink
from plant_sim.config import VehicleConfig
from plant_sim.vehicle import REFUSED, Vehicle

KEY, WRONG = bytes(range(32)), bytes(range(1, 33))
ARBITER, VEHICLE, STRANGER = ("127.0.0.1", 40001), ("127.0.0.1", 40002), ("127.0.0.1", 40003)


class _Wire(list):
    def write(self, buf) -> None:
        self.append(bytes(buf))


def _sender(system: int, component: int, key: bytes | None = None, unsigned_flag: bool = False):
    """A pymavlink sender whose frames land in a list; signed with ``key`` (a current timestamp)."""
    wire = _Wire()
    mav = mavlink.MAVLink(wire, srcSystem=system, srcComponent=component)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = int((time.time() - 1420070400) * 100000)  # 10 us since 2015 (MAVLink's)
    return mav, wire


def _sample(key=None, altitude=10.0, ms=0) -> bytes:
    mav, wire = _sender(1, 1, key)
    mav.local_position_ned_send(ms, 0.0, 0.0, -altitude, 0.0, 0.0, 0.0)
    return wire[-1]


def _setpoint(key=None, ms=0) -> bytes:
    mav, wire = _sender(1, 191, key)
    mav.set_position_target_local_ned_send(ms, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, TYPE_MASK_ACCELERATION,
                                           0, 0, 0, 0, 0, 0, 0, 0, 1.0, 0, 0)
    return wire[-1]


@pytest.fixture()
def arbiter_end(request):
    link = MavlinkLink("udpin:127.0.0.1:0", 1, signing_key=getattr(request, "param", None))
    yield link
    link.close()


@pytest.fixture()
def vehicle_end(request):
    v = Vehicle(VehicleConfig(mavlink="udpin:127.0.0.1:0", clock="lockstep", signing_key=getattr(request, "param", None)))
    v.open()
    yield v
    v.close()


def _arbiter_reads(link, data: bytes, addr=VEHICLE) -> tuple[int, list]:
    events: list = []
    return link.reader.read(data, addr, time.time(), events), events


def _setpoints(stats: dict) -> int:
    """The setpoints the vehicle's autopilot judged (accepted or rejected)."""
    return stats["setpoints_accepted"] + sum(stats["setpoints_rejected"].values())


def _reasons(events) -> list[str]:
    return [e.reason for e in events if isinstance(e, MavlinkRefused)]


@pytest.mark.parametrize("arbiter_end", [KEY], indirect=True, ids=["signed"])
def test_a_signed_arbiter_refuses_unsigned_and_badly_signed_frames(arbiter_end):
    """The signature verdict, at the arbiter: an unsigned frame is ``unsigned``, one signed with
    another key ``bad-signature``; neither is acted on nor names the vehicle; a frame signed with
    the key is read (and its sender is the vehicle). The vehicle's verdict is the same (next)."""
    link = arbiter_end
    for frame, reason in ((_sample(None), "unsigned"), (_sample(WRONG), "bad-signature")):
        verdict, events = _arbiter_reads(link, frame)
        assert verdict == R.READ and _reasons(events) == [reason] and link.peer.address is None
    verdict, events = _arbiter_reads(link, _sample(KEY, 12.0))
    assert verdict == R.MOVED and [e.altitude for e in events if isinstance(e, Telemetry)] == [12.0]
    assert link.peer.address == VEHICLE


@pytest.mark.parametrize("vehicle_end", [KEY], indirect=True, ids=["signed"])
def test_a_signed_vehicle_refuses_unsigned_and_badly_signed_frames(vehicle_end):
    v = vehicle_end
    for frame in (_setpoint(None), _setpoint(WRONG)):
        assert v._reader.read(frame, ARBITER, time.monotonic(), None) == R.READ
    st = v.stats()
    assert st["refused"]["unsigned"] == 1 and st["refused"]["bad-signature"] == 1, st
    assert v._reader.peer.address is None and _setpoints(st) == 0
    assert v._reader.read(_setpoint(KEY), ARBITER, time.monotonic(), None) == R.MOVED
    st = v.stats()
    assert _setpoints(st) == 1 and v._reader.peer.address == ARBITER, st


def test_an_unsigned_link_reads_the_step_s_frame_straight_from_the_datagram_at_both_ends(arbiter_end, vehicle_end):
    """The fast path (FrameCodec) at both ends: no pymavlink decoding of the sample, nor of the
    setpoint; the arbiter passes the frames it does not use undecoded."""
    link = arbiter_end
    triple = _sample(None, 10.0, 0)
    verdict, events = _arbiter_reads(link, triple)
    assert verdict == R.MOVED and [type(e) for e in events] == [Telemetry]
    assert link.frames_in == 1 and link.frames_passed == 0
    mav, wire = _sender(1, 1)
    mav.altitude_send(0, 10, 498, 10, 10, 10, -1)
    verdict, events = _arbiter_reads(link, wire[-1] + _sample(None, 11.0, 20))
    assert verdict == R.VALID and [e.altitude for e in events] == [11.0]
    assert link.frames_in == 2 and link.frames_passed == 1

    v = vehicle_end
    v.autopilot.start(time.monotonic())
    decode = v._conn.mav.parse_char
    v._conn.mav.parse_char = None  # pymavlink is not called
    assert v._reader.read(_setpoint(None), ARBITER, time.monotonic(), None) == R.MOVED
    v._conn.mav.parse_char = decode
    assert v.stats()["frames_received"] == 1 and v.stats()["setpoints_accepted"] == 1


def test_once_the_peer_talks_a_stranger_s_datagram_is_foreign_and_unread_at_both_ends(arbiter_end, vehicle_end):
    link = arbiter_end
    assert _arbiter_reads(link, _sample())[0] == R.MOVED
    assert _arbiter_reads(link, _sample(), STRANGER) == (R.FOREIGN, [])
    assert link.frames_in == 1

    v = vehicle_end
    mav, wire = _sender(1, 191)
    mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    assert v._reader.read(wire[-1], ARBITER, time.monotonic(), None) == R.MOVED  # any authentic frame
    assert v._reader.read(_setpoint(), STRANGER, time.monotonic(), None) == R.FOREIGN
    assert v.stats()["frames_received"] == 1


def test_refusals_are_counted_under_the_reader_s_names_at_both_ends(arbiter_end, vehicle_end):
    """Garbage, a truncated frame and a foreign system: the arbiter's MavlinkRefused reasons and
    the vehicle's ``refused`` keys are the reader's :data:`REASONS`."""
    bad = _sample()[:-1] + bytes([_sample()[-1] ^ 0xFF])  # its CRC broken
    cut = _sample()[:-3]
    mav, wire = _sender(7, 1)
    mav.local_position_ned_send(0, 0, 0, -10, 0, 0, 0)
    verdicts = [_arbiter_reads(arbiter_end, d) for d in (bad, cut, wire[-1])]
    assert [_reasons(ev) for _, ev in verdicts] == [["bad-frame"], ["truncated"], ["foreign-system"]]
    assert set(REFUSED) <= set(R.REASONS) and "mavlink/" + R.FOREIGN_SOURCE == "mavlink/foreign-source"

    v = vehicle_end
    for d in (bad, cut):
        v._reader.read(d, ARBITER, time.monotonic(), None)
    st = v.stats()["refused"]
    assert set(st) == set(REFUSED) and st["bad-frame"] == 1 and st["truncated"] == 1, st


def test_configerror_has_one_home_and_is_re_exported_by_no_module():
    """Issue 24: every module imports ConfigError from arbiter/io/cli.py, where it is defined,
    and no other module lists it in its ``__all__``."""
    root = Path(__file__).resolve().parents[2]
    wrong = []
    for path in [p for d in ("arbiter", "plant_sim", "operator_sim", "bench", "tests") for p in root.joinpath(d).rglob("*.py")]:
        package = list(path.relative_to(root).parent.parts)
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and any(a.name == "ConfigError" for a in node.names):
                base = package[:len(package) - node.level + 1] if node.level else []
                module = ".".join(base + (node.module.split(".") if node.module else []))
                if module != "arbiter.io.cli":
                    wrong.append(f"{path.relative_to(root)}: from {module}")
            if isinstance(node, ast.Assign) and any(getattr(t, "id", "") == "__all__" for t in node.targets):
                if "ConfigError" in ast.literal_eval(node.value) and path != root / "arbiter" / "io" / "cli.py":
                    wrong.append(f"{path.relative_to(root)}: __all__")
    assert wrong == []
