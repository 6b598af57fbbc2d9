"""``flipteam replay DIR``: feed a recording back into the core and check it reproduces every
decision, forwarded setpoint and publication bit for bit.

The core replays with the tables the recording carries, so the result holds on any machine.
Unless ``--no-fresh``, every table is also solved again on this machine and a note says, per
kind, whether the fresh solve is identical or by how many ulps it differs: a note, not a
failure (docs/arbiter.md, "Replay on any machine").

Exit status: 0 identical; 1 a difference (the first one is reported); 2 not a readable recording.
"""

from __future__ import annotations

import sys

from ..io.cli import OneLineParser, run_command

PROG = "flipteam replay"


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
    from ..io.recording import RecordingError

    # A recording that is not one (unreadable, bad model, bad config) is exit 2, like a bad flag.
    return run_command(PROG, build_parser, _main, argv, errors=(RecordingError, ModelError, ConfigurationError),
                       signals=False)


def _main(argv: list[str], stop) -> int:
    from ..io.recording import replay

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
