"""MAVProxy (PyPI ``MAVProxy``) on ``flipteam plant --autopilot ardupilot`` (issue 25 §1): its ``mode
GUIDED``, ``arm throttle`` and ``takeoff`` work, as on an ArduCopter.

MAVProxy listens (``--master udpin:``) where the plant sends, and reads its commands from standard input
(a pipe: MAVProxy's input loop reads lines; end of input stops it). The test watches the vehicle through
the plant's ``--gcs`` link (a pymavlink listener that sends nothing): a command is written again after each
HEARTBEAT that does not show it done yet, until a generous deadline. No sleep-and-hope, no timing assertion.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from tests.support.harness import GroundLink, PlantProcess, free_port, mavlink

DEADLINE = 45.0  # s: MAVProxy loads its default modules first
MAVPROXY = Path(sys.executable).parent / "mavproxy.py"  # installed by the test extra


def test_mode_guided_arm_throttle_and_takeoff(tmp_path):
    port, watch_port = free_port(), free_port()
    with (GroundLink(watch_port) as watch,
          PlantProcess(port, "--autopilot", "ardupilot", "--gcs", f"udpout:127.0.0.1:{watch_port}") as plant):
        proxy = subprocess.Popen([sys.executable, str(MAVPROXY), "--master", f"udpin:127.0.0.1:{port}", "--no-state"],
                                 stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                 cwd=tmp_path)
        try:
            def command(line: str) -> None:
                proxy.stdin.write(line + "\n")
                proxy.stdin.flush()

            steps = []
            end = time.monotonic() + DEADLINE
            while time.monotonic() < end:
                hb = watch.wait_heartbeat(5.0)
                assert hb is not None, "the plant stopped sending HEARTBEAT"
                armed = bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                if watch.conn.flightmode != "GUIDED":
                    assert not armed
                    command("mode GUIDED")
                elif not armed:
                    steps.append("GUIDED")
                    command("arm throttle")
                else:
                    steps.append("armed")
                    break
            assert steps[-1:] == ["armed"], (steps, watch.conn.flightmode)
            command("takeoff 3")
            up = watch.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED" and -m.z > 2.0, DEADLINE)
            assert up is not None, "no take-off to 3 m"
            assert watch.conn.flightmode == "GUIDED"
        finally:
            # communicate() closes its input: the end of input stops MAVProxy
            try:
                out, _ = proxy.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                proxy.kill()
                out, _ = proxy.communicate()
        assert "Got COMMAND_ACK: DO_SET_MODE: ACCEPTED" in out, out[-3000:]
        assert "Got COMMAND_ACK: COMPONENT_ARM_DISARM: ACCEPTED" in out, out[-3000:]
        assert "Got COMMAND_ACK: NAV_TAKEOFF: ACCEPTED" in out, out[-3000:]
        plant.stop()
        assert plant.returncode == 0 and plant.stats["mode"] == "GUIDED" and plant.stats["armed"]
