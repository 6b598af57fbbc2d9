"""``python -m arbiter.tools.health``: a health probe over Zenoh, for container healthchecks.

A process being alive says little: what matters is that the router admits sessions, that the
arbiter and the operator hold their liveliness tokens (``flipteam/<vehicle>/arbiter/alive``,
``.../operator/alive``), and that telemetry flows (the arbiter publishes ``.../state``). The probe
opens a client session to ``--connect``, then checks each ``--alive KEY`` has a token and each
``--sample KEY`` receives a put within ``--within`` seconds. It imports neither numpy nor the
mathematics (starts in ~0.1 s), so a fleet's healthchecks stay cheap.

Exit status: 0 healthy; 1 unhealthy, with one line on stderr saying which check failed; 2 bad flags.
"""

from __future__ import annotations

import argparse
import queue
import sys
import time

from ..io.cli import ConfigError, OneLineParser

PROG = "flipteam health"


def build_parser() -> argparse.ArgumentParser:
    ap = OneLineParser(prog=PROG, description="Exit 0 if a Zenoh router admits a session and the named "
                                        "liveliness tokens and samples are there.")
    ap.add_argument("--connect", action="append", required=True, metavar="ENDPOINT",
                    help="router endpoint(s) to open a client session to")
    ap.add_argument("--auth-file", metavar="FILE", help="user:password file, when the router checks credentials")
    ap.add_argument("--alive", action="append", default=[], metavar="KEY",
                    help="a liveliness token that must exist, e.g. flipteam/v1/arbiter/alive (repeatable)")
    ap.add_argument("--sample", action="append", default=[], metavar="KEY",
                    help="a key expression that must receive a put within --within s (repeatable)")
    ap.add_argument("--within", type=float, default=3.0, metavar="S",
                    help="how long to wait for each token or sample (default 3 s)")
    return ap


def probe(connect, *, alive=(), sample=(), within=3.0, auth_file=None) -> str | None:
    """``None`` if healthy, else a one-line reason. Raises ZenohSetupError for a bad configuration."""
    from ..io.zenoh_session import ZenohOptions, ZenohSetupError, session

    opts = ZenohOptions(mode="client", connect=tuple(connect), auth_file=auth_file)
    try:
        with session(opts) as s:
            for key in alive:
                if not any(r.ok is not None for r in s.liveliness().get(key, timeout=within)):
                    return f"no liveliness token {key}"
            for key in sample:
                q: queue.Queue = queue.Queue()
                sub = s.declare_subscriber(key, q.put)
                try:
                    q.get(timeout=within)
                except queue.Empty:
                    return f"no sample on {key} within {within:g} s"
                finally:
                    sub.undeclare()
    except ZenohSetupError as exc:
        if "cannot connect" in str(exc):
            return str(exc)
        raise
    return None


def main(argv: list[str] | None = None) -> int:
    """Run the probe; returns the exit status (0 healthy, 1 unhealthy, 2 bad flags)."""
    from ..io.zenoh_session import ZenohSetupError

    argv = sys.argv[1:] if argv is None else list(argv)
    if any(a in ("-h", "--help") for a in argv):
        build_parser().print_help()
        return 0
    t0 = time.monotonic()
    try:
        args = build_parser().parse_args(argv)
        if not args.within > 0:
            raise ConfigError("--within: must be > 0")
        reason = probe(args.connect, alive=args.alive, sample=args.sample, within=args.within,
                       auth_file=args.auth_file)
    except (ConfigError, ZenohSetupError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    if reason is not None:
        print(f"{PROG}: unhealthy: {reason}", file=sys.stderr)
        return 1
    print(f"{PROG}: healthy ({(time.monotonic() - t0) * 1000:.0f} ms)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
