"""``flipteam demo --autopilot px4|ardupilot`` (issue 25 §5): a whole realtime flight of the real processes
(``flipteam arbiter``, ``flipteam operator``, ``flipteam plant --autopilot ... --gcs``) and the demo's
ground station, checked on what each side recorded, not on what the demo prints about it:

- the vehicle's own tlog: armed, in air at the task altitude, then OFFBOARD/GUIDED requested by the
  *arbiter's* link and shown by HEARTBEAT; the pilot's takeover (PX4 the stick text, ArduPilot the
  ground station's switch to LOITER) and the hand-back (the switch to OFFBOARD/GUIDED), with not one
  setpoint echoed as flown between them (and some before and after); landed and disarmed at the end;
- the arbiter's recording: from the first step after the takeover seen (the STATUSTEXT event on PX4, the
  HEARTBEAT on ArduPilot) to the HEARTBEAT of the hand-back, authority H with source ``pilot``; A at
  the first step after it; no OFFBOARD/GUIDED request while the pilot holds; ``flipteam replay`` identical;
- the demo exits 0 and prints the table with the pilot's episodes marked.

Bad flags: one line, exit 2."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

from arbiter.core.engagement import PILOT_TEXT  # noqa: E402
from arbiter.core.events import ModeRequest, Publish, StatusText, VehicleHeartbeat  # noqa: E402
from arbiter.io.recording import read  # noqa: E402
from arbiter.wire import protocol as P  # noqa: E402

FLYING = {"px4": "OFFBOARD", "ardupilot": "GUIDED"}
TAKEOVER = {"px4": "POSCTL", "ardupilot": "LOITER"}
ALTITUDE = 10.0  # the packaged scenario's target altitude
GCS, ARBITER = (255, 190), (1, 191)  # the ground station's and the arbiter's (system, component)


def tlog(path):
    """The vehicle's tlog as (index, message) in the order the vehicle wrote it."""
    c = mavutil.mavlink_connection(str(path))
    out = []
    while (m := c.recv_match()) is not None:
        out.append(m)
    return out


def src(m):
    return m.get_srcSystem(), m.get_srcComponent()


def mode_commands(msgs, sender, name, autopilot):
    """Indexes of DO_SET_MODE commands from ``sender`` that request ``name``."""
    from arbiter.io import autopilots as ap

    want = ap.set_mode_command(autopilot, name)[:3]
    return [i for i, m in enumerate(msgs) if m.get_type() == "COMMAND_LONG" and src(m) == sender
            and m.command == 176 and (m.param1, m.param2, m.param3) == want]


@pytest.fixture(scope="module", params=["px4", "ardupilot"])
def flight(request, tmp_path_factory):
    root = tmp_path_factory.mktemp(f"flight-{request.param}") / "rec"
    r = subprocess.run([sys.executable, "-m", "arbiter", "demo", "--autopilot", request.param, "--policy", "optimal",
                        "--episodes", "3", "--record", str(root)], stdin=subprocess.DEVNULL, capture_output=True,
                       text=True, timeout=600)
    return request.param, root, r


def test_the_demo_flies_and_prints_the_table(flight):
    autopilot, root, r = flight
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert "optimal*" in r.stdout and "the safety pilot's steps" in r.stdout, r.stdout
    assert f"{autopilot} flight: armed" in r.stdout and "replay: flipteam replay: identical" in r.stdout, r.stdout


def test_the_vehicle_was_armed_took_off_and_was_engaged_by_the_arbiter(flight):
    autopilot, root, r = flight
    msgs = tlog(root / "optimal-vehicle.tlog")
    beats = [(i, m) for i, m in enumerate(msgs) if m.get_type() == "HEARTBEAT" and src(m) == (1, 1)]
    modes = [(i, mavutil.mode_string_v10(m), bool(m.base_mode & 128)) for i, m in beats]
    assert any(armed for _, _, armed in modes)
    high = next(i for i, m in enumerate(msgs) if m.get_type() == "LOCAL_POSITION_NED" and -m.z >= ALTITUDE - 0.3)
    in_air = [i for i, m in enumerate(msgs) if m.get_type() == "EXTENDED_SYS_STATE" and m.landed_state == 2]
    engaged = next(i for i, mode, armed in modes if mode == FLYING[autopilot] and armed)
    requested = mode_commands(msgs, ARBITER, FLYING[autopilot], autopilot)
    assert requested and high < requested[0] < engaged, (high, requested, engaged)  # at the altitude, then asked
    assert [i for i in in_air if i < requested[0]], "not in air when the arbiter requested"
    assert not mode_commands(msgs, GCS, FLYING[autopilot], autopilot)[:1] or \
        mode_commands(msgs, GCS, FLYING[autopilot], autopilot)[0] > engaged  # the ground station only hands back


def test_no_arbiter_setpoint_flown_while_the_pilot_held(flight):
    autopilot, root, r = flight
    msgs = tlog(root / "optimal-vehicle.tlog")
    if autopilot == "px4":
        start = next(i for i, m in enumerate(msgs) if m.get_type() == "STATUSTEXT" and PILOT_TEXT in m.text)
    else:
        start = mode_commands(msgs, GCS, TAKEOVER[autopilot], autopilot)[0]
    end = next(i for i in mode_commands(msgs, GCS, FLYING[autopilot], autopilot) if i > start)
    echoes = [i for i, m in enumerate(msgs) if m.get_type() == "POSITION_TARGET_LOCAL_NED"]
    held = [i for i in echoes if start < i < end]
    sent = [i for i, m in enumerate(msgs) if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and start < i < end]
    assert sent and not held, (len(sent), held[:5])  # the arbiter kept its stream; the vehicle flew none of it
    assert [i for i in echoes if i < start] and [i for i in echoes if i > end]


def test_the_vehicle_landed_and_disarmed(flight):
    autopilot, root, r = flight
    msgs = tlog(root / "optimal-vehicle.tlog")
    last_beat = [m for m in msgs if m.get_type() == "HEARTBEAT" and src(m) == (1, 1)][-1]
    last_state = [m for m in msgs if m.get_type() == "EXTENDED_SYS_STATE"][-1]
    assert not last_beat.base_mode & 128 and last_state.landed_state == 1
    assert mavutil.mode_string_v10(last_beat) == "LAND"
    landed = [m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"][-1]
    assert abs(landed.z) < 0.01


def test_the_recording_shows_the_pilot_then_autonomy_and_replays_identical(flight):
    autopilot, root, r = flight
    _, records, _ = read(root / "optimal")
    events = [r.event for r in records]
    hb = [(e.now, e.mode_name) for e in events if isinstance(e, VehicleHeartbeat)]
    t_engaged = next(t for t, m in hb if m == FLYING[autopilot])
    seen = [t for t, m in hb if m == TAKEOVER[autopilot] and t > t_engaged]
    seen += [e.now for e in events if isinstance(e, StatusText) and PILOT_TEXT in e.text]
    t_takeover = min(seen)
    t_handback = next(t for t, m in hb if m == FLYING[autopilot] and t > t_takeover)
    states = [(r.event.now, P.decode(a.payload)) for r in records for a in r.actions
              if isinstance(a, Publish) and a.key.endswith("/state")]
    held = [s for t, s in states if t_takeover < t < t_handback]
    after = [s for t, s in states if t > t_handback]
    assert held and all(s.authority == "H" and s.source == "pilot" for s in held), held[:3]
    assert not [s for t, s in states if t < t_takeover and s.source == "pilot"]
    assert after and after[0].authority == "A" and not [s for s in after if s.source == "pilot"]
    requests = [r.event.now for r in records for a in r.actions if isinstance(a, ModeRequest)]
    assert requests and not [t for t in requests if t_takeover <= t <= t_handback], requests
    rp = subprocess.run([sys.executable, "-m", "arbiter", "replay", str(root / "optimal")], capture_output=True,
                        text=True, timeout=300)
    assert rp.returncode == 0 and "identical" in rp.stdout, rp.stdout + rp.stderr


@pytest.mark.parametrize("argv, says", [
    (["--autopilot", "px5"], "invalid choice: 'px5'"),
    (["--autopilot", "px4", "--lockstep"], "unrecognized arguments: --lockstep"),
    (["--autopilot", "ardupilot", "--learn"], "--autopilot ardupilot: not with --learn"),
    (["--autopilot", "px4", "--episodes", "1"], "--episodes: must be >= 2"),
])
def test_bad_flags_are_one_line_and_exit_2(argv, says):
    r = subprocess.run([sys.executable, "-m", "arbiter", "demo", *argv], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and says in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
