"""The offboard manager of a PX4 or ArduPilot vehicle (issue 25, sections 2-4): a pure state machine.

Sans-I/O like the rest of the core: no socket, no clock, no pymavlink. Every input carries ``now`` (the
shell's unix time), every input returns what to do as plain records, and :meth:`Engagement.next_deadline`
says when :meth:`Engagement.on_timer` is next needed. The io link turns HEARTBEAT into plain values (the
autopilot kind ``generic | px4 | ardupilot``, the armed bit, the mode's NAME as pymavlink names it:
``OFFBOARD``, ``POSCTL``, ``GUIDED``, ``LOITER`` ...), EXTENDED_SYS_STATE into the landed state
(MAV_LANDED_STATE: 0 undefined, 1 on ground, 2 in air, 3 takeoff, 4 landing), STATUSTEXT into its text,
COMMAND_ACK into (command, MAV_RESULT), and tells each setpoint it sent (the stream)::

    e = Engagement(EngagementConfig(engage="auto"))
    out = e.on_heartbeat(now, "px4", True, "POSCTL")   # [ModeRequest("OFFBOARD"), Notice(...)] ...
    e.engaged, e.pilot_holds, e.operator_may_take()     # what the step reads at each step

Two facts for the step: ``engaged``, the vehicle flies our setpoints now (armed and in OFFBOARD on PX4, in
GUIDED on ArduPilot; always on the generic vehicle), and ``pilot_holds``, a mode change the arbiter did
not request: the safety pilot's override (authority H, source ``pilot``).

The rules, each held by a test of tests/unit/test_engagement.py:

R1 Stream first. No mode request before the setpoint stream has run without a gap over ``stream_gap``
   (0.5 s: PX4 wants > 2 Hz) for ``stream_before`` (1 s: PX4 v1.14-v1.16 "Offboard Mode": offboard is
   enabled only after more than 1 s of the signal; MAVSDK offboard_impl.cpp ``start()`` refuses with
   NoSetpointSet before a setpoint was set; the MAVROS offb_node example streams 100 setpoints first).
R2 ``--engage auto`` requests OFFBOARD/GUIDED once the vehicle is armed, airborne (landed state 2, in
   air: a vehicle whose landed state never came is not known to be airborne and is not engaged) and R1
   holds. ``--engage manual`` never requests: it waits for the pilot or a ground station to switch.
R3 The mode is confirmed from HEARTBEAT, never from the ACK: PX4 can ACK ACCEPTED for a request that
   changed nothing (../shared/autopilots.md, DO_SET_MODE's params cast to uint8). An ACCEPTED ACK only
   says "wait for the HEARTBEAT"; heartbeats still showing the mode of the time of the request are stale
   for ``confirm_timeout`` (3 s, as MAVSDK process_heartbeat ignores stale heartbeats for 3 s after start).
R4 Retries are bounded: at most ``max_attempts`` (3) requests, the next ``retry_interval`` (1 s) after an
   attempt failed (a refusing ACK: TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED, CANCELLED; or no
   confirming HEARTBEAT within ``confirm_timeout``). The third failure is one alert ``engage-refused``
   with the reason, and the manager stops asking (status REFUSED) until someone switches to
   OFFBOARD/GUIDED, or :meth:`Engagement.request_engage` asks again (three attempts more).
R5 The pilot's takeover is seen on the first HEARTBEAT that shows another mode (within one HEARTBEAT
   period), or at once on PX4's STATUSTEXT "Pilot took over using sticks" (Commander.cpp, the RC override
   with COM_RC_OVERRIDE's offboard bit), whichever comes first. A change of mode while a request is
   outstanding to a mode other than the one of the time of the request is the pilot's too.
R6 Don't fight the human: while the pilot holds, no ModeRequest for OFFBOARD/GUIDED is ever made, not
   by a retry, a timer, ``--engage auto`` nor :meth:`request_engage` (latched; ../shared/autopilots.md:
   uav_motion issue 2, PX4-Autopilot issue 6371; MAVSDK stops for good once out of OFFBOARD > 3 s).
R7 Hand-back: only the pilot's own switch back to OFFBOARD/GUIDED releases the latch (``handbacks``
   counts it): engaged and not pilot_holds, so authority A at the next step. After a STATUSTEXT takeover
   an OFFBOARD heartbeat read within ``stale_heartbeat`` (0.5 s) of the text, before any HEARTBEAT showed
   the vehicle out of OFFBOARD, is stale (sent before the takeover: the link keeps the autopilot's order,
   so such a one arrives within the link's latency), not a hand-back; one read later was sent after the
   takeover, so the pilot switched back (a stick takeover and a switch back within one HEARTBEAT period,
   whose POSCTL no HEARTBEAT showed: without this the arbiter would hold H while the vehicle flies).
R8 The autopilot owns its failsafes. PX4: the stream lost for COM_OF_LOSS_T (``offboard_loss_timeout``,
   default 1.0 s, commander_params.c) puts the vehicle in COM_OBL_RC_ACT's mode (Position by default:
   the same POSCTL as a stick takeover). So the arbiter tells them apart by what it alone knows, its own
   stream: a change out of OFFBOARD after a gap in the stream of at least COM_OF_LOSS_T since the last
   HEARTBEAT that showed OFFBOARD (and into one of ``failsafe_modes`` when they are given) is the
   autopilot's failsafe (status FAILSAFE, alert ``autopilot-failsafe``: not engaged, not the pilot, no
   override counted); any other change is the pilot's. A pilot's STATUSTEXT overrides: it is the pilot's.
   ArduPilot: the stream lost for GUID_TIMEOUT (``guided_timeout``, default 3 s) changes no mode: the
   vehicle decelerates and holds, still in GUIDED (mode_guided.cpp): it stays engaged, and the stream's
   return after such a gap is a note ``guided-timeout``. ArduPilot's own failsafes that change the mode
   (RC, battery, EKF, GCS) are told only with ``failsafe_modes`` and a gap of ``offboard_loss_timeout``;
   otherwise the change is counted as the pilot's (the error errs toward the human: nothing re-requests,
   the console cannot take). A failsafe latches like a takeover: no re-engagement until someone switches
   back to OFFBOARD/GUIDED (or :meth:`request_engage`, which is refused while the pilot holds).
R9 A restarted arbiter. At start the arbiter knows only what the first HEARTBEATs (and the first landed
   state) say: the autopilot, armed, the mode; never who set the mode, nor whether an arbiter flew the
   vehicle before. The exact rule, decided when the first HEARTBEAT comes (or, armed and not in
   OFFBOARD/GUIDED, when the first landed state comes):
   (a) in OFFBOARD/GUIDED: engaged at once, with either ``--engage`` (nobody changed the mode since it was
       engaged: a change away and back is itself a switch to us);
   (b) disarmed, or armed and on the ground (landed state 1): a fresh flight; R2 applies;
   (c) armed and not on the ground (in air, takeoff, landing) in another mode: the pilot or the
       autopilot put it there (which of them, and whether it was engaged before, cannot be known): held
       (status HELD, not engaged, not counted as a pilot's override, the console cannot take); nothing is
       requested, with either ``--engage``, until the pilot or a ground station switches to
       OFFBOARD/GUIDED. So ``--engage auto`` engages a vehicle only if the arbiter has watched it since
       before its take-off (nobody changed its mode since), or if it is in OFFBOARD/GUIDED already.
R10 The generic autopilot (today's plant_sim vehicle): always engaged, never a pilot, nothing requested.
R11 The Zenoh operator (the console) cannot take authority from the pilot: :meth:`operator_may_take` is
   true only while engaged (never while the pilot holds, nor in a failsafe or a held vehicle).
R12 A configured autopilot (``--autopilot px4|ardupilot|generic``) that the HEARTBEAT contradicts is one
   alert ``autopilot-mismatch``; the manager then requests nothing and never says engaged.

Launch (optional, ``launch_altitude``; the demo's flight, issue 25 section 5; with ``--engage auto`` only, on
a fresh flight, disarmed on the ground): ArduPilot: GUIDED (R1, R3, R4), then arm (ArmRequest), then
MAV_CMD_NAV_TAKEOFF (TakeoffRequest), as GUIDED needs a take-off before its acceleration controller
flies (the wiki's "Copter Commands in Guided Mode"); not engaged until the landed state says in air.
PX4: OFFBOARD (R1, R3, R4), then arm: PX4 takes off on an upward acceleration setpoint in OFFBOARD (the
step's first setpoints must climb). Arming and take-off are confirmed from HEARTBEAT's armed bit and the
landed state, retried as R4, and refused as alerts ``arm-refused`` / ``takeoff-refused``.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

GENERIC, PX4, ARDUPILOT = "generic", "px4", "ardupilot"
#: the mode in which the vehicle flies a companion's setpoints
OFFBOARD_MODE = {PX4: "OFFBOARD", ARDUPILOT: "GUIDED"}
#: MAV_LANDED_STATE
LANDED_UNDEFINED, ON_GROUND, IN_AIR, TAKEOFF, LANDING = 0, 1, 2, 3, 4
#: MAV_CMD ids whose ACKs concern us: SET_MODE's ACK carries 11 (ArduPilot), DO_SET_MODE 176, NAV_TAKEOFF 22
CMD_SET_MODE, CMD_DO_SET_MODE, CMD_NAV_TAKEOFF, CMD_ARM = 11, 176, 22, 400
RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED",
                5: "IN_PROGRESS", 6: "CANCELLED"}
PILOT_TEXT = "Pilot took over using sticks"  # PX4 Commander.cpp, the RC override


@dataclass(frozen=True, slots=True)
class ArmRequest:
    """COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM (400), param1 = 1."""


@dataclass(frozen=True, slots=True)
class ModeRequest:
    """MAV_CMD_DO_SET_MODE (176) or SET_MODE (11) to the mode of this name, in the autopilot's encoding."""

    name: str


@dataclass(frozen=True, slots=True)
class TakeoffRequest:
    """MAV_CMD_NAV_TAKEOFF (22) to ``altitude`` m above home (ArduPilot, in GUIDED)."""

    altitude: float


@dataclass(frozen=True, slots=True)
class Notice:
    """One line for the log; ``alert``: the kind of the alert to publish on Zenoh too (None: log only)."""

    text: str
    alert: str | None = None


Request = ArmRequest | ModeRequest | TakeoffRequest
Output = Request | Notice


class Status(StrEnum):
    UNKNOWN = "unknown"  # no HEARTBEAT yet (or R9 waits for the first landed state)
    STANDBY = "standby"  # not engaged, free to engage (R2)
    REQUESTING = "requesting"  # a request out, its HEARTBEAT awaited (R3, R4)
    ENGAGED = "engaged"  # the vehicle flies our setpoints
    PILOT = "pilot"  # the pilot holds (R5-R7)
    FAILSAFE = "failsafe"  # the autopilot's failsafe took the vehicle (R8)
    HELD = "held"  # found at start airborne in another mode (R9 c)
    REFUSED = "refused"  # the bounded retries failed (R4)
    INERT = "inert"  # the configured autopilot is not the vehicle's (R12)


@dataclass(frozen=True, slots=True)
class EngagementConfig:
    autopilot: str = "auto"  # auto | generic | px4 | ardupilot
    engage: str = "auto"  # auto | manual
    stream_before: float = 1.0  # s of stream before a mode request (R1)
    stream_gap: float = 0.5  # s: a longer gap between two setpoints breaks the stream (PX4: > 2 Hz)
    confirm_timeout: float = 3.0  # s for HEARTBEAT to confirm a request (R3)
    retry_interval: float = 1.0  # s after a failed attempt (R4)
    max_attempts: int = 3  # requests of one kind before the alert (R4)
    offboard_loss_timeout: float = 1.0  # PX4 COM_OF_LOSS_T (R8)
    guided_timeout: float = 3.0  # ArduPilot GUID_TIMEOUT (R8)
    stale_heartbeat: float = 0.5  # s after the pilot's STATUSTEXT: an OFFBOARD HEARTBEAT read later is new (R7)
    failsafe_modes: frozenset[str] | None = None  # the failsafe's mode names (None: any, on PX4)
    launch_altitude: float | None = None  # arm and take off a fresh flight (ArduPilot: this altitude)

    def __post_init__(self):
        if self.autopilot not in ("auto", GENERIC, PX4, ARDUPILOT):
            raise ValueError(f"autopilot must be auto, generic, px4 or ardupilot, not {self.autopilot!r}")
        if self.engage not in ("auto", "manual"):
            raise ValueError(f"engage must be auto or manual, not {self.engage!r}")
        if self.max_attempts < 1 or min(self.stream_before, self.stream_gap, self.confirm_timeout,
                                        self.retry_interval, self.offboard_loss_timeout) <= 0:
            raise ValueError("max_attempts >= 1 and every time > 0")


class Stream:
    """The setpoint stream as the arbiter sent it: since when it runs, and its longest gap since a mark."""

    def __init__(self, gap: float):
        self.gap = gap
        self.t_start: float | None = None  # first setpoint of the current unbroken run
        self.t_last: float | None = None
        self.gap_max = 0.0  # the longest gap since mark()

    def sent(self, now: float) -> float:
        """A setpoint went out; the gap it closes (0 for the first)."""
        gap = 0.0 if self.t_last is None else now - self.t_last
        if self.t_last is None or gap > self.gap:
            self.t_start = now
        self.t_last = now
        self.gap_max = max(self.gap_max, gap)
        return gap

    def mark(self) -> None:
        self.gap_max = 0.0

    def longest_gap(self, now: float) -> float:
        """The longest gap since mark(), the current one (up to now) included."""
        return max(self.gap_max, 0.0 if self.t_last is None else now - self.t_last)

    def ran_for(self, now: float) -> float:
        """How long it has run unbroken up to now (0: not running)."""
        if self.t_last is None or now - self.t_last > self.gap:
            return 0.0
        return now - self.t_start


class Attempts:
    """R4 for one kind of request: how many were sent, the one outstanding, when the next may go."""

    def __init__(self, what: str, limit: int):
        self.what, self.limit = what, limit
        self.n = 0
        self.t_sent: float | None = None  # the outstanding request (None: none)
        self.t_next: float | None = None  # a retry not before this time
        self.reason = ""

    def may_send(self, now: float) -> bool:
        return self.t_sent is None and self.n < self.limit and (self.t_next is None or now >= self.t_next)

    def sent(self, now: float) -> None:
        self.n += 1
        self.t_sent = now

    def failed(self, now: float, reason: str, retry_interval: float) -> bool:
        """The outstanding attempt failed; True when it was the last one allowed."""
        self.t_sent, self.t_next, self.reason = None, now + retry_interval, reason
        return self.n >= self.limit

    def reset(self) -> None:
        self.n, self.t_sent, self.t_next, self.reason = 0, None, None, ""


class Launch:
    """The optional launch of a fresh flight (the module's docstring, "Launch"), once the vehicle is in
    OFFBOARD/GUIDED on the ground: arm, then on ArduPilot the take-off; each bounded as R4."""

    def __init__(self, altitude: float | None, limit: int):
        self.altitude, self.active, self.taking_off = altitude, altitude is not None, False
        self.arm, self.takeoff = Attempts("arm", limit), Attempts("takeoff", limit)

    def stop(self) -> None:
        self.active = self.taking_off = False
        self.arm.reset()
        self.takeoff.reset()

    def on_landed(self, state: int) -> bool:
        """The landed state came; True when it ends a take-off."""
        if state in (TAKEOFF, IN_AIR):
            self.takeoff.t_sent = None
        done = state == IN_AIR and self.taking_off
        self.taking_off = self.taking_off and not done
        return done

    def step(self, e: Engagement, now: float) -> None:
        if not e.armed:
            if self.arm.may_send(now):
                self.arm.sent(now)
                e.out.append(ArmRequest())
                e._note(f"arming in {e.mode} (attempt {self.arm.n}/{self.arm.limit})")
        elif e.kind == PX4 or e.landed == IN_AIR:
            self.active = False
            e._note("launched: " + ("armed in OFFBOARD, an upward acceleration setpoint takes off"
                                    if e.kind == PX4 else "in air"))
        elif e.landed == ON_GROUND and self.takeoff.may_send(now):
            self.takeoff.sent(now)
            self.taking_off = True
            e.out.append(TakeoffRequest(float(self.altitude)))
            e._note(f"taking off to {self.altitude:g} m (attempt {self.takeoff.n}/{self.takeoff.limit})")


class Engagement:
    """The offboard manager of one vehicle: rules R1-R12 of the module's docstring.

    Each ``on_*`` returns the outputs it causes, in order; ``engaged``, ``pilot_holds`` and
    :meth:`operator_may_take` are what the step reads. ``wanted`` is the arbiter's own permission to
    request OFFBOARD/GUIDED: set by ``--engage auto`` and by :meth:`request_engage`, cleared for good by
    a takeover, a failsafe, a vehicle held at start and the bounded retries' alert."""

    def __init__(self, config: EngagementConfig | None = None):
        self.c = c = EngagementConfig() if config is None else config
        self.kind: str | None = None if c.autopilot == "auto" else c.autopilot
        self.status = Status.ENGAGED if self.kind == GENERIC else Status.UNKNOWN
        self.armed, self.mode, self.landed = False, None, None
        self.heard, self.fresh, self.now = False, None, None  # fresh: R9 (b); None: not decided yet
        self.wanted = c.engage == "auto"
        self.launch = Launch(c.launch_altitude if c.engage == "auto" else None, c.max_attempts)
        self.stream = Stream(c.stream_gap)
        self.mode_tries = Attempts("engage", c.max_attempts)
        self.mode_at_request: str | None = None
        self.seen_out, self.t_pilot = True, 0.0  # R7: a HEARTBEAT out of OFFBOARD seen since the takeover (at)
        self.takeovers = self.handbacks = self.failsafes = 0
        self.out: list[Output] = []

    # -- what the step reads
    @property
    def engaged(self) -> bool:
        if self.kind == GENERIC:
            return self.status is not Status.INERT  # R10
        return self.status is Status.ENGAGED and self.armed and not self.launch.taking_off

    @property
    def pilot_holds(self) -> bool:
        return self.status is Status.PILOT

    def operator_may_take(self) -> bool:
        """R11: the console may take authority only while the arbiter's setpoints fly the vehicle."""
        return self.engaged

    @property
    def offboard_mode(self) -> str | None:
        return OFFBOARD_MODE.get(self.kind)

    # -- inputs
    def on_heartbeat(self, now: float, autopilot: str, armed: bool, mode: str) -> list[Output]:
        self._begin(now)
        first, self.heard = not self.heard, True
        self.kind = autopilot if self.kind is None else self.kind
        if self.kind != autopilot or self.status is Status.INERT:  # R12
            if self.status is not Status.INERT:
                self.status = Status.INERT
                self._note(f"the vehicle's HEARTBEAT says autopilot {autopilot}, not the configured "
                           f"{self.kind}: requesting nothing, not engaged", "autopilot-mismatch")
            return self.out
        if self.kind == GENERIC:
            return self.out  # R10
        self.armed, self.mode = armed, mode
        ob = mode == self.offboard_mode
        if armed:
            self.launch.arm.t_sent = None
        if first:
            self._start(ob)
        else:
            self._follow(now, ob)
        if ob:
            self.stream.mark()
        return self._advance(now)

    def on_landed_state(self, now: float, state: int) -> list[Output]:
        self._begin(now)
        self.landed = state
        if self.launch.on_landed(state):
            self._note("take-off done: in air, engaged")
        if self.heard and self.fresh is None and self.status is Status.UNKNOWN:
            self._decide_start()
        return self._advance(now)

    def on_statustext(self, now: float, text: str) -> list[Output]:
        self._begin(now)
        if PILOT_TEXT in text and self.kind not in (None, GENERIC) and self.status in (
                Status.ENGAGED, Status.REQUESTING, Status.FAILSAFE):
            self._pilot(f'STATUSTEXT "{PILOT_TEXT}"', seen_out=self.status is Status.FAILSAFE)  # R5, R7
        return self._advance(now)

    def on_ack(self, now: float, command: int, result: int) -> list[Output]:
        self._begin(now)
        tries = {CMD_SET_MODE: self.mode_tries, CMD_DO_SET_MODE: self.mode_tries, CMD_ARM: self.launch.arm,
                 CMD_NAV_TAKEOFF: self.launch.takeoff}.get(command)
        if tries is not None and tries.t_sent is not None and result not in (0, 5):  # R3: ACCEPTED waits
            self._failed(now, tries, f"ACK {RESULT_NAMES.get(result, str(result))}")
        return self._advance(now)

    def on_setpoint_sent(self, now: float) -> list[Output]:
        self._begin(now)
        gap = self.stream.sent(now)
        if self.kind == ARDUPILOT and self.status is Status.ENGAGED and gap >= self.c.guided_timeout:
            self._note(f"setpoint stream back after {gap:.2f} s >= GUID_TIMEOUT {self.c.guided_timeout:g} s: "
                       f"the vehicle had stopped and held, still in GUIDED", "guided-timeout")  # R8
        return self._advance(now)

    def on_timer(self, now: float) -> list[Output]:
        self._begin(now)
        return self._advance(now)

    def request_engage(self, now: float) -> list[Output]:
        """An explicit request to engage (operator, command line): ``max_attempts`` more; not while the pilot holds."""
        self._begin(now)
        if self.status is Status.PILOT:
            self._note(f"engage refused: the pilot holds; only the pilot's switch to {self.offboard_mode} "
                       f"hands back")
        elif self.kind not in (None, GENERIC) and self.status is not Status.INERT:
            self.wanted, self.fresh = True, True
            self.mode_tries.reset()
            if self.status in (Status.REFUSED, Status.FAILSAFE, Status.HELD):
                self.status = Status.STANDBY
        return self._advance(now)

    def next_deadline(self) -> float | None:
        """When :meth:`on_timer` is next needed (a confirmation's timeout, a retry, the stream's 1 s); never past."""
        tries = (self.mode_tries, self.launch.arm, self.launch.takeoff)
        t = [x.t_sent + self.c.confirm_timeout for x in tries if x.t_sent is not None]
        if self.wanted and self.status in (Status.STANDBY, Status.ENGAGED):
            t += [x.t_next for x in tries if x.t_next is not None and x.t_sent is None and x.n < x.limit]
            if self.stream.t_start is not None:
                t.append(self.stream.t_start + self.c.stream_before)
        t = [x for x in t if self.now is None or x > self.now]
        return min(t) if t else None

    # -- the rules
    def _begin(self, now: float) -> None:
        self.out, self.now = [], now

    def _note(self, text: str, alert: str | None = None) -> None:
        self.out.append(Notice(text, alert))

    def _start(self, ob: bool) -> None:
        """R9, at the first HEARTBEAT."""
        if ob:
            self.fresh = False
            self._engage(f"found in {self.mode} at start: engaged (nobody changed the mode since)")
        elif not self.armed:
            self.fresh, self.status = True, Status.STANDBY
        elif self.landed is not None:
            self._decide_start()

    def _decide_start(self) -> None:
        """R9 (b) or (c): armed, not in OFFBOARD/GUIDED, the landed state known."""
        if not self.armed or self.landed == ON_GROUND:
            self.fresh, self.status = True, Status.STANDBY
            return
        self.fresh, self.wanted, self.status = False, False, Status.HELD
        self.launch.stop()
        self._note(f"found armed and airborne in {self.mode} at start: the pilot or the autopilot holds it; "
                   f"not engaged until switched to {self.offboard_mode}", "held-at-start")

    def _follow(self, now: float, ob: bool) -> None:
        s = self.status
        if s is Status.ENGAGED:
            if not ob:
                self._left(now)
        elif s is Status.PILOT:
            if not ob:
                self.seen_out = True
            elif self.seen_out or now - self.t_pilot >= self.c.stale_heartbeat:  # R7: the pilot's switch back
                self.handbacks += 1
                self._engage(f"HAND-BACK: the pilot switched to {self.mode}: authority to autonomy",
                             "pilot-handback")
        elif s is Status.REQUESTING:
            if ob:
                self._engage(f"{self.mode} confirmed by HEARTBEAT: engaged")  # R3
            elif self.mode != self.mode_at_request:  # R5
                self._pilot(f"mode {self.mode_at_request} -> {self.mode} while {self.offboard_mode} was "
                            f"requested", seen_out=True)
        elif ob:  # STANDBY, FAILSAFE, HELD, REFUSED, UNKNOWN: someone else switched
            self._engage(f"switched to {self.mode} by the pilot or a ground station: engaged")
        elif s is Status.UNKNOWN and not self.armed:
            self.fresh, self.status = True, Status.STANDBY

    def _left(self, now: float) -> None:
        """R8: the vehicle left OFFBOARD/GUIDED, not at our request: the autopilot's failsafe or the pilot."""
        gap, c, modes = self.stream.longest_gap(now), self.c, self.c.failsafe_modes
        if gap >= c.offboard_loss_timeout and (self.mode in modes if modes is not None else self.kind == PX4):
            self.status, self.wanted = Status.FAILSAFE, False
            self.launch.stop()
            self.failsafes += 1
            self._note(f"FAILSAFE: the autopilot put the vehicle in {self.mode} after a setpoint gap of "
                       f"{gap:.2f} s >= {c.offboard_loss_timeout:g} s: not engaged; not re-engaged until "
                       f"switched to {self.offboard_mode}", "autopilot-failsafe")
        else:
            self._pilot(f"mode {self.offboard_mode} -> {self.mode}, not requested", seen_out=True)

    def _pilot(self, why: str, seen_out: bool) -> None:
        """R5, R6: the pilot holds, latched."""
        self.status, self.wanted, self.seen_out, self.t_pilot = Status.PILOT, False, seen_out, self.now
        self.takeovers += 1
        self.mode_tries.reset()
        self.launch.stop()
        self._note(f"PILOT TAKEOVER: {why}: authority H (pilot); no {self.offboard_mode} request until the "
                   f"pilot switches back", "pilot-takeover")

    def _engage(self, text: str, alert: str | None = None) -> None:
        self.status = Status.ENGAGED
        self.mode_tries.reset()
        self._note(text, alert)

    def _failed(self, now: float, tries: Attempts, reason: str) -> None:
        """R4: an attempt failed; the last one allowed is the alert."""
        last = tries.failed(now, reason, self.c.retry_interval)
        what = {"engage": self.offboard_mode, "arm": "arming", "takeoff": "take-off"}[tries.what]
        if tries is self.mode_tries and self.status is Status.REQUESTING:
            self.status = Status.STANDBY
        if not last:
            self._note(f"{what} attempt {tries.n}/{tries.limit} failed ({reason}): again in "
                       f"{self.c.retry_interval:g} s")
            return
        if tries is self.mode_tries:
            self.status, self.wanted = Status.REFUSED, False
        self.launch.stop()
        self._note(f"{what} REFUSED: {tries.n} attempts failed, the last: {reason}; not engaged (switch to "
                   f"{self.offboard_mode} by hand, or request again)", f"{tries.what}-refused")

    def _timeouts(self, now: float) -> None:
        for tries, why in ((self.mode_tries, f"HEARTBEAT still shows {self.mode}"),
                           (self.launch.arm, "HEARTBEAT still disarmed"),
                           (self.launch.takeoff, "the landed state still on the ground")):
            if tries.t_sent is not None and now >= tries.t_sent + self.c.confirm_timeout:
                self._failed(now, tries, f"{why} {self.c.confirm_timeout:g} s after the request")

    def _advance(self, now: float) -> list[Output]:
        """Whatever request is due now (R1, R2, R4; the launch)."""
        self._timeouts(now)
        if self.kind in (None, GENERIC) or not self.wanted or not self.fresh or self.status is Status.PILOT:
            return self.out  # R6: nothing below runs while the pilot holds
        if self.status is Status.STANDBY and self.stream.ran_for(now) >= self.c.stream_before:  # R1
            if self.armed and self.landed == IN_AIR:  # R2
                self._request_mode(now)
            elif self.launch.active and not self.armed and self.landed in (None, ON_GROUND):
                self._request_mode(now)
        elif self.status is Status.ENGAGED and self.launch.active:
            self.launch.step(self, now)
        return self.out

    def _request_mode(self, now: float) -> None:
        if self.status is Status.PILOT or not self.mode_tries.may_send(now):  # R6, R4
            return
        self.mode_tries.sent(now)
        self.mode_at_request, self.status = self.mode, Status.REQUESTING
        self.out.append(ModeRequest(self.offboard_mode))
        self._note(f"requesting {self.offboard_mode} (attempt {self.mode_tries.n}/{self.mode_tries.limit})")
