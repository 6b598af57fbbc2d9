"""One MAVLink 2 frame reader for both ends of the link (issue 24): the arbiter's
:class:`~arbiter.io.mavlink_link.MavlinkLink` and plant_sim's vehicle.

Sans-I/O, as h11 is for HTTP: :meth:`FrameReader.read` takes one datagram and the address it
came from, and gives the verdicts and the messages; the ends keep their sockets and their own
reactions (the arbiter's events, the vehicle's autopilot). What it does, in this order:

- **the address**: a datagram from anyone but the :class:`~.mavlink.Peer` (while the peer talks)
  is ``foreign-source``, not parsed (O(1), nothing kept of it); the peer is the source of the
  first datagram holding a valid frame, moved only after its silence;
- **the frames**, found by their headers (:func:`~.mavlink.frame_spans`), in order. A frame of a
  message with a :class:`~.mavlink.FrameCodec` in the end's table is read straight from the
  datagram on an unsigned link (the fast path of every control step: LOCAL_POSITION_NED at the
  arbiter, the setpoint at the vehicle); every other frame, and every datagram that does not split
  into whole frames, is decoded by pymavlink (``bad-frame``, ``parse-error``, ``truncated``);
  an end without a ``default`` handler records the frames of the ids it has no handler for
  undecoded (``passed``);
- **the source** (with ``source``): a frame of another system is ``foreign-system``, of another
  component of ours skipped;
- **the signature** (on a signed link): a frame without one is ``unsigned``, with one that fails
  (wrong key, tampered, replayed) ``bad-signature``: refused before its handler when
  ``authenticate`` (the arbiter: every frame of the vehicle), else asked by the handler
  (:meth:`FrameReader.verdict`; the vehicle: its setpoints and commands);
- **the handler** of the message's id (:class:`Handler`, the end's table): a new message is one
  entry (issue 25 adds the autopilot's commands, modes and parameters this way).

Refusals go to the end's ``refuse(reason, now, out)``; the reasons are :data:`REASONS`, the
same at both ends (the arbiter's ``refused`` counts them as ``mavlink/<reason>``, the vehicle's
stats as ``refused``).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

from .mavlink import PARSE_ERRORS, FrameCodec, Peer, frame_spans, mavlink, parse_datagram

#: why a MAVLink input is refused, at both ends (docs/wire.md, "Validation")
BAD_FRAME = "bad-frame"  # undecodable bytes (pymavlink's BAD_DATA: bad CRC, unknown magic ...)
PARSE_ERROR = "parse-error"  # the parser, or a decoded frame's handler, raised
TRUNCATED = "truncated"  # a datagram's unparsed tail (on UDP never the start of the next one)
UNSIGNED = "unsigned"  # no signature on a signed link
BAD_SIGNATURE = "bad-signature"  # a signature that fails: wrong key, tampered, replayed
FOREIGN_SOURCE = "foreign-source"  # a datagram from an address other than the peer's, unread
FOREIGN_SYSTEM = "foreign-system"  # a frame of another system than the expected source
SOCKET_ERROR = "socket-error"  # the socket's read failed
REASONS = (BAD_FRAME, PARSE_ERROR, TRUNCATED, UNSIGNED, BAD_SIGNATURE, FOREIGN_SOURCE, FOREIGN_SYSTEM, SOCKET_ERROR)

#: :meth:`FrameReader.read`'s verdict on a datagram: from a stranger (not parsed); read, with no
#: valid frame; valid, from the peer; valid, from a new address, which is the peer's now
FOREIGN, READ, VALID, MOVED = range(4)

_HANDLER_ERRORS = PARSE_ERRORS + (AttributeError,)  # a decoded frame with unexpected content


class Handler(NamedTuple):
    """What an end does with one message id. ``message(m, now, out)`` takes the frame decoded
    by pymavlink; with a ``codec``, ``fields(system, component, values, now, out)`` takes it read
    straight from the frame on an unsigned link (``values`` in the wire's order,
    :meth:`~.mavlink.FrameCodec.wire_index`). Each returns True if it accepted the frame (an end
    whose peer is the source of an *accepted* frame: ``adopt="accepted"``)."""

    message: Callable
    codec: FrameCodec | None = None
    fields: Callable | None = None


class FrameReader:
    """The verdicts and messages of the datagrams of one link (module docstring).

    ``mav``: the link's pymavlink parser (signing set up if ``signed``). ``table``: message id ->
    :class:`Handler`; ``default``: the handler of the other decoded ids, or None to pass their
    frames undecoded. ``source``: (system, component) whose frames are read, or None for
    anyone's. ``authenticate``: refuse every frame that is not authentic before its handler.
    ``adopt``: a datagram is valid (it names the peer) if a handler ``"accepted"`` one of its
    frames, or if one of them was ``"authentic"`` (decoded, signed where signing is on).
    ``tlog``: every frame read (decoded or passed) is recorded there, stamped with ``now`` if
    ``stamp`` (else the writer's clock) and flushed once per datagram.

    ``frames`` counts the frames read (decoded, or read by their codec, whatever their verdict
    after), ``passed`` those recorded undecoded."""

    def __init__(self, mav, peer: Peer, table: dict, *, signed: bool, refuse: Callable, source=None,
                 authenticate: bool = True, default: Handler | None = None, adopt: str = "accepted",
                 tlog=None, stamp: bool = True):
        if adopt not in ("accepted", "authentic"):
            raise ValueError(f"adopt: 'accepted' or 'authentic', got {adopt!r}")
        self.mav, self.peer, self.table, self.default = mav, peer, dict(table), default
        self.signed, self.refuse, self.source, self.authenticate = signed, refuse, source, authenticate
        self.authentic_adopts = adopt == "authentic"
        self.tlog, self.stamp = tlog, stamp
        system_id, component_id = (None, None) if source is None else source
        # the frames read straight from the datagram (an unsigned link): id -> (codec, fields handler)
        codecs = {} if signed else {i: (h.codec, h.fields) for i, h in self.table.items() if h.codec is not None}
        self._read = (codecs, self.table, default, system_id, component_id, self.authentic_adopts, tlog, stamp)
        self.previous = None  # after MOVED: the peer's address before (None for the first)
        self._layout: tuple | None = None  # the last datagram's spans, and the header bytes they rest on
        self.frames = 0
        self.passed = 0

    def read(self, data: bytes, addr: tuple, now: float, out: list) -> int:
        """FOREIGN, READ, VALID or MOVED (module constants) for the datagram ``data`` from
        ``addr``; its messages' and refusals' results onto ``out`` (the handlers' and
        ``refuse``'s). Every frame is judged and handled, in order (a reset's ACK comes before
        the next sample)."""
        peer = self.peer
        known = addr == peer.address
        if not known and not peer.candidate(now):  # the peer talks, or spoke within its silence
            return FOREIGN
        spans = self.spans(data)
        valid = False
        if spans is None:  # not whole frames: pymavlink sorts the bytes out
            valid = self._decode(data, now, out)
            spans = ()
        codecs, table, default, system_id, component_id, adopts, tlog, stamp = self._read
        if tlog is None and (layout := self._layout) is not None and spans is layout[1]:
            self.passed += layout[4]  # the frames this end does not use, counted at once (nothing to record)
            spans = layout[3]
        for msgid, start, end in spans:
            if (read := codecs.get(msgid)) is not None and (got := read[0].read_span(data, start, end)) is not None:
                self.frames += 1  # its CRC checked, and the link is unsigned: authentic
                if tlog is not None:
                    tlog.write(data[start:end], now if stamp else None, flush=False)
                system, component, values = got
                if system_id is not None and (system != system_id or component != component_id):
                    self._stranger(system, now, out)
                    continue
                try:
                    if read[1](system, component, values, now, out) or adopts:
                        valid = True
                except _HANDLER_ERRORS:
                    self.refuse(PARSE_ERROR, now, out)
                    valid = valid or adopts
            elif default is not None or msgid in table:
                if self._decode(data[start:end], now, out):
                    valid = True
            else:  # not used by this end: recorded as received, not decoded
                self.passed += 1
                if tlog is not None:
                    tlog.write(data[start:end], now if stamp else None, flush=False)
        if tlog is not None:
            tlog.flush()  # the datagram's frames in one write
        if not valid:
            return READ
        if known:
            peer.heard = now
            return VALID
        self.previous = peer.heard_from(addr, now)
        return MOVED

    def spans(self, data: bytes) -> list | None:
        """:func:`~.mavlink.frame_spans` of ``data``. A vehicle sends the same messages in each
        datagram: when this one is as long as the last and has, at each of the last's frame starts,
        the same magic, length and incompat bytes and the same message id, the walk over its
        headers would find the same frames, and the last's spans are given (a third of the walk's
        bytecodes, issue 27). Those bytes are all the walk reads; a datagram with a MAVLink 1 frame
        is walked each time."""
        layout = self._layout
        if layout is not None and layout[0] == len(data):
            for start, head, at, msgid in layout[2]:
                if data[start:at] != head or data[start + 7:start + 10] != msgid:
                    break
            else:
                return layout[1]
        spans = frame_spans(data)
        if spans is None or any(data[s] != 0xFD for _, s, _ in spans):
            self._layout = None
            return spans
        table, default = self._read[1], self._read[2]
        used = [span for span in spans if default is not None or span[0] in table]  # the rest: counted only
        self._layout = (len(data), spans, [(s, data[s:s + 3], s + 3, data[s + 7:s + 10]) for _, s, _ in spans],
                        used, len(spans) - len(used))
        return spans

    def verdict(self, m) -> str | None:
        """None if the decoded frame ``m`` is authentic (an unsigned link, or its signature
        checked), else why not: UNSIGNED or BAD_SIGNATURE."""
        if not self.signed or m.get_signed():
            return None
        return BAD_SIGNATURE if m.get_header().incompat_flags & mavlink.MAVLINK_IFLAG_SIGNED else UNSIGNED

    def _stranger(self, system: int, now: float, out: list) -> None:
        """A frame not of the source: another system's is refused, another component's skipped
        (a camera, a GCS relay ... of our system: not ours to judge)."""
        if system != self.source[0]:
            self.refuse(FOREIGN_SYSTEM, now, out)

    def _decode(self, data: bytes, now: float, out: list) -> bool:
        """The frames in ``data`` decoded by pymavlink, judged and handled; True if one was valid."""
        messages, errors, truncated = parse_datagram(self.mav, data)
        refuse = self.refuse
        for _ in range(errors):
            refuse(PARSE_ERROR, now, out)
        for _ in range(truncated):
            refuse(TRUNCATED, now, out)
        valid = False
        for m in messages:
            try:
                valid |= self._message(m, now, out)
            except _HANDLER_ERRORS:
                refuse(PARSE_ERROR, now, out)
        return valid

    def _message(self, m, now: float, out: list) -> bool:
        if m.get_type() == "BAD_DATA":
            self.refuse(BAD_FRAME, now, out)
            return False
        self.frames += 1
        if self.tlog is not None:
            self.tlog.write(m.get_msgbuf(), now if self.stamp else None, flush=False)
        source = self.source
        if source is not None and (m.get_srcSystem(), m.get_srcComponent()) != source:
            self._stranger(m.get_srcSystem(), now, out)
            return False
        verdict = self.verdict(m)
        if verdict is not None and self.authenticate:
            self.refuse(verdict, now, out)
            return False
        authentic = self.authentic_adopts and verdict is None
        handler = self.table.get(m.get_msgId(), self.default)
        if handler is None:
            return authentic
        try:
            return bool(handler.message(m, now, out)) or authentic
        except _HANDLER_ERRORS:
            self.refuse(PARSE_ERROR, now, out)
            return authentic
