"""``flipteam replay DIR``: feed a recording back into the core and check it reproduces every
decision, forwarded setpoint and publication bit for bit.

Exit status: 0 identical; 1 a difference (the first one is reported); 2 not a readable recording.
"""

from __future__ import annotations

import argparse
import sys

PROG = "flipteam replay"


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise SystemExit(_fail(message))


def _fail(message: str) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    from ..core.arbitration import ConfigurationError
    from ..flipteam.model import ModelError
    from ..io.recording import RecordingError, replay

    ap = _Parser(prog=PROG, description="Replay a recording (flipteam arbiter --record DIR) through the "
                                        "arbitration core and compare every action with the recorded one.")
    ap.add_argument("directory", metavar="DIR")
    ap.add_argument("--quiet", action="store_true", help="print only a difference or an error")
    try:
        args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    try:
        result = replay(args.directory)
    except (RecordingError, ModelError, ConfigurationError) as exc:
        return _fail(str(exc).splitlines()[0])
    if result.cut and not args.quiet:
        print(f"{PROG}: note: {result.cut}", file=sys.stderr)
    if result.difference is not None:
        print(f"{PROG}: DIFFERENT at {result.difference}", file=sys.stderr)
        return 1
    if not args.quiet:
        print(f"{PROG}: identical: {result.records} events, {result.actions} actions reproduced bit for bit "
              f"in {result.seconds:.2f} s")
    return 0
