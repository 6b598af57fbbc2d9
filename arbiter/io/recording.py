"""Recordings and replay.

A recording is a directory:

- ``events.jsonl``: line 1 a :class:`Header` (format, config, the scenario's TOML text, the
  sender id), then one :class:`Record` per event the core consumed: the event and the actions it
  caused, as JSON (msgspec: floats round-trip exactly, bytes as base64). Each line is flushed, so
  a crash or kill -9 loses at most the line being written;
- ``mavlink.tlog``: every MAVLink frame sent and received (see :mod:`arbiter.io.tlog`).

:func:`replay` rebuilds the core from the header, feeds it the recorded events and compares what
it emits with the recorded actions, byte for byte: the same decisions, the same setpoints, the
same publications. A recording whose last line was cut by a crash replays up to that line.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import msgspec

from ..core.arbitration import Action, Arbiter, ArbiterConfig, Event
from ..core.config import ADDED_FIELDS, RETIRED_FIELDS
from ..flipteam.scenario import loads

FORMAT = "flipteam-recording"
VERSION = 1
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


class Record(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    i: int
    event: Event
    actions: list[Action]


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


class EventLog:
    """Writes ``events.jsonl``: the header, then one flushed line per event."""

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

    def write(self, event: Event, actions: list[Action]) -> None:
        self._write(Record(i=self.records, event=event, actions=actions))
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
    if header.format != FORMAT or header.version != VERSION:
        raise RecordingError(f"{path}:1: format {header.format!r} version {header.version}, "
                             f"this build reads {FORMAT!r} version {VERSION}")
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


def build_core(header: Header) -> Arbiter:
    return Arbiter(loads(header.scenario_label, header.scenario_text), header.config, header.sender)


@dataclass
class ReplayResult:
    records: int
    actions: int
    difference: str | None  # None: identical
    cut: str | None
    seconds: float


def _describe(action) -> str:
    text = _encoder.encode(action).decode()
    return text if len(text) <= 400 else text[:400] + "..."


def replay(directory: str | Path) -> ReplayResult:
    """Feed the recording back into a fresh core; compare every action byte for byte."""
    header, records, cut = read(directory)
    core = build_core(header)
    t0 = time.perf_counter()
    n_actions = 0
    for rec in records:
        got = core.handle(rec.event)
        want = rec.actions
        for j in range(max(len(got), len(want))):
            g = _encoder.encode(got[j]) if j < len(got) else None
            w = _encoder.encode(want[j]) if j < len(want) else None
            if g != w:
                line = rec.i + 2
                diff = (f"record {rec.i} (line {line}, event {rec.event.__struct_config__.tag}), action {j}: "
                        f"recorded {_describe(want[j]) if w is not None else 'nothing'}; "
                        f"replay gave {_describe(got[j]) if g is not None else 'nothing'}")
                return ReplayResult(rec.i, n_actions, diff, cut, time.perf_counter() - t0)
            n_actions += 1
    return ReplayResult(len(records), n_actions, None, cut, time.perf_counter() - t0)
