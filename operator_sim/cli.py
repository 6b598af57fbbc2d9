"""``flipteam operator``: run a simulated operator for one vehicle, or for a fleet (``--fleet N``):
one independent simulated human per vehicle, or with ``--people 1`` one simulated person answering
them all (:mod:`operator_sim.person`).

Exit status: 0 after SIGINT/SIGTERM or ``--duration``; 2 for a bad configuration (unknown
scenario, bad profile, bad endpoint, unreachable endpoint in client mode, busy listen port, a bad
combination of the fleet's flags), reported as one line on stderr.
"""

from __future__ import annotations

import argparse
import sys
import threading

from arbiter.io.cli import (ConfigError, OneLineParser, add_zenoh_flags, fleet_vehicles, floats, non_negative,
                            non_negative_int, positive, positive_int, probability, run_command, zenoh_options)
from arbiter.io.signals import freeze_heap

PROG = "flipteam operator"
DEFAULT_CONNECT = "tcp/127.0.0.1:7447"


def build_parser() -> argparse.ArgumentParser:
    ap = OneLineParser(prog=PROG,
                 description="A simulated human operator: answers the arbiter's decisions over Zenoh.")
    ap.add_argument("--vehicle", default="v1", help="vehicle id (default v1)")
    ap.add_argument("--fleet", type=positive_int, metavar="N",
                    help="the vehicles v1..vN of an arbiter's --fleet, in one process: one simulated human each "
                         "(vehicle i's draws with seed --seed + i - 1), or one person with --people 1")
    ap.add_argument("--fleet-start", type=positive_int, default=1, metavar="S",
                    help="with --fleet: the vehicles are vS..vS+N-1 (default 1)")
    ap.add_argument("--people", type=positive_int, metavar="P",
                    help="with --fleet: 1, one simulated person answers every vehicle, with H on at most one "
                         "at a time (default: one human per vehicle)")
    ap.add_argument("--switch-time", type=non_negative, metavar="S",
                    help="with --people 1: seconds of attention switch before the person can take another "
                         "vehicle after a hold ends (default 0)")
    ap.add_argument("--person", metavar="ID", help="with --people 1: the person's id on the wire (default p1)")
    ap.add_argument("--lockstep", action="store_true",
                    help="with --people 1: answer each step once every vehicle's decision of it is in, by the offline "
                         "fleet's person (flipteam.person.resolve), for arbiters with --board N (default: as they come)")
    ap.add_argument("--scenario", default="quadrotor-altitude",
                    help="packaged scenario name or TOML file (default quadrotor-altitude)")
    add_zenoh_flags(ap, connect=f"Zenoh endpoint to connect to (default {DEFAULT_CONNECT} when no --listen is given)",
                    listen="Zenoh endpoint to listen on (default none)")
    ap.add_argument("--seed", type=non_negative_int, default=0, help="seed of the human's draws (default 0)")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--profile", type=floats, metavar="P1,P2,...",
                   help="true override propensity per step, L values in (0, 1) (default: the scenario's "
                        "[operator] p, else its p)")
    # float, not finite: validate_profile names a NaN "outside (0, 1)", as for a profile's values
    g.add_argument("--propensity", type=float, metavar="P", help="constant true propensity in (0, 1)")
    ap.add_argument("--drift", metavar="SPEC",
                    help="the true propensity drifts across episodes: linear:END:EPISODE, exp:END:TAU or "
                         "step:END:EPISODE (default: the scenario's [operator] drift, else none)")
    ap.add_argument("--spontaneous-rate", type=probability, default=0.0, metavar="R",
                    help="per-step probability of an uncalled-for override under A, below 1 (default 0)")
    ap.add_argument("--response-delay", type=non_negative, default=0.0, metavar="S",
                    help="seconds between a decision and the answer (default 0)")
    ap.add_argument("--max-age", type=positive, default=2.0, metavar="S",
                    help="refuse decisions whose stamp is older than this (default 2 s)")
    ap.add_argument("--duration", type=non_negative, metavar="S",
                    help="exit 0 after S seconds (default: run until signalled)")
    ap.add_argument("--quiet", action="store_true", help="no startup line, no summary at exit")
    return ap


def _people(args, argv) -> list[str]:
    """The vehicles served; ConfigError for a bad combination of --fleet, --people, --switch-time, --person."""
    from arbiter.wire.protocol import validate_vehicle

    vehicles = fleet_vehicles(args, argv)
    if args.people is None:
        for flag in ("--switch-time", "--person", "--lockstep"):
            if getattr(args, flag[2:].replace("-", "_")) not in (None, False):
                raise ConfigError(f"{flag} needs --people 1")
    elif args.fleet is None:
        raise ConfigError("--people needs --fleet N: the vehicles the person answers")
    elif args.people != 1:
        raise ConfigError(f"--people {args.people}: one person per process (--people 1); run one "
                          "flipteam operator --fleet N --fleet-start S --people 1 per person")
    if args.person is not None:
        try:
            validate_vehicle(args.person)
        except ValueError as exc:
            raise ConfigError(f"--person: {exc}".replace("vehicle id", "person id")) from None
    return vehicles


def _configure(argv):
    """Parse and validate everything; return (node, duration, quiet) or raise ConfigError."""
    import numpy as np

    from .human import HumanModel, validate_profile
    from .operator import FleetOperator, OperatorNode, stderr_log
    from .person import LockstepPerson, Person

    args = build_parser().parse_args(argv)
    vehicles = _people(args, argv)

    from arbiter.io.scenario_file import load

    try:
        scenario = load(args.scenario)
    except (ValueError, OSError) as exc:  # ModelError is a ValueError with a one-line message
        raise ConfigError(f"--scenario: {str(exc).splitlines()[0]}") from None
    model = scenario.model
    try:
        if args.profile is not None:
            p = validate_profile(args.profile, model.L)
        elif args.propensity is not None:
            p = validate_profile(np.full(model.L, args.propensity), model.L)
        elif scenario.operator is not None:  # the scenario's [operator]: the true p apart from the belief
            p = scenario.operator.p
        else:
            p = validate_profile(model.p, model.L)
    except ValueError as exc:
        opt = "--profile" if args.profile is not None else "--propensity" if args.propensity is not None else "--scenario p"
        raise ConfigError(f"{opt}: {exc}") from None
    from arbiter.flipteam.scenario import drift_of

    try:
        drift = drift_of(scenario, args.drift)
    except ValueError as exc:
        raise ConfigError(f"--drift: {exc}") from None
    try:
        humans = {v: HumanModel(p, model.K, seed=args.seed + i, spontaneous_rate=args.spontaneous_rate, drift=drift)
                  for i, v in enumerate(vehicles)}  # one p and drift: the [operator] section's, per person
    except ValueError as exc:
        raise ConfigError(str(exc)) from None

    opts = zenoh_options(args, default_connect=[DEFAULT_CONNECT])
    log = None if args.quiet else stderr_log
    if args.fleet is None:
        node = OperatorNode(humans[vehicles[0]], vehicles[0], opts, response_delay=args.response_delay,
                            max_age=args.max_age, log=log)
        return node, args.duration, args.quiet
    if args.lockstep:
        from arbiter.flipteam.person import switch_steps

        if args.response_delay or args.spontaneous_rate:
            raise ConfigError("--lockstep: not with --response-delay or --spontaneous-rate (the offline person has neither)")
        if scenario.dt is None:
            raise ConfigError(f"--lockstep: scenario {scenario.name} has no dt (the switch time in steps)")
        steps = switch_steps(args.switch_time or 0.0, scenario.dt)
        lock = LockstepPerson(humans, steps, person_id=args.person or "p1")
        return FleetOperator.build_lockstep(lock, opts, max_age=args.max_age, log=log), args.duration, args.quiet
    person = None
    if args.people is not None:  # calls expire after the decisions' max age: the arbiter is gone
        person = Person(humans, switch_time=args.switch_time or 0.0, request_timeout=args.max_age,
                        person_id=args.person or "p1")
    fleet = FleetOperator.build(humans, opts, person=person, response_delay=args.response_delay,
                                max_age=args.max_age, log=log)
    return fleet, args.duration, args.quiet


def main(argv: list[str] | None = None) -> int:
    """``flipteam operator [options]``; returns the exit status."""
    from arbiter.io.zenoh_session import ZenohSetupError

    return run_command(PROG, build_parser, _main, argv, errors=(ZenohSetupError,))


def _main(argv: list[str], stop: threading.Event) -> int:
    node, duration, quiet = _configure(argv)
    freeze_heap()
    node.run(stop, duration)
    if not quiet:
        print(node.summary(), file=sys.stderr, flush=True)
    return 0
