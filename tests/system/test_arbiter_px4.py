"""The arbiter flies the emulated PX4 (issue 25 §3), realtime, real processes over loopback UDP:
``flipteam plant --autopilot px4 --start airborne:1 --gcs ...`` and ``flipteam arbiter --autopilot px4
--engage auto`` (and ``--autopilot auto``, from HEARTBEAT). The vehicle starts armed and airborne in POSCTL: held (R9 c), the arbiter streams and
requests nothing; the ground station (the safety pilot's mode switch, on --gcs) switches to OFFBOARD:
engaged, autonomy flies (authority A); then to POSCTL: the pilot's takeover, authority H source
``pilot`` in the arbiter's recorded ``state``, and not one OFFBOARD request while the pilot holds; then
back to OFFBOARD: authority A again. The recording replays identically."""

from __future__ import annotations

import signal
import subprocess
import sys
import tempfile
import time

import pytest

from arbiter.core.events import ModeRequest, Publish, VehicleHeartbeat
from arbiter.io.recording import read
from arbiter.wire import protocol as P
from tests.support.harness import PlantProcess, free_port
from tests.system.test_autopilot_pymavlink import DEADLINE, Endpoint


def switch(gcs: Endpoint, mode: str) -> None:
    """The pilot's mode switch, as the ground station gives it, until the HEARTBEAT shows it."""
    deadline = time.monotonic() + DEADLINE
    while gcs.conn.flightmode != mode and time.monotonic() < deadline:
        gcs.conn.set_mode(mode)
        gcs.wait(lambda m: m.get_type() == "HEARTBEAT", 2.0)
    assert gcs.conn.flightmode == mode, gcs.conn.flightmode


def beats(gcs: Endpoint, n: int) -> None:
    for _ in range(n):
        assert gcs.wait_type("HEARTBEAT", DEADLINE)


@pytest.mark.parametrize("autopilot", ["px4", "auto"])
def test_the_pilots_takeover_and_hand_back_on_px4(tmp_path, autopilot):
    port, gcs_port, zport = free_port(), free_port(), free_port()
    rec = tmp_path / "rec"
    err = tempfile.TemporaryFile(mode="w+")
    arbiter = subprocess.Popen([sys.executable, "-m", "arbiter", "arbiter", "--autopilot", autopilot, "--engage", "auto",
                                "--mavlink", f"udpin:127.0.0.1:{port}", "--listen", f"tcp/127.0.0.1:{zport}",
                                "--record", str(rec)], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err)
    gcs = Endpoint(gcs_port, 190)
    plant = PlantProcess(port, "--autopilot", "px4", "--start", "airborne:1",
                         "--gcs", f"udpout:127.0.0.1:{gcs_port}").start()
    try:
        gcs.wait_heartbeat(DEADLINE)
        assert gcs.conn.flightmode == "POSCTL"
        beats(gcs, 2)  # the arbiter's stream for more than 1 s (PX4 refuses OFFBOARD before)
        switch(gcs, "OFFBOARD")
        beats(gcs, 3)
        switch(gcs, "POSCTL")  # the pilot takes over
        beats(gcs, 3)
        switch(gcs, "OFFBOARD")  # and hands back
        beats(gcs, 3)
    finally:
        arbiter.send_signal(signal.SIGINT)
        try:
            arbiter.wait(20)
        except subprocess.TimeoutExpired:
            arbiter.kill()
            arbiter.wait()
        plant.stop()
        gcs.close()
    err.seek(0)
    log = err.read()
    assert arbiter.returncode == 0, log[-2000:]
    _, records, _ = read(rec)
    modes = [(r.event.now, r.event.mode_name) for r in records if isinstance(r.event, VehicleHeartbeat)]
    engaged = [t for t, m in modes if m == "OFFBOARD"]
    t_takeover = next(t for t, m in modes if m == "POSCTL" and t > engaged[0])
    t_handback = next(t for t, m in modes if m == "OFFBOARD" and t > t_takeover)
    states = [(r.event.now, P.decode(a.payload)) for r in records for a in r.actions
              if isinstance(a, Publish) and a.key.endswith("/state")]
    # no arbitrated step before engagement (with --autopilot auto: none before the first HEARTBEAT either)
    assert not [t for t, _ in states if t < engaged[0]]
    # PX4's 30 Hz position stream at its own phase: each step on the arbiter's grid, t = (k - 1) dt
    # exactly, and the steps whose grid time fell between two samples predicted to it (their setpoint
    # is stamped with the grid time, which no sample carries)
    assert all(s.t == (s.k - 1) * 100 / 1000 for _, s in states), [(s.k, s.t) for _, s in states][:5]
    sampled = {r.event.time_boot_ms for r in records if type(r.event).__name__ == "Telemetry"}
    stepped = [a.time_boot_ms for r in records for a in r.actions if type(a).__name__ == "Forward"
               and a.source != "pilot" and r.event.now > engaged[0]]
    predicted = [ms for ms in stepped if ms not in sampled]
    assert predicted and len(predicted) < len(stepped), (len(predicted), len(stepped))
    before = [s for t, s in states if engaged[0] < t < t_takeover]
    held = [s for t, s in states if t_takeover < t < t_handback]
    after = [s for t, s in states if t > t_handback]
    assert before and all(s.authority == "A" for s in before)
    assert held and all(s.authority == "H" and s.source == "pilot" for s in held), held[:3]
    assert after and after[0].authority == "A" and not isinstance(after[0].source, str)
    requests = [r.event.now for r in records for a in r.actions if isinstance(a, ModeRequest)]
    assert not [t for t in requests if t_takeover <= t <= t_handback], requests
    assert "PILOT TAKEOVER" in log and "HAND-BACK" in log, log[-2000:]
    r = subprocess.run([sys.executable, "-m", "arbiter", "replay", str(rec)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0 and "identical" in r.stdout, r.stdout + r.stderr
