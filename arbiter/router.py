"""``flipteam router``: a Zenoh router as a Python process (eclipse-zenoh, ``mode: "router"``).

No zenohd binary is on PyPI or Debian, so the deployment's router is this: one session in router
mode that listens on the given endpoints, optionally connects to routers on other machines, and
routes between every client and peer attached to it (``flipteam/<vehicle>/**`` for each vehicle).
Optionally it authenticates sessions against a dictionary file (``--users``, ``user:password``
lines) and applies zenoh's ``access_control`` from a JSON file (``--acl``).

Exit status: 0 after SIGINT/SIGTERM or ``--duration``; 2 for a bad flag, a bad endpoint, an
unreadable users/ACL file or a busy listen port, reported as one line on stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time

from .cliutil import ConfigError, OneLineParser
from .signals import StopOnSignals
from .zenoh_session import split_endpoints

PROG = "flipteam router"
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def build_parser() -> argparse.ArgumentParser:
    ap = OneLineParser(prog=PROG, description="A Zenoh router: the meeting point of arbiters, operators and "
                                        "other routers.")
    ap.add_argument("--listen", action="append", metavar="ENDPOINT",
                    help=f"endpoint to listen on, repeatable or comma-separated (default {DEFAULT_LISTEN}; "
                         f"tcp/0.0.0.0:7447 in a container)")
    ap.add_argument("--connect", action="append", metavar="ENDPOINT",
                    help="router on another machine to connect to, repeatable or comma-separated; "
                         "retried in the background until it comes up")
    ap.add_argument("--users", metavar="FILE",
                    help="zenoh dictionary file (user:password lines): only sessions presenting one of "
                         "these credentials are admitted")
    ap.add_argument("--acl", metavar="FILE",
                    help="JSON file holding zenoh's access_control object (enabled, default_permission, "
                         "rules, subjects, policies)")
    ap.add_argument("--lease-ms", type=int, metavar="MS", help="Zenoh transport lease (default 10000)")
    ap.add_argument("--duration", type=float, metavar="S", help="exit 0 after S seconds (default: run until signalled)")
    ap.add_argument("--quiet", action="store_true", help="print nothing but errors")
    return ap


def _read_acl(path: str) -> dict:
    """The ``access_control`` object from a JSON file; a one-line error for anything else."""
    try:
        with open(path, encoding="utf-8") as f:
            acl = json.load(f)
    except OSError as exc:
        raise ConfigError(f"--acl {path}: cannot read ({exc.strerror or exc.__class__.__name__})") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise ConfigError(f"--acl {path}: not JSON ({str(exc).splitlines()[0]})") from None
    if not isinstance(acl, dict):
        raise ConfigError(f"--acl {path}: expected a JSON object (zenoh's access_control)")
    return acl


def _options(argv):
    """Parse and validate; return ``(ZenohOptions, duration, quiet)`` or raise ConfigError."""
    from .zenoh_session import ZenohOptions, ZenohSetupError

    args = build_parser().parse_args(argv)
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration >= 0):
        raise ConfigError("--duration: must be a finite number >= 0")
    extra = {"access_control": _read_acl(args.acl)} if args.acl is not None else {}
    try:
        opts = ZenohOptions(mode="router", listen=tuple(split_endpoints(args.listen) or [DEFAULT_LISTEN]),
                            connect=tuple(split_endpoints(args.connect)), lease_ms=args.lease_ms,
                            auth_dictionary_file=args.users, extra=extra)
    except ZenohSetupError as exc:
        raise ConfigError(str(exc)) from None
    return opts, args.duration, args.quiet


def _wait(stop: threading.Event, duration: float | None) -> None:
    """Until ``stop`` or ``duration`` s, in short waits: when numpy's BLAS threads predate the
    signal mask (``flipteam`` imports numpy first), a signal can land on one of them, and only
    the Python-level handler, which runs between two waits of the main thread, sees it."""
    t_end = None if duration is None else time.monotonic() + duration
    while not stop.is_set():
        left = 0.1 if t_end is None else min(0.1, t_end - time.monotonic())
        if left <= 0:
            return
        stop.wait(left)


def main(argv: list[str] | None = None) -> int:
    """``flipteam router [options]``; returns the exit status."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if any(a in ("-h", "--help") for a in argv):
        build_parser().print_help()
        return 0
    stop = threading.Event()
    with StopOnSignals(stop):  # before any Zenoh thread exists
        from .zenoh_session import ZenohSetupError, close_session, open_session

        try:
            opts, duration, quiet = _options(argv)
            s = open_session(opts)
        except (ConfigError, ZenohSetupError) as exc:
            print(f"{PROG}: error: {exc}", file=sys.stderr)
            return 2
        t0 = time.monotonic()
        try:
            if not quiet:
                print(f"{PROG}: {s.zid()} listening on {', '.join(opts.listen)}"
                      + (f", connecting to {', '.join(opts.connect)}" if opts.connect else "")
                      + (" (authenticated)" if opts.auth_dictionary_file else ""), file=sys.stderr, flush=True)
            _wait(stop, duration)
        finally:
            close_session(s)
    if not quiet:
        print(f"{PROG}: stopped after {time.monotonic() - t0:.1f} s", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
