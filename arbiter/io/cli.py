"""The command-line toolkit of every ``flipteam`` command (and of plant_sim, operator_sim and the
test tools): argparse types, the Zenoh flags, the one usage error and the ``main()`` wrapper.

The promise it keeps: bad input ends in one line on stderr, ``<prog>: error: <message>``, and exit
status 2; never a usage block, never a traceback. It lives in ``arbiter.io`` (not in the service)
because plant_sim and operator_sim use it and may import only ``arbiter.flipteam``,
``arbiter.wire.protocol`` and ``arbiter.io``. It imports neither numpy nor zenoh at import: the
health probe must start fast.
"""

from __future__ import annotations

import argparse
import math
import sys


class ConfigError(ValueError):
    """THE usage or configuration error: a bad flag, file or combination, reported as one line
    ``<prog>: error: <message>`` with exit status 2 by :func:`run_command`.

    ``prog``, when set (a subcommand's parser sets it), replaces the command's name in that line.
    A ValueError, for the callers that catch bad values as one. The core cannot import this
    module (it imports only flipteam): its :class:`~arbiter.core.config.ConfigurationError` is
    passed to ``run_command(errors=...)`` by the commands that build a core."""

    def __init__(self, message: str, prog: str | None = None):
        super().__init__(message)
        self.prog = prog


class _Exit(Exception):
    """argparse wants to exit (``--help`` of a subcommand): the status, without SystemExit."""

    def __init__(self, status: int):
        self.status = status


class OneLineParser(argparse.ArgumentParser):
    """argparse that raises :class:`ConfigError` instead of printing its usage and exiting."""

    def error(self, message: str):
        raise ConfigError(message, prog=self.prog)

    def exit(self, status: int = 0, message: str | None = None):
        if message:
            sys.stderr.write(message)
        raise _Exit(status)


# ---------------------------------------------------------------------- argparse types
# Each raises ArgumentTypeError, which argparse turns into "argument --flag: <message>".


def _number(kind, text: str):
    try:
        try:
            v = kind(text)
        except ValueError:
            if kind is not int:
                raise
            v = int(text, 0)  # 0x.., 0o.., 0b.. too (a seed in hex)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not {'an integer' if kind is int else 'a number'}: {text!r}") from None
    if kind is float and not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return v


def finite(text: str) -> float:
    """A finite float (NaN and infinities are refused, as every field of the protocol is)."""
    return _number(float, text)


def _bounded(name: str, kind, ok, bound: str, doc: str):
    """An argparse type: a ``kind`` (finite if float) for which ``ok(v)``; else "must be <bound>"."""
    def parse(text: str):
        v = _number(kind, text)
        if not ok(v):
            raise argparse.ArgumentTypeError(f"must be {bound}, got {text!r}")
        return v
    parse.__name__ = parse.__qualname__ = name  # argparse names the type by it in some messages
    parse.__doc__ = doc
    return parse


positive = _bounded("positive", float, lambda v: v > 0, "> 0", "A finite float > 0 (a rate, a timeout).")
non_negative = _bounded("non_negative", float, lambda v: v >= 0, ">= 0",
                        "A finite float >= 0 (a delay, a noise level, a duration that may be zero).")
probability = _bounded("probability", float, lambda v: 0 <= v <= 1, "in [0, 1]", "A float in [0, 1].")
positive_int = _bounded("positive_int", int, lambda v: v >= 1, ">= 1",
                        "An integer >= 1 (a count); 0x, 0o and 0b prefixes are accepted.")
non_negative_int = _bounded("non_negative_int", int, lambda v: v >= 0, ">= 0", "An integer >= 0 (a seed).")
port = _bounded("port", int, lambda v: 0 <= v < 65536, "a port number, 0 to 65535",
                "A UDP/TCP port number, 0 (pick one) to 65535.")


def floats(text: str) -> tuple[float, ...]:
    """Comma-separated finite floats, e.g. a state vector ``1.5,-0.2``."""
    try:
        return tuple(finite(t.strip()) for t in text.split(","))
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected comma-separated finite numbers, got {text!r}") from None


# ---------------------------------------------------------------------- Zenoh flags


def add_zenoh_flags(parser: argparse.ArgumentParser, *, listen: str | None = None, connect: str | None = None,
                    modes: tuple[str, ...] | None = ("peer", "client"), auth_file: bool = True,
                    lease: bool = True, lowlatency: bool = True, connect_required: bool = False) -> None:
    """The Zenoh flags of a command that opens a session; each is optional so that every command
    offers only what it uses, with help that says what its defaults are.

    ``listen``/``connect``: the help of ``--listen``/``--connect`` (None: no such flag); both are
    repeatable and comma-separated (:func:`arbiter.io.zenoh_session.split_endpoints`), which the
    help says. ``modes``: the choices of ``--mode``, the first the default (None: no ``--mode``).
    ``--auth-file``, ``--lease-ms`` and ``--no-lowlatency`` (``ZenohOptions.lowlatency``:
    zenoh_session.LOWLATENCY says what it changes) when asked for. :func:`zenoh_options` reads them."""
    a = parser.add_argument
    if modes:
        a("--mode", choices=modes, default=modes[0], help=f"Zenoh mode (default {modes[0]})")
    if listen is not None:
        a("--listen", action="append", metavar="ENDPOINT", help=f"{listen}; repeatable or comma-separated")
    if connect is not None:
        a("--connect", action="append", metavar="ENDPOINT", required=connect_required,
          help=f"{connect}; repeatable or comma-separated")
    if auth_file:
        a("--auth-file", metavar="FILE", help="file with one line user:password for Zenoh authentication")
    if lease:
        a("--lease-ms", type=positive_int, metavar="MS", help="Zenoh transport lease (default 10000)")
    if lowlatency:
        a("--no-lowlatency", dest="lowlatency", action="store_false",
          help="Zenoh's default batched transport with QoS, instead of the low-latency one")


def zenoh_options(args, *, default_listen=(), default_connect=(), **fields):
    """``ZenohOptions`` from the flags of :func:`add_zenoh_flags`, checked now so that a bad endpoint
    or an unreadable auth file is a :class:`ConfigError` before anything starts.

    When neither ``--listen`` nor ``--connect`` is given, ``default_listen`` and ``default_connect``
    apply. ``fields`` are further ``ZenohOptions`` fields (``mode="router"``, ``extra=...``); they
    win over the flags."""
    from .zenoh_session import ZenohOptions, ZenohSetupError, check_endpoint, read_auth_file, split_endpoints

    connect = split_endpoints(getattr(args, "connect", None))
    listen = split_endpoints(getattr(args, "listen", None))
    if not connect and not listen:
        connect, listen = list(default_connect), list(default_listen)
    opts = {"mode": getattr(args, "mode", "peer"), "lease_ms": getattr(args, "lease_ms", None),
            "auth_file": getattr(args, "auth_file", None), "lowlatency": getattr(args, "lowlatency", True)}
    opts.update(fields)
    try:
        for ep in connect:
            check_endpoint(ep, role="connect")
        for ep in listen:
            check_endpoint(ep, role="listen")
        if opts["auth_file"] is not None:
            read_auth_file(opts["auth_file"])
        return ZenohOptions(connect=tuple(connect), listen=tuple(listen), **opts)
    except ZenohSetupError as exc:
        raise ConfigError(str(exc)) from None


# ---------------------------------------------------------------------- main()


def fleet_vehicles(args, argv: list[str]) -> list[str]:
    """The vehicles a command serves: ``--vehicle``, or ``--fleet N`` (with ``--fleet-start S``)
    naming vS..vS+N-1, as ``flipteam arbiter --fleet`` names them; ConfigError for a bad name or both."""
    from ..wire.protocol import validate_vehicle  # here, not at import: --help stays light

    try:
        validate_vehicle(args.vehicle)
    except ValueError as exc:
        raise ConfigError(f"--vehicle: {exc}") from None
    if args.fleet is not None and "--vehicle" in argv:
        raise ConfigError("--fleet names its vehicles v1..vN: give --fleet or --vehicle, not both")
    first = args.fleet_start
    return [args.vehicle] if args.fleet is None else [f"v{i}" for i in range(first, first + args.fleet)]


def run_command(prog: str, build_parser, body, argv: list[str] | None, *, errors: tuple = (),
                signals: bool = True, interrupted: int = 130) -> int:
    """The ``main()`` of every command; returns its exit status.

    ``-h``/``--help`` prints ``build_parser()``'s help and returns 0 before anything heavy is set
    up (``build_parser=None``: the body's parser prints it, for a command with subcommands).
    Otherwise ``body(argv, stop)`` runs and returns the status; with ``signals``, SIGINT/SIGTERM
    set the event ``stop``, blocked before any Zenoh thread exists
    (:class:`arbiter.io.signals.StopOnSignals`); without, ``stop`` is never set and the body
    handles signals itself. A :class:`ConfigError`, or one of ``errors``, is printed as one line
    ``<prog>: error: <first line of the message>`` and returns 2; Ctrl-C before the body handles
    it returns ``interrupted``."""
    import threading

    from .signals import StopOnSignals

    argv = sys.argv[1:] if argv is None else list(argv)
    if build_parser is not None and any(a in ("-h", "--help") for a in argv):
        build_parser().print_help()
        return 0
    stop = threading.Event()
    try:
        if not signals:
            return body(argv, stop)
        with StopOnSignals(stop):
            return body(argv, stop)
    except _Exit as exc:
        return exc.status
    except (ConfigError, *errors) as exc:
        lines = str(exc).strip().splitlines() or [type(exc).__name__]
        print(f"{getattr(exc, 'prog', None) or prog}: error: {lines[0]}", file=sys.stderr, flush=True)
        return 2
    except KeyboardInterrupt:
        return interrupted
