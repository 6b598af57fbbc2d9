"""The arbiter's brain, sans-I/O: events in, actions out, deterministic given its inputs.

No sockets and no clock: every event carries ``now`` (the shell's unix time when it arrived), so
the service, the tests and :mod:`arbiter.recording`'s replay drive the same code to the same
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
   override opportunities only (see :mod:`arbiter.flipteam.propensity`); alert when p_hat
   drops below p_lower_k (Theorem 2, the paper's decision rule).

After step L the next sample is x_{L+1}: the terminal cost closes the episode, which is published;
the next one starts at once, or after a reset of the simulated vehicle (``reset_vehicle``).
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any, Literal, Union

import msgspec
import numpy as np

from . import protocol as P
from .estimation import AltitudeEstimator
from ..evaluation.montecarlo import episode_x1
from ..evaluation.strategies import Solved, policy_for
from ..flipteam.authority import next_authority
from ..flipteam.cost import stage_cost, terminal_cost
from ..flipteam.policy import Decision, Policy
from ..flipteam.propensity import EpisodeCounts, SmoothedPropensity, decision_rule
from ..flipteam.scenario import Scenario
from ..flipteam.threshold import thresholds

POLICIES = ("theorem", "state", "optimal")
RECENT_EPISODES = 1000  # episode summaries kept in memory (Arbiter.results)
#: The hold setpoint when no controller is usable: u = -(e + 2 v), a critically damped
#: second-order hold (natural frequency 1 rad/s) on the altitude error e.
HOLD_GAINS = (1.0, 2.0)


class ArbiterConfig(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """Everything that shapes the core's behaviour (recorded in the header of every recording)."""

    vehicle: str = "v1"
    policy: Literal["theorem", "state", "optimal"] = "optimal"
    adaptive: bool = False  # decide on the learnt profile (eq. 24) instead of the scenario's p
    adapt_every: int = 10  # episodes between re-solves of the adaptive policy
    adapt_directions: int = 512  # direction set of those re-solves (see flipteam.optimum)
    autonomy: Literal["internal", "external"] = "internal"
    operator_timeout: float = 0.25  # s for the operator's answer to a decision
    autonomy_timeout: float = 0.25  # s for an external autonomy setpoint
    telemetry_timeout: float = 1.5  # s without telemetry (when it is due) = telemetry lost
    reset_timeout: float = 1.0  # s before a reset command is sent again
    resend_after: float = 0.2  # s without the next sample after a forward: send it again (lost?)
    await_operator: float = 0.0  # s to wait for an operator before the first episode
    episodes: int | None = None  # stop after this many episodes (None: run for ever)
    reset_vehicle: bool = False  # reset the simulated vehicle to a drawn x_1 at each episode
    seed: int = 0  # x_1 of episode e is drawn from default_rng([seed, e])
    target_altitude: float | None = None  # None: the scenario's
    u_limit: float = 20.0  # |u| beyond this is refused from a source and clipped from autonomy
    smoothing: float = 0.9  # lambda of eq. 25
    prior: float = 0.5  # p_hat before any opportunity
    prior_weight: float = 1.0  # Beta pseudo-count of the prior in eq. 24
    clip: float = 0.01  # the adaptive profile is kept in [clip, 1 - clip]
    measurement_sigma: tuple[float, float] = (0.01, 0.01)  # Kalman R: altitude [m], velocity [m/s]
    # The Kalman filter takes every sample ("telemetry"), or only those of control steps
    # ("control": exact for the noise-free zero-order hold, a fifth of the cost at 50 Hz / 10 Hz).
    estimator_rate: Literal["telemetry", "control"] = "telemetry"
    process_noise: float = 1e-3  # Kalman Q spectral density [m^2/s^3]
    diagnostics_period: float = 1.0  # s
    max_age: float = 2.0  # s: older Zenoh messages are stale
    future_tolerance: float = 0.5  # s


# ---------------------------------------------------------------------------------------------
# Events (what the shells feed in) and actions (what the core asks the shells to do)


class _Event(msgspec.Struct, kw_only=True, frozen=True, tag_field="type"):
    now: float  # unix time [s] at which the shell received it


class Telemetry(_Event, kw_only=True, frozen=True, tag="telemetry"):
    """One vehicle sample (LOCAL_POSITION_NED, converted to up): its boot time and (h, v)."""

    time_boot_ms: int
    altitude: float
    velocity: float


class VehicleHeartbeat(_Event, kw_only=True, frozen=True, tag="heartbeat"):
    mode: int  # plant_sim custom_mode: 0 hold, 1 offboard, 2 failsafe


class ResetAck(_Event, kw_only=True, frozen=True, tag="reset-ack"):
    accepted: bool


class MavlinkRefused(_Event, kw_only=True, frozen=True, tag="mavlink-refused"):
    """A MAVLink input the shell refused (bad CRC, foreign system, non-finite field ...)."""

    reason: str


class Sample(_Event, kw_only=True, frozen=True, tag="sample"):
    """A Zenoh data sample, raw: validation is the core's (so replay reproduces refusals)."""

    key: str
    payload: bytes


class Liveliness(_Event, kw_only=True, frozen=True, tag="liveliness"):
    key: str
    alive: bool


class Tick(_Event, kw_only=True, frozen=True, tag="tick"):
    """Time passes; ``stats``: the shell's own figures (loop time ...) for the diagnostics."""

    stats: dict[str, Any] = {}


Event = Union[Telemetry, VehicleHeartbeat, ResetAck, MavlinkRefused, Sample, Liveliness, Tick]


class _Action(msgspec.Struct, kw_only=True, frozen=True, tag_field="type"):
    pass


class Forward(_Action, kw_only=True, frozen=True, tag="forward"):
    """Send u as the setpoint of the vehicle's step ``time_boot_ms`` (step k of ``episode``)."""

    episode: int
    k: int
    time_boot_ms: int
    u: list[float]
    source: Literal["operator", "autonomy", "hold"]
    resend: bool = False


class Publish(_Action, kw_only=True, frozen=True, tag="publish"):
    key: str
    payload: bytes


class ResetVehicle(_Action, kw_only=True, frozen=True, tag="reset"):
    altitude: float
    velocity: float


class Note(_Action, kw_only=True, frozen=True, tag="note"):
    """A line for the log: something an operator of the service wants to know."""

    text: str


Action = Union[Forward, Publish, ResetVehicle, Note]


# ---------------------------------------------------------------------------------------------


class ConfigurationError(ValueError):
    """The configuration cannot drive this scenario; one line."""


def make_policy(name: str, model) -> Policy:
    """The policy ``theorem``, ``state`` or ``optimal`` of ``model`` (the evaluation's own)."""
    return policy_for(f"flipteam-{name}", Solved(model))


class _Pending:
    """A decision published, waiting for its answers."""

    __slots__ = ("k", "x", "decision", "t_decided", "intent", "setpoints", "time_boot_ms")

    def __init__(self, k, x, decision, t_decided, time_boot_ms):
        self.k, self.x, self.decision, self.t_decided = k, x, decision, t_decided
        self.time_boot_ms = time_boot_ms
        self.intent: P.Intent | None = None
        self.setpoints: dict[str, P.Setpoint] = {}


class _EpisodeTally:
    __slots__ = ("J", "switches", "human_steps", "opportunity_steps", "override_steps",
                 "spontaneous", "failsafes")

    def __init__(self):
        self.J = 0.0
        self.switches = self.human_steps = self.spontaneous = self.failsafes = 0
        self.opportunity_steps: list[int] = []
        self.override_steps: list[int] = []


class Arbiter:
    """The arbitration core of one vehicle. ``handle(event)`` returns the actions to carry out;
    ``next_deadline()`` is when a :class:`Tick` is next needed; ``done`` once ``episodes`` ran."""

    def __init__(self, scenario: Scenario, config: ArbiterConfig, sender: str, policy: Policy | None = None):
        """``policy``: the policy ``config.policy`` of ``scenario.model`` if already solved (the
        vehicles of a fleet share one; policies are immutable); solved here otherwise."""
        model = scenario.model
        if model.n != 2 or model.B.shape[2] != 1:
            raise ConfigurationError(f"scenario {scenario.name!r}: the live vehicle needs n = 2, m = 1 "
                                     f"(altitude error, vertical velocity; acceleration), got n = "
                                     f"{model.n}, m = {model.B.shape[2]}")
        if scenario.dt is None or abs(scenario.dt * 1000 - round(scenario.dt * 1000)) > 1e-9:
            raise ConfigurationError(f"scenario {scenario.name!r}: dt must be a whole number of ms")
        if config.reset_vehicle and scenario.x1_mean is None:
            raise ConfigurationError(f"scenario {scenario.name!r}: reset_vehicle needs [task] x1_mean")
        for name in ("operator_timeout", "autonomy_timeout", "telemetry_timeout", "reset_timeout", "resend_after",
                     "diagnostics_period", "u_limit"):
            v = getattr(config, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigurationError(f"{name.replace('_', '-')}: must be a positive number, got {v!r}")
        if config.episodes is not None and config.episodes < 1:
            raise ConfigurationError("episodes: must be >= 1")
        self.scenario, self.model, self.config = scenario, model, config
        self.L = model.L
        self.dt_ms = int(round(scenario.dt * 1000))
        self.keys = P.VehicleKeys(config.vehicle)
        self.inbox = P.Inbox(config.vehicle, max_age=config.max_age,
                             future_tolerance=config.future_tolerance, kinds=(P.Intent, P.Setpoint))
        self.outbox = P.Outbox(config.vehicle, sender)
        self.target = scenario.target_altitude if config.target_altitude is None else config.target_altitude
        self.estimator = AltitudeEstimator(self.target, config.measurement_sigma, config.process_noise)
        self.p_lower, self.p_upper = thresholds(model)
        self.counts = EpisodeCounts(self.L, config.prior, config.prior_weight)
        self.smoothed = SmoothedPropensity(config.smoothing, config.prior)
        self.believed = model
        if config.adaptive:
            self.policy = make_policy(config.policy, self._learnt_model())
        else:
            self.policy = policy if policy is not None else make_policy(config.policy, model)

        self.phase = "waiting"  # waiting | resetting | starting | idle | awaiting | lost | done
        self.episode = 0  # episodes started (1-based number of the current one)
        # The most recent episode summaries (a long-running service must not grow without
        # bound: the recording keeps them all) and running totals over every episode.
        self.results: deque[P.Episode] = deque(maxlen=RECENT_EPISODES)
        self.episodes_done = 0
        self.totals = {"J": 0.0, "switches": 0, "human_fraction": 0.0}
        self.k = 0
        self.is_H = False
        self.t0_ms = 0
        self.last_ms: int | None = None
        self.went_back: int | None = None  # an earlier time_boot_ms than last_ms, not yet confirmed
        self.kf_ms: int | None = None  # time_boot_ms of the last sample the Kalman filter took
        self.u_applied = 0.0
        self.pending: _Pending | None = None
        self.tally = _EpisodeTally()
        self.last_forward: Forward | None = None
        self.selected = "none"
        self.t_first: float | None = None
        self.t_telemetry: float | None = None
        self.t_forward: float | None = None
        self.t_resent: float | None = None
        self.t_operator: float | None = None
        self.t_autonomy: float | None = None
        self.t_reset: float | None = None
        self.next_diagnostics: float | None = None
        self.operator_tokens: set[str] = set()
        self.vehicle_mode: int | None = None
        self.alerting = False
        self.failsafes = 0
        self.shell_stats: dict[str, Any] = {}
        self.refused: dict[str, int] = {}
        self.counters = {"telemetry": 0, "telemetry_repeats": 0, "steps": 0, "forwarded": 0,
                         "resent": 0, "held": 0, "clipped": 0, "decisions": 0, "alerts": 0,
                         "resets": 0, "episodes_aborted": 0}
        self._out: list[Action] = []

    # -------------------------------------------------------------- public

    @property
    def done(self) -> bool:
        return self.phase == "done"

    @property
    def operator_alive(self) -> bool:
        return bool(self.operator_tokens)

    def handle(self, ev: Event) -> list[Action]:
        """Consume one event; return the actions it causes, in order."""
        self._out = []
        now = ev.now
        if self.t_first is None:
            self.t_first = now
            self.next_diagnostics = now
        if isinstance(ev, Telemetry):
            self._on_telemetry(ev)
        elif isinstance(ev, Sample):
            self._on_sample(ev)
        elif isinstance(ev, Liveliness):
            self._on_liveliness(ev)
        elif isinstance(ev, ResetAck):
            self._on_reset_ack(ev)
        elif isinstance(ev, VehicleHeartbeat):
            self.vehicle_mode = ev.mode
        elif isinstance(ev, MavlinkRefused):
            self._refuse(f"mavlink/{ev.reason}")
        elif isinstance(ev, Tick):
            self.shell_stats = dict(ev.stats)
        self._on_time(now)
        return self._out

    def next_deadline(self) -> float | None:
        """The earliest time at which the core wants a :class:`Tick`."""
        c = self.config
        times = [self.next_diagnostics]
        if self.pending is not None:
            times.append(self.pending.t_decided + self._wait_limit())
        if self.phase == "resetting" and self.t_reset is not None:
            times.append(self.t_reset + c.reset_timeout)
        if self.phase == "waiting" and self.t_first is not None and c.await_operator > 0:
            times.append(self.t_first + c.await_operator)
        due = self._telemetry_due_since()
        if due is not None:
            times.append(due + c.telemetry_timeout)
        if self._resend_due() is not None:
            times.append(self._resend_due())
        return min((t for t in times if t is not None), default=None)

    def diagnostics(self, now: float) -> dict[str, Any]:
        """What the 1 Hz diagnostics carry: sources fresh or stale, selection, refusals, p_hat."""
        c = self.config

        def fresh(t, timeout):
            return "never" if t is None else ("fresh" if now - t <= timeout else "stale")

        k = min(max(self.k, 1), self.L)
        operator = "lost" if not self.operator_alive and self.t_operator is not None else (
            "absent" if not self.operator_alive else fresh(self.t_operator, max(c.operator_timeout, 1.0)))
        return {
            "phase": self.phase, "episode": self.episode, "k": self.k,
            "authority": "H" if self.is_H else "A", "selected": self.selected,
            "sources": {"operator": operator,
                        "autonomy": "internal" if c.autonomy == "internal" else fresh(self.t_autonomy, c.autonomy_timeout),
                        "telemetry": "lost" if self.phase == "lost" else fresh(self.t_telemetry, c.telemetry_timeout)},
            "vehicle_mode": self.vehicle_mode,
            "policy": c.policy + (" (adaptive)" if c.adaptive else ""),
            "p_hat": self.smoothed.p_hat, "p_lower": float(self.p_lower[k - 1]),
            "p_upper": float(self.p_upper[k - 1]),
            "rule": decision_rule(self.smoothed.p_hat, self.p_lower[k - 1], self.p_upper[k - 1]),
            "refused": {**{f"zenoh/{r}": n for r, n in self.inbox.refusals.items() if n}, **self.refused},
            "accepted": self.inbox.accepted, "counters": dict(self.counters), "failsafes": self.failsafes,
            "episodes_done": self.episodes_done, "shell": self.shell_stats,
        }

    # -------------------------------------------------------------- helpers

    def _emit(self, action: Action) -> None:
        self._out.append(action)

    def _note(self, text: str) -> None:
        self._emit(Note(text=text))

    def _publish(self, kind: type, now: float, **fields) -> None:
        key_expr, payload = self.outbox.encode(kind, k=max(self.k, 0), episode=self.episode, stamp=now,
                                               **fields)
        self._emit(Publish(key=key_expr, payload=payload))

    def _refuse(self, reason: str) -> None:
        self.refused[reason] = self.refused.get(reason, 0) + 1

    def _learnt_model(self):
        c = self.config
        return self.model.with_p(np.clip(self.counts.p_hat, c.clip, 1 - c.clip))

    def _wait_limit(self) -> float:
        c = self.config
        return max(c.operator_timeout, c.autonomy_timeout) if c.autonomy == "external" else c.operator_timeout

    def _telemetry_due_since(self) -> float | None:
        """Since when a telemetry sample has been due (None: none is due now)."""
        if self.phase not in ("idle", "starting"):
            return None
        return max(t for t in (self.t_telemetry, self.t_forward, self.t_reset) if t is not None) \
            if self.t_telemetry is not None else None

    # -------------------------------------------------------------- time

    def _on_time(self, now: float) -> None:
        c = self.config
        if self.phase == "waiting" and self.t_telemetry is not None:
            if self.operator_alive or c.await_operator <= 0 or now >= self.t_first + c.await_operator:
                self._start_episode(now)
        elif self.phase == "resetting" and now >= self.t_reset + c.reset_timeout:
            self._note("vehicle did not acknowledge the reset: sending it again")
            self._send_reset(now, again=True)
        if self.pending is not None and now >= self.pending.t_decided + self._wait_limit():
            self._resolve(now)
        resend = self._resend_due()
        if resend is not None and now >= resend:
            self._resend(now)
        due = self._telemetry_due_since()
        if due is not None and now - due > c.telemetry_timeout:
            self._telemetry_lost(now)
        if self.next_diagnostics is not None and now >= self.next_diagnostics:
            self._publish(P.Diagnostics, now, fields=self.diagnostics(now))
            self.next_diagnostics = max(self.next_diagnostics + c.diagnostics_period, now)

    def _resend_due(self) -> float | None:
        """When the last setpoint is to be sent again: the vehicle has not moved on since."""
        lf = self.last_forward
        if self.phase != "idle" or lf is None or lf.time_boot_ms != self.last_ms or self.t_forward is None:
            return None
        return (self.t_resent or self.t_forward) + self.config.resend_after

    def _resend(self, now: float) -> None:
        # Lockstep: a lost setpoint stalls the vehicle until its 1 Hz repeat, as long as its own
        # setpoint timeout; the vehicle takes the copy only if it still waits at that step.
        self._emit(msgspec.structs.replace(self.last_forward, resend=True))
        self.counters["resent"] += 1
        self.t_resent = now  # not t_forward: a resend does not make telemetry less overdue

    def _telemetry_lost(self, now: float) -> None:
        self._note(f"telemetry lost: no sample for {self.config.telemetry_timeout:g} s; forwarding "
                   f"stopped (the vehicle's failsafe holds)")
        self._abort_episode("telemetry lost")
        self.phase = "lost"
        self._alert(now, "telemetry-lost")

    def _abort_episode(self, why: str) -> None:
        if self.phase in ("idle", "awaiting") and self.k >= 1:
            self.counters["episodes_aborted"] += 1
            self._note(f"episode {self.episode} aborted at step {self.k}: {why}")
        self.pending = None
        self.selected = "none"

    # -------------------------------------------------------------- episodes

    def _start_episode(self, now: float) -> None:
        if self.config.episodes is not None and self.episodes_done >= self.config.episodes:
            self.phase = "done"
            return
        if self.config.reset_vehicle:
            self._send_reset(now)
        else:
            self.phase = "starting"

    def _send_reset(self, now: float, again: bool = False) -> None:
        c = self.config
        episode = self.episode + (0 if again else 1)
        x1 = episode_x1(self.scenario.x1_mean, self.scenario.x1_cov, c.seed, episode)
        self._emit(ResetVehicle(altitude=float(self.target + x1[0]), velocity=float(x1[1])))
        self.counters["resets"] += 1
        self.phase = "resetting"
        self.t_reset = now

    def _on_reset_ack(self, ev: ResetAck) -> None:
        if self.phase != "resetting":
            self._refuse("mavlink/unexpected-reset-ack")
            return
        if not ev.accepted:
            self._note("vehicle denied the reset: stopping")
            self.phase = "done"
            return
        self.phase = "starting"
        self.last_ms = None  # the vehicle's clock restarts at 0

    def _begin_episode(self, ms: int) -> None:
        self.episode += 1
        self.phase = "idle"
        self.k = 1
        self.is_H = False
        self.t0_ms = ms
        self.tally = _EpisodeTally()
        self.smoothed.p_hat = float(np.clip((self.counts.M.sum() + self.config.prior_weight * self.config.prior)
                                            / (self.counts.N.sum() + self.config.prior_weight), 0, 1)) \
            if self.counts.N.sum() + self.config.prior_weight > 0 else self.config.prior
        self.alerting = False
        if self.config.reset_vehicle:
            self.estimator.restart()

    def _finish_episode(self, now: float, x) -> None:
        t = self.tally
        t.J += terminal_cost(self.model, x, self.is_H)
        summary = self.outbox.make(
            P.Episode, k=self.L + 1, episode=self.episode, stamp=now, J=t.J, switches=t.switches,
            human_fraction=t.human_steps / self.L, policy=self.config.policy, p_hat=self.smoothed.p_hat,
            opportunity_steps=t.opportunity_steps, override_steps=t.override_steps,
            spontaneous=t.spontaneous, failsafes=t.failsafes)
        self._emit(Publish(key=self.keys.episode, payload=P.encode(summary)))
        self.results.append(summary)
        self.episodes_done += 1
        for name in self.totals:
            self.totals[name] += getattr(summary, name)
        c = self.config
        if c.adaptive and self.episodes_done % c.adapt_every == 0:
            self.believed = self._learnt_model()
            self.policy = make_policy(c.policy, self.believed)
            self._note(f"adaptive: re-solved on p_hat after {self.episodes_done} episodes")

    # -------------------------------------------------------------- telemetry and steps

    def _on_telemetry(self, ev: Telemetry) -> None:
        self.counters["telemetry"] += 1
        now, ms = ev.now, ev.time_boot_ms
        if self.phase == "lost":
            self._note("telemetry restored")
            self.phase = "waiting"
            self.last_ms = None
            self.estimator.restart()
        self.t_telemetry = now
        if self.phase == "resetting":
            return  # samples of the previous episode still in flight
        if self.last_ms is not None and ms == self.last_ms:
            self.counters["telemetry_repeats"] += 1
            lf = self.last_forward
            if (self.phase == "idle" and lf is not None and lf.time_boot_ms == ms
                    and now - (self.t_resent or self.t_forward) >= self.config.resend_after):
                # The vehicle still waits at the step we answered. Not sooner than resend_after
                # after the last copy: the vehicle answers a copy with a repeat, and a repeat
                # answered at once with a copy would ping-pong on a duplicating link.
                self._resend(now)
            return
        if self.last_ms is not None and ms < self.last_ms:
            if self.went_back is None or ms < self.went_back:
                # A late copy of an earlier sample (a reordering link) or a restarted vehicle:
                # the next sample tells. Until then this one is not acted on.
                self.went_back = ms
                self._refuse("telemetry/stale")
                return
            self.went_back = None  # a second sample on the earlier clock: the vehicle restarted
            self._refuse("telemetry/time-went-back")
            self._note(f"vehicle clock went back ({self.last_ms} -> {ms} ms): vehicle restarted?")
            self._abort_episode("vehicle restarted")
            self.last_ms = None
            self.estimator.restart()
            self.phase = "waiting"
            self._on_time(now)
            if self.phase == "resetting":
                return
        self.last_ms = ms
        self.went_back = None
        if self.phase == "waiting":
            self._on_time(now)
        if self.phase == "starting":
            self._begin_episode(ms)
        elif self.phase == "awaiting" and ms >= self.t0_ms + self.k * self.dt_ms:
            self._resolve(now, force=True)  # realtime: the next step is due, decide without them
        control = self.phase == "idle" and ms >= self.t0_ms + (self.k - 1) * self.dt_ms
        if control or self.config.estimator_rate == "telemetry" or not self.estimator.initialised:
            tau = 0.0 if self.kf_ms is None else (ms - self.kf_ms) / 1000.0
            self.kf_ms = ms
            x = self.estimator.step(tau, self.u_applied, ev.altitude, ev.velocity)
            if control:
                self._step(now, ms, x)

    def _step(self, now: float, ms: int, x: np.ndarray) -> None:
        if self.k == self.L + 1:
            self._finish_episode(now, x)
            self._start_episode(now)
            if self.phase == "starting":  # no reset: this sample is x_1 of the next episode too
                self._begin_episode(ms)
                self._step(now, ms, x)
            return
        authority = "H" if self.is_H else "A"
        d = self.policy.decide(self.k, x, authority)
        self.counters["decisions"] += 1
        xs = [float(v) for v in x]
        # The decision first: the operator answers it, the state is for whoever watches.
        self._publish(P.Decision, now, pi_H=d.pi_H, pi_A=d.pi_A, regime=d.regime, authority=authority,
                      x_hat=xs, p_hat=self.smoothed.p_hat, policy=self.config.policy)
        self._publish(P.State, now, authority=authority, x_hat=xs, t=(ms - self.t0_ms) / 1000.0)
        self.pending = _Pending(self.k, x, d, now, ms)
        self.phase = "awaiting"
        self._resolve(now)

    # -------------------------------------------------------------- Zenoh input

    def _on_liveliness(self, ev: Liveliness) -> None:
        if ev.key != self.keys.operator_alive:
            self._refuse("liveliness/unexpected-key")
            return
        if ev.alive:
            if not self.operator_tokens:
                self._note("operator alive")
            self.operator_tokens.add(ev.key)
        else:
            self.operator_tokens.discard(ev.key)
            self._note("operator lost (liveliness token gone)" + (" while holding authority" if self.is_H else ""))
            if self.pending is not None:
                self._resolve(ev.now)

    def _on_sample(self, ev: Sample) -> None:
        msg = self.inbox.receive(ev.payload, ev.key, ev.now)
        if isinstance(msg, P.Refusal):
            return
        p = self.pending
        if p is None or msg.episode != self.episode or msg.k != p.k:
            self._refuse("step/not-awaited")  # late (after a timeout), early, or unasked for
            return
        if isinstance(msg, P.Intent):
            self.t_operator = ev.now
            if p.intent is not None:
                self._refuse("step/second-answer")
                return
            p.intent = msg
        else:
            if len(msg.u) != self.model.B.shape[2]:
                self._refuse("step/wrong-dimension")
                return
            if max(abs(v) for v in msg.u) > self.config.u_limit:
                self._refuse("step/over-limit")
                return
            if msg.source == "autonomy" and self.config.autonomy != "external":
                self._refuse("step/autonomy-is-internal")
                return
            if msg.source in p.setpoints:
                self._refuse("step/second-setpoint")
                return
            if msg.source == "operator":
                self.t_operator = ev.now
            else:
                self.t_autonomy = ev.now
            p.setpoints[msg.source] = msg
        self._resolve(ev.now)

    # -------------------------------------------------------------- resolution of a step

    def _resolve(self, now: float, force: bool = False) -> None:
        """Finish the pending step if its answers are in, or can no longer come (timeouts,
        operator gone, or ``force``: the next step is due)."""
        p = self.pending
        c = self.config
        op_gone = not self.operator_alive
        op_expired = force or op_gone or now >= p.t_decided + c.operator_timeout
        au_expired = force or now >= p.t_decided + c.autonomy_timeout
        if p.intent is None and not op_expired:
            return
        d: Decision = p.decision
        pi_H = p.intent.pi_H if p.intent is not None else 0
        next_H = bool(next_authority(self.is_H, pi_H, d.pi_A, bool(pi_H)))
        failsafe = None
        if p.intent is None and self.is_H:
            failsafe = "operator lost" if op_gone else "operator timeout"
        elif next_H and "operator" not in p.setpoints:
            if not op_expired:
                return
            failsafe = "operator setpoint missing"
        if failsafe is not None:
            next_H = False
        if next_H:
            u, source = list(p.setpoints["operator"].u), "operator"
        elif c.autonomy == "internal":
            u, source = [float(v) for v in self.model.W[p.k - 1] @ p.x], "autonomy"
        elif "autonomy" in p.setpoints:
            u, source = list(p.setpoints["autonomy"].u), "autonomy"
        elif not au_expired and self._autonomy_fresh(now):
            return
        else:
            u, source = [-(HOLD_GAINS[0] * float(p.x[0]) + HOLD_GAINS[1] * float(p.x[1]))], "hold"
            self.counters["held"] += 1
        if max(abs(v) for v in u) > c.u_limit:
            u = [float(np.clip(v, -c.u_limit, c.u_limit)) for v in u]
            self.counters["clipped"] += 1
        self._account(now, p, pi_H, next_H, failsafe)
        fwd = Forward(episode=self.episode, k=p.k, time_boot_ms=p.time_boot_ms, u=u, source=source)
        self._emit(fwd)
        self.counters["forwarded"] += 1
        self.counters["steps"] += 1
        self.last_forward = fwd
        self.t_forward = now
        self.t_resent = None
        self.u_applied = u[0]
        self.selected = source
        self.is_H = next_H
        self.k += 1
        self.pending = None
        self.phase = "idle"

    def _autonomy_fresh(self, now: float) -> bool:
        return self.t_autonomy is not None and now - self.t_autonomy <= self.config.autonomy_timeout

    def _account(self, now: float, p: _Pending, pi_H: int, next_H: bool, failsafe: str | None) -> None:
        """Cost (eq. 5), metrics, propensity estimates (eqs. 24-25) and alerts of step k."""
        t, d, k = self.tally, p.decision, p.k
        # h is paid when the team policy calls for the human (pi_H = 1, attempted or not, as
        # offline) and when the human acts uncalled for (a spontaneous override).
        t.J += stage_cost(self.model, k, p.x, self.is_H, max(d.pi_H, pi_H), d.pi_A)
        t.human_steps += self.is_H
        t.switches += next_H != self.is_H
        if failsafe is not None:
            t.failsafes += 1
            self.failsafes += 1
            self._note(f"FAILSAFE episode {self.episode} step {k}: {failsafe}: authority to autonomy")
            self._alert(now, f"failsafe: {failsafe}")
        if not self.is_H and d.regime == "override" and p.intent is not None:
            t.opportunity_steps.append(k)
            if pi_H:
                t.override_steps.append(k)
            self.counts.observe(k, bool(pi_H))
            self.smoothed.update(bool(pi_H))
            low = self.smoothed.p_hat < self.p_lower[k - 1]
            if low and not self.alerting:
                self._alert(now, "p_hat below p_lower: do not rely on the operator's overrides")
            self.alerting = low
        elif not self.is_H and d.pi_H == 0 and pi_H == 1:
            t.spontaneous += 1

    def _alert(self, now: float, reason: str) -> None:
        k = min(max(self.k, 1), self.L)
        self.counters["alerts"] += 1
        self._publish(P.Alert, now, reason=reason, p_hat=self.smoothed.p_hat,
                      p_lower=float(self.p_lower[k - 1]), p_upper=float(self.p_upper[k - 1]))
