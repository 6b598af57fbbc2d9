"""Failsafe (setpoint loss), refused setpoints and hostile bytes, over real UDP and processes."""

import contextlib
import math
import time

import numpy as np

from arbiter.io.mavlink import TYPE_MASK_ACCELERATION
from tests.support.harness import GroundLink, PlantProcess, free_port, mavlink


@contextlib.contextmanager
def plant(*args):
    port = free_port()
    with GroundLink(port) as link, PlantProcess(port, *args) as proc:
        assert link.wait_heartbeat(15) is not None, "no HEARTBEAT from the vehicle"
        yield proc, link


def latest(link, mtype):
    return next((m for m in reversed(link.received) if m.get_type() == mtype), None)


def test_lockstep_failsafe_free_runs_on_hold_and_returns_to_lockstep():
    with plant("--clock", "lockstep", "--setpoint-timeout", "2") as (proc, link):
        s = link.reset(12.0, 0.0, hold=10.0)
        s = link.step(0, 0.0)
        assert s.time_boot_ms == 100
        assert link.wait_text("FAILSAFE", 60) is not None
        # free-running in real time, one dt per dt of wall clock, descending to the hold altitude
        later = link.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.time_boot_ms >= 1000, 60)
        assert later is not None and -later.z < 12.0 and -later.vz < 0.0
        hb = link.wait_type("HEARTBEAT", 3)
        assert hb.custom_mode == 2 and hb.system_status == mavlink.MAV_STATE_CRITICAL
        # a setpoint for the current step ends the failsafe (retry: the vehicle may step meanwhile)
        end = time.monotonic() + 60
        while not any("Failsafe cleared" in t for t in link.texts()):
            assert time.monotonic() < end, "the failsafe was never cleared"
            current = latest(link, "LOCAL_POSITION_NED")
            s = link.step(current.time_boot_ms, 0.0, timeout=0.5)
            link.wait_text("Failsafe cleared", 0.2)
        assert "Failsafe cleared: setpoints resumed" in link.texts()
        # back in lockstep: time stands still until the next setpoint (within the setpoint
        # timeout, 2 s). The fence: a copy of the setpoint just taken, which the vehicle answers at
        # once with its current sample (test_a_resent_setpoint_brings_back_a_lost_sample).
        t = max(m.time_boot_ms for m in link.received if m.get_type() == "LOCAL_POSITION_NED")
        link.send_setpoint(t - link.dt_ms, 0.0)
        again = link.wait_type("LOCAL_POSITION_NED", 60)
        assert again is not None and again.time_boot_ms == t, (t, again)
        assert link.step(t, 0.0) is not None
    assert proc.stats["failsafe_engagements"] >= 1 and proc.stats["failsafe_releases"] >= 1


def test_realtime_failsafe_engages_after_the_timeout_and_releases_on_fresh_setpoints():
    with plant("--clock", "realtime", "--setpoint-timeout", "0.3") as (proc, link):
        assert link.reset(11.0, 0.0, hold=10.0) is not None

        def stream(seconds):
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                link.send_setpoint(0, 0.0)
                link.wait(lambda m: False, 0.05)

        stream(0.5)
        assert "Offboard: following setpoints" in link.texts()
        assert not any("FAILSAFE" in t for t in link.texts())
        assert link.wait_text("FAILSAFE", 60) is not None
        assert link.wait_type("LOCAL_POSITION_NED", 60) is not None  # the first step on hold
        # In sim time, whatever the load: the vehicle checks the timeout at each physics tick
        # (50 Hz: 20 ms) and engages at the first tick more than 300 ms after the last setpoint it
        # accepted (its echo's time); the next sample is the first step on hold.
        i = next(n for n, m in enumerate(link.received) if m.get_type() == "STATUSTEXT" and "FAILSAFE" in m.text)
        before = [m for m in link.received[:i] if m.get_type() in ("LOCAL_POSITION_NED", "POSITION_TARGET_LOCAL_NED")]
        t_last = next(m for m in reversed(before) if m.get_type() == "POSITION_TARGET_LOCAL_NED").time_boot_ms
        t_check = next(m for m in reversed(before) if m.get_type() == "LOCAL_POSITION_NED").time_boot_ms
        t_fs = next(m for m in link.received[i:] if m.get_type() == "LOCAL_POSITION_NED").time_boot_ms
        assert 300 < t_check - t_last <= 300 + 20 and t_fs == t_check + 20, (t_last, t_check, t_fs)
        stream(0.3)
        assert link.wait_text("Failsafe cleared", 60) is not None
    assert proc.stats["failsafe_engagements"] == 1 and proc.stats["failsafe_releases"] == 1


def test_hold_brings_the_vehicle_to_the_hold_altitude_accelerated():
    with plant("--clock", "accelerated", "--speed", "25", "--initial-altitude", "13",
               "--initial-velocity", "1", "--hold-altitude", "10") as (proc, link):
        late = link.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.time_boot_ms >= 20000, 10)
        assert late is not None
        np.testing.assert_allclose([-late.z, -late.vz], [10.0, 0.0], atol=0.01)


def test_invalid_setpoints_are_refused_counted_and_reported():
    with plant("--clock", "lockstep", "--accel-limit", "20") as (proc, link):
        assert link.reset(11.0, 0.0) is not None
        link.send_setpoint(0, math.nan)
        link.send_setpoint(0, math.inf)
        link.send_setpoint(0, 25.0)
        link.send_setpoint(0, -20.5)
        link.send_setpoint(0, 1.0, type_mask=0b110111111000)  # a position setpoint
        link.send_setpoint(0, 1.0, frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT)
        assert link.wait_type("LOCAL_POSITION_NED", 0.5, time_boot_ms=100) is None
        assert link.step(0, -20.0) is not None  # exactly at the limit: accepted
        texts = link.texts()
        for fragment in ("afz nan", "|afz| 25>20", "type_mask 3576 != 3135", "frame 3"):
            assert any(fragment in t for t in texts), (fragment, texts)
        # rate-limited: one text per reason and second, however many setpoints
        assert sum("Setpoint rejected" in t for t in texts) == 4
        assert len([m for m in link.received if m.get_type() == "POSITION_TARGET_LOCAL_NED"]) == 1
    st = proc.stats
    assert st["setpoints_rejected"] == {"non_finite": 2, "over_limit": 2, "type_mask": 1, "frame": 1}
    assert st["setpoints_accepted"] == 1 and st["steps"] == 1


def test_garbage_bad_crc_and_truncated_frames_never_stop_the_vehicle():
    rng = np.random.default_rng(0)
    encoder = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)

    def frame(t, afz):
        return encoder.set_position_target_local_ned_encode(
            t, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, TYPE_MASK_ACCELERATION, 0, 0, 0, 0, 0, 0, 0, 0, afz, 0, 0).pack(encoder)

    with plant("--clock", "lockstep") as (proc, link):
        assert link.reset(11.0, 0.0) is not None
        to = link.vehicle_address
        good = frame(0, 0.0)
        bad_crc = bytearray(good)
        bad_crc[-1] ^= 0xFF
        hostile = [bytes(rng.integers(0, 256, n, dtype=np.uint8)) for n in (1, 7, 50, 300, 2000)]
        hostile += [bytes(bad_crc), good[:9], good[:-1], b"\xfd" * 40, b"\xfe\x05", b""]
        for data in hostile:
            link.conn.port.sendto(data, to)
        assert link.wait_type("LOCAL_POSITION_NED", 0.5, time_boot_ms=100) is None
        # garbage in front of a good frame in one datagram: the frame still counts
        link.conn.port.sendto(b"\x00garbage" + frame(0, -1.0), to)
        s = link.wait_type("LOCAL_POSITION_NED", 3, time_boot_ms=100)
        assert s is not None
        # two frames in one datagram are both read
        link.conn.port.sendto(frame(100, 0.0) + frame(200, 0.0), to)
        assert link.wait_type("LOCAL_POSITION_NED", 3, time_boot_ms=300) is not None
    assert proc.returncode == 0
    st = proc.stats
    assert st["refused"]["bad-frame"] >= 3 and st["refused"]["truncated"] >= 2
    assert st["setpoints_accepted"] == 3
