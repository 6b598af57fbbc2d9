"""``flipteam arbiter``: the long-running service's command: its flags, the cores and links it
wires from them, and the exit report; the loop that runs them is :mod:`.loop`'s.

``--help`` loads no core (numpy, scipy): the core, the links and the loop are imported once the
flags are parsed.

Exit status: 0 after SIGINT/SIGTERM, ``--duration`` or ``--episodes``; 1 when the run cannot go on
(the vehicle denied the reset); 2 for a bad configuration, as one line on stderr.
"""

from __future__ import annotations

import sys
import time

from ..flipteam.names import EPISODE_FORGETTING, EXPLORATIONS, FORGETTING, LivePolicy
from ..io.cli import (ConfigError, OneLineParser, add_zenoh_flags, finite, fleet_vehicles, non_negative,
                      non_negative_int, positive, positive_int, run_command, zenoh_options)
from .loop import PROG, Lane, Service, log as _log  # the loop imports no core beyond its events

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
#: the flags that tune the learner, and their defaults: refused without --learn
LEARN_FLAGS = {"explore": EXPLORATIONS[0], "forgetting": FORGETTING, "episode_forgetting": EPISODE_FORGETTING}


def build_parser() -> OneLineParser:
    ap = OneLineParser(prog=PROG, description=(
        "Flip-Team arbitration between a human operator (Zenoh) and autonomy for a MAVLink vehicle: "
        "at every control step, decide who holds authority and forward that controller's setpoint."))
    a = ap.add_argument
    a("--vehicle", default="v1", help="vehicle id, the Zenoh subtree flipteam/<vehicle>/ (default v1)")
    a("--fleet", type=positive_int, metavar="N",
      help="serve N vehicles v1..vN in this process: vehicle i on the --mavlink port + i - 1, "
           "recorded into DIR/v<i>/ (default: one vehicle, --vehicle)")
    a("--fleet-start", type=positive_int, default=1, metavar="S",
      help="with --fleet: the vehicles are vS..vS+N-1 (several processes share a fleet; default 1)")
    a("--scenario", default="quadrotor-altitude", help="packaged scenario or TOML file (default quadrotor-altitude)")
    a("--policy", choices=[p.value for p in LivePolicy], default=LivePolicy.OPTIMAL.value,
      help="switching policy: Theorem 1's regimes, its tables at x, or the exact optimum (default optimal)")
    a("--adaptive", action="store_true", help="decide on the learnt propensity profile (eq. 24) instead of the scenario's p")
    a("--adapt-every", type=positive_int, default=10, metavar="N", help="episodes between re-solves with --adaptive (default 10)")
    a("--learn", action="store_true",
      help="learn the operator: discounted counts, exploration, a grid of policies solved before the start "
           "(docs/mathematics.md, \"Learning the operator\")")
    # default None: given without --learn they are refused (_configure), then take these defaults
    a("--explore", choices=EXPLORATIONS,
      help=f"with --learn: the exploration rule (default {EXPLORATIONS[0]})")
    a("--forgetting", type=positive, metavar="G",
      help=f"with --learn: the counts of an opportunity i opportunities ago weigh G^i, G in (0, 1] (default {FORGETTING})")
    a("--episode-forgetting", type=positive, metavar="GE",
      help=f"with --learn: and those of an episode e episodes ago GE^e, GE in (0, 1] (default {EPISODE_FORGETTING})")
    a("--autonomy", choices=("internal", "external"), default="internal",
      help="internal: w = W x_hat in the arbiter; external: setpoints on flipteam/<vehicle>/autonomy/setpoint")
    a("--autopilot", choices=("auto", "generic", "px4", "ardupilot"), default="auto",
      help="the vehicle's autopilot: auto takes it from HEARTBEAT, and makes no step before the first one "
           "(docs/autopilots.md)")
    a("--engage", choices=("auto", "manual"), default="auto",
      help="px4/ardupilot: auto requests OFFBOARD/GUIDED once armed, airborne and after 1 s of setpoints; "
           "manual waits for the pilot or a ground station to switch (default auto)")
    a("--person", choices=("none", "blind", "aware"), default="none",
      help="one person answering a fleet (flipteam operator --people 1; issue 26): blind publishes the value of "
           "the person's attention and refuses a takeover while the person holds another vehicle; aware also "
           "conditions the policy on the person's availability (default none)")
    a("--board", type=positive_int, metavar="M",
      help="with --person: decide each step on the lockstep board of the person's fleet v1..vM (every vehicle's "
           "request of the step, published on flipteam/<v>/request): the offline fleet's rule, live (default: no board)")
    a("--switch-time", type=non_negative, metavar="S",
      help="with --board: the person's attention switch, seconds (whole control steps; default 0)")
    a("--mavlink", default="udpin:127.0.0.1:14540", metavar="URL", help="pymavlink UDP URL (default %(default)s)")
    a("--system-id", type=int, default=1, help="the vehicle's MAVLink system id (default 1)")
    a("--role", choices=("primary", "standby", "solo"),
      help="primary: take the lease (flipteam/<vehicle>/arbiter/active) unless an active arbiter holds it, "
           "then be its standby; standby: follow the active arbiter's stream, send nothing, take over when its "
           "lease goes; solo: no lease (default primary; solo with --fleet)")
    a("--silence", type=positive, default=0.5, metavar="S",
      help="with a lease: a standby takes over when S s of the vehicle's time (its telemetry) pass with no "
           "decision of the active arbiter, whose lease a hung process keeps; at least three control steps, "
           "under the vehicle's setpoint timeout (PX4 COM_OF_LOSS_T 1 s; default 0.5)")
    a("--component-id", type=int, metavar="N",
      help="this arbiter's MAVLink component id (default 191, MAV_COMP_ID_ONBOARD_COMPUTER; 192 with --role "
           "standby: the vehicle's tlog tells the two arbiters apart)")
    a("--signing-key", metavar="FILE", help="MAVLink 2 signing key file (32 raw bytes or 64 hex characters)")
    add_zenoh_flags(ap, listen=f"Zenoh endpoint to listen on (default {DEFAULT_LISTEN} when no --connect is given)",
                    connect="Zenoh endpoint to connect to (a router)")
    a("--operator-timeout", type=positive, default=0.25, metavar="S",
      help="the operator's answer to a decision is due within S s, else it is absent for the step (default 0.25)")
    a("--autonomy-timeout", type=positive, default=0.25, metavar="S", help="same for external autonomy (default 0.25)")
    a("--telemetry-timeout", type=positive, default=1.5, metavar="S",
      help="no telemetry for S s when due: telemetry lost, forwarding stops (default 1.5)")
    a("--await-operator", type=non_negative, default=0.0, metavar="S",
      help="wait up to S s for an operator before the first episode (default 0)")
    a("--episodes", type=positive_int, metavar="N", help="stop after N episodes (default: run until signalled)")
    a("--reset-vehicle", action="store_true",
      help="simulation harness: reset the simulated vehicle to a drawn x_1 at each episode")
    a("--seed", type=non_negative_int, default=0, help="seed of the x_1 draws with --reset-vehicle (default 0)")
    a("--target-altitude", type=finite, metavar="M", help="altitude to regulate to (default: the scenario's)")
    a("--estimator-rate", choices=("telemetry", "control"), default="telemetry",
      help="the Kalman filter takes every telemetry sample, or only those of control steps "
           "(a fifth of the Kalman steps at 50 Hz telemetry and 10 Hz control)")
    a("--record", metavar="DIR", help="record events.jsonl and mavlink.tlog into DIR (a new directory)")
    a("--duration", type=non_negative, metavar="S", help="stop after S s of wall time")
    a("--quiet", action="store_true", help="print only errors")
    return ap


def _configure(argv):
    from ..wire import protocol as P
    from ..core.arbitration import Arbiter, ArbiterConfig, ConfigurationError
    from ..core.computed import Computations
    from ..core.config import check
    from ..flipteam.model import ModelError
    from ..flipteam.scenario import loads
    from ..io.scenario_file import read_text

    args = build_parser().parse_args(argv)
    learning = [f"--{n.replace('_', '-')}" for n in LEARN_FLAGS if getattr(args, n) is not None]
    if learning and not args.learn:
        raise ConfigError(f"{', '.join(learning)}: only with --learn (the learner is off without it)")
    for n, default in LEARN_FLAGS.items():
        setattr(args, n, default if getattr(args, n) is None else getattr(args, n))
    vehicles = fleet_vehicles(args, argv)
    if args.switch_time is not None and args.board is None:
        raise ConfigError("--switch-time needs --board M (the person's switch on the board)")
    board = () if args.board is None else tuple(f"v{i}" for i in range(1, args.board + 1))
    if board and not set(vehicles) <= set(board):
        raise ConfigError(f"--board {args.board}: the vehicles {vehicles[0]}..{vehicles[-1]} are not all in v1..v{args.board}")
    if args.role is None:
        args.role = "solo" if args.fleet is not None else "primary"
    if args.component_id is None:
        args.component_id = 192 if args.role == "standby" else 191
    try:
        label, text = read_text(args.scenario)
        scenario = loads(label, text)
    except ModelError as exc:
        raise ConfigError(f"--scenario: {str(exc).splitlines()[0]}") from None
    cfg = dict(
        policy=args.policy, adaptive=args.adaptive, adapt_every=args.adapt_every,
        learn=args.learn, explore=args.explore, forgetting=args.forgetting, episode_forgetting=args.episode_forgetting,
        autonomy=args.autonomy, operator_timeout=args.operator_timeout, autonomy_timeout=args.autonomy_timeout,
        telemetry_timeout=args.telemetry_timeout, await_operator=args.await_operator, episodes=args.episodes,
        reset_vehicle=args.reset_vehicle, seed=args.seed, target_altitude=args.target_altitude,
        estimator_rate=args.estimator_rate, autopilot=args.autopilot, engage=args.engage, role=args.role,
        person=args.person, silence=args.silence, **({} if not board else {"board": board, "switch_time": args.switch_time or 0.0}))
    try:
        check(ArbiterConfig(**cfg), scenario)
        # The tables (the policy, with --learn the grid, solved before the first event) are solved
        # once for the fleet: its cores share the memo.
        memo: dict = {}
        # In a fleet, vehicle i draws its x_1 from seed + i - 1: the vehicles are not clones; and
        # its diagnostics come i / N of a period after its first event, not all in one wake-up.
        n, period = len(vehicles), ArbiterConfig().diagnostics_period
        cores = [Arbiter(scenario, ArbiterConfig(vehicle=v, **{**cfg, "seed": args.seed + i,
                                                                "diagnostics_phase": period * i / n}),
                         P.new_sender_id("arbiter"), Computations(memo)) for i, v in enumerate(vehicles)]
    except ConfigurationError as exc:
        raise ConfigError(str(exc)) from None
    zopts = zenoh_options(args, default_listen=[DEFAULT_LISTEN])
    key = None
    if args.signing_key is not None:
        from arbiter.io.signing import KeyFileError, key_file_is_private, load_key

        try:
            key = load_key(args.signing_key)
        except KeyFileError as exc:
            raise ConfigError(f"--signing-key: {exc}") from None
        if not args.quiet and not key_file_is_private(args.signing_key):
            print(f"{PROG}: warning: signing key file {args.signing_key!r} is readable by others", file=sys.stderr)
    return args, cores, zopts, key, (label, text)



def summary(core) -> str:
    n, t = core.cycle.ledger.episodes_done, core.cycle.ledger.totals
    refused = core.diagnostics(time.time())["refused"]
    if not n:
        return f"no episode finished; refused {refused or 0}"
    return (f"{n} episodes, mean J = {t['J'] / n:.3f}, switches {t['switches'] / n:.2f}, "
            f"{100 * t['human_fraction'] / n:.1f} % human, {core.failsafes} failsafes, refused {refused or 0}")


def _lease_stats(core) -> dict:
    """The exit stats of a core with a lease (issue 27): its role now and what it did."""
    f = getattr(core, "follow", None)
    if f is None:
        return {}
    return {"lease": {"active": f.active, "takeovers": f.takeovers, "yields": f.yields, "followed": f.followed,
                      "steps_followed": f.shadowed, "silent_takeovers": f.silent_takeovers, "steps_back": f.steps_back}}


def main(argv: list[str] | None = None) -> int:
    return run_command(PROG, build_parser, _main, argv)


def _main(argv, stop) -> int:
    import json

    from ..io import recording
    from ..io.mavlink_link import MavlinkLink
    from ..io.zenoh_link import ZenohLink
    from ..io.zenoh_session import ZenohSetupError

    args, cores, zopts, key, (label, text) = _configure(argv)
    log = _log
    fleet = args.fleet is not None
    root = None
    if args.record:
        try:
            root = recording.prepare(args.record)
        except recording.RecordingError as exc:
            raise ConfigError(f"--record: {exc}") from None
    scheme, _, rest = args.mavlink.partition(":")
    host, _, port = rest.rpartition(":")
    lanes = []
    try:
        for i, core in enumerate(cores):
            url = args.mavlink if not fleet else f"{scheme}:{host}:{int(port) + i}"
            d = None if root is None else (recording.prepare(root / core.keys.vehicle) if fleet else root)
            mav = MavlinkLink(url, args.system_id, key, None if d is None else str(d / recording.TLOG),
                              log=None if args.quiet else log, silence=args.telemetry_timeout,
                              component_id=args.component_id)
            recorder = None if d is None else recording.EventLog(
                d, recording.header(core, label, text, time.time(), argv))
            lanes.append(Lane(core, mav, recorder))
    except (recording.RecordingError, ValueError) as exc:  # ConfigError is a ValueError
        for lane in lanes:
            lane.mav.close()
        raise ConfigError(str(exc).splitlines()[0]) from None
    zen = ZenohLink(zopts, [core.keys.vehicle for core in cores],
                    roles=None if args.role == "solo" else {core.keys.vehicle: args.role for core in cores},
                    persons=[] if args.person == "none" else [core.keys.vehicle for core in cores],
                    board=cores[0].config.board)
    service = Service(lanes, zen, log, progress=not args.quiet)
    if not args.quiet:
        who = f"vehicle {cores[0].keys.vehicle}" if not fleet else \
            f"{len(cores)} vehicles {cores[0].keys.vehicle}..{cores[-1].keys.vehicle}"
        log(f"{who}: {args.policy} policy{' (adaptive)' if args.adaptive else ''}{f' (learning, {args.explore})' if args.learn else ''}, "
            f"MAVLink {args.mavlink}{' + i - 1' if fleet else ''} (system {args.system_id}, component {args.component_id}), "
            f"role {args.role}, "
            f"Zenoh {zopts.mode} listen {list(zopts.listen)} connect {list(zopts.connect)}")
    try:
        from ..io.signals import freeze_heap

        freeze_heap()
        service.run(stop, args.duration)
    except ZenohSetupError as exc:
        raise ConfigError(str(exc)) from None
    failed = False
    for core in cores:
        if not args.quiet:
            log((f"{core.keys.vehicle}: " if fleet else "") + summary(core))
        d = core.diagnostics(time.time())
        print(f"{PROG}: stats " + json.dumps({"vehicle": core.keys.vehicle, "episodes": core.cycle.ledger.episodes_done,
                                               "failsafes": core.failsafes, "refused": d["refused"],
                                               "counters": d["counters"], **_lease_stats(core),
                                               "worst_handle_us": round(service.worst_handle * 1e6, 1)}),
              file=sys.stderr, flush=True)
        if core.done and core.config.episodes is not None and core.cycle.ledger.episodes_done < core.config.episodes:
            print(f"{PROG}: error: {core.keys.vehicle} stopped after {core.cycle.ledger.episodes_done} of "
                  f"{core.config.episodes} episodes (see the log above)", file=sys.stderr)
            failed = True
    return 1 if failed else 0
