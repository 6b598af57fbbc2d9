"""The simulated vehicle's MAVLink 2 endpoint: the I/O shell around :mod:`plant_sim.autopilot`.

System 1, component 1. The shell owns the socket, the clock, batching and the .tlog; everything
the vehicle decides (modes, failsafe, setpoint and reset validation, stepping on three clocks) is
the pure :class:`~plant_sim.autopilot.Autopilot`, which this feeds with the frames addressed to
it and the time, and whose answers it packs and sends. The exact contracts are in docs/wire.md.

Everything received is validated before it is acted on, by the arbiter's own reader
(:class:`arbiter.io.mavlink_reader.FrameReader`: the address, the frames, the signature, under the
same refusal names, stats ``refused``); nothing received can raise out of the loop: undecodable
bytes are counted (pymavlink's robust parser turns them into BAD_DATA), parser exceptions are
caught narrowly and counted, and a datagram's unparsed tail is discarded (on UDP a datagram holds
whole frames, so a tail is a truncated frame, never the start of the next one). This keeps the
socket and the vehicle's reactions: its handlers of the setpoint, the command and the rest.
"""

from __future__ import annotations

import contextlib
import errno
import math
import select
import time

from arbiter.io.cli import ConfigError
from arbiter.io.mavlink import (ALTITUDE, GLOBAL_POSITION_INT, LOCAL_POSITION_NED, POSITION_TARGET_LOCAL_NED,
                                SET_POSITION_TARGET_LOCAL_NED, TYPE_MASK_ACCELERATION, guard_stream_timestamps,
                                mavlink, mavutil, parse_udp_url, peer_for, probe_bind, udp_sender)
from arbiter.io.mavlink_reader import (BAD_FRAME, BAD_SIGNATURE, FOREIGN, FOREIGN_SOURCE, MOVED, PARSE_ERROR,
                                       SOCKET_ERROR, TRUNCATED, UNSIGNED, FrameReader, Handler)
from arbiter.io.signals import StopRequest
from arbiter.io.tlog import TlogWriter
from arbiter.io.autopilots import CommandAck, StatusText

from .autopilot import Autopilot, Echo, Heartbeat, Log, Telemetry, TextRateLimit
from .config import VehicleConfig

__all__ = ["COMPONENT_ID", "REFUSED", "SYSTEM_ID", "Vehicle"]

SYSTEM_ID = 1
COMPONENT_ID = 1
MAX_DATAGRAM = 1200  # bytes: batched frames are flushed before a datagram grows past this
_DRAIN_LIMIT = 256  # datagrams per poll, so timers are never starved by a flood
#: udpin: the arbiter's address may change (a restarted arbiter) after this long without a valid
#: frame from it: three of its 1 Hz heartbeats
PEER_SILENCE = 3.0  # s
_HEARTBEAT_BASE_MODE = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
                        | mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
_I32 = (-(2**31), 2**31 - 1)
#: the reader's refusals the vehicle counts (stats ``refused``; the reasons are the arbiter's)
REFUSED = (BAD_FRAME, PARSE_ERROR, TRUNCATED, UNSIGNED, BAD_SIGNATURE, FOREIGN_SOURCE, SOCKET_ERROR)


def _clamp_int(value: float, lo: int, hi: int) -> int:
    if not math.isfinite(value):
        return hi if value > 0 else lo
    return int(min(hi, max(lo, round(value))))


class Vehicle:
    """The MAVLink vehicle. ``open()``, then ``run()`` until ``request_stop()``; ``close()``.

    ``stats()`` returns the counters (a dict, JSON-serialisable) at any time.
    """

    def __init__(self, config: VehicleConfig, log=None) -> None:
        self.autopilot = Autopilot(config)  # validates the config
        self.cfg = config
        self._log = log if log is not None else (lambda line: None)
        self._conn = None
        self._batch: list[bytes] | None = None  # frames waiting to go out as one datagram
        self._tlog: TlogWriter | None = None
        self._stop = StopRequest()
        self._texts = TextRateLimit()  # of the signing drops (the autopilot has its own)
        self._counters = dict.fromkeys(("frames_sent", "unknown_messages", "ignored_messages", "not_for_us"), 0)
        self._refused = dict.fromkeys(REFUSED, 0)
        self._reader: FrameReader | None = None  # the arbiter's frames judged and read (open())

    # ------------------------------------------------------------------ lifecycle

    def open(self) -> None:
        """Open the MAVLink link (and the .tlog); ConfigError with one line if impossible."""
        cfg = self.cfg
        server, host, port = parse_udp_url(cfg.mavlink)
        if server:
            probe_bind(host, port, cfg.mavlink)
        if cfg.tlog is not None:
            self._tlog = _open_tlog(cfg.tlog)
        try:
            conn = _connect(cfg)
        except ConfigError:
            self.close()
            raise
        # Answer the arbiter only (issue 14): udpout's destination, or in udpin the source of the
        # first valid frame, never pymavlink's udpin list of every address ever heard from.
        peer = peer_for(cfg.mavlink, PEER_SILENCE)
        self._inner_write = udp_sender(conn.port, peer)
        # Anyone's frames (no source), the setpoints read straight from their frames on an
        # unsigned link; only setpoints and commands must be authentic (the handlers ask), and
        # the arbiter is the source of the first authentic frame, whatever it is (its heartbeat).
        m = mavlink
        table = {SET_POSITION_TARGET_LOCAL_NED.id: Handler(self._setpoint_message, SET_POSITION_TARGET_LOCAL_NED,
                                                           self._setpoint_fields),
                 m.MAVLINK_MSG_ID_COMMAND_LONG: Handler(self._command)}
        self._reader = FrameReader(conn.mav, peer, table, signed=cfg.signing_key is not None, refuse=self._refuse,
                                   authenticate=False, default=Handler(self._other), adopt="authentic",
                                   tlog=self._tlog, stamp=False)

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
        self._conn = conn

    def close(self) -> None:
        if self._conn is not None:
            with contextlib.suppress(OSError):
                self._conn.close()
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
        out["frames_received"] = 0 if self._reader is None else self._reader.frames
        out["refused"] = dict(self._refused)
        out.update(self.autopilot.stats())
        out["clock"] = self.cfg.clock
        return out

    # ------------------------------------------------------------------ main loop

    def run(self) -> None:
        """Serve until request_stop() or the configured duration has passed."""
        if self._conn is None:
            raise RuntimeError("open() first")
        ap = self.autopilot
        now = time.monotonic()
        end = None if self.cfg.duration is None else now + self.cfg.duration
        self._send(ap.start(now))
        sock = self._conn.port
        while not self._stop.requested:
            now = time.monotonic()
            if end is not None and now >= end:
                break
            self._send(ap.on_timer(now))
            deadline = min(d for d in (ap.next_deadline(), end) if d is not None)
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
                self._refused[SOCKET_ERROR] += 1

    # ------------------------------------------------------------------ receive

    def _drain(self) -> None:
        recvfrom, read = self._conn.port.recvfrom, self._reader.read
        for _ in range(_DRAIN_LIMIT):
            try:
                data, addr = recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionRefusedError:  # an ICMP error of an earlier send: not a datagram
                continue
            except OSError:
                self._refused[SOCKET_ERROR] += 1
                return
            verdict = read(data, addr, time.monotonic(), None)
            if verdict == FOREIGN:
                self._refused[FOREIGN_SOURCE] += 1  # not parsed: O(1), nothing kept of it
            elif verdict == MOVED:
                self._log(f"MAVLink arbiter at {addr[0]}:{addr[1]}")

    # the reader's handlers (mavlink_reader.Handler), and its refusals

    def _refuse(self, reason: str, now: float, out) -> None:
        self._refused[reason] += 1

    def _setpoint_fields(self, system: int, component: int, values: tuple, now: float, out) -> None:
        sp = SET_POSITION_TARGET_LOCAL_NED.named(values)  # its CRC checked, and the link is unsigned
        if self._addressed(sp):
            self._on_setpoint(sp)

    def _setpoint_message(self, m, now: float, out) -> None:
        if self._addressed(m) and self._authentic(m):
            self._on_setpoint(m)

    def _command(self, m, now: float, out) -> None:
        if self._addressed(m) and self._authentic(m):
            self._send(self.autopilot.on_command(time.monotonic(), m.command, (m.param1, m.param2, m.param3, m.param4),
                                                 (m.get_srcSystem(), m.get_srcComponent())))

    def _other(self, m, now: float, out) -> None:
        if m.get_type().startswith("UNKNOWN_"):
            self._counters["unknown_messages"] += 1
        else:
            self._counters["ignored_messages"] += 1

    def _on_setpoint(self, sp) -> None:
        out = self.autopilot.on_setpoint(time.monotonic(), sp)
        if self.autopilot.lockstep:
            with self._batched():  # the echo and the next step's sample: one datagram
                self._send(out)
        else:
            self._send(out)

    def _addressed(self, m) -> bool:
        if m.target_system == SYSTEM_ID and m.target_component in (0, COMPONENT_ID):
            return True
        self._counters["not_for_us"] += 1
        return False

    def _authentic(self, m) -> bool:
        reason = self._reader.verdict(m)  # bad-signature: wrong key, tampered, or replayed (timestamp not newer)
        if reason is None:
            return True
        self._refused[reason] += 1
        if self._texts.allow(reason, time.monotonic()):
            self._send([StatusText(mavlink.MAV_SEVERITY_WARNING, f"Dropped {reason.replace('-', ' ')} {m.get_type()[:24]}")])
        return False

    # ------------------------------------------------------------------ send

    def _send(self, outputs) -> None:
        """Pack and send what the autopilot returned, in order; one datagram per record (a
        Telemetry's three frames in one), unless the caller batches them together."""
        mav = self._conn.mav
        for o in outputs:
            if isinstance(o, Log):
                self._log(o.text)
            elif isinstance(o, Telemetry):
                with self._batched():
                    _pack_telemetry(mav, self.cfg, o)
            else:
                _pack(mav, o)


def _pack(mav, o) -> None:
    """Send one autopilot record other than Telemetry as its MAVLink frame."""
    if isinstance(o, Echo):
        POSITION_TARGET_LOCAL_NED.send(mav, o.time_boot_ms, o.coordinate_frame, TYPE_MASK_ACCELERATION,
                                       0.0, 0.0, 0.0, 0.0, 0.0, 0.0, o.afx, o.afy, o.afz, 0.0, 0.0)
    elif isinstance(o, StatusText):
        mav.statustext_send(o.severity, o.text.encode("utf-8")[:50])
    elif isinstance(o, Heartbeat):
        mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC,
                           _HEARTBEAT_BASE_MODE, o.custom_mode, o.system_status)
    elif isinstance(o, CommandAck):
        mav.command_ack_send(o.command, o.result, 0, 0, o.target_system, o.target_component)
    else:
        raise TypeError(f"unknown autopilot output {o!r}")


def _pack_telemetry(mav, cfg: VehicleConfig, t: Telemetry) -> None:
    """ALTITUDE, GLOBAL_POSITION_INT, LOCAL_POSITION_NED of one sample (docs/wire.md: units, signs)."""
    h, v, ms = t.altitude, t.velocity, t.time_boot_ms
    ALTITUDE.send(mav, t.time_usec, h, cfg.home_amsl + h, h, h, h, -1.0)
    GLOBAL_POSITION_INT.send(
        mav, ms, _clamp_int(cfg.home_lat * 1e7, *_I32), _clamp_int(cfg.home_lon * 1e7, *_I32),
        _clamp_int((cfg.home_amsl + h) * 1000.0, *_I32), _clamp_int(h * 1000.0, *_I32),
        0, 0, _clamp_int(-v * 100.0, -32768, 32767), 65535)
    LOCAL_POSITION_NED.send(mav, ms, 0.0, 0.0, -h, 0.0, 0.0, -v)


def _open_tlog(path: str) -> TlogWriter:
    try:
        return TlogWriter(path)
    except OSError as e:
        raise ConfigError(f"--tlog {path!r}: cannot write: {e.strerror or e}") from None


def _connect(cfg: VehicleConfig, url: str | None = None, flag: str = "--mavlink"):
    """pymavlink's connection for ``url`` (default ``cfg.mavlink``), signing set up; ConfigError with one line."""
    url = cfg.mavlink if url is None else url
    try:
        conn = mavutil.mavlink_connection(url, source_system=SYSTEM_ID, source_component=COMPONENT_ID)
    except (OSError, ValueError) as e:
        raise ConfigError(f"{flag} {url!r}: {getattr(e, 'strerror', None) or e}") from None
    if cfg.signing_key is not None:
        # Accept everything at the parser, then refuse unsigned/badly signed frames ourselves:
        # pymavlink would otherwise turn them into anonymous BAD_DATA and we could not tell a
        # forged setpoint from line noise, nor count by reason.
        conn.setup_signing(cfg.signing_key, sign_outgoing=True, allow_unsigned_callback=lambda mav, msg_id: True)
        guard_stream_timestamps(conn.mav)
    return conn
