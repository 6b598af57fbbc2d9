"""``flipteam demo --autopilot px4|ardupilot``: one whole flight of the emulated vehicle (issue 25 §5).

Four processes on loopback, realtime: the arbiter (``flipteam arbiter --autopilot px4|ardupilot --engage
auto``, recording), the simulated operator, the vehicle (``flipteam plant --autopilot px4|ardupilot --gcs
...``, its own tlog) and, in this process, :class:`GroundStation`: the ground station and the safety
pilot's transmitter on the vehicle's ``--gcs`` link (pymavlink). The flight:

1. arm (COMMAND_LONG 400). ArduPilot: first the flight-mode switch to ALT_HOLD, the throttle at mid;
2. take off to the task altitude (the scenario's target): PX4 MAV_CMD_NAV_TAKEOFF with param7 the
   AMSL altitude (home from GLOBAL_POSITION_INT: alt - relative_alt), AUTO.TAKEOFF then Hold;
   ArduPilot MAV_CMD_NAV_TAKEOFF in ALT_HOLD (param3 = 1: the pilot holds the horizontal position,
   Mode::do_user_takeoff), param7 the altitude above home. The landed state is TAKEOFF while it climbs,
   so the arbiter (R2: armed, *in air*, 1 s of stream) does not engage before the altitude is reached;
   a take-off in GUIDED would have been engaged on the ground and its climb cancelled by the first
   acceleration target (mode_guided.cpp: a new target replaces the take-off);
3. engage: the arbiter requests OFFBOARD / GUIDED itself; the ground station only watches the HEARTBEAT;
4. the episodes of the paper's task on the arbiter's grid (receding horizon: no reset);
5. the safety pilot's takeover early in episode 2 (episode 1 of 2): PX4 a stick move beyond
   COM_RC_STICK_OV (the plant runs with COM_RC_OVERRIDE=3: sticks override OFFBOARD too) -> POSCTL and
   "Pilot took over using sticks"; ArduPilot the mode switch to LOITER. Held ``hold`` s, the sticks
   centred, then the hand-back: the switch to OFFBOARD / GUIDED;
6. once the arbiter has run its episodes and exited: land (PX4 MAV_CMD_NAV_LAND, ArduPilot the switch to
   LAND) and wait for the touchdown's disarm.

Then the recording is replayed (``flipteam replay``, a process of its own) and must be identical; the
table compares each episode with the offline Monte Carlo of the same policy from the live episode's own
x_1 (the vehicle is not reset: x_1 of episode e + 1 is where episode e ended) and the operator's uniforms.
"""

from __future__ import annotations

import math
import re
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..io import autopilots as ap
from ..io.mavlink import mavlink, mavutil
from ..core.engagement import PILOT_TEXT
from .processes import Child, free_endpoint, free_port

#: the mode the arbiter's setpoints fly in; the pilot's takeover mode; the switch the ArduPilot pilot takes off in
FLYING = {ap.PX4: "OFFBOARD", ap.ARDUPILOT: "GUIDED"}
TAKEOVER = {ap.PX4: "POSCTL", ap.ARDUPILOT: "LOITER"}
TAKEOFF_SWITCH = "ALT_HOLD"
STICK_RATE = 10.0  # Hz: MANUAL_CONTROL, as a ground station's joystick streams it
STICK_NUDGE = 600  # of 1000: the roll stick's move that takes over (6 /s of travel over 0.1 s >> 30 %/s)
STICK_SETTLE = 0.6  # s: centred sticks, so that the filtered rate is below COM_RC_STICK_OV before the hand-back
PX4_PARAMS = ("--param", "COM_RC_OVERRIDE=3")  # bit 1: the sticks override OFFBOARD (bit 0, auto modes: default)
DEADLINE = 60.0  # s for each phase of the flight
HEARD_LINE = re.compile(r"^flipteam arbiter: MAVLink \S+: vehicle at ")  # the arbiter's first frame from it
EPISODE_LINE = re.compile(r"flipteam arbiter: episode \d+/\d+: J")  # the core's note of an episode done


FLIGHT_TITLE = ("live: a flight of the arbiter, the operator, the vehicle and the ground station on loopback; offline: "
                "the Monte Carlo of the same policy from each live episode's x_1 and operator draws, and on 10^4 "
                "fresh trajectories")


class FlightError(RuntimeError):
    """A phase of the flight did not happen in time (the message names it)."""


class GroundStation:
    """The ground station and the safety pilot's transmitter on the vehicle's ``--gcs`` link (udpin)."""

    def __init__(self, port: int, autopilot: str, check=lambda: None) -> None:
        self.autopilot, self.check = autopilot, check
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
        self.armed = False
        self.mode: str | None = None
        self.landed: int | None = None
        self.altitude = 0.0  # m above home (LOCAL_POSITION_NED)
        self.home_amsl: float | None = None
        self.texts: list[str] = []
        self.sticks = (0, 0, 500, 0)  # MANUAL_CONTROL x, y, z (throttle 0..1000, mid 500), r
        self._next_sticks = 0.0

    def close(self) -> None:
        self.conn.close()

    # -- reading
    def poll(self, timeout: float = 0.05) -> None:
        """Read what came (up to ``timeout``), stream the sticks, and check the other processes."""
        self.check()
        now = time.monotonic()
        if self.conn.target_system and now >= self._next_sticks:
            self._next_sticks = now + 1.0 / STICK_RATE
            self.conn.mav.manual_control_send(1, *self.sticks, 0)
        m = self.conn.recv_match(blocking=True, timeout=timeout)
        while m is not None:
            self._take(m)
            m = self.conn.recv_match(blocking=False)

    def _take(self, m) -> None:
        kind = m.get_type()
        if kind == "HEARTBEAT" and m.get_srcSystem() == 1:
            self.armed = bool(m.base_mode & ap.ARMED_FLAG)
            self.mode = self.conn.flightmode
        elif kind == "EXTENDED_SYS_STATE":
            self.landed = m.landed_state
        elif kind == "LOCAL_POSITION_NED":
            self.altitude = -m.z
        elif kind == "GLOBAL_POSITION_INT":
            self.home_amsl = (m.alt - m.relative_alt) / 1000.0
        elif kind == "STATUSTEXT":
            self.texts.append(m.text)

    def wait(self, what: str, predicate, timeout: float = DEADLINE) -> None:
        end = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > end:
                raise FlightError(f"{what}: not seen within {timeout:g} s (mode {self.mode}, armed {self.armed}, "
                                  f"altitude {self.altitude:.2f} m, landed state {self.landed})")
            self.poll()

    def hold(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.poll(min(0.05, max(0.0, end - time.monotonic())))

    # -- acting
    def command(self, command: int, *params: float) -> None:
        """COMMAND_LONG to the vehicle (params padded with 0), once; the HEARTBEAT confirms, not the ACK."""
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(1, 1, command, 0, *p)

    def switch(self, name: str) -> None:
        """The mode switch (a mode command on --gcs is the RC switch), until the HEARTBEAT shows the mode."""
        def sent() -> bool:
            return self.mode == name

        for _ in range(3):
            self.command(mavlink.MAV_CMD_DO_SET_MODE, *ap.set_mode_command(self.autopilot, name))
            try:
                return self.wait(f"the switch to {name}", sent, 3.0)
            except FlightError:
                continue
        self.wait(f"the switch to {name}", sent, 0.0)

    def arm(self) -> None:
        for _ in range(3):
            self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
            try:
                return self.wait("armed", lambda: self.armed, 3.0)
            except FlightError:
                continue
        self.wait("armed", lambda: self.armed, 0.0)

    def take_off(self, altitude: float) -> None:
        """To ``altitude`` m above home (module docstring, step 2); returns once in air at it."""
        if self.autopilot == ap.PX4:
            self.wait("GLOBAL_POSITION_INT (home)", lambda: self.home_amsl is not None)
            self.command(mavlink.MAV_CMD_NAV_TAKEOFF, math.nan, 0, 0, math.nan, math.nan, math.nan,
                         self.home_amsl + altitude)
        else:
            self.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 1, 0, 0, 0, altitude)
        self.wait(f"the take-off to {altitude:g} m", lambda: self.landed == 2 and self.altitude >= altitude - 0.3)

    def take_over(self) -> None:
        if self.autopilot == ap.PX4:
            self.sticks = (0, STICK_NUDGE, 500, 0)  # the roll stick: PX4 flies no horizontal axis here
            self.poll(0.0)
        else:
            self.switch(TAKEOVER[ap.ARDUPILOT])
        self.wait(f"the pilot's takeover ({TAKEOVER[self.autopilot]})",  # PX4 says it at once, the HEARTBEAT at 1 Hz
                  lambda: self.mode == TAKEOVER[self.autopilot] or PILOT_TEXT in self.texts)

    def hand_back(self) -> None:
        self.sticks = (0, 0, 500, 0)
        self.hold(STICK_SETTLE)
        self.switch(FLYING[self.autopilot])

    def land(self) -> None:
        if self.autopilot == ap.PX4:
            self.command(mavlink.MAV_CMD_NAV_LAND)
            self.wait("LAND", lambda: self.mode == "LAND")
        else:
            self.switch("LAND")
        self.wait("the touchdown's disarm", lambda: not self.armed and self.landed == 1, 120.0)


@dataclass
class Flight:
    """What the flight did, as the ground station saw it (wall-clock seconds since its start)."""
    autopilot: str
    record: Path
    tlog: Path
    phases: dict = field(default_factory=dict)  # phase -> wall time
    episodes: list = field(default_factory=list)  # protocol.Episode
    x1: list = field(default_factory=list)  # each episode's x_hat at k = 1
    pilot_steps: dict = field(default_factory=dict)  # episode -> the steps k under the pilot
    steps: int = 0
    seconds: float = 0.0
    replay: str = ""


def fly(autopilot: str, policy: str, episodes: int, scenario: str, seed: int, altitude: float, record: Path,
        tlog: Path, takeover_episode: int | None = None, hold: float = 1.0, progress=None) -> Flight:
    """The whole flight (module docstring); raises RuntimeError (FlightError) naming what failed. The
    takeover comes in episode 2 (1 of 2): an episode is left after it for the hand-back, which PX4 takes
    only with the arbiter's stream running."""
    takeover_episode = takeover_episode or max(1, min(2, episodes - 1))
    udp, gcs_port, endpoint = free_port(), free_port(), free_endpoint()
    flight = Flight(autopilot, record, tlog)
    done, heard = [0], [False]
    t0 = time.monotonic()

    def on_arbiter_line(line: str) -> None:
        heard[0] = heard[0] or HEARD_LINE.search(line) is not None
        if EPISODE_LINE.match(line):
            done[0] += 1
            if progress is not None:
                progress(policy, done[0], episodes)

    children: list[Child] = []

    def check() -> None:
        """The arbiter may end (its episodes done, exit 0); the operator only after it; the vehicle never."""
        arbiter_rc = children[0].proc.poll()
        if arbiter_rc not in (None, 0):
            raise FlightError(f"the arbiter exited with {arbiter_rc}: {children[0].tail()}")
        for c in children[1:]:
            if c.proc.poll() is not None and (c.name == "plant" or arbiter_rc is None):
                raise FlightError(f"the {c.name} exited early ({c.proc.returncode}): {c.tail()}")

    def phase(name: str) -> None:
        flight.phases[name] = time.monotonic() - t0

    gs = None
    try:
        children.append(Child("arbiter", ["arbiter", "--autopilot", autopilot, "--engage", "auto", "--scenario", scenario,
                                          "--policy", policy, "--mavlink", f"udpin:127.0.0.1:{udp}", "--listen", endpoint,
                                          "--episodes", str(episodes), "--seed", str(seed), "--await-operator", "10",
                                          "--record", str(record)], on_arbiter_line))
        children.append(Child("operator", ["operator", "--scenario", scenario, "--connect", endpoint,
                                           "--seed", str(seed), "--quiet"]))
        gs = GroundStation(gcs_port, autopilot, check)
        children.append(Child("plant", ["plant", "--autopilot", autopilot, "--scenario", scenario,
                                        "--mavlink", f"udpout:127.0.0.1:{udp}", "--gcs", f"udpout:127.0.0.1:{gcs_port}",
                                        "--clock", "realtime", "--tlog", str(tlog), "--quiet",
                                        *(PX4_PARAMS if autopilot == ap.PX4 else ())]))
        gs.wait("the vehicle's HEARTBEAT", lambda: gs.mode is not None)
        gs.wait("the arbiter hearing the vehicle", lambda: heard[0])
        gs.hold(1.5)  # a HEARTBEAT and a landed state more: the arbiter saw it disarmed on the ground (R9 b)
        if autopilot == ap.ARDUPILOT:
            gs.switch(TAKEOFF_SWITCH)
        gs.arm()
        phase("armed")
        gs.take_off(altitude)
        phase("airborne")
        gs.wait(f"{FLYING[autopilot]} requested by the arbiter", lambda: gs.mode == FLYING[autopilot])
        phase("engaged")
        gs.wait(f"episode {takeover_episode - 1} done", lambda: done[0] >= takeover_episode - 1, 30.0 * episodes)
        gs.hold(0.3)  # a few steps into the episode
        gs.take_over()
        phase("takeover")
        gs.hold(hold)
        gs.hand_back()
        phase("handback")
        arbiter = children[0]
        gs.wait("the arbiter's last episode and exit", lambda: arbiter.proc.poll() is not None, 30.0 * episodes)
        if arbiter.proc.returncode != 0:
            raise FlightError(f"the arbiter exited with {arbiter.proc.returncode}: {arbiter.tail()}")
        gs.land()
        phase("landed")
    finally:
        if gs is not None:
            gs.close()
        for c in reversed(children):
            c.stop()
    flight.seconds = time.monotonic() - t0
    _read(flight)
    r = subprocess.run([sys.executable, "-m", "arbiter", "replay", str(record)], capture_output=True, text=True,
                       timeout=300)
    flight.replay = (r.stdout.strip() or r.stderr.strip()).splitlines()[-1] if (r.stdout or r.stderr) else ""
    if r.returncode != 0 or "identical" not in r.stdout:
        raise FlightError(f"flipteam replay {record}: exit {r.returncode}: {flight.replay}")
    return flight


def _read(flight: Flight) -> None:
    """The episodes, their x_1 and the steps under the pilot, from the arbiter's recording."""
    from ..core.events import Publish
    from ..io.recording import read
    from ..wire import protocol as P

    _, records, _ = read(flight.record)
    actions = [a for r in records for a in r.actions]
    x1, pilot = {}, {}
    for a in actions:
        if isinstance(a, Publish) and a.key.endswith("/state"):
            s = P.decode(a.payload)
            if s.k == 1:
                x1.setdefault(s.episode, list(s.x_hat))
            if s.source == "pilot":
                pilot.setdefault(s.episode, []).append(s.k)
    flight.episodes = [P.decode(a.payload) for a in actions if isinstance(a, Publish) and a.key.endswith("/episode")]
    flight.x1 = [x1[e.episode] for e in flight.episodes]
    flight.pilot_steps = {e.episode: pilot[e.episode] for e in flight.episodes if e.episode in pilot}
    flight.steps = sum(1 for a in actions if type(a).__name__ == "Forward" and not a.resend)


def compare_flight(flight: Flight, policy: str, scenario, seed: int) -> list[dict]:
    """The table's rows (demo.table's keys): the episodes without the pilot's steps, then those with them,
    each beside the offline Monte Carlo from the same x_1 and operator uniforms."""
    from operator_sim.human import HumanModel

    from ..evaluation.montecarlo import Draws, draw, simulate
    from ..flipteam.strategies import make_policy
    from .demo import p_hat_by_level

    m = scenario.model
    human = HumanModel(m.p, m.K, seed=seed)
    pol = make_policy(policy, m)
    fresh = simulate(m, pol, draw(10_000, m.L, scenario.x1_mean, scenario.x1_cov, seed), start_H=False)
    rows, touched = [], pilot_episodes(flight, m.L)
    for label, sel in (("", [e for e in flight.episodes if e.episode not in touched]),
                       ("*", [e for e in flight.episodes if e.episode in touched])):
        if not sel:
            continue
        x1 = np.array([flight.x1[flight.episodes.index(e)] for e in sel])
        U = np.array([[human.uniform(e.episode, k) for k in range(1, m.L + 1)] for e in sel])
        same = simulate(m, pol, Draws(x1, U), start_H=False)
        J = np.array([e.J for e in sel])
        n = len(J)
        rows.append({
            "policy": policy + label, "episodes": n, "steps": flight.steps, "seconds": flight.seconds,
            "steps_per_s": flight.steps / flight.seconds, "live_J": float(J.mean()),
            "live_J_ci95": float(1.96 * J.std(ddof=1) / np.sqrt(n)) if n > 1 else float("nan"),
            "offline_same_J": float(same.cost.mean()), "max_abs_dJ": float(np.max(np.abs(J - same.cost))),
            "offline_fresh_J": float(fresh.cost.mean()),
            "offline_fresh_ci95": float(1.96 * fresh.cost.std(ddof=1) / np.sqrt(len(fresh.cost))),
            "live_switches": float(np.mean([e.switches for e in sel])), "offline_switches": float(same.switches.mean()),
            "live_human": float(np.mean([e.human_fraction for e in sel])),
            "offline_human": float(same.human_fraction.mean()),
            "failsafes": int(sum(e.failsafes for e in sel)),
            "p_hat": p_hat_by_level(_Episodes(sel), m.p),
            "pilot": {e.episode: flight.pilot_steps[e.episode] for e in sel if e.episode in flight.pilot_steps},
        })
    return rows


def pilot_episodes(flight: Flight, L: int) -> set[int]:
    """The episodes the pilot touched: those with the pilot's steps, and the one after an episode the pilot
    held to its step L (authority comes back to autonomy at its k = 1: a switch in its account)."""
    return set(flight.pilot_steps) | {e + 1 for e, ks in flight.pilot_steps.items() if ks[-1] == L}


@dataclass
class _Episodes:
    episodes: list


def flight_footer(flight: Flight, rows: list[dict]) -> str:
    """What the flight table's rows mean, and why live and offline differ."""
    ph = flight.phases
    pilot = "; ".join(f"episode {e}: steps {k[0]}-{k[-1]}" for e, k in flight.pilot_steps.items()) or "none"
    lines = [f"{flight.autopilot} flight: armed {ph.get('armed', 0):.1f} s, at the task altitude {ph.get('airborne', 0):.1f} s, "
             f"{FLYING[flight.autopilot]} by the arbiter {ph.get('engaged', 0):.1f} s, the pilot's takeover "
             f"({TAKEOVER[flight.autopilot]}) {ph.get('takeover', 0):.1f} s, hand-back {ph.get('handback', 0):.1f} s, "
             f"landed and disarmed {ph.get('landed', 0):.1f} s; {flight.seconds:.1f} s in all",
             f"* the episodes with the safety pilot's steps (authority H, source pilot): {pilot} (and the episode "
             "after one the pilot held to its end: the hand-back's switch is at its k = 1). Their live J costs the "
             "pilot's steps as H on the observed state; the offline twin has no pilot: they differ by design.",
             "Offline from each live episode's own x_1 (the vehicle is not reset: episode e+1 starts where e ended) "
             "and the operator's draws; the other episodes differ from it by the realtime loop: the Kalman "
             "estimate at t_k, the autopilot's 50 Hz physics under a setpoint held between steps, and the "
             "HEARTBEAT's 1 Hz confirmation of the modes.",
             f"replay: {flight.replay}"]
    return "\n".join(lines)
