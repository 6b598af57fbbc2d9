"""MAVLink 2 signing: unsigned and badly signed commands/setpoints are dropped and counted."""

import os
import time

import pytest

from arbiter.io.mavlink import MAV_CMD_SIM_RESET, TYPE_MASK_ACCELERATION
from tests.support.harness import GroundLink, PlantProcess, free_port, mavlink
from arbiter.io.signing import KeyFileError, load_key

KEY = bytes(range(32))
WRONG = bytes(range(1, 33))


def write_key(tmp_path, text_or_bytes, name="key"):
    path = tmp_path / name
    path.write_bytes(text_or_bytes if isinstance(text_or_bytes, bytes) else text_or_bytes.encode())
    os.chmod(path, 0o600)
    return path


def test_key_file_formats(tmp_path):
    assert load_key(write_key(tmp_path, KEY, "raw")) == KEY
    assert load_key(write_key(tmp_path, KEY.hex() + "\n", "hex")) == KEY
    assert load_key(write_key(tmp_path, KEY.hex().upper(), "HEX")) == KEY
    for bad in (b"", b"x" * 31, KEY.hex()[:-1], "zz" * 32):
        with pytest.raises(KeyFileError, match="expected 32 raw bytes or 64 hex"):
            load_key(write_key(tmp_path, bad, "bad"))
    with pytest.raises(KeyFileError, match="cannot read"):
        load_key(tmp_path / "missing")


def test_signed_vehicle_refuses_unsigned_and_badly_signed_frames(tmp_path):
    key_file = write_key(tmp_path, KEY.hex() + "\n")
    port = free_port()
    with GroundLink(port) as link, PlantProcess(port, "--clock", "lockstep",
                                                "--signing-key", str(key_file)) as plant:
        hb = link.wait_heartbeat(15)
        assert hb is not None and hb.get_header().incompat_flags & mavlink.MAVLINK_IFLAG_SIGNED

        # unsigned: dropped
        link.sign_with(None)
        link.conn.mav.command_long_send(1, 1, MAV_CMD_SIM_RESET, 0, 11, 0, float("nan"),
                                        float("nan"), 0, 0, 0)
        link.send_setpoint(0, 0.0)
        assert link.wait_type("COMMAND_ACK", 0.7) is None
        assert link.wait_text("Dropped unsigned", 2) is not None

        # wrong key, and a timestamp far in the future (it must not poison the stream)
        link.sign_with(WRONG, initial_timestamp=2**46)
        assert link.reset(11.0, 0.0, timeout=0.7) is None
        assert link.wait_text("Dropped bad signature", 2) is not None

        # the right key: accepted; what the vehicle sends verifies with it
        link.sign_with(KEY)
        s = link.reset(11.0, 0.0)
        assert s is not None and s.get_signed()
        s = link.step(0, -1.0)
        assert s is not None and s.get_signed() and s.time_boot_ms == 100

    st = plant.stats
    assert st["refused"]["unsigned"] == 2 and st["refused"]["bad-signature"] == 1
    assert st["resets_accepted"] == 1 and st["setpoints_accepted"] == 1
    assert "0001020304" not in plant.stderr  # the key is never logged


def test_replayed_signed_frame_is_dropped(tmp_path):
    key_file = write_key(tmp_path, KEY)
    port = free_port()
    encoder = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    encoder.signing.secret_key = KEY
    encoder.signing.sign_outgoing = True
    encoder.signing.link_id = 3
    encoder.signing.timestamp = int((time.time() - 1420070400) * 1e5)
    with GroundLink(port, key=KEY) as link, PlantProcess(port, "--clock", "lockstep",
                                                         "--signing-key", str(key_file)) as plant:
        assert link.wait_heartbeat(15) is not None
        assert link.reset(11.0, 0.0) is not None
        frame = encoder.set_position_target_local_ned_encode(
            0, 1, 1, 1, TYPE_MASK_ACCELERATION, 0, 0, 0, 0, 0, 0, 0, 0, 0.0, 0, 0).pack(encoder)
        link.conn.port.sendto(frame, link.vehicle_address)
        assert link.wait_type("LOCAL_POSITION_NED", 3, time_boot_ms=100) is not None
        link.conn.port.sendto(frame, link.vehicle_address)  # the same bytes again
        assert link.wait_text("Dropped bad signature", 3) is not None
    assert plant.stats["refused"]["bad-signature"] == 1 and plant.stats["setpoints_accepted"] == 1
