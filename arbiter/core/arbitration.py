"""The arbiter's brain, sans-I/O: events in, actions out, deterministic given its inputs.

No sockets and no clock: every event carries ``now`` (the shell's unix time when it arrived), so
the service, the tests and :mod:`arbiter.io.recording`'s replay drive the same code to the same
actions. The decision is the offline evaluation's: :meth:`Policy.decide` at (k, x_hat, alpha_k),
then :func:`arbiter.flipteam.authority.next_authority` (eqs. 3-4) with what the operator actually
did, and the cost of eq. 5 with :mod:`arbiter.flipteam.cost`.

One control step k (the vehicle's telemetry sample at ``t0 + (k-1) dt``):

1. the Kalman filter turns the sample into x_hat_k; publish ``state`` and the ``decision``
   (pi_H, pi_A) of the policy under alpha_k;
2. wait for the operator's intent for (episode, k), and for the setpoint of whoever will hold
   authority: the operator's (``operator/setpoint``) or, with external autonomy, the autonomy's;
   internal autonomy is w = W_k x_hat. Zenoh does not order samples across keys: both are
   matched by (episode, k), in either order;
3. alpha_{k+1} = next_authority(alpha_k, pi_H', pi_A, exercised) with pi_H' the operator's
   answer: a human override is always honoured (the human has the higher authority), and an
   override called for but not exercised keeps A. An operator that is lost (liveliness token
   gone, or no answer within ``operator_timeout``) while holding authority loses it to autonomy:
   a failsafe. No usable source: a hold setpoint;
4. forward u_k to the vehicle for its step (lockstep: the vehicle then advances); count the
   stage cost; update p_hat: eq. 25 within the episode, eq. 24 counts across episodes, on
   override opportunities only (see :mod:`arbiter.flipteam.estimators`); alert when p_hat
   drops below p_lower_k (Theorem 2, the paper's decision rule).

After step L the next sample is x_{L+1}: the terminal cost closes the episode, which is published;
the next one starts at once, or after a reset of the simulated vehicle (``reset_vehicle``).

What is here: the dispatch of events, the :class:`Phase` of the arbiter and its deadlines. The
rest has a module each: the configuration (:mod:`.config`), events and actions (:mod:`.events`),
the control step k from decision to setpoint (:mod:`.step`), the setpoint sources and their
selection (:mod:`.sources`), the telemetry clock
(:mod:`.vehicle_clock`), the state estimate (:mod:`.estimation`), the episodes' account
(:mod:`.episode`), the operator's propensity (:mod:`.propensity`), the diagnostics' format
(:mod:`.diagnostics`). The data flow one way: the Arbiter asks its parts, each returns what it
decided (the step cycle its actions, in order), and the Arbiter carries it on; the parts keep
their own counters and status, which the Arbiter reads. The core imports only
:mod:`arbiter.flipteam` (and :mod:`arbiter.wire`) beside itself.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Any

from ..wire import protocol as P
from .config import ArbiterConfig, ConfigurationError, check
from .attention import BUSY_ELSEWHERE
from .board import on_request
from .diagnostics import counters, snapshot
from .episode import RECENT_EPISODES
from .estimation import AltitudeEstimator
from .events import (Action, CommandAck, Event, Forward, LandedState, Liveliness, MavlinkRefused, Note, Publish,
                     ResetAck, ResetVehicle, Sample, StatusText, Telemetry, Tick, VehicleHeartbeat)
from .offboard import Offboard
from .propensity import OperatorPropensity
from .sources import Sources
from .standby import follower_for
from .step import StepCycle
from .vehicle_clock import Verdict, VehicleClock
from ..flipteam.scenario import Scenario, episode_x1
from ..flipteam.tables import model_data, model_of
from .computed import Computations

# Names of the core's interface, imported from here by the shells, the tools and the tests.
__all__ = ["Action", "Arbiter", "ArbiterConfig", "ConfigurationError", "Event", "Forward", "Liveliness",
           "MavlinkRefused", "Note", "Phase", "Publish", "RECENT_EPISODES", "ResetAck", "ResetVehicle", "Sample",
           "Telemetry", "Tick", "VehicleHeartbeat"]


#: The Arbiter's counters (the others are the step cycle's, :data:`.step.STEP_COUNTERS`).
ARBITER_COUNTERS = ("telemetry", "telemetry_repeats", "resets", "episodes_aborted")


class Phase(StrEnum):
    WAITING = "waiting"  # for telemetry (and an operator, up to await_operator) before an episode
    RESETTING = "resetting"  # the vehicle to the episode's x_1, until it acknowledges
    STARTING = "starting"  # the next sample is x_1 of a new episode
    IDLE = "idle"  # step k - 1 forwarded; the sample of step k is awaited
    AWAITING = "awaiting"  # step k decided and published; its answers are awaited
    LOST = "lost"  # telemetry lost: forwarding stopped until it comes back
    DONE = "done"  # every episode ran, or the vehicle denied a reset


# The phases (and the clock's verdicts) by module name: an Enum member looked up on its class costs
# ~0.1 us in Python 3.11, and one control step looked up some twenty (bench/handle.py).
WAITING, RESETTING, STARTING, IDLE, AWAITING, LOST, DONE = Phase
NEW, REPEAT, STALE, RESTARTED = Verdict

#: Arbiter.handle's skip of :meth:`Arbiter._on_time` (issue 27: ~100 bytecodes at every event of a fleet).
#: _on_time acts on time only where a deadline of :func:`next_deadline` has passed (the answers', the
#: resend's, the telemetry's, the diagnostics'), and an event makes none at or before its own ``now``
#: (each is ``now`` plus a positive duration): so while ``now`` is before the deadline known after the
#: last event, it has nothing to do. Always run: in the phases whose step depends on more than time
#: (WAITING: the operator; RESETTING), for a core with a standby's follower, and when the deadline is
#: UNKNOWN (the first event, or the last one was the follower's).
UNKNOWN = object()
_ALWAYS = (WAITING, RESETTING)


def reset_x1(compute: Computations, scenario: Scenario, seed: int, episode: int) -> list[float]:
    """x_1 of ``episode`` for the vehicle's reset (a normal draw: the C library's exp and log)."""
    return compute("x1", {"seed": seed, "episode": episode},
                   lambda: episode_x1(scenario.x1_mean, scenario.x1_cov, seed, episode).tolist(), list)


def abort_episode(a: Arbiter, why: str) -> None:
    """The episode in flight ends without its summary (telemetry lost, the vehicle restarted ...)."""
    if a.phase in (IDLE, AWAITING) and a.cycle.k >= 1:
        a.own["episodes_aborted"] += 1
        a.out.append(Note(text=f"episode {a.cycle.episode} aborted at step {a.cycle.k}: {why}"))
    a.cycle.abort()


def resend_due(a: Arbiter) -> float | None:
    """When the Arbiter ``a``'s last setpoint is to be sent again (the vehicle has not moved on since)."""
    return a.cycle.resend_due(a.clock.last_ms) if a.phase is IDLE else None


def next_deadline(a: Arbiter) -> float | None:
    """:meth:`Arbiter.next_deadline`: the earliest of the parts' deadlines: the diagnostics, the resend
    (IDLE), the pending step's answers, the reset's (RESETTING) or the operator's wait (WAITING), the
    telemetry's, the offboard manager's. Written out, each only where its phase has one: the loop asks
    it after every event of a fleet (a loop over a tuple of all seven cost 171 bytecodes an event)."""
    c, phase, earliest = a.config, a.phase, a.next_diagnostics
    if phase is IDLE and (t := a.cycle.resend_due(a.clock.last_ms)) is not None:
        earliest = t if earliest is None or t < earliest else earliest
    if (pending := a.cycle.pending) is not None:
        t = pending.t_decided + a.sources.wait_limit()
        earliest = t if earliest is None or t < earliest else earliest
    if phase is RESETTING and a.t_reset is not None:
        t = a.t_reset + c.reset_timeout
        earliest = t if earliest is None or t < earliest else earliest
    elif phase is WAITING and a.t_first is not None and c.await_operator > 0:
        t = a.t_first + c.await_operator
        earliest = t if earliest is None or t < earliest else earliest
    if (due := telemetry_due_since(a)) is not None:
        t = due + c.telemetry_timeout
        earliest = t if earliest is None or t < earliest else earliest
    if a.offboard.active and (t := a.offboard.next_deadline()) is not None:
        earliest = t if earliest is None or t < earliest else earliest
    return earliest


def telemetry_due_since(a: Arbiter) -> float | None:
    """Since when a telemetry sample has been due (None: none is due now): the latest of three times."""
    due, t_forward, t_reset = a.clock.t_heard, a.cycle.t_forward, a.t_reset  # no generator: every event
    if (a.phase is not IDLE and a.phase is not STARTING) or due is None:
        return None
    return max(due, due if t_forward is None else t_forward, due if t_reset is None else t_reset)


class Arbiter:
    """The arbitration core of one vehicle. ``handle(event)`` returns the actions to carry out;
    ``next_deadline()`` is when a :class:`Tick` is next needed; ``done`` once ``episodes`` ran.
    The rest is read from the parts: ``cycle`` (its ``ledger``), ``propensity``, ``sources`` ..."""

    def __init__(self, scenario: Scenario, config: ArbiterConfig, sender: str,
                 compute: Computations | None = None):
        """``compute``: where the tables (the model's LQR gains too) and draws come from (:mod:`.computed`)."""
        check(config, scenario)
        self.compute = Computations() if compute is None else compute
        self.scenario, self.config = scenario, config
        self.model = self.compute("model", {}, lambda: model_data(scenario.model), model_of, shared=True)
        self.L = self.model.L
        self.keys = P.VehicleKeys(config.vehicle)
        self.inbox = P.Inbox(config.vehicle, max_age=config.max_age,
                             future_tolerance=config.future_tolerance,
                             kinds=(P.Intent, P.Setpoint) + ((P.Person,) if config.person != "none" else ()))
        self.outbox = P.Outbox(config.vehicle, sender)
        self.target = scenario.target_altitude if config.target_altitude is None else config.target_altitude
        self.estimator = AltitudeEstimator(self.target, config.measurement_sigma, config.process_noise)
        self.clock = VehicleClock()
        self.sources = Sources(config.operator_timeout, config.autonomy, config.autonomy_timeout, config.u_limit,
                               self.model)
        self.propensity = OperatorPropensity(self.model, config, self.compute)
        self.cycle = StepCycle(self.model, config, self.sources, self.propensity, self.outbox, scenario.dt)
        # PX4/ArduPilot (issue 25): the offboard manager, wired; inert on the generic vehicle
        self.offboard = self.cycle.offboard = Offboard(config.autopilot, config.engage, self.cycle.alert,
                                                       self.cycle.dt_ms, config.u_limit, self.sources.autonomy.W)
        self.follow = follower_for(self)  # the lease and the active's stream (.standby); None: solo
        self.own = dict.fromkeys(ARBITER_COUNTERS, 0)  # the Arbiter's counters
        self.out: list[Action] = []  # the actions of the event being handled
        self.phase = WAITING
        self.shell_stats: dict[str, Any] = {}
        self.refused: dict[str, int] = {}
        # Deadlines run from these unix times (and from the cycle's t_forward, t_resent).
        self.t_first: float | None = None  # the first event (await_operator)
        self.t_reset: float | None = None  # the last reset command
        self.next_diagnostics: float | None = None
        self._deadline: float | None | object = UNKNOWN  # next_deadline() after the last event handled in full

    # What the shells, the tools and the tests read (the rest: the parts, directly).
    episode = property(lambda self: self.cycle.episode)
    k = property(lambda self: self.cycle.k)
    is_H = property(lambda self: self.cycle.is_H)
    pending = property(lambda self: self.cycle.pending)
    failsafes = property(lambda self: self.cycle.failsafes)
    results = property(lambda self: self.cycle.ledger.results)
    done = property(lambda self: self.phase is DONE)
    counters = property(lambda self: counters(self.own, self.cycle.counters))  # the diagnostics' order

    def handle(self, ev: Event) -> list[Action]:
        """Consume one event; return the actions it causes, in order."""
        self.out, now, known, self._deadline = [], ev.now, self._deadline, UNKNOWN  # known: see _on_time's skip
        if self.t_first is None:
            self.t_first, self.next_diagnostics = now, now + self.config.diagnostics_phase
        if self.follow is not None and (out := self.follow.handle(self, ev)) is not None:
            return out  # the lease, the active's stream, and every event of a standby (.standby)
        if isinstance(ev, Telemetry):
            self._on_telemetry(ev)
        elif isinstance(ev, Sample):
            self._on_sample(ev)
        elif isinstance(ev, Liveliness):
            self._on_liveliness(ev)
        elif isinstance(ev, ResetAck):
            self._on_reset_ack(ev)
        elif isinstance(ev, (VehicleHeartbeat, LandedState, StatusText, CommandAck)):
            self.out += self.offboard.on_event(ev)  # HEARTBEAT's mode: offboard.vehicle_mode
        elif isinstance(ev, MavlinkRefused):
            self.refused[key] = self.refused.get(key := f"mavlink/{ev.reason}", 0) + ev.count
        elif isinstance(ev, Tick):
            self.shell_stats = dict(ev.stats)
            self.out += self.offboard.on_timer(now)
        if known is UNKNOWN or known is not None and now >= known or self.phase in _ALWAYS or self.follow is not None:
            self._on_time(now)
        if self.offboard.active:  # every setpoint sent is the stream the autopilot watches
            self.out += self.offboard.sent(now, self.out)
        self._deadline = next_deadline(self)
        return self.out

    def next_deadline(self) -> float | None:
        """The earliest time at which the core wants a :class:`Tick` (each is checked in :meth:`_on_time`)."""
        return next_deadline(self) if (d := self._deadline) is UNKNOWN else d

    def _on_time(self, now: float) -> None:
        """Whatever is due at ``now``, in this order (each sees what the previous did)."""
        c, cycle, out = self.config, self.cycle, self.out
        if self.phase is WAITING and self.clock.t_heard is not None and self.offboard.engagement.kind is not None:
            if self.sources.operator.alive or c.await_operator <= 0 or now >= self.t_first + c.await_operator:
                self._start_episode(now)
        elif self.phase is RESETTING and now >= self.t_reset + c.reset_timeout:
            out.append(Note(text="vehicle did not acknowledge the reset: sending it again"))
            self._send_reset(now, again=True)
        if cycle.pending is not None and now >= cycle.pending.t_decided + self.sources.wait_limit():
            self._resolve(now)
        if self.phase is IDLE and (resend := cycle.resend_due(self.clock.last_ms)) is not None and now >= resend:
            out.append(cycle.resend(now))  # resend_due(self), without its call at every event
        due = telemetry_due_since(self)
        if due is not None and now - due > c.telemetry_timeout:
            out.append(Note(text=f"telemetry lost: no sample for {c.telemetry_timeout:g} s; forwarding "
                                 f"stopped (the vehicle's failsafe holds)"))
            abort_episode(self, "telemetry lost")
            self.phase = LOST
            out.append(cycle.alert(now, "telemetry-lost"))
        if self.next_diagnostics is not None and now >= self.next_diagnostics:
            key_expr, payload = self.outbox.encode(P.Diagnostics, k=cycle.k, episode=cycle.episode, stamp=now,
                                                   fields=self.diagnostics(now))
            out.append(Publish(key=key_expr, payload=payload))
            self.next_diagnostics = max(self.next_diagnostics + c.diagnostics_period, now)

    def _start_episode(self, now: float) -> None:
        if self.config.episodes is not None and self.cycle.ledger.episodes_done >= self.config.episodes:
            self.phase = DONE
        elif self.config.reset_vehicle:
            self._send_reset(now)
        else:
            self.phase = STARTING

    def _send_reset(self, now: float, again: bool = False) -> None:
        episode = self.cycle.episode + (0 if again else 1)
        x1 = reset_x1(self.compute, self.scenario, self.config.seed, episode)
        self.out.append(ResetVehicle(altitude=float(self.target + x1[0]), velocity=float(x1[1])))
        self.own["resets"] += 1
        self.phase = RESETTING
        self.t_reset = now

    def _on_reset_ack(self, ev: ResetAck) -> None:
        if self.phase is not RESETTING:
            self._refuse("mavlink/unexpected-reset-ack")
        elif not ev.accepted:
            self.out.append(Note(text="vehicle denied the reset: stopping"))
            self.phase = DONE
        else:
            self.phase = STARTING
            self.clock.restart(reset=True)  # the vehicle's clock restarts at 0

    def _begin_episode(self, ms: int) -> None:
        self.out += self.cycle.begin(ms)
        self.phase = IDLE
        if self.config.reset_vehicle:
            self.estimator.restart()

    def _on_telemetry(self, ev: Telemetry) -> None:
        self.own["telemetry"] += 1
        now, ms, cycle = ev.now, ev.time_boot_ms, self.cycle
        if self.phase is LOST:
            self.out.append(Note(text="telemetry restored"))
            self.phase = WAITING
            self.clock.restart()
            self.estimator.restart()
        self.clock.t_heard = now
        if self.phase is RESETTING:
            return  # samples of the previous episode still in flight
        last_ms = self.clock.last_ms
        verdict = self.clock.observe(ms)
        if verdict is REPEAT:
            self.own["telemetry_repeats"] += 1
            if self.phase is IDLE and cycle.repeat_unanswered(ms, now):
                self.out.append(cycle.resend(now))  # the vehicle still waits at the step we answered
            return
        if verdict is STALE:  # a late copy (a reordering link) or a restarted vehicle: the next tells
            self._refuse("telemetry/stale")
            return
        if verdict is RESTARTED:
            self._refuse("telemetry/time-went-back")
            self.out.append(Note(text=f"vehicle clock went back ({last_ms} -> {ms} ms): vehicle restarted?"))
            abort_episode(self, "vehicle restarted")
            self.estimator.restart()
            self.phase = WAITING
            self._on_time(now)
            if self.phase is RESETTING:
                return
            self.clock.observe(ms)  # the first sample of the restarted vehicle's clock
        if self.offboard.engagement.kind is None:  # --autopilot auto before the first HEARTBEAT: no step
            self.estimator.take(ms, 0.0, ev.altitude, ev.velocity)  # until it says which vehicle this is
            return
        if self.offboard.active and not self.offboard.flying:  # no arbitrated step (.offboard)
            if self.phase is not WAITING and self.phase is not DONE:
                abort_episode(self, f"the vehicle is not engaged ({self.offboard.engagement.status})")
                self.phase = WAITING
            self.out += self.offboard.stream(self.cycle, self.estimator, ev)
            return
        if self.phase is WAITING:
            self._on_time(now)
        if self.phase is STARTING:
            self._begin_episode(ms)
        elif self.phase is AWAITING and cycle.due(ms, ahead=1):
            self._resolve(now, force=True)  # realtime: the next step is due, decide without them
        u = cycle.u_applied  # flown until the vehicle has this sample's answer
        control = self.phase is IDLE and cycle.due(ms)  # asked once a sample, and again after each step
        while control and ms > cycle.t_k() and self.estimator.initialised \
                and self.config.estimator_rate == "telemetry":  # a step's x_hat is at t_k, on the grid
            self._step(now, cycle.t_k(), self.estimator.predict_to(cycle.t_k(), u))
            control = self.phase is IDLE and cycle.due(ms)
        if control or self.config.estimator_rate == "telemetry" or not self.estimator.initialised:
            x = self.estimator.take(ms, u, ev.altitude, ev.velocity)
            if control:
                self._step(now, ms, x)

    def _step(self, now: float, ms: int, x) -> None:
        """Step k at x_hat_k; after step L, x_{L+1} closes the episode (and may open the next)."""
        cycle = self.cycle
        if cycle.k <= self.L:
            self.out += cycle.decide(now, ms, x)  # and its setpoint, if no answer is awaited
            self.phase = AWAITING if cycle.pending is not None else IDLE
            return
        self.out += cycle.finish(now, x)
        self._start_episode(now)
        if self.phase is STARTING:  # no reset: this sample is x_1 of the next episode too
            self._begin_episode(ms)
            self._step(now, ms, x)

    def _on_liveliness(self, ev: Liveliness) -> None:
        if ev.key != self.keys.operator_alive:
            self._refuse("liveliness/unexpected-key")
            return
        self.out += self.sources.operator.token(ev.key, ev.alive, self.cycle.is_H)
        if not ev.alive and self.cycle.pending is not None:
            self._resolve(ev.now)

    def _on_sample(self, ev: Sample) -> None:
        if self.cycle.board is not None and ev.key.endswith("/request"):  # another vehicle's (.board)
            on_request(self, ev, self.phase is AWAITING)
            self.phase = IDLE if self.phase is AWAITING and self.cycle.pending is None else self.phase
            return
        msg = self.inbox.receive(ev.payload, ev.key, ev.now)
        if not isinstance(msg, P.Refusal):  # a refusal is counted by the inbox
            self._file(msg, ev.now)

    def _file(self, msg, now: float) -> None:  # an input (the standby's too): the person, or a step's answer
        if type(msg) is P.Person:  # the fleet's person (.attention): no answer to a step
            self.cycle.attention.hear(msg, now)
            return
        refusal = self.cycle.answer(msg, now)
        if refusal is not None:
            self._refuse(refusal)
        if refusal is None or refusal == BUSY_ELSEWHERE:  # that one is filed as an idle answer
            self._resolve(now)

    def _resolve(self, now: float, force: bool = False) -> None:
        actions = self.cycle.resolve(now, force)
        if actions is not None:
            self.out += actions
            self.phase = IDLE

    def _refuse(self, reason: str) -> None:
        self.refused[reason] = self.refused.get(reason, 0) + 1

    def diagnostics(self, now: float) -> dict[str, Any]:
        """The 1 Hz diagnostics' fields: a :class:`.diagnostics.Snapshot` of what each part says."""
        return snapshot(self, now, self.phase is LOST)
