"""``python -m arbiter.tools.health``: a health probe over Zenoh, for container healthchecks.

A process being alive says little: what matters is that the router admits sessions, that the
arbiter and the operator hold their liveliness tokens (``flipteam/<vehicle>/arbiter/alive``,
``.../operator/alive``), and that telemetry flows (the arbiter publishes ``.../state``). The probe
opens a client session to ``--connect``, then checks each ``--alive KEY`` has a token and each
``--sample KEY`` receives a put within ``--within`` seconds. ``--failover VEHICLE`` (issue 27):
an arbiter holds the vehicle's lease (``.../arbiter/active``) and a warm standby is ready to take
over (``.../arbiter/standby``): unhealthy while one of the two is down. It imports neither numpy nor the
mathematics (starts in ~0.1 s), so a fleet's healthchecks stay cheap.

Exit status: 0 healthy; 1 unhealthy, with one line on stderr saying which check failed; 2 bad flags.
"""

from __future__ import annotations

import argparse
import queue
import sys
import time

from ..io.cli import OneLineParser, add_zenoh_flags, positive, run_command

PROG = "flipteam health"


def build_parser() -> argparse.ArgumentParser:
    ap = OneLineParser(prog=PROG, description="Exit 0 if a Zenoh router admits a session and the named "
                                        "liveliness tokens and samples are there.")
    add_zenoh_flags(ap, modes=None, lease=False, lowlatency=False, connect_required=True,
                    connect="router endpoint to open a client session to")
    ap.add_argument("--alive", action="append", default=[], metavar="KEY",
                    help="a liveliness token that must exist, e.g. flipteam/v1/arbiter/alive (repeatable)")
    ap.add_argument("--sample", action="append", default=[], metavar="KEY",
                    help="a key expression that must receive a put within --within s (repeatable)")
    ap.add_argument("--failover", action="append", default=[], metavar="VEHICLE",
                    help="the vehicle has an active arbiter (flipteam/VEHICLE/arbiter/active) and a ready "
                         "standby (flipteam/VEHICLE/arbiter/standby) (repeatable)")
    ap.add_argument("--within", type=positive, default=3.0, metavar="S",
                    help="how long to wait for each token or sample (default 3 s)")
    return ap


def probe(connect, *, alive=(), sample=(), within=3.0, auth_file=None) -> str | None:
    """``None`` if healthy, else a one-line reason. Raises ZenohSetupError for a bad configuration."""
    from ..io.zenoh_session import ZenohOptions, ZenohSetupError, session, split_endpoints

    opts = ZenohOptions(mode="client", connect=tuple(split_endpoints(connect)), auth_file=auth_file)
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

    # No signal handling: a probe is over in --within seconds, and its caller may kill it.
    return run_command(PROG, build_parser, _main, argv, errors=(ZenohSetupError,), signals=False)


def _main(argv: list[str], stop) -> int:
    t0 = time.monotonic()
    args = build_parser().parse_args(argv)
    from ..wire.protocol import VehicleKeys

    try:
        pairs = [k for v in args.failover for k in (VehicleKeys(v).arbiter_active, VehicleKeys(v).arbiter_standby)]
    except ValueError as exc:
        print(f"{PROG}: error: --failover: {exc}", file=sys.stderr)
        return 2
    reason = probe(args.connect, alive=[*args.alive, *pairs], sample=args.sample, within=args.within, auth_file=args.auth_file)
    if reason is not None:
        print(f"{PROG}: unhealthy: {reason}", file=sys.stderr)
        return 1
    print(f"{PROG}: healthy ({(time.monotonic() - t0) * 1000:.0f} ms)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
