"""Recordings: their format, the writer and the reader (replay is :mod:`arbiter.service.replay`).

A recording is a directory:

- ``events.jsonl``: line 1 a :class:`Header` (format, config, the scenario's TOML text, the
  sender id, and the tables the core was built with: :mod:`arbiter.core.computed`), then one
  :class:`Record` per event the core consumed: the event, the actions it caused, and what the
  core computed meanwhile that no fixed formula gives alike on every machine (an adaptive
  re-solve, the learner's draw, a reset's x_1), as JSON (msgspec: floats round-trip exactly,
  bytes as base64). Each line is flushed, so a crash or kill -9 loses at most the line being
  written;
- ``mavlink.tlog``: every MAVLink frame sent and received (see :mod:`arbiter.io.tlog`).

:func:`read` gives the header and the records; a recording whose last line was cut by a crash
reads up to that line.
"""

from __future__ import annotations

from pathlib import Path

import msgspec

from ..core.computed import Computed
from ..core.config import ADDED_FIELDS, RETIRED_FIELDS, ArbiterConfig
from ..core.events import Action, Event

FORMAT = "flipteam-recording"
#: 2: the tables and draws the core used are recorded (``Header.computed``, ``Record.computed``).
#: Version 1 is still read (its header), but not replayed: it carried no tables, and the core's
#: arithmetic was then the machine's.
VERSION = 2
READABLE = (1, 2)
EVENTS = "events.jsonl"
TLOG = "mavlink.tlog"


class RecordingError(ValueError):
    """A recording that cannot be written or read; one line naming the file."""


class Header(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    format: str
    version: int
    config: ArbiterConfig
    scenario_label: str
    scenario_text: str
    sender: str
    started: float  # unix time
    argv: list[str] = []
    computed: list[Computed] = []  # the tables the core was built with, in the order it asked


class Record(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True, omit_defaults=True):
    i: int
    event: Event
    actions: list[Action]
    computed: list[Computed] = []  # what the core computed while it handled the event


_encoder = msgspec.json.Encoder()
_header_decoder = msgspec.json.Decoder(Header)
_record_decoder = msgspec.json.Decoder(Record)


def prepare(directory: str | Path) -> Path:
    """Create the recording directory; refuse one that already holds a recording (never
    overwrite a recording)."""
    d = Path(directory)
    if (d / EVENTS).exists():
        raise RecordingError(f"{d}: already holds a recording ({EVENTS}); choose another directory")
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RecordingError(f"{d}: cannot create the recording directory: {exc.strerror}") from None
    return d


def header(core, label: str, text: str, started: float, argv=()) -> Header:
    """The header of a recording of ``core`` (an :class:`arbiter.core.arbitration.Arbiter`), from
    the scenario's ``label`` and TOML ``text``:
    with the tables the core was built with (taken from ``core.compute``)."""
    return Header(format=FORMAT, version=VERSION, config=core.config, scenario_label=label, scenario_text=text,
                  sender=core.outbox.sender, started=started, argv=list(argv), computed=core.compute.take())


class EventLog:
    """Writes ``events.jsonl``: the header, then one flushed line per event (:meth:`write`: the
    event, its actions, and what the core computed meanwhile, ``core.compute.take()``)."""

    def __init__(self, directory: str | Path, header: Header):
        self.path = Path(directory) / EVENTS
        try:
            self._f = open(self.path, "xb")
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot create: {exc.strerror}") from None
        self.records = 0
        self._write(header)

    def _write(self, obj) -> None:
        self._f.write(_encoder.encode(obj) + b"\n")
        self._f.flush()

    def write(self, event: Event, actions: list[Action], computed: list[Computed] = ()) -> None:
        self._write(Record(i=self.records, event=event, actions=actions, computed=list(computed)))
        self.records += 1

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()


def _decode_header(line: bytes) -> Header:
    """The header, strict, read as the version that wrote it ran: a configuration field that an
    older version wrote and this one retired (:data:`arbiter.core.config.RETIRED_FIELDS`) is
    dropped, and one added since (:data:`arbiter.core.config.ADDED_FIELDS`) that it lacks takes
    the value of the code before it, so that old recordings replay."""
    doc = msgspec.json.decode(line)
    config = doc.get("config") if isinstance(doc, dict) else None
    if not isinstance(config, dict):
        return _header_decoder.decode(line)  # no configuration: the strict decoder says what is wrong
    doc["config"] = {**{name: value for name, value in ADDED_FIELDS.items() if name not in config},
                     **{name: value for name, value in config.items() if name not in RETIRED_FIELDS}}
    return msgspec.convert(doc, Header)


def read(directory: str | Path) -> tuple[Header, list[Record], str | None]:
    """The header, the records, and a note if the last line was cut short (a crash)."""
    path = Path(directory) / EVENTS
    if Path(directory).is_file():
        raise RecordingError(f"{directory}: is a file; give the recording directory")
    try:
        lines = path.read_bytes().split(b"\n")
    except FileNotFoundError:
        raise RecordingError(f"{directory}: no recording here ({EVENTS} not found)") from None
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read: {exc.strerror}") from None
    if not lines[0]:
        raise RecordingError(f"{path}: empty")
    try:
        header = _decode_header(lines[0])
    except (msgspec.DecodeError, msgspec.ValidationError) as exc:
        raise RecordingError(f"{path}:1: not a recording header: {exc}") from None
    if header.format != FORMAT or header.version not in READABLE:
        raise RecordingError(f"{path}:1: format {header.format!r} version {header.version}, "
                             f"this build reads {FORMAT!r} versions {', '.join(map(str, READABLE))}")
    records, cut = [], None
    body = lines[1:]
    if body and body[-1] == b"":
        body = body[:-1]
    for n, line in enumerate(body, start=2):
        try:
            rec = _record_decoder.decode(line)
        except (msgspec.DecodeError, msgspec.ValidationError) as exc:
            if n == len(body) + 1:  # only the last line may be cut short by a crash
                cut = f"line {n} is incomplete (the recorder was stopped while writing it); replayed up to line {n - 1}"
                break
            raise RecordingError(f"{path}:{n}: corrupt record: {exc}") from None
        if rec.i != n - 2:
            raise RecordingError(f"{path}:{n}: record {rec.i} where {n - 2} was expected (lines lost or reordered)")
        records.append(rec)
    return header, records, cut


