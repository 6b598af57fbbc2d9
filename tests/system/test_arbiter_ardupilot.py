"""The arbiter flies the emulated ArduPilot Copter, and ``--engage manual`` and a restarted arbiter on both
autopilots (issue 25 §2-4), realtime, real processes over loopback UDP: ``flipteam plant --autopilot
px4|ardupilot --gcs ... --tlog ...`` and ``flipteam arbiter --autopilot px4|ardupilot --record ...``; the
safety pilot is a pymavlink ground station on ``--gcs`` (its mode commands are the RC mode switch, its
MANUAL_CONTROL the sticks). Every property is read from what the processes wrote: the plant's tlog (the
frames it received, in the order it handled them, and its echo of each setpoint it flew) and the
arbiter's recording (its events and actions); no timing is asserted.

- ArduPilot, ``--engage auto``: the pilot takes off in ALT_HOLD; the arbiter, which has watched the vehicle
  since it was disarmed, requests GUIDED itself and is engaged only once a HEARTBEAT shows GUIDED; the
  pilot's switch to LOITER is authority H source ``pilot``, with no GUIDED request and no setpoint flown
  until the pilot's switch back to GUIDED, which gives authority A; the recording replays identically.
- ``--engage manual`` on both: the same fresh flight, the arbiter streams setpoints and requests nothing;
  the ground station's switch to OFFBOARD/GUIDED engages it, and the vehicle flies its setpoints.
- A restarted arbiter (engagement.py's R9, docs/autopilots.md "A restarted arbiter"): on a vehicle still in
  OFFBOARD/GUIDED it is engaged at once without a request; on one the pilot has put in another mode
  meanwhile it requests nothing, with ``--engage auto``, until the pilot switches back.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from arbiter.core.events import CommandAck, ModeRequest, Publish, VehicleHeartbeat
from arbiter.io import autopilots as ap
from arbiter.io.recording import read
from arbiter.wire import protocol as P
from tests.support.harness import PlantProcess, free_port, mavlink, mavutil
from tests.system.test_arbiter_px4 import beats, switch
from tests.system.test_autopilot_pymavlink import DEADLINE, Endpoint

OFFBOARD = {"px4": "OFFBOARD", "ardupilot": "GUIDED"}
PILOT_MODE = {"px4": "POSCTL", "ardupilot": "LOITER"}
PLANT, GCS, ARBITER = 1, 190, 191  # the components in the plant's tlog (all system 1)


class Arbiter:
    """``flipteam arbiter --autopilot A --engage E --record DIR`` on udpin ``port``; stopped with SIGINT."""

    def __init__(self, port: int, autopilot: str, engage: str, rec: Path):
        self.rec, self.err = rec, tempfile.TemporaryFile(mode="w+")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "arbiter", "arbiter", "--autopilot", autopilot, "--engage", engage,
             "--mavlink", f"udpin:127.0.0.1:{port}", "--listen", f"tcp/127.0.0.1:{free_port()}",
             "--record", str(rec)], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=self.err)
        self.log = ""

    def wait_for(self, fragment: str) -> None:
        """Until its log says ``fragment`` (polled; it writes to a file)."""
        deadline = time.monotonic() + DEADLINE
        while time.monotonic() < deadline:
            self.err.seek(0)
            if fragment in self.err.read():
                return
            time.sleep(0.1)
        raise AssertionError(f"the arbiter never said {fragment!r}")

    def stop(self):
        """Stop it; its recording: (records, log)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.err.seek(0)
        self.log = self.err.read()
        assert self.proc.returncode == 0, self.log[-2000:]
        return read(self.rec)[1], self.log


class Flight:
    """The plant (``--autopilot A --gcs --tlog``) and the pilot's ground station; arbiters come and go."""

    def __init__(self, tmp: Path, autopilot: str, *plant_args: str):
        self.tmp, self.autopilot, self.port = tmp, autopilot, free_port()
        self.tlog = tmp / "plant.tlog"
        gcs_port = free_port()
        self.gcs = Endpoint(gcs_port, GCS)
        self.plant = PlantProcess(self.port, "--autopilot", autopilot, "--gcs", f"udpout:127.0.0.1:{gcs_port}",
                                  "--tlog", str(self.tlog), *plant_args).start()
        self.arbiters: list[Arbiter] = []
        self.gcs.wait_heartbeat(DEADLINE)

    def arbiter(self, engage: str = "auto") -> Arbiter:
        a = Arbiter(self.port, self.autopilot, engage, self.tmp / f"rec{len(self.arbiters) + 1}")
        self.arbiters.append(a)
        a.wait_for(": vehicle at ")  # it hears the vehicle (a HEARTBEAT comes first, 1 Hz)
        beats(self.gcs, 1)
        return a

    def command(self, command: int, *params: float) -> None:
        """A COMMAND_LONG from the ground station, until ACCEPTED."""
        p = list(params) + [0.0] * (7 - len(params))
        deadline = time.monotonic() + DEADLINE
        while time.monotonic() < deadline:
            self.gcs.conn.mav.command_long_send(1, 1, command, 0, *p)
            ack = self.gcs.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command, 2.0)
            if ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED:
                return
        raise AssertionError(f"command {command} never accepted")

    def sticks(self, throttle: int) -> None:
        """MANUAL_CONTROL at 20 Hz while anyone waits: x, y, r centred, z (throttle, 0..1000) as given."""
        self.gcs.stream = lambda: self.gcs.conn.mav.manual_control_send(1, 0, 0, throttle, 0, 0)

    def altitude(self) -> float:
        m = self.gcs.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED", DEADLINE)
        return -m.z

    def take_off(self) -> None:
        """The pilot's fresh flight, the arbiter watching: PX4 armed in POSCTL and climbed on the throttle
        stick; ArduPilot switched to ALT_HOLD, armed, MAV_CMD_NAV_TAKEOFF to 3 m; both held at the end.
        ALT_HOLD, not LOITER: ArduPilot's mode switch acts only when its position changes, so a switch
        left at LOITER could not take the vehicle back to LOITER from GUIDED (ardupilot.py)."""
        self.sticks(500)  # centred: the vehicle holds its altitude
        if self.autopilot == "ardupilot":
            switch(self.gcs, "ALT_HOLD")
            self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            self.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0)
        else:
            self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            self.sticks(800)
        deadline = time.monotonic() + DEADLINE
        while self.altitude() < 2.5:
            assert time.monotonic() < deadline, "the vehicle never climbed"
        self.sticks(500)
        beats(self.gcs, 2)  # EXTENDED_SYS_STATE in air, and its HEARTBEAT, to the arbiter

    def close(self) -> None:
        for a in self.arbiters:
            if a.proc.poll() is None:
                a.proc.kill()
                a.proc.wait()
        self.plant.stop()
        self.gcs.close()

    def frames(self):
        """The plant's tlog: (component, type, message), in the order the plant handled them."""
        log = mavutil.mavlink_connection(str(self.tlog))
        out = []
        while (m := log.recv_msg()) is not None:
            if m.get_type() != "BAD_DATA":
                out.append((m.get_srcComponent(), m.get_type(), m))
        return out


def asked_mode(autopilot: str, m) -> str | None:
    """The mode a DO_SET_MODE or SET_MODE frame asks for (arbiter/io/autopilots.py's names)."""
    if m.get_type() == "SET_MODE":
        return ap.mode_name(autopilot, m.custom_mode)
    if m.get_type() == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_DO_SET_MODE:
        custom = (ap.px4_custom_mode(int(m.param2) & 0xFF, int(m.param3) & 0xFF) if autopilot == "px4"
                  else int(m.param2))
        return ap.mode_name(autopilot, custom)
    return None


def requests_by(frames, autopilot: str, component: int) -> list[int]:
    """Indices in ``frames`` of the mode requests (to any mode) sent by ``component``."""
    return [i for i, (c, _, m) in enumerate(frames) if c == component and asked_mode(autopilot, m) is not None]


def switches_to(frames, autopilot: str, mode: str) -> list[int]:
    """Indices of the ground station's mode commands to ``mode``."""
    return [i for i, (c, _, m) in enumerate(frames) if c == GCS and asked_mode(autopilot, m) == mode]


def echoes(frames) -> list[int]:
    """Indices of the plant's echoes: a setpoint it flew."""
    return [i for i, (c, t, _) in enumerate(frames) if c == PLANT and t == "POSITION_TARGET_LOCAL_NED"]


def setpoints_from_arbiter(frames) -> list[int]:
    return [i for i, (c, t, _) in enumerate(frames) if c == ARBITER and t == "SET_POSITION_TARGET_LOCAL_NED"]


def states(records):
    """(event time, State) of every ``state`` the arbiter published."""
    return [(r.event.now, P.decode(a.payload)) for r in records for a in r.actions
            if isinstance(a, Publish) and a.key.endswith("/state")]


def heartbeats(records, mode: str) -> list[float]:
    return [r.event.now for r in records if isinstance(r.event, VehicleHeartbeat) and r.event.mode_name == mode]


def mode_requests(records) -> list[tuple[float, str]]:
    return [(r.event.now, a.name) for r in records for a in r.actions if isinstance(a, ModeRequest)]


@pytest.fixture
def flight(tmp_path, request):
    f = Flight(tmp_path, *request.param)
    try:
        yield f
    finally:
        f.close()


@pytest.mark.parametrize("flight", [("ardupilot",)], indirect=True)
def test_ardupilot_engaged_in_guided_the_pilots_loiter_and_hand_back(flight):
    arbiter = flight.arbiter("auto")
    flight.take_off()
    flight.gcs.wait_mode("GUIDED")  # the arbiter's own request, confirmed by the vehicle
    beats(flight.gcs, 3)
    switch(flight.gcs, "LOITER")  # the pilot takes over
    beats(flight.gcs, 3)
    switch(flight.gcs, "GUIDED")  # and hands back
    beats(flight.gcs, 3)
    records, log = arbiter.stop()
    flight.plant.stop()
    frames = flight.frames()

    # engaged by its own GUIDED request, confirmed from HEARTBEAT (not from the ACK)
    own = requests_by(frames, "ardupilot", ARBITER)
    assert own and all(asked_mode("ardupilot", frames[i][2]) == "GUIDED" for i in own), own
    t_request = mode_requests(records)[0][0]
    t_ack = next(r.event.now for r in records if isinstance(r.event, CommandAck) and r.event.now >= t_request)
    t_guided = heartbeats(records, "GUIDED")[0]
    st = states(records)
    assert not [t for t, _ in st if t < t_guided], "an arbitrated step before the HEARTBEAT showed GUIDED"
    assert t_ack < t_guided and "GUIDED confirmed by HEARTBEAT: engaged" in log, log[-2000:]

    # the pilot's LOITER: authority H source pilot, no GUIDED request, no setpoint flown; GUIDED again: A
    t_loiter = next(t for t in heartbeats(records, "LOITER") if t > t_guided)
    t_back = next(t for t in heartbeats(records, "GUIDED") if t > t_loiter)
    before = [s for t, s in st if t < t_loiter]
    held = [s for t, s in st if t_loiter < t < t_back]
    after = [s for t, s in st if t > t_back]
    assert before and all(s.authority == "A" for s in before)
    assert held and all(s.authority == "H" and s.source == "pilot" for s in held), held[:3]
    assert after and after[0].authority == "A" and not isinstance(after[0].source, str)
    assert not [t for t, _ in mode_requests(records) if t_loiter <= t <= t_back]
    took = switches_to(frames, "ardupilot", "LOITER")[0]
    gave = next((i for i in switches_to(frames, "ardupilot", "GUIDED") if i > took), len(frames))
    assert not [i for i in own if took < i < gave], "a GUIDED request while the pilot held"
    assert not [i for i in echoes(frames) if took < i < gave], "a setpoint flown while the pilot held"
    assert [i for i in echoes(frames) if i < took] and [i for i in echoes(frames) if i > gave]
    r = subprocess.run([sys.executable, "-m", "arbiter", "replay", str(arbiter.rec)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0 and "identical" in r.stdout, r.stdout + r.stderr


@pytest.mark.parametrize("flight", [("px4",), ("ardupilot",)], indirect=True, ids=["px4", "ardupilot"])
def test_engage_manual_streams_requests_nothing_and_flies_once_switched(flight):
    ob = OFFBOARD[flight.autopilot]
    arbiter = flight.arbiter("manual")
    flight.take_off()
    beats(flight.gcs, 4)  # armed, in air, > 1 s of stream: --engage auto would have asked by now
    assert flight.gcs.conn.flightmode != ob
    switch(flight.gcs, ob)  # the ground station engages it
    beats(flight.gcs, 3)
    records, log = arbiter.stop()
    flight.plant.stop()
    frames = flight.frames()
    assert requests_by(frames, flight.autopilot, ARBITER) == [] and mode_requests(records) == []
    gave = next(iter(switches_to(frames, flight.autopilot, ob)), len(frames))
    streamed = setpoints_from_arbiter(frames)
    assert len([i for i in streamed if i < gave]) >= 20, "no setpoint stream before the switch"
    assert not [i for i in echoes(frames) if i < gave]  # nothing flown before
    assert [i for i in echoes(frames) if i > gave], "the vehicle does not fly the arbiter's setpoints"
    t_ob = heartbeats(records, ob)[0]
    st = states(records)
    assert not [t for t, _ in st if t < t_ob]
    assert [s for t, s in st if t > t_ob] and all(s.authority == "A" for t, s in st if t > t_ob)
    assert f"switched to {ob} by the pilot or a ground station: engaged" in log, log[-2000:]


# COM_OF_LOSS_T 5 s: the restart takes longer than PX4's default 1 s, whose failsafe would move the vehicle first
@pytest.mark.parametrize("flight", [("px4", "--start", "airborne:3", "--param", "COM_OF_LOSS_T=5"),
                                    ("ardupilot", "--start", "airborne:3")],
                         indirect=True, ids=["px4", "ardupilot"])
def test_a_restarted_arbiter_does_not_re_engage_a_vehicle_the_pilot_moved(flight):
    ob, other = OFFBOARD[flight.autopilot], PILOT_MODE[flight.autopilot]
    first = flight.arbiter("auto")
    beats(flight.gcs, 2)
    switch(flight.gcs, ob)  # held at start (airborne in another mode, R9 c): the pilot engages it
    beats(flight.gcs, 2)
    first.stop()
    second = flight.arbiter("auto")  # restarted at once: the vehicle still in OFFBOARD/GUIDED (R9 a)
    beats(flight.gcs, 3)
    records2, log2 = second.stop()
    switch(flight.gcs, other)  # no arbiter now: the pilot moves the vehicle
    third = flight.arbiter("auto")
    beats(flight.gcs, 5)  # armed, in air, its stream > 1 s: a fresh flight's rule would have asked
    assert flight.gcs.conn.flightmode == other
    switch(flight.gcs, ob)  # the pilot hands it back
    beats(flight.gcs, 3)
    records3, log3 = third.stop()
    flight.plant.stop()

    # (a) found in OFFBOARD/GUIDED: engaged at once, no request, autonomy flies
    assert mode_requests(records2) == []
    st2 = states(records2)
    assert st2 and all(s.authority == "A" for _, s in st2)
    assert f"found in {ob} at start: engaged" in log2, log2[-2000:]
    # (c) found airborne in the pilot's mode: held, nothing requested with --engage auto, no step; the
    # pilot's switch back engages it
    assert mode_requests(records3) == []
    t_ob = heartbeats(records3, ob)[0]
    st3 = states(records3)
    assert not [t for t, _ in st3 if t < t_ob] and [s for t, s in st3 if t > t_ob]
    assert f"found armed and airborne in {other} at start" in log3, log3[-2000:]
    frames = flight.frames()
    moved = switches_to(frames, flight.autopilot, other)[-1]
    back = next((i for i in switches_to(frames, flight.autopilot, ob) if i > moved), len(frames))
    assert not [i for i in requests_by(frames, flight.autopilot, ARBITER) if moved < i < back]
    assert not [i for i in echoes(frames) if moved < i < back]


@pytest.mark.parametrize("flight", [("px4", "--start", "airborne:3")], indirect=True)
def test_px4_after_its_offboard_loss_fallback_a_restarted_arbiters_stream_brings_offboard_back(flight):
    """PX4's offboard-loss fallback keeps the user's intention OFFBOARD (failsafe.cpp checkModeFallback):
    the stream of a restarted arbiter, not a request of it, returns the vehicle to OFFBOARD."""
    first = flight.arbiter("auto")
    beats(flight.gcs, 2)
    switch(flight.gcs, "OFFBOARD")
    beats(flight.gcs, 2)
    first.stop()
    assert flight.gcs.wait_mode("POSCTL") == "POSCTL"  # COM_OF_LOSS_T 1 s, COM_OBL_RC_ACT 0: Position
    second = flight.arbiter("auto")
    assert flight.gcs.wait_mode("OFFBOARD") == "OFFBOARD"
    beats(flight.gcs, 2)
    records, _ = second.stop()
    flight.plant.stop()
    assert mode_requests(records) == []
    frames = flight.frames()
    assert requests_by(frames, "px4", ARBITER) == [] and switches_to(frames, "px4", "OFFBOARD")
    st = states(records)
    assert st and all(s.authority == "A" for _, s in st)
