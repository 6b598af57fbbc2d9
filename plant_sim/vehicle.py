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

import errno
import functools
import math
import select
import time

from arbiter.io.mavlink import (ALTITUDE, GLOBAL_POSITION_INT, LOCAL_POSITION_NED, POSITION_TARGET_LOCAL_NED,
                                SET_POSITION_TARGET_LOCAL_NED, TYPE_MASK_ACCELERATION, mavlink)
from arbiter.io.cli import ConfigError
from arbiter.io.mavlink_reader import Handler
from arbiter.io.signals import StopRequest
from arbiter.io.autopilots import CommandAck, StatusText

from .autopilot import Autopilot, Echo, Heartbeat, Log, Telemetry, TextRateLimit
from .config import VehicleConfig
from .link import COMPONENT_ID, REFUSED, SYSTEM_ID, Link, Senders, open_tlog

__all__ = ["COMPONENT_ID", "REFUSED", "SYSTEM_ID", "Vehicle"]

_HEARTBEAT_BASE_MODE = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
                        | mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
_I32 = (-(2**31), 2**31 - 1)


def _clamp_int(value: float, lo: int, hi: int) -> int:
    if not math.isfinite(value):
        return hi if value > 0 else lo
    return int(min(hi, max(lo, round(value))))


class Vehicle:
    """The MAVLink vehicle. ``open()``, then ``run()`` until ``request_stop()``; ``close()``.

    One :class:`~plant_sim.link.Link` per ``--mavlink`` URL: what the autopilot says (telemetry,
    HEARTBEAT, echoes, STATUSTEXT) goes to every link, a COMMAND_ACK to the link that asked, and
    setpoints and commands are taken from any link, as PX4's MAVLink instances do.
    ``stats()`` returns the counters (a dict, JSON-serialisable) at any time.
    """

    def __init__(self, config: VehicleConfig, log=None) -> None:
        self.autopilot = Autopilot(config)  # validates the config
        self.cfg = config
        self._log = log if log is not None else (lambda line: None)
        self._tlog = None
        self._stop = StopRequest()
        self._texts = TextRateLimit()  # of the signing drops (the autopilot has its own)
        self._counters = dict.fromkeys(("frames_sent", "unknown_messages", "ignored_messages", "not_for_us"), 0)
        self._refused = dict.fromkeys(REFUSED, 0)
        self.links = [Link(config, url, index=i, counters=self._counters, refused=self._refused, log=self._log)
                      for i, url in enumerate(config.mavlinks)]
        self._senders = Senders(self._log)

    @property
    def _reader(self):
        """The first link's reader (the only one of a one-link vehicle)."""
        return self.links[0].reader

    @property
    def _conn(self):
        return self.links[0].conn

    # ------------------------------------------------------------------ lifecycle

    def open(self) -> None:
        """Open the MAVLink links (and the .tlog); ConfigError with one line if impossible."""
        if self.cfg.tlog is not None:
            self._tlog = open_tlog(self.cfg.tlog)
        try:
            for link in self.links:
                p = functools.partial
                table = {SET_POSITION_TARGET_LOCAL_NED.id: Handler(p(self._setpoint_message, link),
                                                                   SET_POSITION_TARGET_LOCAL_NED,
                                                                   p(self._setpoint_fields, link)),
                         mavlink.MAVLINK_MSG_ID_COMMAND_LONG: Handler(p(self._command, link))}
                link.open(self._tlog, table, Handler(self._other))
        except ConfigError:
            self.close()
            raise

    def close(self) -> None:
        for link in self.links:
            link.close()
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None
        self._stop.close()

    def request_stop(self) -> None:
        """Ask ``run()`` to return; safe from a signal handler or another thread."""
        self._stop.request()

    def stats(self) -> dict:
        """Counters: frames, setpoints (accepted, rejected by reason, stale), failsafe, resets;
        ``links``: each link's URL, frames received and setpoints taken by sender."""
        out = dict(self._counters)
        out["frames_received"] = sum(link.reader.frames for link in self.links if link.reader is not None)
        out["refused"] = dict(self._refused)
        out.update(self.autopilot.stats())
        out["clock"] = self.cfg.clock
        out["links"] = [link.stats() for link in self.links]
        return out

    # ------------------------------------------------------------------ main loop

    def run(self) -> None:
        """Serve until request_stop() or the configured duration has passed."""
        if any(link.conn is None for link in self.links):
            raise RuntimeError("open() first")
        ap = self.autopilot
        now = time.monotonic()
        end = None if self.cfg.duration is None else now + self.cfg.duration
        self._send(ap.start(now))
        socks = {link.port: link for link in self.links}
        waited = list(socks) + [self._stop]
        while not self._stop.requested:
            now = time.monotonic()
            if end is not None and now >= end:
                break
            self._send(ap.on_timer(now))
            deadline = min(d for d in (ap.next_deadline(), end) if d is not None)
            timeout = max(0.0, deadline - time.monotonic())
            try:
                ready, _, _ = select.select(waited, [], [], timeout)
            except OSError as e:
                if e.errno == errno.EBADF:
                    break
                raise
            for sock in ready:
                if sock is self._stop:
                    self._stop.drain()
                else:
                    socks[sock].drain()

    # ------------------------------------------------------------------ the readers' handlers (mavlink_reader.Handler)

    def _setpoint_fields(self, link: Link, system: int, component: int, values: tuple, now: float, out) -> None:
        sp = SET_POSITION_TARGET_LOCAL_NED.named(values)  # its CRC checked, and the link is unsigned
        if self._addressed(sp):
            self._senders.took(link, system, component)
            self._on_setpoint(sp)

    def _setpoint_message(self, link: Link, m, now: float, out) -> None:
        if self._addressed(m) and self._authentic(m, link):
            self._senders.took(link, m.get_srcSystem(), m.get_srcComponent())
            self._on_setpoint(m)

    def _command(self, link: Link, m, now: float, out) -> None:
        if self._addressed(m) and self._authentic(m, link):
            out = self.autopilot.on_command(time.monotonic(), m.command, (m.param1, m.param2, m.param3, m.param4),
                                            (m.get_srcSystem(), m.get_srcComponent()))
            for o in out:  # in order (the ACK before the reset's first sample): the ACK to the asker
                self._send([o], (link,) if isinstance(o, CommandAck) else None)

    def _other(self, m, now: float, out) -> None:
        if m.get_type().startswith("UNKNOWN_"):
            self._counters["unknown_messages"] += 1
        else:
            self._counters["ignored_messages"] += 1

    def _on_setpoint(self, sp) -> None:
        out = self.autopilot.on_setpoint(time.monotonic(), sp)
        if self.autopilot.lockstep:
            for link in self.links:  # the echo and the next step's sample: one datagram per link
                with link.batched():
                    self._send(out, (link,), log=link.index == 0)
        else:
            self._send(out)

    def _addressed(self, m) -> bool:
        if m.target_system == SYSTEM_ID and m.target_component in (0, COMPONENT_ID):
            return True
        self._counters["not_for_us"] += 1
        return False

    def _authentic(self, m, link: Link) -> bool:
        reason = link.reader.verdict(m)  # bad-signature: wrong key, tampered, or replayed (timestamp not newer)
        if reason is None:
            return True
        self._refused[reason] += 1
        if self._texts.allow(reason, time.monotonic()):
            self._send([StatusText(mavlink.MAV_SEVERITY_WARNING, f"Dropped {reason.replace('-', ' ')} {m.get_type()[:24]}")])
        return False

    # ------------------------------------------------------------------ send

    def _send(self, outputs, links=None, log: bool = True) -> None:
        """Pack and send what the autopilot returned, in order, on every link (or ``links``): one
        datagram per record (a Telemetry's three frames in one), unless the caller batches them
        together; its Log lines to the log if ``log``."""
        links = self.links if links is None else links
        for o in outputs:
            if isinstance(o, Log):
                if log:
                    self._log(o.text)
            elif isinstance(o, Telemetry):
                for link in links:
                    with link.batched():
                        _pack_telemetry(link.mav, self.cfg, o)
            else:
                for link in links:
                    _pack(link.mav, o)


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
