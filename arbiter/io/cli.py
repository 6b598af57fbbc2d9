"""What every long-running ``flipteam`` subcommand's command line shares: errors as one line."""

from __future__ import annotations

import argparse
import math


class ConfigError(Exception):
    """A bad flag or configuration; the command prints ``<prog>: error: <message>`` and exits 2."""


def finite(text: str) -> float:
    """argparse type: a finite float (NaN and infinities are refused, as every field is)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return v


class OneLineParser(argparse.ArgumentParser):
    """argparse that raises :class:`ConfigError` instead of printing usage and exiting."""

    def error(self, message: str):
        raise ConfigError(message)


def add_transport_flag(ap) -> None:
    """The ``--no-lowlatency`` flag of every flipteam command that opens a Zenoh session
    (``ZenohOptions.lowlatency``; zenoh_session.LOWLATENCY says what it changes)."""
    ap.add_argument("--no-lowlatency", dest="lowlatency", action="store_false",
                    help="Zenoh's default batched transport with QoS, instead of the low-latency one")


def run_command(prog: str, build_parser, body, argv: list[str] | None, errors: tuple = ()) -> int:
    """The ``main()`` of a long-running command.

    ``-h``/``--help`` prints the help and returns 0 (before anything heavy is set up). Otherwise
    ``body(argv, stop)`` runs with SIGINT/SIGTERM setting ``stop``, blocked before any Zenoh
    thread exists (:class:`arbiter.signals.StopOnSignals`), and returns the exit status; a
    :class:`ConfigError`, or one of ``errors``, is printed as ``<prog>: error: <message>`` and
    returns 2."""
    import sys
    import threading

    from .signals import StopOnSignals

    argv = sys.argv[1:] if argv is None else list(argv)
    if any(a in ("-h", "--help") for a in argv):
        build_parser().print_help()
        return 0
    stop = threading.Event()
    with StopOnSignals(stop):
        try:
            return body(argv, stop)
        except (ConfigError, *errors) as exc:
            print(f"{prog}: error: {exc}", file=sys.stderr)
            return 2
