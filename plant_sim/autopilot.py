"""The simulated vehicle's autopilot: a pure, sans-I/O state machine around :mod:`plant_sim.dynamics`.

No socket, no clock read, no pymavlink I/O. Every input is a method call carrying ``now`` (the
shell's monotonic wall clock, s), and every call returns what to send, in order, as plain
records (:class:`Heartbeat`, :class:`Telemetry`, :class:`Echo`, :class:`~arbiter.io.autopilots.CommandAck`,
:class:`~arbiter.io.autopilots.StatusText`) that the shell (:mod:`plant_sim.vehicle`) packs into MAVLink frames, and
:class:`Log` lines for the operator. The shell decides nothing: it receives, addresses and
authenticates frames, reads its clock, and sends what it is told. The tests drive this machine
with invented times (tests/unit/test_plant_autopilot.py).

Inputs::

    ap = Autopilot(config)
    out = ap.start(now)                     # heartbeat, the first sample
    out = ap.on_setpoint(now, sp)           # SET_POSITION_TARGET_LOCAL_NED, addressed to us
    out = ap.on_command(now, command, (p1, p2, p3, p4), (src_system, src_component))
    out = ap.on_timer(now)                  # whenever now >= ap.next_deadline()

Modes (HEARTBEAT custom_mode):

- :data:`MODE_HOLD` (0): since start or the last reset no setpoint was accepted. The hold
  controller flies to the hold altitude. In lockstep time stands still (there is no controller
  yet to set the pace); in realtime/accelerated the physics runs on the hold command.
- :data:`MODE_OFFBOARD` (1): following acceleration setpoints. In lockstep a setpoint for the
  current step takes exactly one step of dt; in realtime/accelerated the last accepted setpoint
  is held over each physics tick.
- :data:`MODE_FAILSAFE` (2): no setpoint accepted for ``setpoint_timeout`` (wall time in lockstep,
  sim time otherwise). The hold controller takes over at the altitude where the failsafe began
  (or the configured hold altitude) and the heartbeat says MAV_STATE_CRITICAL. In lockstep the
  vehicle then free-runs one dt per dt of wall clock: a vehicle whose controller is gone must be
  seen to fly on, not freeze. The next accepted setpoint releases it (back to offboard).
"""

from __future__ import annotations

import math
from typing import NamedTuple

from arbiter.io.autopilots import CommandAck, StatusText  # the records every profile sends, one definition
from arbiter.io.cli import ConfigError
from arbiter.io.mavlink import MAV_CMD_SIM_RESET, MAX_ABS_ALTITUDE, MAX_ABS_VELOCITY, TYPE_MASK_ACCELERATION, mavlink

from .config import VehicleConfig
from .dynamics import AltitudeDynamics, HoldController, check_acceleration

MODE_HOLD, MODE_OFFBOARD, MODE_FAILSAFE = 0, 1, 2
MODE_NAMES = {MODE_HOLD: "hold", MODE_OFFBOARD: "offboard", MODE_FAILSAFE: "failsafe"}
REJECT_REASONS = ("type_mask", "frame", "non_finite", "over_limit")
#: frames in which the z axis is the local down axis for a level 1-D vehicle
ACCEPTED_FRAMES = (
    mavlink.MAV_FRAME_LOCAL_NED,
    mavlink.MAV_FRAME_LOCAL_OFFSET_NED,
    mavlink.MAV_FRAME_BODY_NED,
    mavlink.MAV_FRAME_BODY_OFFSET_NED,
)
COPY_ANSWER_INTERVAL = 0.1  # s of wall clock between two repeats that answer setpoint copies
STATUSTEXT_MIN_INTERVAL = 1.0  # s of wall clock between two rejection texts of one reason
HEARTBEAT_PERIOD = 1.0  # s of wall clock
#: steps taken by one on_timer() at most: after a long stall the machine resynchronises (and
#: counts an overrun) instead of sending a burst that would take as long again
_CATCH_UP_LIMIT = 50


class Heartbeat(NamedTuple):
    custom_mode: int
    system_status: int


class Telemetry(NamedTuple):
    """One measurement of the current step; the shell sends it as ALTITUDE, GLOBAL_POSITION_INT
    and LOCAL_POSITION_NED, in that order, in one datagram."""
    time_usec: int  # sim time
    time_boot_ms: int  # sim time, uint32 (wraps)
    altitude: float  # m, up, above home (measured)
    velocity: float  # m/s, up (measured)


class Echo(NamedTuple):
    """POSITION_TARGET_LOCAL_NED: the setpoint as accepted (type_mask TYPE_MASK_ACCELERATION)."""
    time_boot_ms: int
    coordinate_frame: int
    afx: float
    afy: float
    afz: float


class Log(NamedTuple):
    """A line for the operator's log (stderr), not for the wire."""
    text: str


class TextRateLimit:
    """At most one text per key and ``interval`` seconds: a flood of bad frames must not become a
    flood of STATUSTEXT (the first of each reason still tells the operator what is wrong)."""

    def __init__(self, interval: float = STATUSTEXT_MIN_INTERVAL) -> None:
        self.interval = interval
        self._last: dict[str, float] = {}

    def allow(self, key: str, now: float) -> bool:
        if now - self._last.get(key, -math.inf) >= self.interval:
            self._last[key] = now
            return True
        return False


def check_setpoint(sp, accel_limit: float) -> tuple[str, str] | None:
    """``(reason, detail)`` if the setpoint must be refused (reason in :data:`REJECT_REASONS`),
    else None. ``sp`` has SET_POSITION_TARGET_LOCAL_NED's fields; only afz is flown (afz = -u)."""
    if sp.type_mask != TYPE_MASK_ACCELERATION:
        return "type_mask", f"type_mask {sp.type_mask} != {TYPE_MASK_ACCELERATION}"
    if sp.coordinate_frame not in ACCEPTED_FRAMES:
        return "frame", f"frame {sp.coordinate_frame}"
    if not (math.isfinite(sp.afx) and math.isfinite(sp.afy)):
        return "non_finite", "afx/afy not finite"
    reason = check_acceleration(-float(sp.afz), accel_limit)
    if reason is None:
        return None
    return reason, (f"afz {sp.afz:.4g}" if reason == "non_finite" else f"|afz| {abs(sp.afz):.4g}>{accel_limit:g}")


def check_reset(h: float, v: float, seed: float, hold: float) -> str | None:
    """What is wrong with MAV_CMD_SIM_RESET's parameters (a word for the text), or None."""
    if not (math.isfinite(h) and abs(h) <= MAX_ABS_ALTITUDE):
        return "altitude"
    if not (math.isfinite(v) and abs(v) <= MAX_ABS_VELOCITY):
        return "velocity"
    if not (math.isnan(seed) or (seed == int(seed) and 0 <= seed < 2**32)):
        return "seed"
    if not (math.isnan(hold) or (math.isfinite(hold) and abs(hold) <= MAX_ABS_ALTITUDE)):
        return "hold altitude"
    return None


class Autopilot:
    """The mode/failsafe machine, setpoint and reset validation, the three clocks' stepping, and
    their counters (module docstring). Raises :class:`ConfigError` for an unusable config."""

    def __init__(self, config: VehicleConfig) -> None:
        config.validate()
        self.cfg = config
        self.lockstep = config.clock == "lockstep"
        self._dt_us = int(round(config.dt * 1e6))
        self._tick_us = int(round(1e6 / config.rate))
        self._speed = 1.0 if config.clock == "realtime" else float(config.speed)
        self._timeout_us = int(round(config.setpoint_timeout * 1e6))
        self._hold = HoldController(limit=config.accel_limit)
        self._hold_altitude = config.hold_altitude
        try:
            self._dyn = AltitudeDynamics(
                config.dt, (config.initial_altitude, config.initial_velocity),
                process_noise=config.process_noise, measurement_noise=config.measurement_noise,
                disturbance=config.disturbance, seed=config.seed)
        except ValueError as e:
            raise ConfigError(str(e)) from None
        self._texts = TextRateLimit()
        self._last_copy_answer = -math.inf
        self._next_heartbeat = math.inf  # start() sets the wall-clock timers
        self.counters = dict.fromkeys((
            "setpoints_received", "setpoints_accepted", "setpoints_stale", "commands_received",
            "resets_accepted", "resets_denied", "commands_unsupported", "failsafe_engagements",
            "failsafe_releases", "steps", "resets", "overruns"), 0)
        self.rejected = dict.fromkeys(REJECT_REASONS, 0)
        self._reset_state(0.0)

    # ------------------------------------------------------------------ inputs

    def start(self, now: float) -> list:
        """The vehicle comes up at ``now``: sim time 0, mode hold, a heartbeat and the first sample."""
        self._reset_state(now)
        self._next_heartbeat = now + HEARTBEAT_PERIOD
        return [self._heartbeat(), self._telemetry()]

    def next_deadline(self) -> float:
        """The wall-clock time of the next on_timer() that has something to do."""
        d = self._next_heartbeat
        if not self.lockstep:
            d = min(d, self._next_tick)
        elif self.mode == MODE_OFFBOARD:
            d = min(d, self._last_setpoint_wall + self.cfg.setpoint_timeout)
        elif self.mode == MODE_FAILSAFE:
            d = min(d, self._next_free_step)
        return d

    def on_timer(self, now: float) -> list:
        """Heartbeat (1 Hz), realtime/accelerated ticks, the lockstep timeout and free-running."""
        out = []
        if now >= self._next_heartbeat:
            out.append(self._heartbeat())
            if self.lockstep and self.mode != MODE_FAILSAFE:
                # A waiting lockstep vehicle repeats its current step (same time_boot_ms, same
                # values) so that a controller that joins late or lost a datagram can go on.
                out.append(self._telemetry(repeat=True))
            self._next_heartbeat += HEARTBEAT_PERIOD
            if self._next_heartbeat <= now:  # fell behind (suspended): 1 Hz from now, no burst
                self._next_heartbeat = now + HEARTBEAT_PERIOD
        if not self.lockstep:
            self._run_ticks(now, out)
        elif self.mode == MODE_OFFBOARD and now - self._last_setpoint_wall >= self.cfg.setpoint_timeout:
            self._engage_failsafe(out)
            self._next_free_step = now + self.cfg.dt
        elif self.mode == MODE_FAILSAFE:
            n = 0
            while now >= self._next_free_step and n < _CATCH_UP_LIMIT:
                self._advance(self._hold_command(), self._dt_us)
                out.append(self._telemetry())
                self._next_free_step += self.cfg.dt
                n += 1
            if now - self._next_free_step > 1.0:
                self.counters["overruns"] += 1
                self._next_free_step = now + self.cfg.dt
        return out

    def on_setpoint(self, now: float, sp) -> list:
        """SET_POSITION_TARGET_LOCAL_NED (addressed to this vehicle): validate, then fly it.

        Refused setpoints are counted by reason and change nothing else. In lockstep only a
        setpoint for the current step (its time_boot_ms) is flown, and it takes the step: the
        echo and the next step's sample (the shell sends them as one datagram). Any other is
        stale and counted; a copy of the setpoint of the step just taken is answered by a repeat
        of the current sample (its sample was lost), at most every COPY_ANSWER_INTERVAL, so that
        a duplicating link cannot start a ping-pong."""
        self.counters["setpoints_received"] += 1
        refused = check_setpoint(sp, self.cfg.accel_limit)
        if refused is not None:
            reason, detail = refused
            self.rejected[reason] += 1
            if self._texts.allow(reason, now):
                return [StatusText(mavlink.MAV_SEVERITY_WARNING, f"Setpoint rejected: {detail} (n={self.rejected[reason]})")]
            return []
        u_up = -float(sp.afz)  # NED z is down
        if not self.lockstep:
            return self._accept(now, u_up, sp)
        if sp.time_boot_ms != self.time_boot_ms:
            self.counters["setpoints_stale"] += 1
            if ((self.time_boot_ms - sp.time_boot_ms) & 0xFFFFFFFF == self._dt_us // 1000
                    and now - self._last_copy_answer >= COPY_ANSWER_INTERVAL):
                self._last_copy_answer = now
                return [self._telemetry(repeat=True)]
            return []
        out = self._accept(now, u_up, sp)
        self._advance(u_up, self._dt_us)
        out.append(self._telemetry())
        return out

    def on_command(self, now: float, command: int, params, requester: tuple[int, int]) -> list:
        """COMMAND_LONG (addressed to this vehicle); ``params`` are param1..param4 and
        ``requester`` (system, component) is who gets the COMMAND_ACK.

        Only MAV_CMD_SIM_RESET is supported: (altitude, velocity, seed or NaN to keep the noise
        streams, hold altitude or NaN to keep it). An accepted reset restarts sim time at 0 in
        mode hold and sends the new first sample; a denied one changes nothing."""
        self.counters["commands_received"] += 1
        if command != MAV_CMD_SIM_RESET:
            self.counters["commands_unsupported"] += 1
            return [CommandAck(command, mavlink.MAV_RESULT_UNSUPPORTED, *requester)]
        h, v, seed, hold = (float(p) for p in params)
        problem = check_reset(h, v, seed, hold)
        if problem is not None:
            self.counters["resets_denied"] += 1
            return [CommandAck(command, mavlink.MAV_RESULT_DENIED, *requester),
                    StatusText(mavlink.MAV_SEVERITY_WARNING, f"Reset denied: bad {problem}")]
        if not math.isnan(hold):
            self._hold_altitude = hold
        keep_noise = math.isnan(seed)
        self._dyn.reset((h, v), None if keep_noise else int(seed), reseed=not keep_noise)
        self._reset_state(now)
        self.counters["resets_accepted"] += 1
        self.counters["resets"] += 1
        return [CommandAck(command, mavlink.MAV_RESULT_ACCEPTED, *requester),
                Log(f"reset: altitude {h:g} m, velocity {v:g} m/s" + ("" if keep_noise else f", seed {int(seed)}")),
                self._telemetry()]

    # ------------------------------------------------------------------ state

    @property
    def time_boot_ms(self) -> int:
        """The current step's time_boot_ms: uint32 on the wire, so it wraps after 49.7 days of sim
        time (reachable when accelerated)."""
        return (self._sim_us // 1000) & 0xFFFFFFFF

    @property
    def state(self):
        """The true state (altitude, velocity), up."""
        return self._dyn.x

    def stats(self) -> dict:
        out = dict(self.counters)
        out["setpoints_rejected"] = dict(self.rejected)
        out["mode"] = MODE_NAMES[self.mode]
        out["sim_time_ms"] = self._sim_us // 1000
        return out

    def _reset_state(self, now: float) -> None:
        self._sim_us = 0
        self.mode = MODE_HOLD
        self._u = 0.0
        self._y = self._dyn.x
        self._have_measurement = False
        self._enter_hold()
        self._last_setpoint_wall = now
        self._last_setpoint_sim_us = 0
        self._next_tick = now + self._tick_us * 1e-6 / self._speed
        self._next_free_step = now + self.cfg.dt

    def _run_ticks(self, now: float, out: list) -> None:
        """Realtime/accelerated: one physics step of 1/rate sim seconds per tick, then telemetry;
        the setpoint timeout is in sim time here."""
        period = self._tick_us * 1e-6 / self._speed
        n = 0
        while now >= self._next_tick and n < _CATCH_UP_LIMIT:
            if self.mode == MODE_OFFBOARD and self._sim_us - self._last_setpoint_sim_us > self._timeout_us:
                self._engage_failsafe(out)
            u = self._u if self.mode == MODE_OFFBOARD else self._hold_command()
            self._advance(u, self._tick_us)
            out.append(self._telemetry())
            self._next_tick += period
            n += 1
        if now - self._next_tick > 1.0:  # far behind (suspended, or speed too high): resynchronise
            self.counters["overruns"] += 1
            self._next_tick = now + period

    def _advance(self, u: float, step_us: int) -> None:
        self._dyn.step(u, step_us * 1e-6 if step_us != self._dt_us else None)
        self._sim_us += step_us
        self.counters["steps"] += 1

    def _hold_command(self) -> float:
        return self._hold(self._dyn.x, self._hold_ref)

    def _enter_hold(self) -> None:
        self._hold_ref = self._hold_altitude if self._hold_altitude is not None else float(self._dyn.x[0])

    def _engage_failsafe(self, out: list) -> None:
        self.mode = MODE_FAILSAFE
        self.counters["failsafe_engagements"] += 1
        self._enter_hold()
        out.append(StatusText(mavlink.MAV_SEVERITY_CRITICAL,
                              f"FAILSAFE: no setpoint {self.cfg.setpoint_timeout:g}s, hold {self._hold_ref:.2f}m"))
        out.append(Log(f"failsafe engaged at t={self._sim_us / 1e6:.3f} s: holding {self._hold_ref:.2f} m"))

    def _accept(self, now: float, u_up: float, sp) -> list:
        out = []
        if self.mode == MODE_FAILSAFE:
            self.counters["failsafe_releases"] += 1
            out.append(StatusText(mavlink.MAV_SEVERITY_NOTICE, "Failsafe cleared: setpoints resumed"))
            out.append(Log(f"failsafe released at t={self._sim_us / 1e6:.3f} s"))
        elif self.mode == MODE_HOLD:
            out.append(StatusText(mavlink.MAV_SEVERITY_INFO, "Offboard: following setpoints"))
        self.mode = MODE_OFFBOARD
        self.counters["setpoints_accepted"] += 1
        self._last_setpoint_wall = now
        self._last_setpoint_sim_us = self._sim_us
        self._u = u_up
        out.append(Echo(self.time_boot_ms, sp.coordinate_frame, sp.afx, sp.afy, -u_up))
        return out

    def _heartbeat(self) -> Heartbeat:
        return Heartbeat(self.mode, mavlink.MAV_STATE_CRITICAL if self.mode == MODE_FAILSAFE else mavlink.MAV_STATE_ACTIVE)

    def _telemetry(self, repeat: bool = False) -> Telemetry:
        """The current step's sample; a repeat sends the same measurement again (not a new draw
        of the measurement noise), so a repeated step is indistinguishable from the original."""
        if not repeat or not self._have_measurement:
            self._y = self._dyn.measure()
            self._have_measurement = True
        return Telemetry(self._sim_us, self.time_boot_ms, float(self._y[0]), float(self._y[1]))
