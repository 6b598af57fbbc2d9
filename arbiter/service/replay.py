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

``flipteam replay A B ...``: each recording replays on its own, then :func:`join` reads them as
one episode stream (a crashed active arbiter's and its standby's, issue 27): every step sent by one
arbiter only, the episodes closed once each and in order.

Exit status: 0 identical; 1 a difference (the first one is reported), or recordings that are not
one stream; 2 not a readable recording.
"""

from __future__ import annotations

import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import msgspec

from ..core.computed import Recorded, Unrecorded
from ..core.events import Note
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


#: the core's Note of an episode closed (arbiter.core.step.episode_line)
EPISODE_LINE = re.compile(r"episode \d+(/\d+)?: J = ")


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
    # A recording made before the core said each episode's line (issue 24: a Note after the episode's
    # summary) holds none of them: the replay's are left out of the comparison, nothing else is.
    said = any(type(a) is Note and EPISODE_LINE.match(a.text) for rec in records for a in rec.actions)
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
        if not said:
            got = [a for a in got if not (type(a) is Note and EPISODE_LINE.match(a.text))]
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



@dataclass
class Joined:
    """The recordings read as one stream: ``episodes`` closed (number, recording index), ``steps``
    sent (episode, k, recording index) in time order, the ``takeovers`` (index in steps where
    the sender changed), ``gaps`` (steps of the stream no recording sent) and ``problem``."""

    episodes: list[tuple[int, int]]
    steps: list[tuple[int, int, int]]
    takeovers: list[int]
    gaps: int
    problem: str | None


def join(directories) -> Joined:
    """The recordings of the arbiters of one vehicle, as one episode stream (see :class:`Joined`)."""
    from ..core.events import Forward, Publish
    from ..wire import protocol as P

    sent, closed = [], []
    for i, d in enumerate(directories):
        _, records, _ = read(d)
        for rec in records:
            for a in rec.actions:
                if isinstance(a, Forward) and not a.resend:
                    sent.append((rec.event.now, a.episode, a.k, i))
                elif isinstance(a, Publish) and a.key.endswith("/episode"):
                    closed.append((P.decode(a.payload).episode, i))
    sent.sort()
    steps = [(e, k, i) for _, e, k, i in sent]
    takeovers = [j for j in range(1, len(steps)) if steps[j][2] != steps[j - 1][2]]
    problem, seen, gaps = None, {}, 0
    for e, k, i in steps:
        if (e, k) in seen and seen[(e, k)] != i:
            problem = f"step {k} of episode {e} sent by {directories[seen[(e, k)]]} and by {directories[i]}"
            break
        seen[(e, k)] = i
    for (e1, k1, _), (e2, k2, _) in zip(steps, steps[1:]):
        if problem is None and (e2, k2) < (e1, k1):
            problem = f"the steps go back from {e1}.{k1} to {e2}.{k2}"
        gaps += k2 - k1 - 1 if e2 == e1 else k2 - 1  # (a new episode starts at step 1)
    numbers = sorted(e for e, _ in closed)
    if problem is None and len(numbers) != len(set(numbers)):
        problem = f"an episode closed twice: {sorted(e for e in numbers if numbers.count(e) > 1)[0]}"
    if problem is None and numbers and numbers != list(range(numbers[0], numbers[0] + len(numbers))):
        problem = f"the episodes closed are not consecutive: {numbers}"
    return Joined(sorted(closed), steps, takeovers, gaps, problem)


def build_parser() -> OneLineParser:
    ap = OneLineParser(prog=PROG, description="Replay a recording (flipteam arbiter --record DIR) through the "
                                              "arbitration core and compare every action with the recorded one.")
    ap.add_argument("directory", metavar="DIR", nargs="+",
                    help="a recording; several: the arbiters of one vehicle (active, then standby ...), "
                         "each replayed, then read as one episode stream")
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
    for directory in args.directory:
        result = replay(directory, fresh=not args.no_fresh)
        name = f"{directory}: " if len(args.directory) > 1 else ""
        if result.cut and not args.quiet:
            print(f"{PROG}: note: {name}{result.cut}", file=sys.stderr)
        for kind, text in (result.fresh or {}).items() if not args.quiet else ():
            print(f"{PROG}: note: {name}a fresh solve on this machine, {kind}: {text}", file=sys.stderr)
        if result.difference is not None:
            print(f"{PROG}: DIFFERENT at {name}{result.difference}", file=sys.stderr)
            return 1
        if not args.quiet:
            print(f"{PROG}: {name}identical: {result.records} events, {result.actions} actions reproduced bit for "
                  f"bit in {result.seconds:.2f} s")
    if len(args.directory) == 1:
        return 0
    j = join(args.directory)
    if j.problem is not None:
        print(f"{PROG}: NOT ONE STREAM: {j.problem}", file=sys.stderr)
        return 1
    if not args.quiet:
        first, last = (j.steps[0], j.steps[-1]) if j.steps else ((0, 0, 0), (0, 0, 0))
        by = ", ".join(f"{args.directory[i]} {sum(1 for *_, r in j.steps if r == i)}" for i in range(len(args.directory)))
        print(f"{PROG}: one episode stream: steps {first[0]}.{first[1]} to {last[0]}.{last[1]}, each sent once "
              f"({by}), {len(j.takeovers)} takeovers, {j.gaps} steps not sent; episodes closed "
              f"{[e for e, _ in j.episodes]}")
    return 0
