"""``flipteam console``: the operator console in the browser, for a person on the loop.

A local web application (:mod:`.app`) bridging the arbiter's Zenoh keys of one vehicle and the
browser (:mod:`.bridge`); the person's inputs and their answer to a decision are
:mod:`.pilot`'s. docs/console.md is the user's guide.

Binds 127.0.0.1 by default: the console flies a vehicle, and anyone who can reach its port can
open the page. ``--host`` another address only on purpose, with a warning.

Exit status: 0 after SIGINT/SIGTERM or ``--duration``; 2 for a bad configuration (bad vehicle
id, unknown scenario, bad endpoint or auth file, busy HTTP port), reported as one line on stderr.
"""

from __future__ import annotations

import argparse
import socket
import sys
import threading

from ...io.cli import (ConfigError, OneLineParser, add_zenoh_flags, fleet_vehicles, non_negative, positive,
                       positive_int, run_command, zenoh_options)

PROG = "flipteam console"
DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
DEFAULT_PORT = 8765
LOOPBACK = ("127.0.0.1", "localhost", "::1")


def build_parser() -> argparse.ArgumentParser:
    ap = OneLineParser(prog=PROG, description="The operator console in the browser: watch a vehicle, "
                       "take over (hold Space) and hand back (let go).")
    ap.add_argument("--vehicle", default="v1", help="vehicle id (default v1)")
    ap.add_argument("--fleet", type=positive_int, metavar="N",
                    help="the vehicles v1..vN of an arbiter's --fleet, with a selector on the page "
                         "(default: one vehicle, --vehicle)")
    ap.add_argument("--fleet-start", type=positive_int, default=1, metavar="S",
                    help="with --fleet: the vehicles are vS..vS+N-1 (default 1)")
    ap.add_argument("--discover", action="store_true",
                    help="serve every vehicle whose arbiter the Zenoh session sees (the liveliness of "
                         "flipteam/*/arbiter/alive), added as they appear, marked gone when they go; "
                         "not with --vehicle or --fleet")
    ap.add_argument("--scenario", default="quadrotor-altitude",
                    help="packaged scenario name or TOML file, the arbiter's (default quadrotor-altitude)")
    add_zenoh_flags(ap, connect=f"Zenoh endpoint to connect to (default {DEFAULT_CONNECT} when no --listen is given)",
                    listen="Zenoh endpoint to listen on (default none)")
    ap.add_argument("--port", type=int, default=DEFAULT_PORT, metavar="N",
                    help=f"HTTP port of the page (default {DEFAULT_PORT}; 0: any free port)")
    ap.add_argument("--host", default="127.0.0.1",
                    help="address to serve the page on (default 127.0.0.1; another one exposes the controls: "
                         "a warning is printed)")
    ap.add_argument("--u-limit", type=positive, metavar="A",
                    help="largest |vertical acceleration| the person may set, m/s^2, at most the arbiter's "
                         "u_limit (default: that limit)")
    ap.add_argument("--page-timeout", type=positive, default=0.25, metavar="S",
                    help="a page silent this long is frozen: the person's authority ends (default 0.25 s, "
                         "the arbiter's default operator timeout)")
    ap.add_argument("--recording", metavar="DIR",
                    help="open a recording (flipteam arbiter --record DIR; a fleet's root too) in the same views, "
                         "with a timeline to scrub and play back; read-only, no Zenoh session")
    ap.add_argument("--duration", type=non_negative, metavar="S", help="exit 0 after S seconds")
    ap.add_argument("--quiet", action="store_true", help="no startup line, no summary at exit")
    return ap


def _bind(host: str, port: int) -> socket.socket:
    if not 0 <= port <= 65535:
        raise ConfigError(f"--port: {port} is not a TCP port (0-65535)")
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise ConfigError(f"--host/--port: cannot listen on {host}:{port}: {exc.strerror or exc}") from None
    sock.listen(64)
    return sock


def _main(argv: list[str], stop: threading.Event) -> int:
    args = build_parser().parse_args(argv)
    from ...core.config import ArbiterConfig
    from ...io.scenario_file import load

    vehicles = fleet_vehicles(args, argv)
    if args.discover and (args.fleet is not None or "--vehicle" in argv or args.recording is not None):
        raise ConfigError("--discover finds the vehicles itself: not with --vehicle, --fleet or --recording")
    if args.discover:
        vehicles = []
    try:
        scenario = load(args.scenario)
    except (ValueError, OSError) as exc:
        raise ConfigError(f"--scenario: {str(exc).splitlines()[0]}") from None
    opts = zenoh_options(args, default_connect=[DEFAULT_CONNECT])
    limit = ArbiterConfig().u_limit
    if args.u_limit is not None and args.u_limit > limit:
        # The arbiter refuses an operator's setpoint beyond its own limit (step/over-limit): the
        # page would let the person set accelerations that never reach the vehicle.
        raise ConfigError(f"--u-limit: {args.u_limit:g} m/s^2 is above the arbiter's limit of {limit:g} m/s^2")
    u_limit = limit if args.u_limit is None else args.u_limit
    sock = _bind(args.host, args.port)

    import uvicorn

    from ...io.zenoh_session import ZenohSetupError
    from .app import allowed_origins, build_app
    from .bridge import Console

    def log(text: str) -> None:
        if not args.quiet:
            print(text, file=sys.stderr, flush=True)

    port = sock.getsockname()[1]
    if args.recording is not None:
        from ...io.recording import RecordingError
        from .playback import Playback

        try:
            console = Playback(args.recording, target=scenario.target_altitude, u_limit=u_limit, L=scenario.model.L)
            console.open()
        except (RecordingError, OSError) as exc:
            sock.close()
            raise ConfigError(f"--recording: {str(exc).splitlines()[0]}") from None
        vehicles = console.vehicles
    else:
        console = Console(vehicles, opts, model=scenario.model, target=scenario.target_altitude, u_limit=u_limit,
                          page_timeout=args.page_timeout, log=log, discover=args.discover)
        try:
            console.open()
        except ZenohSetupError:
            sock.close()
            raise
    host = f"[{args.host}]" if ":" in args.host else args.host
    app = build_app(console, allowed_origins(host, port))
    from .pilot import MAX_MESSAGE  # counted as malformed beyond it; the socket is closed beyond 16 times it

    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", ws="websockets-sansio",
                                           ws_max_size=16 * MAX_MESSAGE,
                                           lifespan="off", access_log=False))
    web = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, name="console-http", daemon=True)
    watchdog = threading.Thread(target=console.watch, args=(stop,), name="console-watchdog", daemon=True)
    try:
        web.start()
        watchdog.start()
        if args.host not in LOOPBACK:
            print(f"{PROG}: warning: serving on {args.host}, not loopback: anyone who reaches port {port} "
                  f"can open the page and fly {', '.join(vehicles)}", file=sys.stderr, flush=True)
        # The one line a person needs, on stderr like every command's startup line (printed even
        # with --quiet: it is the console's address).
        who = ("discovering the vehicles (flipteam/*/arbiter/alive)" if args.discover else f"vehicle {vehicles[0]}"
               if len(vehicles) == 1 else f"vehicles {vehicles[0]}..{vehicles[-1]}")
        print(f"{PROG}: {who}: open http://{host}:{port}/", file=sys.stderr, flush=True)
        stop.wait(args.duration)
    finally:
        server.should_exit = True
        stop.set()
        web.join(timeout=5)
        console.close()
        sock.close()
    st = console.status()
    answers = sum(v["answers"] for v in st.get("vehicles", {}).values())
    zenoh = {}
    for lane in st.get("vehicles", {}).values():
        for k, v in lane["zenoh_refused"].items():
            zenoh[k] = zenoh.get(k, 0) + v
        for k, v in lane.get("person_refused", {}).items():  # the fleet's person (the fleet view)
            zenoh[f"person {k}"] = zenoh.get(f"person {k}", 0) + v
    found = st.get("discovery")
    log(f"{PROG}: {st['counters']['pages']} pages, {answers} decisions answered, "
        + ("" if found is None else f"{found['vehicles']} vehicles discovered ({len(found['gone'])} gone), "
           f"discovery refused {found['refused'] or 0}, ")
        + f"refused {({k: v for k, v in st['refused'].items() if v}) or 0}, "
        f"{st['counters'].get('dropped', 0)} page messages dropped, zenoh refused {zenoh or 0}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``flipteam console [options]``; returns the exit status."""
    from ...io.zenoh_session import ZenohSetupError

    return run_command(PROG, build_parser, _main, argv, errors=(ZenohSetupError,))
