"""Command line of the simulated vehicle: ``flipteam plant ...`` and ``python -m plant_sim``.

Exit status: 0 after SIGINT/SIGTERM or ``--duration``; 2 for a bad configuration, reported as
one line on stderr (never a traceback). On exit a one-line JSON summary of the counters is
printed on stderr (unless ``--quiet``).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys

from arbiter.io.cli import ConfigError, OneLineParser, finite, non_negative, non_negative_int, positive, run_command

PROG = "flipteam plant"
DEFAULT_MAVLINK = "udpout:127.0.0.1:14540"


def _noise_pair(text: str) -> tuple[float, float]:
    parts = text.split(",")
    if len(parts) > 2:
        raise argparse.ArgumentTypeError(f"expected SIGMA_ALT[,SIGMA_VEL], got {text!r}")
    values = [non_negative(p.strip()) for p in parts]
    return (values[0], values[1] if len(values) == 2 else 0.0)


def _start(text: str) -> tuple[str, float | None]:
    """``landed``, ``airborne`` or ``airborne:H`` (H > 0, m above home)."""
    kind, sep, height = text.partition(":")
    if kind == "landed" and not sep:
        return ("landed", None)
    if kind == "airborne":
        if not sep:
            return ("airborne", None)
        h = finite(height)
        if h <= 0:
            raise argparse.ArgumentTypeError(f"the altitude must be > 0, got {height!r}")
        return ("airborne", h)
    raise argparse.ArgumentTypeError(f"expected landed, airborne or airborne:H, got {text!r}")


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog=PROG, description=(
        "Simulated MAVLink 2 vehicle: 1-D quadrotor altitude, the double integrator of the paper's "
        "eq. (26), flown by acceleration setpoints (SET_POSITION_TARGET_LOCAL_NED, type_mask 3135)."))
    a = p.add_argument
    a("--mavlink", metavar="URL", action="append", default=None,
      help=f"pymavlink UDP URL: udpout:HOST:PORT (send to a listening arbiter; default {DEFAULT_MAVLINK}) "
           "or udpin:HOST:PORT (listen); repeatable, one link each (telemetry to all, setpoints and "
           "commands from any, as PX4's MAVLink instances: a standby arbiter on its own)")
    a("--scenario", metavar="NAME|FILE", default="quadrotor-altitude",
      help="scenario giving dt and the target altitude (default %(default)s)")
    a("--clock", choices=("realtime", "accelerated", "lockstep"), default="realtime",
      help="realtime (wall clock), accelerated (--speed), lockstep (one dt per setpoint); default %(default)s")
    a("--speed", type=positive, metavar="FACTOR", default=None,
      help="sim seconds per wall second with --clock accelerated (default 10)")
    a("--rate", type=positive, metavar="HZ", default=50.0,
      help="telemetry rate and physics step in realtime/accelerated, Hz of sim time (default %(default)s)")
    a("--accel-limit", type=positive, metavar="M/S2", default=20.0,
      help="largest |acceleration setpoint| accepted, m/s^2 (default %(default)s)")
    a("--setpoint-timeout", type=positive, metavar="S", default=1.0,
      help="failsafe after this long without a valid setpoint, s (default %(default)s, like PX4 COM_OF_LOSS_T)")
    a("--initial-altitude", type=finite, metavar="M", default=None,
      help="initial altitude above home, m up (default: the scenario's target altitude, else 10)")
    a("--initial-velocity", type=finite, metavar="M/S", default=0.0,
      help="initial vertical velocity, m/s up (default %(default)s)")
    a("--hold-altitude", type=finite, metavar="M", default=None,
      help="altitude the failsafe holds (default: the scenario's target altitude, else the altitude "
           "where the hold begins)")
    a("--process-noise", type=non_negative, metavar="Q", default=0.0,
      help="spectral density of white acceleration noise, m^2/s^3 (default 0: off)")
    a("--measurement-noise", type=_noise_pair, metavar="SIGMA_ALT[,SIGMA_VEL]", default=(0.0, 0.0),
      help="std of the reported altitude [m] and velocity [m/s] (default 0: off)")
    a("--disturbance", type=finite, metavar="M/S2", default=0.0,
      help="constant disturbance acceleration, m/s^2 up (default %(default)s)")
    a("--seed", type=non_negative_int, default=None, help="noise seed (default: fresh entropy)")
    a("--home-amsl", type=finite, metavar="M", default=488.0,
      help="home altitude above mean sea level, m (default %(default)s)")
    a("--home-lat", type=finite, metavar="DEG", default=47.397742, help="home latitude (default %(default)s)")
    a("--home-lon", type=finite, metavar="DEG", default=8.545594, help="home longitude (default %(default)s)")
    a("--signing-key", metavar="FILE", default=None,
      help="MAVLink 2 signing key file: 32 raw bytes or 64 hex characters; when given, unsigned or "
           "badly signed setpoints and commands are dropped and everything sent is signed")
    a("--tlog", metavar="FILE", default=None, help="record every frame sent and received (.tlog)")
    a("--duration", type=positive, metavar="S", default=None,
      help="stop after this many wall-clock seconds (default: run until SIGINT/SIGTERM)")
    a("--quiet", action="store_true", help="print nothing but errors")
    e = p.add_argument_group("autopilot emulation (docs/autopilots.md)")
    e.add_argument("--autopilot", choices=("generic", "px4", "ardupilot"), default="generic",
                   help="generic: the paper's vehicle (default); px4: PX4 v1.14; ardupilot: ArduPilot Copter "
                        "(both realtime or accelerated only)")
    e.add_argument("--start", type=_start, metavar="landed|airborne[:H]", default=None,
                   help="px4/ardupilot: landed and disarmed at h = 0 (default), or armed and flying at H m "
                        "(default: --initial-altitude's default)")
    e.add_argument("--param", action="append", metavar="NAME=VALUE", default=[],
                   help="px4/ardupilot: set an autopilot parameter at boot (repeatable), e.g. COM_OF_LOSS_T=2")
    e.add_argument("--gcs", metavar="URL", default=None,
                   help="px4/ardupilot: a second MAVLink link for a ground station (udpout:/udpin:HOST:PORT): "
                        "its mode commands are the RC mode switch, its MANUAL_CONTROL the sticks")
    return p


def build_config(args):
    """VehicleConfig from parsed options; ConfigError/ScenarioError/KeyFileError if unusable."""
    from . import scenario
    from arbiter.io import signing
    from .config import VehicleConfig

    sc = scenario.load(args.scenario)
    if args.speed is not None and args.clock != "accelerated":
        raise ConfigError("--speed needs --clock accelerated")
    target = sc.target_altitude
    start, start_altitude = args.start if args.start is not None else (None, None)
    initial_altitude = (args.initial_altitude if args.initial_altitude is not None
                        else (target if target is not None else 10.0))
    if start_altitude is not None:
        initial_altitude = start_altitude
    urls = args.mavlink or [DEFAULT_MAVLINK]
    key = None
    if args.signing_key is not None:
        key = signing.load_key(args.signing_key)
        if not args.quiet and not signing.key_file_is_private(args.signing_key):
            print(f"{PROG}: warning: signing key file {args.signing_key!r} is readable by others",
                  file=sys.stderr)
    return VehicleConfig(
        mavlink=urls[0], extra_mavlink=tuple(urls[1:]), dt=sc.dt, clock=args.clock,
        speed=args.speed if args.speed is not None else (10.0 if args.clock == "accelerated" else 1.0),
        rate=args.rate, accel_limit=args.accel_limit, setpoint_timeout=args.setpoint_timeout,
        initial_altitude=initial_altitude,
        initial_velocity=args.initial_velocity,
        hold_altitude=args.hold_altitude if args.hold_altitude is not None else target,
        process_noise=args.process_noise, measurement_noise=args.measurement_noise,
        disturbance=args.disturbance, seed=args.seed, home_amsl=args.home_amsl,
        home_lat=args.home_lat, home_lon=args.home_lon, signing_key=key, tlog=args.tlog,
        duration=args.duration, quiet=args.quiet, autopilot=args.autopilot, start=start,
        params=tuple(args.param), gcs=args.gcs)


def main(argv: list[str] | None = None) -> int:
    """Run the vehicle; the exit status (0 clean stop, 2 bad configuration).

    signals=False: the vehicle installs its own handlers (:class:`_Stop`), which must forward a
    stop to the running vehicle; interrupted=0: a SIGINT before they are installed is still a
    clean stop."""
    return run_command(PROG, build_parser, _main, argv, signals=False, interrupted=0)


class _Stop:
    """Signal target: remembers a request and forwards it to the vehicle once there is one."""

    def __init__(self) -> None:
        self.requested = False
        self.vehicle = None

    def __call__(self, signum, frame) -> None:
        self.requested = True
        if self.vehicle is not None:
            self.vehicle.request_stop()


def _main(argv, _):
    args = build_parser().parse_args(argv)

    # Handlers first: a SIGTERM while pymavlink is still importing must also be a clean stop.
    stop = _Stop()
    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            previous[sig] = signal.signal(sig, stop)
        except ValueError:  # not the main thread (embedded use): the caller handles signals
            pass
    try:
        return _serve(args, stop)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _serve(args, stop: _Stop) -> int:
    from .scenario import ScenarioError
    from arbiter.io.signing import KeyFileError
    from .emulated import EmulatedVehicle
    from .vehicle import Vehicle

    def log(line: str) -> None:
        if not args.quiet:
            print(f"{PROG}: {line}", file=sys.stderr, flush=True)

    vehicle = None
    try:
        cfg = build_config(args)
        vehicle = (EmulatedVehicle if cfg.emulated else Vehicle)(cfg, log=log)
        vehicle.open()
    except (ConfigError, ScenarioError, KeyFileError) as e:
        if vehicle is not None:
            vehicle.close()
        raise ConfigError(str(e).splitlines()[0]) from None  # one line, whichever of the three
    stop.vehicle = vehicle
    try:
        log(f"system 1/1 on {' + '.join(cfg.mavlinks)}" + (f", {cfg.autopilot} ({cfg.start or 'landed'})" if cfg.emulated else "")
            + (f", gcs {cfg.gcs}" if cfg.gcs else "") + f", clock {cfg.clock}"
            + (f" x{cfg.speed:g}" if cfg.clock == "accelerated" else "")
            + f", dt {cfg.dt:g} s, rate {cfg.rate:g} Hz, signing {'on' if cfg.signing_key else 'off'}")
        if not stop.requested:
            from arbiter.io.signals import freeze_heap

            freeze_heap()
            vehicle.run()
    finally:
        stop.vehicle = None
        stats = vehicle.stats()
        vehicle.close()
    if not args.quiet:
        print(f"{PROG}: stats {json.dumps(stats, sort_keys=True)}", file=sys.stderr, flush=True)
    return 0
