"""``flipteam arbiter``: the long-running service, a thin I/O shell around :mod:`.arbitration`.

One thread runs the loop: ``epoll`` on the MAVLink sockets and a wake pipe (Zenoh callbacks
enqueue and write one byte), then every event, in arrival order, goes through its vehicle's
``core.handle``; the event and its actions are recorded (``--record``, before they are carried
out: a crash never loses the record of a setpoint sent) and the actions carried out: the vehicle's
at once, the publications once every event of the wake-up has been handled, so that a setpoint
never waits behind Zenoh (:meth:`Service._execute`). A Tick is
fed when a core's next deadline passes (:class:`Deadlines`). HEARTBEAT to each vehicle at 1 Hz,
the vehicles' turns spread over the second (:class:`Rounds`).
(Handling Zenoh samples on Zenoh's own thread, under a lock, saved a thread switch per step
for one vehicle but starved that thread behind the loop's MAVLink work with many: a lock is not
fair. One thread and one queue are.)

Exit status: 0 after SIGINT/SIGTERM, ``--duration`` or ``--episodes``; 1 when the run cannot go on
(the vehicle denied the reset); 2 for a bad configuration, as one line on stderr.
"""

from __future__ import annotations

import heapq
import os
import select
import sys
import threading
import time

from ..wire import protocol as P
from ..core.events import Note, Publish, Tick  # not core.arbitration: `--help` must not load scipy
from ..flipteam.names import EPISODE_FORGETTING, EXPLORATIONS, FORGETTING, LivePolicy
from ..io.cli import (ConfigError, OneLineParser, add_zenoh_flags, finite, fleet_vehicles, non_negative,
                      non_negative_int, positive, positive_int, run_command, zenoh_options)

PROG = "flipteam arbiter"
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
    a("--mavlink", default="udpin:127.0.0.1:14540", metavar="URL", help="pymavlink UDP URL (default %(default)s)")
    a("--system-id", type=int, default=1, help="the vehicle's MAVLink system id (default 1)")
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
        estimator_rate=args.estimator_rate)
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


def _log(text: str) -> None:
    print(f"{PROG}: {text}", file=sys.stderr, flush=True)


class Deadlines:
    """The cores' next deadlines, earliest first: a heap with lazy deletion, O(log N) per change
    and per look. (A scan of every core at every wake-up made a fleet's cost grow as N^2.)"""

    def __init__(self):
        self.at: dict[int, float | None] = {}  # lane index -> its current deadline
        self._heap: list[tuple[float, int]] = []

    def set(self, i: int, deadline: float | None) -> None:
        if self.at.get(i) == deadline:
            return
        self.at[i] = deadline
        if deadline is not None:
            heapq.heappush(self._heap, (deadline, i))

    def first(self) -> float | None:
        heap = self._heap
        while heap and self.at.get(heap[0][1]) != heap[0][0]:  # superseded entries
            heapq.heappop(heap)
        return heap[0][0] if heap else None

    def pop_due(self, now: float) -> list[int]:
        """The lanes whose deadline has passed, in deadline order; their deadlines are cleared."""
        due = []
        while (d := self.first()) is not None and d <= now:
            i = heapq.heappop(self._heap)[1]
            self.at[i] = None
            due.append(i)
        return due


class Rounds:
    """Once-a-period work for each of ``n`` lanes (the HEARTBEAT to the vehicle and the count of its
    strangers, issue 14), spread over the period: lane i's turn at ``t0 + (i + m n) period / n``.
    Done for all lanes at once, it made one long wake-up every second, and the steps that came in
    meanwhile waited behind it. A loop late by more than a period does each lane once and
    goes on from ``now`` (no burst to catch up)."""

    def __init__(self, n: int, period: float, t0: float):
        self.n, self.gap = n, period / n
        self.next_at = t0  # the next lane's turn
        self._i = 0  # the next lane

    def due(self, now: float) -> list[int]:
        """The lanes whose turn came by ``now``, in turn order."""
        lanes = []
        while self.next_at <= now and len(lanes) < self.n:
            lanes.append(self._i)
            self._i = (self._i + 1) % self.n
            self.next_at += self.gap
        if self.next_at <= now:
            self.next_at = now + self.gap
        return lanes


class Lane:
    """One vehicle of the service: its core, its MAVLink link and its recording."""

    def __init__(self, core, mav, recorder=None):
        self.core, self.mav, self.recorder = core, mav, recorder
        self.index = 0  # in the service's lanes
        self.finished = core.done


class Service:
    """The loop: see the module docstring. One process may serve many vehicles (``lanes``):
    one core and one MAVLink link each, one Zenoh session for all."""

    def __init__(self, lanes, zen, log=_log, progress=True):
        self.lanes = list(lanes)
        self.by_vehicle = {lane.core.keys.vehicle: lane for lane in self.lanes}
        self.zen = zen
        self.log, self.progress = log, progress
        self.handle_times: list[float] = []
        self.events = 0
        self.worst_handle = 0.0
        self.outgoing: list = []  # (core, Publish) of this wake-up, published at its end
        # Each core's next deadline, refreshed when that core has handled an event (only its own
        # events move it): the loop must not ask every core at every wake-up of a large fleet.
        self.deadlines = Deadlines()
        for i, lane in enumerate(self.lanes):
            lane.index = i
            self.deadlines.set(i, lane.core.next_deadline())
        self.running = sum(not lane.core.done for lane in self.lanes)  # cores not done

    @property
    def done(self) -> bool:
        return self.running == 0

    def _stats(self) -> dict:
        t = sorted(self.handle_times)
        self.handle_times = []
        pct = (lambda q: round(t[min(len(t) - 1, int(q * len(t)))] * 1e6, 1)) if t else (lambda q: None)
        return {"events": self.events, "handle_p50_us": pct(0.5), "handle_p99_us": pct(0.99),
                "frames_in": sum(lane.mav.frames_in for lane in self.lanes),
                "frames_out": sum(lane.mav.frames_out for lane in self.lanes),
                "frames_passed": sum(lane.mav.frames_passed for lane in self.lanes), "published": self.zen.published,
                "vehicles": len(self.lanes)}

    def _execute(self, lane, actions) -> None:
        """The vehicle's actions at once, the publications once the wake-up's events (then its Ticks)
        are handled (:meth:`_publish`): a step's setpoint goes to its vehicle before the step's
        decision and state go on Zenoh, and before another vehicle's event of the same wake-up is
        handled. The recording keeps the core's order (replay compares it); only the carrying out
        is reordered."""
        for a in actions:
            if isinstance(a, Publish):
                self.outgoing.append((lane.core, a))
            elif isinstance(a, Note):
                if self.progress:
                    self.log(a.text if len(self.lanes) == 1 else f"{lane.core.keys.vehicle}: {a.text}")
            else:
                lane.mav.execute(a)

    def _publish(self) -> None:
        """The wake-up's publications, in the order the cores made them, then the episodes' log
        lines: an episode's summary comes just before the next episode's first decision, which
        must not wait for it to be decoded and written."""
        for core, a in self.outgoing:
            self.zen.publish(a.key, a.payload)
        for core, a in (self.outgoing if self.progress else ()):  # --quiet: no second pass
            if a.key == core.keys.episode:
                e = P.decode(a.payload)
                total = f"/{core.config.episodes}" if core.config.episodes else ""
                who = f"{e.vehicle} " if len(self.lanes) > 1 else ""
                self.log(f"{who}episode {e.episode}{total}: J = {e.J:.3f}, {e.switches} switches, "
                         f"{100 * e.human_fraction:.0f} % human, p_hat = {e.p_hat:.3f}"
                         + (f", {e.failsafes} failsafes" if e.failsafes else ""))
        self.outgoing.clear()

    def feed(self, lane, ev) -> None:
        t0 = time.perf_counter()
        actions = lane.core.handle(ev)
        dt = time.perf_counter() - t0
        self.handle_times.append(dt)
        self.worst_handle = max(self.worst_handle, dt)
        self.events += 1
        computed = lane.core.compute.take() if lane.core.compute.entries else ()
        if lane.recorder is not None:
            lane.recorder.write(ev, actions, computed)
        self._execute(lane, actions)
        self.deadlines.set(lane.index, lane.core.next_deadline())
        if lane.core.done and not lane.finished:
            lane.finished = True
            self.running -= 1

    def run(self, stop: threading.Event, duration: float | None = None) -> None:
        wake_r, wake_w = os.pipe()
        os.set_blocking(wake_r, False)
        os.set_blocking(wake_w, False)
        self.zen.wake_fd = wake_w
        try:
            self.zen.open()
            self._loop(stop, duration, wake_r)
        finally:
            self.zen.close()
            for lane in self.lanes:
                lane.mav.close()
                if lane.recorder is not None:
                    lane.recorder.close()
            os.close(wake_r)
            os.close(wake_w)

    def _loop(self, stop, duration, wake_r) -> None:
        sys.setswitchinterval(0.0005)  # Zenoh's threads get the GIL soon to enqueue a sample
        by_fd = {lane.mav.fileno(): lane for lane in self.lanes}
        # epoll: the cost of a wake-up is O(ready sockets), not O(N) as with select (Linux; poll()
        # elsewhere, which takes milliseconds)
        epoll = hasattr(select, "epoll")
        poller, scale = (select.epoll(), 1.0) if epoll else (select.poll(), 1000.0)
        for fd in (*by_fd, wake_r):
            poller.register(fd, select.POLLIN)
        end = None if duration is None else time.monotonic() + duration
        beats = Rounds(len(self.lanes), 1.0, time.monotonic())
        # The loop's own figures for the Ticks (_stats: O(vehicles)), computed at most every 0.1 s:
        # a fleet's ticks are spread over the second, and one computation per tick grew as N^2.
        stats, stats_t = None, float("-inf")
        try:
            while not stop.is_set() and not self.done:
                mono = time.monotonic()
                if end is not None and mono >= end:
                    break
                events = []
                for i in beats.due(mono):
                    lane = self.lanes[i]
                    lane.mav.heartbeat()
                    events += [(lane, ev) for ev in lane.mav.strangers()]  # counted at 1 Hz (issue 14)
                timeout = min(0.2, beats.next_at - mono)
                first = self.deadlines.first()
                if first is not None:
                    timeout = min(timeout, first - time.time())
                if events:
                    timeout = 0.0
                woken = False  # by a Zenoh callback: its samples are queued
                for fd, _ in poller.poll(max(0.0, timeout) * scale):
                    if fd == wake_r:
                        woken = True
                        try:
                            os.read(wake_r, 4096)
                        except BlockingIOError:
                            pass
                        continue
                    lane = by_fd[fd]
                    # One datagram per readiness: epoll is level-triggered, so a socket with
                    # more waiting is reported again at once. Draining each socket would cost
                    # a recv that fails (EAGAIN) per datagram when, as in a fleet, one is waiting,
                    # and would let a flooded link hold up the others.
                    events += [(lane, ev) for ev in lane.mav.receive(1)]
                if woken:  # a sample queued without a byte is drained with the one that wrote it (ZenohLink.receive)
                    events += [(self.by_vehicle[v], ev) for v, ev in self.zen.receive()]
                if len(events) > 1:
                    events.sort(key=lambda pair: pair[1].now)  # stable: arrival order across the links
                for lane, ev in events:
                    self.feed(lane, ev)
                if self.outgoing:
                    self._publish()  # before the Ticks: a decision does not wait for the diagnostics
                now = time.time()
                due = self.deadlines.pop_due(now)
                if due:
                    if now - stats_t >= 0.1:
                        stats, stats_t = self._stats(), now
                    for i in due:
                        self.feed(self.lanes[i], Tick(now=now, stats=stats))
                    self._publish()
            for lane in self.lanes:  # the strangers of the last second, counted (issue 14)
                for ev in lane.mav.strangers():
                    self.feed(lane, ev)
            self._publish()
        finally:
            if epoll:
                poller.close()


def summary(core) -> str:
    n, t = core.cycle.ledger.episodes_done, core.cycle.ledger.totals
    refused = core.diagnostics(time.time())["refused"]
    if not n:
        return f"no episode finished; refused {refused or 0}"
    return (f"{n} episodes, mean J = {t['J'] / n:.3f}, switches {t['switches'] / n:.2f}, "
            f"{100 * t['human_fraction'] / n:.1f} % human, {core.failsafes} failsafes, refused {refused or 0}")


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
                              log=None if args.quiet else log, silence=args.telemetry_timeout)
            recorder = None if d is None else recording.EventLog(
                d, recording.header(core, label, text, time.time(), argv))
            lanes.append(Lane(core, mav, recorder))
    except (recording.RecordingError, ValueError) as exc:  # ConfigError is a ValueError
        for lane in lanes:
            lane.mav.close()
        raise ConfigError(str(exc).splitlines()[0]) from None
    zen = ZenohLink(zopts, [core.keys.vehicle for core in cores])
    service = Service(lanes, zen, log, progress=not args.quiet)
    if not args.quiet:
        who = f"vehicle {cores[0].keys.vehicle}" if not fleet else \
            f"{len(cores)} vehicles {cores[0].keys.vehicle}..{cores[-1].keys.vehicle}"
        log(f"{who}: {args.policy} policy{' (adaptive)' if args.adaptive else ''}{f' (learning, {args.explore})' if args.learn else ''}, "
            f"MAVLink {args.mavlink}{' + i - 1' if fleet else ''} (system {args.system_id}, component 191), "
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
                                               "counters": d["counters"],
                                               "worst_handle_us": round(service.worst_handle * 1e6, 1)}),
              file=sys.stderr, flush=True)
        if core.done and core.config.episodes is not None and core.cycle.ledger.episodes_done < core.config.episodes:
            print(f"{PROG}: error: {core.keys.vehicle} stopped after {core.cycle.ledger.episodes_done} of "
                  f"{core.config.episodes} episodes (see the log above)", file=sys.stderr)
            failed = True
    return 1 if failed else 0
