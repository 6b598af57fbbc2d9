"""One MAVLink link of a simulated vehicle, the generic one's and the emulated PX4/ArduPilot's alike.

A vehicle has one link per ``--mavlink URL`` (a PX4 has several MAVLink instances: a companion
computer each, a standby arbiter on its own) and, emulated, one more for ``--gcs``. Each link owns
its pymavlink connection (signing set up, the vehicle's one key), its :class:`~arbiter.io.mavlink.Peer`
(the one address it answers), its :class:`~arbiter.io.mavlink_reader.FrameReader` (the frames judged
and read, the refusals counted under the reader's names) and its sends: every frame the vehicle packs
on the link's parser goes out through :meth:`Link._frame`, counted, recorded in the .tlog, and
batched into one datagram inside :meth:`Link.batched`, as PX4 packs its stream. The vehicle decides
what to send to which link (telemetry and HEARTBEAT to all, an ACK to the link that asked).
"""

from __future__ import annotations

import contextlib
import time

from arbiter.io.cli import ConfigError
from arbiter.io.mavlink import guard_stream_timestamps, mavutil, parse_udp_url, peer_for, probe_bind, udp_sender
from arbiter.io.mavlink_reader import (BAD_FRAME, BAD_SIGNATURE, FOREIGN, FOREIGN_SOURCE, MOVED, PARSE_ERROR,
                                       SOCKET_ERROR, TRUNCATED, UNSIGNED, FrameReader)
from arbiter.io.tlog import TlogWriter

__all__ = ["COMPONENT_ID", "Link", "MAX_DATAGRAM", "PEER_SILENCE", "REFUSED", "SYSTEM_ID", "Senders", "connect",
           "open_tlog"]

SYSTEM_ID = 1
COMPONENT_ID = 1
MAX_DATAGRAM = 1200  # bytes: batched frames are flushed before a datagram grows past this
_DRAIN_LIMIT = 256  # datagrams per poll, so timers are never starved by a flood
#: udpin: the arbiter's address may change (a restarted arbiter) after this long without a valid
#: frame from it: three of its 1 Hz heartbeats
PEER_SILENCE = 3.0  # s
#: the reader's refusals the vehicle counts (stats ``refused``; the reasons are the arbiter's)
REFUSED = (BAD_FRAME, PARSE_ERROR, TRUNCATED, UNSIGNED, BAD_SIGNATURE, FOREIGN_SOURCE, SOCKET_ERROR)


class Link:
    """One link: ``open(tlog, table, default)``, then the vehicle packs on ``mav`` and calls
    ``drain()`` when ``port`` is readable; ``close()``.

    ``index`` is the link's place on the command line (the ``--mavlink`` links in order, then
    ``--gcs``); ``flag`` names it in a configuration error; ``label`` in the log line of a new peer.
    ``counters`` (``frames_sent``) and ``refused`` are the vehicle's, shared by its links."""

    def __init__(self, cfg, url: str, *, index: int = 0, flag: str = "--mavlink", label: str = "arbiter",
                 counters: dict, refused: dict, log) -> None:
        self.cfg, self.url, self.index, self.flag, self.label = cfg, url, index, flag, label
        self._counters, self._refused, self._log = counters, refused, log
        self.conn = self.mav = self.port = self.reader = None
        self._tlog = None
        self._batch: list[bytes] | None = None  # frames waiting to go out as one datagram
        self._depth = 0  # of the batched() blocks entered
        #: the setpoints taken from this link, by their sender (system, component): stats ``links``
        self.setpoints: dict[tuple[int, int], int] = {}

    def open(self, tlog, table: dict, default) -> None:
        """Bind or connect, set up signing and the reader (``table``, ``default``: the vehicle's
        :class:`~arbiter.io.mavlink_reader.Handler` s); ConfigError with one line if impossible."""
        try:
            server, host, port = parse_udp_url(self.url)
            if server:
                probe_bind(host, port, self.url)
        except ConfigError as e:  # the io layer's text names --mavlink
            raise ConfigError(str(e).replace("--mavlink", self.flag, 1)) from None
        self.conn = conn = connect(self.cfg, self.url, self.flag)
        self.mav, self.port, self._tlog = conn.mav, conn.port, tlog
        # Answer the arbiter only (issue 14): udpout's destination, or in udpin the source of the
        # first valid frame, never pymavlink's udpin list of every address ever heard from.
        peer = peer_for(self.url, PEER_SILENCE)
        self._write = udp_sender(conn.port, peer)
        # Anyone's frames (no source), the setpoints read straight from their frames on an
        # unsigned link; only setpoints and commands must be authentic (the handlers ask), and
        # the arbiter is the source of the first authentic frame, whatever it is (its heartbeat).
        self.reader = FrameReader(conn.mav, peer, table, signed=self.cfg.signing_key is not None,
                                  refuse=self._refuse, authenticate=False, default=default, adopt="authentic",
                                  tlog=tlog, stamp=False)
        conn.write = self._frame

    def close(self) -> None:
        if self.conn is not None:
            with contextlib.suppress(OSError):
                self.conn.close()
            self.conn = None

    # ------------------------------------------------------------------ send

    def _frame(self, buf) -> None:
        """pymavlink writes exactly one frame per call: count and record it here."""
        self._counters["frames_sent"] += 1
        if self._tlog is not None:
            self._tlog.write(buf)
        if self._batch is None:
            return self._write(buf)
        self._batch.append(bytes(buf))
        if sum(map(len, self._batch)) >= MAX_DATAGRAM:
            self._flush()

    def batched(self) -> "Link":
        """``with link.batched():`` frames sent inside go out as one datagram (several if over
        MAX_DATAGRAM), as PX4 packs its MAVLink stream: a telemetry sample (and, in lockstep, the
        echo before it) is one sendto and one wake-up of the receiver, not four. Re-entrant: the
        outermost block sends. (The link is its own context manager: a generator's would cost
        more than the block's frames on every sample.)"""
        return self

    def __enter__(self) -> None:
        if self._batch is None:
            self._batch = []
        self._depth += 1

    def __exit__(self, *exc) -> None:
        self._depth -= 1
        if not self._depth:
            self._flush()
            self._batch = None

    def _flush(self) -> None:
        if self._batch:
            data = b"".join(self._batch)
            self._batch.clear()
            try:
                self._write(data)
            except OSError:
                self._refused[SOCKET_ERROR] += 1

    # ------------------------------------------------------------------ receive

    def drain(self) -> None:
        """Read the datagrams waiting (at most _DRAIN_LIMIT): the reader calls the handlers."""
        recvfrom, read, refused = self.port.recvfrom, self.reader.read, self._refused
        for _ in range(_DRAIN_LIMIT):
            try:
                data, addr = recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionRefusedError:  # an ICMP error of an earlier send: not a datagram
                continue
            except OSError:
                refused[SOCKET_ERROR] += 1
                return
            verdict = read(data, addr, time.monotonic(), None)
            if verdict == FOREIGN:
                refused[FOREIGN_SOURCE] += 1  # not parsed: O(1), nothing kept of it
            elif verdict == MOVED:
                self._log(f"MAVLink {self.label} at {addr[0]}:{addr[1]}"
                          + (f" (link {self.index}, {self.url})" if self.index else ""))

    def _refuse(self, reason: str, now: float, out) -> None:
        self._refused[reason] += 1

    def stats(self) -> dict:
        return {"mavlink": self.url, "frames_received": 0 if self.reader is None else self.reader.frames,
                "setpoints": {f"{s}/{c}": n for (s, c), n in sorted(self.setpoints.items())}}


class Senders:
    """Who sends the setpoints a vehicle takes (addressed to it, authentic): counted per link
    and sender (stats ``links``), and a log line each time the sender changes (the first, a
    standby arbiter taking over, or two arbiters alternating), naming the link's index and URL
    and the sender's system and component. The .tlog has every setpoint frame with its sender."""

    def __init__(self, log) -> None:
        self._log = log
        self.last: tuple | None = None  # (link index, system, component)

    def took(self, link: Link, system: int, component: int) -> None:
        key = (system, component)
        link.setpoints[key] = link.setpoints.get(key, 0) + 1
        if self.last is None or self.last[0] != link.index or self.last[1:] != key:
            self.last = (link.index, system, component)
            self._log(f"setpoints from link {link.index} ({link.url}): system {system}, component {component}")


def open_tlog(path: str) -> TlogWriter:
    try:
        return TlogWriter(path)
    except OSError as e:
        raise ConfigError(f"--tlog {path!r}: cannot write: {e.strerror or e}") from None


def connect(cfg, url: str, flag: str = "--mavlink"):
    """pymavlink's connection for ``url``, signing set up; ConfigError with one line."""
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
