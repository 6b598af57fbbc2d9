"""The simulated vehicle's MAVLink 2 endpoint: a thin I/O shell around :mod:`plant_sim.dynamics`.

System 1, component 1, HEARTBEAT at 1 Hz (wall clock) as MAV_TYPE_QUADROTOR / MAV_AUTOPILOT_GENERIC.
Telemetry (ALTITUDE, GLOBAL_POSITION_INT, then LOCAL_POSITION_NED, always in this order, all
carrying the same measurement), acceleration setpoints in (SET_POSITION_TARGET_LOCAL_NED,
type_mask 3135), echo out (POSITION_TARGET_LOCAL_NED), a reset command for harnesses
(COMMAND_LONG MAV_CMD_USER_1), a setpoint-loss failsafe and three clocks. The exact contracts are
in plant_sim/README.md ("Wire contract"); the summary of each is in the method that implements it.

Everything received is validated before it is acted on; nothing received can raise out of the
loop: undecodable bytes are counted (pymavlink's robust parser turns them into BAD_DATA), parser
exceptions are caught narrowly and counted, and a datagram's unparsed tail is discarded (on UDP a
datagram holds whole frames, so a tail is a truncated frame, never the start of the next one).
"""

from __future__ import annotations

import contextlib
import errno
import math
import os
import select
import time
from dataclasses import dataclass, field

# MAVLink 2 from the first frame (signing needs it); pymavlink picks the wire version at import.
os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # imported earlier by someone else, as v1
    mavutil.set_dialect(mavutil.current_dialect)
mavlink = mavutil.mavlink

from .dynamics import AltitudeDynamics, HoldController, check_acceleration, validate_accel_limit  # noqa: E402
from arbiter.io.mavlink import (ALTITUDE, GLOBAL_POSITION_INT, LOCAL_POSITION_NED,  # noqa: E402
                                    PARSE_ERRORS, POSITION_TARGET_LOCAL_NED, SET_POSITION_TARGET_LOCAL_NED,
                                    ConfigError, guard_stream_timestamps, parse_datagram, parse_udp_url, probe_bind,
                                    split_frames)
from arbiter.io.signals import StopRequest  # noqa: E402
from arbiter.io.tlog import TlogWriter  # noqa: E402

SYSTEM_ID = 1
COMPONENT_ID = 1
#: ignore x, y, z, vx, vy, vz (bits 0-5), yaw (bit 10), yaw rate (bit 11); use afx, afy, afz as
#: acceleration (bits 6-8 clear, FORCE_SET bit 9 clear). 1+2+4+8+16+32+1024+2048 = 3135.
TYPE_MASK_ACCELERATION = 3135
#: frames in which the z axis is the local down axis for a level 1-D vehicle
ACCEPTED_FRAMES = (
    mavlink.MAV_FRAME_LOCAL_NED,
    mavlink.MAV_FRAME_LOCAL_OFFSET_NED,
    mavlink.MAV_FRAME_BODY_NED,
    mavlink.MAV_FRAME_BODY_OFFSET_NED,
)
MAV_CMD_SIM_RESET = mavlink.MAV_CMD_USER_1  # 31010
CLOCKS = ("realtime", "accelerated", "lockstep")
REJECT_REASONS = ("type_mask", "frame", "non_finite", "over_limit")
# custom_mode in HEARTBEAT
MODE_HOLD, MODE_OFFBOARD, MODE_FAILSAFE = 0, 1, 2
MODE_NAMES = {MODE_HOLD: "hold", MODE_OFFBOARD: "offboard", MODE_FAILSAFE: "failsafe"}
COPY_ANSWER_INTERVAL = 0.1  # s of wall clock between two repeats that answer setpoint copies
MAX_DATAGRAM = 1200  # bytes: batched frames are flushed before a datagram grows past this
MAX_ABS_ALTITUDE = 1.0e5  # m; a reset beyond this is refused as absurd
MAX_ABS_VELOCITY = 1.0e3  # m/s
STATUSTEXT_MIN_INTERVAL = 1.0  # s of wall clock between two rejection texts of one reason
_DRAIN_LIMIT = 256  # datagrams per poll, so timers are never starved by a flood


@dataclass
class VehicleConfig:
    """Everything the vehicle needs; the CLI fills it from options and the scenario."""

    mavlink: str = "udpout:127.0.0.1:14540"
    dt: float = 0.1  # s; the lockstep step (the scenario's dt)
    clock: str = "realtime"
    speed: float = 1.0  # sim seconds per wall second (accelerated)
    rate: float = 50.0  # Hz of sim time; telemetry rate and physics step in realtime/accelerated
    accel_limit: float = 20.0  # m/s^2
    setpoint_timeout: float = 1.0  # s (sim time in realtime/accelerated, wall time in lockstep)
    initial_altitude: float = 10.0  # m, up, above home
    initial_velocity: float = 0.0  # m/s, up
    hold_altitude: float | None = None  # m; None: hold the altitude where the hold begins
    process_noise: float = 0.0  # m^2/s^3, spectral density of white acceleration noise
    measurement_noise: tuple[float, float] = (0.0, 0.0)  # std of altitude [m], velocity [m/s]
    disturbance: float = 0.0  # m/s^2, up
    seed: int | None = None
    home_amsl: float = 488.0  # m
    home_lat: float = 47.397742  # deg
    home_lon: float = 8.545594  # deg
    signing_key: bytes | None = field(default=None, repr=False)
    tlog: str | None = None
    duration: float | None = None  # s of wall clock; None: forever
    quiet: bool = False

    def validate(self) -> None:
        def positive(name, value):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a positive number, got {value!r}")

        if self.clock not in CLOCKS:
            raise ConfigError(f"clock must be one of {', '.join(CLOCKS)}, got {self.clock!r}")
        positive("dt", self.dt)
        if abs(self.dt * 1000.0 - round(self.dt * 1000.0)) > 1e-9 or round(self.dt * 1000.0) < 1:
            # time_boot_ms = k * dt * 1000 must be an exact integer for every step k
            raise ConfigError(f"dt must be a whole number of milliseconds, got {self.dt!r} s")
        positive("speed", self.speed)
        positive("rate", self.rate)
        if self.rate > 1000.0:
            raise ConfigError(f"rate must be at most 1000 Hz, got {self.rate!r}")
        try:
            validate_accel_limit(self.accel_limit)
        except ValueError as e:
            raise ConfigError(str(e)) from None
        positive("setpoint timeout", self.setpoint_timeout)
        for name, v, bound in (("initial altitude", self.initial_altitude, MAX_ABS_ALTITUDE),
                               ("initial velocity", self.initial_velocity, MAX_ABS_VELOCITY),
                               ("hold altitude", self.hold_altitude, MAX_ABS_ALTITUDE)):
            if v is not None and not (math.isfinite(v) and abs(v) <= bound):
                raise ConfigError(f"{name} must be a finite number of magnitude <= {bound:g}, got {v!r}")
        if not (math.isfinite(self.process_noise) and self.process_noise >= 0):
            raise ConfigError(f"process noise must be >= 0, got {self.process_noise!r}")
        if len(self.measurement_noise) != 2 or not all(math.isfinite(s) and s >= 0 for s in self.measurement_noise):
            raise ConfigError(f"measurement noise must be one or two numbers >= 0, got {self.measurement_noise!r}")
        if not math.isfinite(self.disturbance):
            raise ConfigError(f"disturbance must be finite, got {self.disturbance!r}")
        if self.seed is not None and not (0 <= self.seed < 2**63):
            raise ConfigError(f"seed must be a non-negative integer, got {self.seed!r}")
        for name, v in (("home AMSL", self.home_amsl), ("home latitude", self.home_lat),
                        ("home longitude", self.home_lon)):
            if not math.isfinite(v):
                raise ConfigError(f"{name} must be finite, got {v!r}")
        if not -90 <= self.home_lat <= 90 or not -180 <= self.home_lon <= 180:
            raise ConfigError("home latitude must be in [-90, 90] and longitude in [-180, 180]")
        if self.duration is not None:
            positive("duration", self.duration)
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise ConfigError("signing key must be 32 bytes")


def _clamp_int(value: float, lo: int, hi: int) -> int:
    if not math.isfinite(value):
        return hi if value > 0 else lo
    return int(min(hi, max(lo, round(value))))


class Vehicle:
    """The MAVLink vehicle. ``open()``, then ``run()`` until ``request_stop()``; ``close()``.

    ``stats()`` returns the counters (a dict, JSON-serialisable) at any time.
    """

    def __init__(self, config: VehicleConfig, log=None) -> None:
        config.validate()
        self.cfg = config
        self._log = log if log is not None else (lambda line: None)
        self._lockstep = config.clock == "lockstep"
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
        self._conn = None
        self._batch: list[bytes] | None = None  # frames waiting to go out as one datagram
        self._last_copy_answer = -math.inf
        self._tlog: TlogWriter | None = None
        self._stop = StopRequest()
        self._last_text: dict[str, float] = {}
        self._counters = {
            "frames_sent": 0, "frames_received": 0, "bad_frames": 0, "parse_errors": 0,
            "truncated_datagrams": 0, "socket_errors": 0, "unknown_messages": 0,
            "ignored_messages": 0, "not_for_us": 0, "unsigned_dropped": 0,
            "bad_signature_dropped": 0, "setpoints_received": 0, "setpoints_accepted": 0,
            "setpoints_stale": 0, "commands_received": 0, "resets_accepted": 0,
            "resets_denied": 0, "commands_unsupported": 0, "failsafe_engagements": 0,
            "failsafe_releases": 0, "steps": 0, "resets": 0, "overruns": 0,
        }
        self._rejected = dict.fromkeys(REJECT_REASONS, 0)
        self._reset_state(time.monotonic())

    # ------------------------------------------------------------------ lifecycle

    def open(self) -> None:
        """Open the MAVLink link (and the .tlog); ConfigError with one line if impossible."""
        cfg = self.cfg
        server, host, port = parse_udp_url(cfg.mavlink)
        if server:
            probe_bind(host, port, cfg.mavlink)
        if cfg.tlog is not None:
            try:
                self._tlog = TlogWriter(cfg.tlog)
            except OSError as e:
                raise ConfigError(f"--tlog {cfg.tlog!r}: cannot write: {e.strerror or e}") from None
        try:
            conn = mavutil.mavlink_connection(cfg.mavlink, source_system=SYSTEM_ID,
                                              source_component=COMPONENT_ID)
        except (OSError, ValueError) as e:
            self.close()
            raise ConfigError(f"--mavlink {cfg.mavlink!r}: {getattr(e, 'strerror', None) or e}") from None
        self._inner_write = conn.write

        def write(buf):  # pymavlink writes exactly one frame per call: count and record it here
            self._counters["frames_sent"] += 1
            if self._tlog is not None:
                self._tlog.write(buf)
            if self._batch is None:
                return self._inner_write(buf)
            self._batch.append(bytes(buf))
            if sum(map(len, self._batch)) >= MAX_DATAGRAM:
                self._flush_batch()

        conn.write = write
        if cfg.signing_key is not None:
            # Accept everything at the parser, then refuse unsigned/badly signed frames ourselves:
            # pymavlink would otherwise turn them into anonymous BAD_DATA and we could not tell a
            # forged setpoint from line noise, nor count by reason.
            conn.setup_signing(cfg.signing_key, sign_outgoing=True,
                               allow_unsigned_callback=lambda mav, msg_id: True)
            guard_stream_timestamps(conn.mav)
        self._conn = conn

    def close(self) -> None:
        if self._conn is not None:
            try:
                self._conn.close()
            except OSError:
                pass
            self._conn = None
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None
        self._stop.close()

    def request_stop(self) -> None:
        """Ask ``run()`` to return; safe from a signal handler or another thread."""
        self._stop.request()

    def stats(self) -> dict:
        """Counters: frames, setpoints (accepted, rejected by reason, stale), failsafe, resets."""
        out = dict(self._counters)
        out["setpoints_rejected"] = dict(self._rejected)
        out["mode"] = MODE_NAMES[self._mode]
        out["sim_time_ms"] = self._sim_us // 1000
        out["clock"] = self.cfg.clock
        return out

    # ------------------------------------------------------------------ main loop

    def run(self) -> None:
        """Serve until request_stop() or the configured duration has passed."""
        if self._conn is None:
            raise RuntimeError("open() first")
        now = time.monotonic()
        end = None if self.cfg.duration is None else now + self.cfg.duration
        self._reset_state(now)
        self._send_heartbeat()
        self._next_heartbeat = now + 1.0
        self._send_telemetry()
        sock = self._conn.port
        while not self._stop.requested:
            now = time.monotonic()
            if end is not None and now >= end:
                break
            self._on_timers(now)
            deadline = min(d for d in (self._next_deadline(), end) if d is not None)
            timeout = max(0.0, deadline - time.monotonic())
            try:
                ready, _, _ = select.select([sock, self._stop], [], [], timeout)
            except OSError as e:
                if e.errno == errno.EBADF:
                    break
                raise
            if self._stop in ready:
                self._stop.drain()
            if sock in ready:
                self._drain()

    @contextlib.contextmanager
    def _batched(self):
        """Frames sent inside go out as one datagram (several if over MAX_DATAGRAM), as PX4 packs
        its MAVLink stream: a telemetry sample (and, in lockstep, the echo before it) is one sendto
        and one wake-up of the receiver, not four. Re-entrant: the outermost block sends."""
        if self._batch is not None:
            yield
            return
        self._batch = []
        try:
            yield
        finally:
            self._flush_batch()
            self._batch = None

    def _flush_batch(self) -> None:
        if self._batch:
            data = b"".join(self._batch)
            self._batch.clear()
            try:
                self._inner_write(data)
            except OSError:
                self._counters["socket_errors"] += 1

    def _next_deadline(self) -> float:
        d = self._next_heartbeat
        if not self._lockstep:
            d = min(d, self._next_tick)
        elif self._mode == MODE_OFFBOARD:
            d = min(d, self._last_setpoint_wall + self.cfg.setpoint_timeout)
        elif self._mode == MODE_FAILSAFE:
            d = min(d, self._next_free_step)
        return d

    def _on_timers(self, now: float) -> None:
        if now >= self._next_heartbeat:
            self._send_heartbeat()
            if self._lockstep and self._mode != MODE_FAILSAFE:
                # A waiting lockstep vehicle repeats its current step (same time_boot_ms, same
                # values) so that a controller that joins late or lost a datagram can go on.
                self._send_telemetry(repeat=True)
            self._next_heartbeat += 1.0
            if self._next_heartbeat <= now:  # fell behind (suspended): 1 Hz from now, no burst
                self._next_heartbeat = now + 1.0
        if not self._lockstep:
            self._run_ticks(now)
        elif self._mode == MODE_OFFBOARD and now - self._last_setpoint_wall >= self.cfg.setpoint_timeout:
            self._engage_failsafe()
            self._next_free_step = now + self.cfg.dt
        elif self._mode == MODE_FAILSAFE:
            n = 0
            while now >= self._next_free_step and n < 50:
                self._advance(self._hold_command(), self._dt_us)
                self._send_telemetry()
                self._next_free_step += self.cfg.dt
                n += 1
            if now - self._next_free_step > 1.0:
                self._counters["overruns"] += 1
                self._next_free_step = now + self.cfg.dt

    def _run_ticks(self, now: float) -> None:
        """Realtime/accelerated: one physics step of 1/rate sim seconds per tick, then telemetry."""
        period = self._tick_us * 1e-6 / self._speed
        n = 0
        while now >= self._next_tick and n < 50:
            if self._mode == MODE_OFFBOARD and self._sim_us - self._last_setpoint_sim_us > self._timeout_us:
                self._engage_failsafe()
            u = self._u if self._mode == MODE_OFFBOARD else self._hold_command()
            self._advance(u, self._tick_us)
            self._send_telemetry()
            self._next_tick += period
            n += 1
        if now - self._next_tick > 1.0:  # far behind (suspended, or speed too high): resynchronise
            self._counters["overruns"] += 1
            self._next_tick = now + period

    # ------------------------------------------------------------------ state

    def _reset_state(self, now: float) -> None:
        self._sim_us = 0
        self._mode = MODE_HOLD
        self._u = 0.0
        self._y = self._dyn.x
        self._have_measurement = False
        self._hold_ref = self._hold_altitude if self._hold_altitude is not None else float(self._dyn.x[0])
        self._last_setpoint_wall = now
        self._last_setpoint_sim_us = 0
        self._next_tick = now + self._tick_us * 1e-6 / self._speed
        self._next_free_step = now + self.cfg.dt

    def _time_boot_ms(self) -> int:
        # uint32 on the wire: wraps after 49.7 days of sim time (reachable when accelerated)
        return (self._sim_us // 1000) & 0xFFFFFFFF

    def _advance(self, u: float, step_us: int) -> None:
        self._dyn.step(u, step_us * 1e-6 if step_us != self._dt_us else None)
        self._sim_us += step_us
        self._counters["steps"] += 1

    def _hold_command(self) -> float:
        return self._hold(self._dyn.x, self._hold_ref)

    def _enter_hold(self) -> None:
        self._hold_ref = self._hold_altitude if self._hold_altitude is not None else float(self._dyn.x[0])

    def _engage_failsafe(self) -> None:
        self._mode = MODE_FAILSAFE
        self._counters["failsafe_engagements"] += 1
        self._enter_hold()
        self._statustext(mavlink.MAV_SEVERITY_CRITICAL,
                         f"FAILSAFE: no setpoint {self.cfg.setpoint_timeout:g}s, hold {self._hold_ref:.2f}m")
        self._log(f"failsafe engaged at t={self._sim_us / 1e6:.3f} s: holding {self._hold_ref:.2f} m")

    def _setpoint_accepted(self, u_up: float, msg) -> None:
        if self._mode == MODE_FAILSAFE:
            self._counters["failsafe_releases"] += 1
            self._statustext(mavlink.MAV_SEVERITY_NOTICE, "Failsafe cleared: setpoints resumed")
            self._log(f"failsafe released at t={self._sim_us / 1e6:.3f} s")
        elif self._mode == MODE_HOLD:
            self._statustext(mavlink.MAV_SEVERITY_INFO, "Offboard: following setpoints")
        self._mode = MODE_OFFBOARD
        self._counters["setpoints_accepted"] += 1
        self._last_setpoint_wall = time.monotonic()
        self._last_setpoint_sim_us = self._sim_us
        self._u = u_up
        self._send_echo(msg, u_up)

    # ------------------------------------------------------------------ receive

    def _drain(self) -> None:
        conn = self._conn
        for _ in range(_DRAIN_LIMIT):
            try:
                data = conn.recv()
            except OSError:
                self._counters["socket_errors"] += 1
                return
            if not data:
                return
            self._handle_datagram(data)

    def _handle_datagram(self, data: bytes) -> None:
        # Unsigned: the setpoint frames straight from their bytes (FrameCodec), the rest through
        # pymavlink, in frame order. Signed, or not whole frames: all through pymavlink.
        frames = split_frames(data) if self.cfg.signing_key is None else None
        if frames is None:
            self._parse(data)
            return
        for msgid, frame in frames:
            sp = SET_POSITION_TARGET_LOCAL_NED.read(frame) if msgid == SET_POSITION_TARGET_LOCAL_NED.id else None
            if sp is None:
                self._parse(frame)
                continue
            self._counters["frames_received"] += 1
            if self._tlog is not None:
                self._tlog.write(frame)
            try:
                if self._addressed(sp[2]):
                    self._on_setpoint(sp[2])
            except PARSE_ERRORS + (AttributeError,):  # as for a frame pymavlink decoded
                self._counters["parse_errors"] += 1

    def _parse(self, data: bytes) -> None:
        messages, parse_errors, truncated = parse_datagram(self._conn.mav, data)
        self._counters["parse_errors"] += parse_errors
        self._counters["truncated_datagrams"] += truncated
        for m in messages:
            try:
                self._handle_message(m)
            except PARSE_ERRORS + (AttributeError,):
                # A decoded frame with unexpected content must not stop the vehicle.
                self._counters["parse_errors"] += 1

    def _handle_message(self, m) -> None:
        mtype = m.get_type()
        if mtype == "BAD_DATA":
            self._counters["bad_frames"] += 1
            return
        self._counters["frames_received"] += 1
        if self._tlog is not None:
            self._tlog.write(m.get_msgbuf())
        if mtype.startswith("UNKNOWN_"):
            self._counters["unknown_messages"] += 1
            return
        if mtype == "SET_POSITION_TARGET_LOCAL_NED":
            if self._addressed(m) and self._authentic(m):
                self._on_setpoint(m)
        elif mtype == "COMMAND_LONG":
            if self._addressed(m) and self._authentic(m):
                self._on_command(m)
        else:
            self._counters["ignored_messages"] += 1

    def _addressed(self, m) -> bool:
        if m.target_system == SYSTEM_ID and m.target_component in (0, COMPONENT_ID):
            return True
        self._counters["not_for_us"] += 1
        return False

    def _authentic(self, m) -> bool:
        if self.cfg.signing_key is None or m.get_signed():
            return True
        if m.get_header().incompat_flags & mavlink.MAVLINK_IFLAG_SIGNED:
            reason = "bad_signature"  # wrong key, tampered, or replayed (timestamp not newer)
        else:
            reason = "unsigned"
        self._counters[f"{reason}_dropped"] += 1
        self._rate_limited_text(reason, mavlink.MAV_SEVERITY_WARNING,
                                f"Dropped {reason.replace('_', ' ')} {m.get_type()[:24]}")
        return False

    def _on_setpoint(self, m) -> None:
        """Validate SET_POSITION_TARGET_LOCAL_NED, then apply it (u_up = -afz, NED z is down)."""
        self._counters["setpoints_received"] += 1
        u_up = -float(m.afz)
        if m.type_mask != TYPE_MASK_ACCELERATION:
            reason, detail = "type_mask", f"type_mask {m.type_mask} != {TYPE_MASK_ACCELERATION}"
        elif m.coordinate_frame not in ACCEPTED_FRAMES:
            reason, detail = "frame", f"frame {m.coordinate_frame}"
        elif not (math.isfinite(m.afx) and math.isfinite(m.afy)):
            reason, detail = "non_finite", "afx/afy not finite"
        else:
            reason = check_acceleration(u_up, self.cfg.accel_limit)
            detail = f"afz {m.afz:.4g}" if reason == "non_finite" else f"|afz| {abs(m.afz):.4g}>{self.cfg.accel_limit:g}"
        if reason is not None:
            self._rejected[reason] += 1
            self._rate_limited_text(reason, mavlink.MAV_SEVERITY_WARNING,
                                    f"Setpoint rejected: {detail} (n={self._rejected[reason]})")
            return
        if self._lockstep:
            if m.time_boot_ms != self._time_boot_ms():
                self._counters["setpoints_stale"] += 1
                now = time.monotonic()
                if ((self._time_boot_ms() - m.time_boot_ms) & 0xFFFFFFFF == self._dt_us // 1000
                        and now - self._last_copy_answer >= COPY_ANSWER_INTERVAL):
                    # A copy of the setpoint of the step just taken: the controller resends when
                    # this step's sample did not reach it. Send the sample again, now (at most
                    # every COPY_ANSWER_INTERVAL: a duplicating link must not start a ping-pong).
                    self._last_copy_answer = now
                    self._send_telemetry(repeat=True)
                return
            with self._batched():  # the echo and the next step's sample: one datagram
                self._setpoint_accepted(u_up, m)
                self._advance(u_up, self._dt_us)
                self._send_telemetry()
        else:
            self._setpoint_accepted(u_up, m)

    def _on_command(self, m) -> None:
        self._counters["commands_received"] += 1
        if m.command != MAV_CMD_SIM_RESET:
            self._counters["commands_unsupported"] += 1
            self._ack(m, mavlink.MAV_RESULT_UNSUPPORTED)
            return
        h, v, seed, hold = float(m.param1), float(m.param2), float(m.param3), float(m.param4)
        problem = None
        if not (math.isfinite(h) and abs(h) <= MAX_ABS_ALTITUDE):
            problem = "altitude"
        elif not (math.isfinite(v) and abs(v) <= MAX_ABS_VELOCITY):
            problem = "velocity"
        elif not (math.isnan(seed) or (seed == int(seed) and 0 <= seed < 2**32)):
            problem = "seed"
        elif not (math.isnan(hold) or (math.isfinite(hold) and abs(hold) <= MAX_ABS_ALTITUDE)):
            problem = "hold altitude"
        if problem is not None:
            self._counters["resets_denied"] += 1
            self._ack(m, mavlink.MAV_RESULT_DENIED)
            self._statustext(mavlink.MAV_SEVERITY_WARNING, f"Reset denied: bad {problem}")
            return
        if not math.isnan(hold):
            self._hold_altitude = hold
        keep_noise = math.isnan(seed)
        self._dyn.reset((h, v), None if keep_noise else int(seed), reseed=not keep_noise)
        self._reset_state(time.monotonic())
        self._counters["resets_accepted"] += 1
        self._counters["resets"] += 1
        self._ack(m, mavlink.MAV_RESULT_ACCEPTED)
        self._log(f"reset: altitude {h:g} m, velocity {v:g} m/s"
                  + ("" if keep_noise else f", seed {int(seed)}"))
        self._send_telemetry()

    # ------------------------------------------------------------------ send

    def _send_heartbeat(self) -> None:
        base = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
                | mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        status = mavlink.MAV_STATE_CRITICAL if self._mode == MODE_FAILSAFE else mavlink.MAV_STATE_ACTIVE
        self._conn.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC,
                                      base, self._mode, status)

    def _send_telemetry(self, repeat: bool = False) -> None:
        """ALTITUDE, GLOBAL_POSITION_INT, LOCAL_POSITION_NED of the current step, one measurement."""
        with self._batched():
            if not repeat or not self._have_measurement:
                self._y = self._dyn.measure()
                self._have_measurement = True
            h, v = float(self._y[0]), float(self._y[1])
            cfg = self.cfg
            ms = self._time_boot_ms()
            mav = self._conn.mav
            ALTITUDE.send(mav, self._sim_us, h, cfg.home_amsl + h, h, h, h, -1.0)
            i32 = (-(2**31), 2**31 - 1)
            GLOBAL_POSITION_INT.send(
                mav, ms, _clamp_int(cfg.home_lat * 1e7, *i32), _clamp_int(cfg.home_lon * 1e7, *i32),
                _clamp_int((cfg.home_amsl + h) * 1000.0, *i32), _clamp_int(h * 1000.0, *i32),
                0, 0, _clamp_int(-v * 100.0, -32768, 32767), 65535)
            LOCAL_POSITION_NED.send(mav, ms, 0.0, 0.0, -h, 0.0, 0.0, -v)

    def _send_echo(self, m, u_up: float) -> None:
        POSITION_TARGET_LOCAL_NED.send(
            self._conn.mav, self._time_boot_ms(), m.coordinate_frame, TYPE_MASK_ACCELERATION,
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, m.afx, m.afy, -u_up, 0.0, 0.0)

    def _ack(self, m, result: int) -> None:
        self._conn.mav.command_ack_send(m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())

    def _statustext(self, severity: int, text: str) -> None:
        self._conn.mav.statustext_send(severity, text.encode("utf-8")[:50])

    def _rate_limited_text(self, key: str, severity: int, text: str) -> None:
        now = time.monotonic()
        if now - self._last_text.get(key, -math.inf) >= STATUSTEXT_MIN_INTERVAL:
            self._last_text[key] = now
            self._statustext(severity, text)
