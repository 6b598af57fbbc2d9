"""The safety pilot's takeover and hand-back, measured on real processes (issue 25, the goals):
``flipteam plant --autopilot px4|ardupilot --start airborne:10 --gcs URL`` (realtime, 50 Hz telemetry
and physics) and ``flipteam arbiter --autopilot px4|ardupilot --engage auto --record DIR`` (10 Hz
control steps) over loopback UDP, and this process as the ground station on ``--gcs``: the safety
pilot's transmitter (pymavlink, system 255). Each of ``--n`` scripted cycles: engaged for a random
1-2 s (authority A), the pilot's takeover, held for one HEARTBEAT in the pilot's mode and a random
0.6-1.6 s more, the pilot's switch back (the hand-back). The random waits put the commands at every
phase of the vehicle's 1 Hz HEARTBEAT and of the 0.1 s steps.

Kinds of takeover: ``switch``, the RC mode switch as a mode command on ``--gcs`` (PX4: POSCTL,
ArduPilot: LOITER; seen by the arbiter on the next HEARTBEAT); ``sticks`` (PX4 only, with
``--param COM_RC_OVERRIDE=2``): MANUAL_CONTROL at 20 Hz, centred, then the roll stick at 80 % in one
frame, beyond COM_RC_STICK_OV: PX4 goes to POSCTL and says "Pilot took over using sticks" (seen at
once). The hand-back is always the mode switch to OFFBOARD / GUIDED.

Measured, per autopilot and kind (goals of issue 25):

- takeover latency: from this process's unix time when it sent the pilot's first command frame to the
  ``stamp`` of the first ``state`` the arbiter published (its recording) with authority H source
  ``pilot``: the core's own step time, both clocks the host's; p50, p99, max against one HEARTBEAT
  period (1 s) plus one step (0.1 s); and the part of it until the arbiter had the HEARTBEAT or the
  STATUSTEXT that told it (the recording's event time);
- setpoints applied while the pilot holds: the plant's echoes (POSITION_TARGET_LOCAL_NED, sent only for
  a setpoint it flies) in its tlog between the frame of the pilot's takeover (the ground station's mode
  command as received, or the plant's STATUSTEXT) and the frame of the pilot's switch back: goal 0;
- hand-back: the arbitrated steps from the HEARTBEAT that showed the switch back to the first step with
  authority A (1: the very next step; goal <= 2), and the time from the pilot's command to that step;
- OFFBOARD/GUIDED requests while the pilot holds: the arbiter's DO_SET_MODE / SET_MODE frames in the
  plant's tlog between the same two frames (goal 0), and the ModeRequest actions in its recording.

    .venv/bin/python -m bench.takeover [--n 50] [--only px4-switch,px4-sticks,ardupilot-switch] [--seed 0]
"""

from __future__ import annotations

import argparse
import random
import socket
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from arbiter.core.events import ModeRequest, Publish, StatusText, VehicleHeartbeat
from arbiter.io import autopilots as ap
from arbiter.io.mavlink import mavlink, mavutil
from arbiter.io.recording import read
from arbiter.wire import protocol as P
from bench.common import HostLoad, Stack, checkout, conditions, free_port, percentile, versions

HEARTBEAT_PERIOD, STEP = 1.0, 0.1  # s: the emulations' HEARTBEAT, the scenario's dt
GOAL = HEARTBEAT_PERIOD + STEP
OFFBOARD = {"px4": "OFFBOARD", "ardupilot": "GUIDED"}
PILOT_MODE = {"px4": "POSCTL", "ardupilot": "LOITER"}
PILOT_TEXT = "Pilot took over using sticks"
KINDS = ("px4-switch", "px4-sticks", "ardupilot-switch")
GCS_SYSTEM, GCS_COMPONENT = 255, 190  # a ground station's ids (QGroundControl's, MAVProxy's)
ARBITER_COMPONENT = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
STICK_PERIOD = 0.05  # s: MANUAL_CONTROL at 20 Hz, as QGroundControl sends a joystick's
DEADLINE = 30.0  # s for any one event the script waits on


@dataclass
class Cycle:
    t_takeover: float  # unix s: the pilot's first command frame sent
    t_handback: float = float("nan")


@dataclass
class Run:
    autopilot: str
    kind: str
    cycles: list[Cycle] = field(default_factory=list)
    rec: Path | None = None
    tlog: Path | None = None
    load: HostLoad | None = None


class Pilot:
    """The ground station on ``--gcs``: a pymavlink udpin endpoint that reads everything it is sent and,
    with ``sticks``, sends MANUAL_CONTROL every STICK_PERIOD (the transmitter is always on)."""

    def __init__(self, port: int, sticks: bool):
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=GCS_SYSTEM,
                                               source_component=GCS_COMPONENT)
        self.sticks = (0, 0, 500, 0) if sticks else None  # x, y, z (throttle centred at 500), r
        self.t_stick = 0.0
        self.beats: list[tuple[float, str]] = []  # (unix s, pymavlink's flightmode) of each HEARTBEAT

    def pump(self, seconds: float, until=None) -> bool:
        """Read (and send the sticks) for ``seconds``, or until ``until()``; True if it held."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if until is not None and until():
                return True
            self._stick_due()
            m = self.conn.recv_msg()
            if m is None:
                self.conn.select(0.01)
            elif m.get_type() == "HEARTBEAT":
                self.beats.append((time.time(), self.conn.flightmode))
        return until is None or until()

    def _stick_due(self) -> None:
        if self.sticks is not None and time.monotonic() >= self.t_stick:
            self.t_stick = time.monotonic() + STICK_PERIOD
            self.conn.mav.manual_control_send(1, *self.sticks, 0)

    def mode(self) -> str | None:
        return self.beats[-1][1] if self.beats else None

    def beats_in(self, mode: str, since: float) -> int:
        return sum(1 for t, m in self.beats if m == mode and t >= since)

    def switch(self, mode: str) -> float:
        """The RC mode switch to ``mode`` (pymavlink's set_mode in the autopilot's encoding): its unix time."""
        t = time.time()
        self.conn.set_mode(mode)
        return t

    def deflect(self) -> float:
        """The roll stick to 80 % in one frame (and held there until :meth:`centre`): its unix time."""
        self.sticks = (800, 0, 500, 0)
        t = time.time()
        self.t_stick = 0.0
        self._stick_due()
        return t

    def centre(self) -> None:
        self.sticks = (0, 0, 500, 0)

    def close(self) -> None:
        self.conn.close()


def count(lines: list[str], fragment: str) -> int:
    return sum(fragment in ln for ln in list(lines))


def fly(autopilot: str, kind: str, n: int, rng: random.Random, workdir: Path) -> Run:
    """One stack, ``n`` takeovers and hand-backs; the recording and the plant's tlog kept in ``workdir``."""
    run = Run(autopilot, kind, rec=workdir / f"{autopilot}-{kind}-rec", tlog=workdir / f"{autopilot}-{kind}.tlog")
    sticks = kind == "sticks"
    gcs_port = free_port()
    pilot = Pilot(gcs_port, sticks)
    ob, held = OFFBOARD[autopilot], PILOT_MODE[autopilot]
    with HostLoad() as load, Stack("--autopilot", autopilot, "--engage", "auto", "--record", str(run.rec)) as st:
        st.plant("--autopilot", autopilot, "--start", "airborne:10", "--rate", "50", "--tlog", str(run.tlog),
                 "--gcs", f"udpout:127.0.0.1:{gcs_port}", *(("--param", "COM_RC_OVERRIDE=2") if sticks else ()))
        lines = st.arbiter.lines
        try:
            if not pilot.pump(DEADLINE, lambda: len(pilot.beats) >= 3):  # > 1 s of the arbiter's stream
                raise RuntimeError(f"no HEARTBEAT on --gcs: {st.children[-1].tail()}")
            t = time.time()
            while not pilot.pump(2.0, lambda: pilot.beats_in(ob, t) > 0):  # held at start (R9 c): engage
                if time.time() - t > DEADLINE:
                    raise RuntimeError(f"never in {ob}: {st.arbiter.tail()}")
                pilot.switch(ob)
            for i in range(1, n + 1):
                pilot.pump(rng.uniform(1.0, 2.0))
                cycle = Cycle(pilot.deflect() if sticks else pilot.switch(held))
                run.cycles.append(cycle)
                if not pilot.pump(DEADLINE, lambda: count(lines, "PILOT TAKEOVER") >= i
                                  and pilot.beats_in(held, cycle.t_takeover) > 0):
                    raise RuntimeError(f"takeover {i} not seen: {st.arbiter.tail()}")
                pilot.centre()  # PX4's stick-rate filter (0.1 s) settles within 0.5 s: else the sticks,
                pilot.pump(rng.uniform(0.6, 1.6))  # still "moving", take the vehicle again from the hand-back
                cycle.t_handback = pilot.switch(ob)
                if not pilot.pump(DEADLINE, lambda: count(lines, "HAND-BACK") >= i):
                    raise RuntimeError(f"hand-back {i} not seen: {st.arbiter.tail()}")
                print(f"  {autopilot} {kind}: {i}/{n}", end="\r", file=sys.stderr, flush=True)
            pilot.pump(1.5)  # the last hand-back's steps recorded
        finally:
            pilot.close()
    run.load = load
    print(file=sys.stderr)
    return run


# ---------------------------------------------------------------------- what the recording and the tlog say


def from_recording(run: Run):
    """Per cycle: (latency to H, latency to the event that told, hand-back steps, hand-back time),
    and the ModeRequests made between a takeover's command and its hand-back's first A step."""
    _, records, _ = read(run.rec)
    states, told, back_seen, requests = [], [], [], []
    ob = OFFBOARD[run.autopilot]
    for r in records:
        ev = r.event
        if isinstance(ev, VehicleHeartbeat):
            (back_seen if ev.mode_name == ob else told).append(ev.now)
        elif isinstance(ev, StatusText) and PILOT_TEXT in ev.text:
            told.append(ev.now)
        for a in r.actions:
            if isinstance(a, Publish) and a.key.endswith("/state"):
                s = P.decode(a.payload)
                states.append((s.stamp, s.authority == "H" and s.source == "pilot", s.authority == "A"))
            elif isinstance(a, ModeRequest):
                requests.append(ev.now)
    rows, asked = [], 0
    for c in run.cycles:
        t_h = next(t for t, h, _ in states if h and t >= c.t_takeover)
        t_told = next(t for t in told if t >= c.t_takeover)
        t_seen = next(t for t in back_seen if t >= c.t_handback)
        after = [(t, a) for t, _, a in states if t > t_seen]
        steps = next(i for i, (_, a) in enumerate(after, 1) if a)
        rows.append((t_h - c.t_takeover, t_told - c.t_takeover, steps, after[steps - 1][0] - c.t_handback))
        asked += sum(1 for t in requests if c.t_takeover <= t <= after[steps - 1][0])
    return rows, asked, len(requests)


def from_tlog(run: Run) -> tuple[int, int, int, int]:
    """(setpoints the plant applied while the pilot held, all it applied, the arbiter's mode requests
    while the pilot held, the cycles found) from the plant's tlog, in the order the plant handled its
    frames."""
    log = mavutil.mavlink_connection(str(run.tlog), notimestamps=False)
    ob, held = OFFBOARD[run.autopilot], PILOT_MODE[run.autopilot]
    holds, applied, total, asked, cycles = False, 0, 0, 0, 0
    while (m := log.recv_msg()) is not None:
        t, src = m.get_type(), (m.get_srcSystem(), m.get_srcComponent())
        if src == (GCS_SYSTEM, GCS_COMPONENT) and t in ("COMMAND_LONG", "SET_MODE"):
            mode = _mode_in(run.autopilot, m)
            if mode == held and run.kind == "switch" and not holds:
                holds, cycles = True, cycles + 1
            elif mode == ob:
                holds = False
        elif src == (1, 1) and t == "STATUSTEXT" and PILOT_TEXT in m.text and not holds:
            holds, cycles = True, cycles + 1
        elif src == (1, 1) and t == "POSITION_TARGET_LOCAL_NED":
            applied, total = applied + holds, total + 1
        elif holds and src[1] == ARBITER_COMPONENT and (t == "SET_MODE" or (
                t == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_DO_SET_MODE)):
            asked += 1
    return applied, total, asked, cycles


def _mode_in(autopilot: str, m) -> str | None:
    """The mode a DO_SET_MODE / SET_MODE frame asks for (the names of arbiter/io/autopilots.py)."""
    if m.get_type() == "SET_MODE":
        custom = m.custom_mode
    elif m.command == mavlink.MAV_CMD_DO_SET_MODE:
        custom = (ap.px4_custom_mode(int(m.param2) & 0xFF, int(m.param3) & 0xFF) if autopilot == "px4"
                  else int(m.param2))
    else:
        return None
    return ap.mode_name(autopilot, custom)


# ---------------------------------------------------------------------- the report


def report(run: Run) -> list[str]:
    rows, asked_rec, requests = from_recording(run)
    applied, total, asked_tlog, found = from_tlog(run)
    lat = [r[0] for r in rows]
    told = [r[1] for r in rows]
    steps = [r[2] for r in rows]
    back = [r[3] for r in rows]
    how = ("mode switch on --gcs (seen on the next HEARTBEAT)" if run.kind == "switch"
           else "MANUAL_CONTROL sticks beyond COM_RC_STICK_OV, COM_RC_OVERRIDE=2 (seen on the STATUSTEXT)")
    ok = lambda good: "met" if good else "MISSED"  # noqa: E731

    def fig(v):
        return f"p50 {percentile(v, 50):.3f} s, p99 {percentile(v, 99):.3f} s, max {max(v):.3f} s"

    return [
        f"{run.autopilot}, {how}: n = {len(rows)} takeovers and hand-backs ({found} found in the plant's tlog); "
        f"{run.load}",
        f"  takeover to authority H (source pilot) in the core: {fig(lat)}; goal p99 <= {GOAL:.1f} s "
        f"(one HEARTBEAT {HEARTBEAT_PERIOD:g} s + one step {STEP:g} s): {ok(percentile(lat, 99) <= GOAL)}",
        f"    of which until the arbiter had the HEARTBEAT/STATUSTEXT that told it: {fig(told)}; then to the step: "
        f"max {max(a - b for a, b in zip(lat, told)):.3f} s",
        f"  arbiter setpoints applied by the vehicle while the pilot held (plant tlog echoes): {applied} "
        f"(of {total} applied over the run); goal 0: {ok(applied == 0)}",
        f"  hand-back to A: steps after the HEARTBEAT that showed {OFFBOARD[run.autopilot]}: max {max(steps)} "
        f"(p50 {percentile(steps, 50):g}); goal <= 2: {ok(max(steps) <= 2)}; from the pilot's switch: {fig(back)}",
        f"  {OFFBOARD[run.autopilot]} requests by the arbiter while the pilot held: {asked_tlog} in the plant's tlog, "
        f"{asked_rec} in the recording ({requests} over the whole run); goal 0: {ok(asked_tlog == asked_rec == 0)}",
    ]


def main(argv: list[str] | None = None) -> int:
    ap_ = argparse.ArgumentParser(prog="python -m bench.takeover", description=__doc__.split("\n\n")[0])
    ap_.add_argument("--n", type=int, default=50, help="takeovers (and hand-backs) per kind (default 50)")
    ap_.add_argument("--only", default=",".join(KINDS), help=f"comma-separated kinds (default {','.join(KINDS)})")
    ap_.add_argument("--seed", type=int, default=0, help="the random waits' seed (default 0)")
    ap_.add_argument("--keep", metavar="DIR", help="keep the recordings and tlogs in DIR (a new directory)")
    args = ap_.parse_args(argv)
    kinds = [k.strip() for k in args.only.split(",") if k.strip()]
    bad = [k for k in kinds if k not in KINDS]
    if bad or args.n < 1:
        print(f"bench.takeover: {'unknown kind ' + ', '.join(bad) if bad else '--n must be >= 1'} "
              f"(kinds: {', '.join(KINDS)})", file=sys.stderr)
        return 2
    if args.keep:
        workdir = Path(args.keep)
        workdir.mkdir(parents=True)
    else:
        workdir = Path(tempfile.mkdtemp(prefix="takeover-"))
    print(f"bench.takeover: {conditions()}, {socket.gethostname()}, {checkout()}, {versions('pymavlink')}; "
          f"realtime, plant telemetry and physics 50 Hz, HEARTBEAT {1 / HEARTBEAT_PERIOD:g} Hz, control "
          f"steps {1 / STEP:g} Hz, loopback UDP; seed {args.seed}")
    rng = random.Random(args.seed)
    for kind in kinds:
        autopilot, how = kind.split("-")
        try:
            run = fly(autopilot, how, args.n, rng, workdir)
        except RuntimeError as e:
            print(f"bench.takeover: {kind}: {e} (recordings and tlogs in {workdir})", file=sys.stderr)
            return 1
        print("\n".join(report(run)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
