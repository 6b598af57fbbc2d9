"""The .tlog holds every frame sent and received, and pymavlink's mavlogdump.py reads it."""

import collections
import os
import re
import shutil
import struct
import subprocess
import sys
import sysconfig
import time
from pathlib import Path

import pytest

from tests.support.tools import missing
from tests.support.harness import GroundLink, PlantProcess, free_port, mavlink

KEY = bytes(range(32))
LINE = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d\.\d+: ([A-Z0-9_]+) \{")


def mavlogdump() -> Path:
    candidates = [Path(sysconfig.get_path("scripts")) / "mavlogdump.py",
                  Path(sys.executable).parent / "mavlogdump.py"]
    found = shutil.which("mavlogdump.py")
    if found:
        candidates.append(Path(found))
    for c in candidates:
        if c.is_file():
            return c
    missing("mavlogdump.py (it comes with pymavlink, a dependency)", "pip install -e .")


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_tlog_holds_every_frame_and_mavlogdump_reads_it(tmp_path, signed):
    tlog = tmp_path / "plant.tlog"
    args = ["--clock", "lockstep", "--tlog", str(tlog)]
    key = None
    if signed:
        (tmp_path / "key").write_bytes(KEY)
        os.chmod(tmp_path / "key", 0o600)
        args += ["--signing-key", str(tmp_path / "key")]
        key = KEY
    port = free_port()
    t0 = time.time()
    with GroundLink(port, key=key) as link, PlantProcess(port, *args) as plant:
        assert link.wait_heartbeat(15) is not None
        s = link.reset(11.0, 1.0)
        for _ in range(5):
            s = link.step(s.time_boot_ms, 0.5)
            assert s is not None
        link.send_setpoint(s.time_boot_ms, float("nan"))  # received and recorded, though refused
        link.conn.port.sendto(b"\x01\x02garbage", link.vehicle_address)  # counted, not recorded
        link.conn.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        assert link.wait_text("Setpoint rejected", 3) is not None
        link.wait(lambda m: False, 0.3)
    st = plant.stats
    assert plant.returncode == 0 and st["refused"]["bad-frame"] >= 1

    raw = tlog.read_bytes()
    (first_us,) = struct.unpack(">Q", raw[:8])
    assert t0 - 5 < first_us * 1e-6 < time.time() + 5  # unix time in microseconds
    assert raw[8] == 0xFD  # then a MAVLink 2 frame

    out = subprocess.run([sys.executable, str(mavlogdump()), str(tlog)], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    types = collections.Counter(m.group(1) for m in map(LINE.match, out.stdout.splitlines()) if m)
    assert "BAD_DATA" not in types
    assert sum(types.values()) == st["frames_sent"] + st["frames_received"]
    # received: 1 reset, 6 setpoints, 1 heartbeat; sent: 5 echoes, 1 ack, 7 steps of telemetry
    assert types["COMMAND_LONG"] == 1 and types["SET_POSITION_TARGET_LOCAL_NED"] == 6
    assert types["POSITION_TARGET_LOCAL_NED"] == 5 and types["COMMAND_ACK"] == 1
    assert types["HEARTBEAT"] >= 2
    assert types["LOCAL_POSITION_NED"] == types["ALTITUDE"] == types["GLOBAL_POSITION_INT"] >= 7
