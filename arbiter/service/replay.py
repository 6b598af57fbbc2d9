"""``flipteam replay DIR``: feed a recording back into the core and check it reproduces every
decision, forwarded setpoint and publication bit for bit; and :func:`replay`, which does it.

:func:`replay` rebuilds the core from the header and its recorded tables (:func:`build_core`),
feeds it the recorded events (and each record's computations) and compares what it emits with
the recorded actions, byte for byte: the same decisions, the same setpoints, the same
publications, on any machine. A recording whose last line was cut by a crash replays up to it.

The core replays with the tables the recording carries, so the result holds on any machine.
Unless ``--no-fresh``, every table is also solved again on this machine and a note says, per
kind, whether the fresh solve is identical or by how many ulps it differs: a note, not a
failure (docs/arbiter.md, "Replay on any machine").

Exit status: 0 identical; 1 a difference (the first one is reported); 2 not a readable recording.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import msgspec

from ..core.computed import Recorded, Unrecorded
from ..io.cli import OneLineParser, run_command
from ..io.recording import EVENTS, VERSION, Header, RecordingError, read

PROG = "flipteam replay"
_encoder = msgspec.json.Encoder()


def build_core(header: Header, compute: Recorded):
    """The core of the recording, built with its recorded tables (``header.computed``)."""
    from ..core.arbitration import Arbiter  # here: `flipteam replay --help` loads no core (scipy)
    from ..flipteam.scenario import loads

    compute.load(header.computed)
    return Arbiter(loads(header.scenario_label, header.scenario_text), header.config, header.sender, compute)


@dataclass
class ReplayResult:
    records: int
    actions: int
    difference: str | None  # None: identical
    cut: str | None
    seconds: float
    fresh: dict[str, str] | None = None  # with fresh: per kind of table, how a fresh solve differs


def _describe(action) -> str:
    text = _encoder.encode(action).decode()
    return text if len(text) <= 400 else text[:400] + "..."


def replay(directory: str | Path, fresh: bool = False) -> ReplayResult:
    """Feed the recording back into a core built from its tables; compare every action byte for
    byte. ``fresh``: also solve every recorded table again here and say how it differs."""
    header, records, cut = read(directory)
    if header.version != VERSION:
        raise RecordingError(f"{Path(directory) / EVENTS}:1: version {header.version} recording: it holds no "
                             f"solved tables, and its arithmetic was the recording machine's (BLAS), so it "
                             f"cannot be replayed bit for bit; this build replays version {VERSION}")
    compute = Recorded(fresh=fresh)
    t0 = time.perf_counter()

    def result(n, actions, diff):
        report = {kind: d.text() for kind, d in compute.fresh.items()} if fresh else None
        return ReplayResult(n, actions, diff, cut, time.perf_counter() - t0, report)

    try:
        core = build_core(header, compute)
    except Unrecorded as exc:
        return result(0, 0, f"the header's tables: {exc}")
    if compute.left():
        return result(0, 0, f"the header holds {compute.left()} tables more than the core asked for")
    n_actions = 0
    for rec in records:
        compute.load(rec.computed)
        where = f"record {rec.i} (line {rec.i + 2}, event {rec.event.__struct_config__.tag})"
        try:
            got = core.handle(rec.event)
        except Unrecorded as exc:
            return result(rec.i, n_actions, f"{where}: {exc}")
        if compute.left():
            return result(rec.i, n_actions, f"{where}: the record holds {compute.left()} computations "
                                            f"the core did not ask for")
        want = rec.actions
        for j in range(max(len(got), len(want))):
            g = _encoder.encode(got[j]) if j < len(got) else None
            w = _encoder.encode(want[j]) if j < len(want) else None
            if g != w:
                diff = (f"{where}, action {j}: "
                        f"recorded {_describe(want[j]) if w is not None else 'nothing'}; "
                        f"replay gave {_describe(got[j]) if g is not None else 'nothing'}")
                return result(rec.i, n_actions, diff)
            n_actions += 1
    return result(len(records), n_actions, None)



def build_parser() -> OneLineParser:
    ap = OneLineParser(prog=PROG, description="Replay a recording (flipteam arbiter --record DIR) through the "
                                              "arbitration core and compare every action with the recorded one.")
    ap.add_argument("directory", metavar="DIR")
    ap.add_argument("--quiet", action="store_true", help="print only a difference or an error")
    ap.add_argument("--no-fresh", action="store_true",
                    help="do not solve the recorded tables again on this machine to compare them")
    return ap


def main(argv: list[str] | None = None) -> int:
    from ..core.arbitration import ConfigurationError
    from ..flipteam.model import ModelError
    # A recording that is not one (unreadable, bad model, bad config) is exit 2, like a bad flag.
    return run_command(PROG, build_parser, _main, argv, errors=(RecordingError, ModelError, ConfigurationError),
                       signals=False)


def _main(argv: list[str], stop) -> int:
    args = build_parser().parse_args(argv)
    result = replay(args.directory, fresh=not args.no_fresh)
    if result.cut and not args.quiet:
        print(f"{PROG}: note: {result.cut}", file=sys.stderr)
    for kind, text in (result.fresh or {}).items() if not args.quiet else ():
        print(f"{PROG}: note: a fresh solve on this machine, {kind}: {text}", file=sys.stderr)
    if result.difference is not None:
        print(f"{PROG}: DIFFERENT at {result.difference}", file=sys.stderr)
        return 1
    if not args.quiet:
        print(f"{PROG}: identical: {result.records} events, {result.actions} actions reproduced bit for bit "
              f"in {result.seconds:.2f} s")
    return 0
