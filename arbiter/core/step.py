"""Control step k of the current episode, from the decision to the setpoint forwarded.

1. :meth:`StepCycle.decide`: the policy's choice (pi_H, pi_A) at (k, x_hat_k, alpha_k), published
   as the ``decision`` (and the ``state``);
2. :meth:`StepCycle.answer`: the operator's intent and the setpoints for (episode, k), in either
   order (Zenoh does not order samples across keys);
3. :meth:`StepCycle.resolve`: once the answers are in or can no longer come, alpha_{k+1} =
   next_authority(alpha_k, pi_H', pi_A, exercised) with pi_H' the operator's answer (eqs. 3-4):
   a human override is always honoured (the human has the higher authority), an override called
   for but not exercised keeps A; an operator lost while holding authority loses it to autonomy
   (a failsafe). A person's ``release`` under H passes authority to autonomy whatever the
   policy decided, as an override passes it to the human, priced like a handoff (1, 1) and
   counted apart from failsafes (``releases``).
   The setpoint is :meth:`.sources.Sources.select`'s; the step is accounted for
   (eq. 5, eqs. 24-25, alerts) and forwarded.

The data flow one way: the :class:`arbiter.core.arbitration.Arbiter` asks, the cycle returns what
it decided (its actions, in order), and the Arbiter carries them on. The cycle keeps its own
counters (:data:`STEP_COUNTERS`); the Arbiter reads them, never writes them.
"""

from __future__ import annotations

import msgspec

from ..wire import protocol as P
from .config import ArbiterConfig
from .diagnostics import StepStatus
from .attention import BUSY_ELSEWHERE
from .board import Board, attention_for, episode_fields, request_step
from .episode import EpisodeAccount, Ledger
from .events import Action, Forward, Note, Publish
from .propensity import OperatorPropensity
from .sources import PendingStep, Sources
from ..flipteam.authority import next_authority
from ..flipteam.model import TeamModel
from ..flipteam.regime import Regime

REGIME_LABELS = {r: r.label for r in Regime}  # the wire's names, looked up at every step
#: The cycle's counters (the rest of the diagnostics' are the Arbiter's).
STEP_COUNTERS = ("steps", "forwarded", "resent", "held", "clipped", "decisions", "alerts")


def episode_line(e: P.Episode, episodes: int | None) -> str:
    """The episode's line for the log (the core's Note: the service writes it, composes none)."""
    total = f"/{episodes}" if episodes else ""
    return (f"episode {e.episode}{total}: J = {e.J:.3f}, {e.switches} switches, {100 * e.human_fraction:.0f} % "
            f"human, p_hat = {e.p_hat:.3f}" + (f", {e.failsafes} failsafes" if e.failsafes else ""))


class StepCycle:
    """The steps of the current episode: ``episode`` (1-based, 0 before the first), ``k``,
    alpha_k (``is_H``), the ``pending`` step, the last setpoint forwarded, and the ``ledger`` of
    the episodes closed. Each method that
    acts returns its actions; ``outbox`` (the vehicle's envelope: sender, seq) encodes them."""

    def __init__(self, model: TeamModel, config: ArbiterConfig, sources: Sources, propensity: OperatorPropensity,
                 outbox: P.Outbox, dt: float):
        self.model, self.sources, self.propensity, self.outbox = model, sources, propensity, outbox
        self.dt_ms = int(round(dt * 1000))  # a whole number of ms (config.check)
        self.policy_name, self.resend_after, self.episodes = config.policy, config.resend_after, config.episodes
        self.counters = dict.fromkeys(STEP_COUNTERS, 0)
        self.ledger = Ledger()  # the episodes closed
        # One person, many vehicles (issue 26): the person's state and the value of attention; None: no person
        self.attention = attention_for(config, model, dt)  # None: no person; a Board: the fleet's lockstep board
        self.board = self.attention if type(self.attention) is Board else None
        self.episode = 0  # episodes started
        self.k = 0
        self.is_H = False
        self.t0_ms = 0  # time_boot_ms of x_1
        self.pending: PendingStep | None = None
        self.account = EpisodeAccount(model)
        self.selected = "none"  # the source of the last setpoint
        self.last_forward: Forward | None = None
        self.t_forward: float | None = None  # when it was forwarded
        self.t_resent: float | None = None  # its last copy
        self.u_applied = 0.0  # the input the vehicle flies until the next setpoint (the filter's u)
        self.failsafes = 0  # over the run
        self.releases = 0  # over the run: the person let go (Intent "release"), not a failsafe
        # A PX4/ArduPilot vehicle's offboard manager (.offboard.Offboard, set by the Arbiter): while its
        # pilot holds, authority H with source "pilot" (``by_pilot``); None: the generic vehicle.
        self.offboard = None
        self.by_pilot = False
        self.takeovers = 0  # over the run: the pilot's takeovers seen at a step
        self.rc_opportunity: int | None = None  # step k - 1's opportunity, its outcome the pilot's (_pilot)

    def begin(self, ms: int) -> list[Action]:
        """A new episode whose x_1 is the sample stamped ``ms``; with ``learn``, the learner's note."""
        self.episode += 1
        self.k = 1
        self.is_H = self.by_pilot  # a new episode under the pilot starts under H (False: the generic vehicle)
        self.t0_ms = ms
        self.account = EpisodeAccount(self.model)
        self.propensity.begin_episode(self.episode)
        note = self.propensity.episode_note(self.episode)
        return [] if note is None else [Note(text=note)]

    def status(self) -> StepStatus:
        return StepStatus(self.episode, self.k, "H" if self.is_H else "A", self.selected, self.failsafes,
                          self.releases, self.ledger.episodes_done)

    def abort(self) -> None:
        self.pending = None
        self.selected = "none"

    def due(self, ms: int, ahead: int = 0) -> bool:
        """The sample stamped ``ms`` is that of step k + ``ahead`` or later."""
        return ms >= self.t0_ms + (self.k - 1 + ahead) * self.dt_ms

    def t_k(self) -> int:
        """Step k's time on the arbiter's grid, t_k = t_1 + (k - 1) dt, in the vehicle's boot ms
        (integers: exact in a replay)."""
        return self.t0_ms + (self.k - 1) * self.dt_ms

    def alert(self, now: float, reason: str) -> Publish:
        p_lower, p_upper = self.propensity.bounds(min(max(self.k, 1), self.model.L))
        self.counters["alerts"] += 1
        key_expr, payload = self.outbox.encode(P.Alert, k=self.k, episode=self.episode, stamp=now, reason=reason,
                                               p_hat=self.propensity.p_hat, p_lower=p_lower, p_upper=p_upper)
        return Publish(key=key_expr, payload=payload)

    def finish(self, now: float, x) -> list[Action]:
        """The episode closed at x_{L+1} (the terminal cost) and recorded in the ledger: its summary
        to publish, its line for the log, and the adaptive policy's note if it was re-solved."""
        e = self.outbox.make(P.Episode, k=self.model.L + 1, episode=self.episode, stamp=now, policy=self.policy_name,
                             p_hat=self.propensity.p_hat, **self.account.close(x, self.is_H), **episode_fields(self.board),
                             **self.propensity.counts_field())
        self.ledger.record(e)
        actions: list[Action] = [Publish(key=self.outbox.keys.episode, payload=P.encode(e)),
                                 Note(text=episode_line(e, self.episodes))]
        if self.propensity.episode_ended():
            actions.append(Note(text=f"adaptive: re-solved on p_hat after {self.ledger.episodes_done} episodes"))
        return actions

    def resend_due(self, last_ms: int | None) -> float | None:
        """When the last setpoint is to be sent again if the vehicle's last sample (``last_ms``) is
        still that of the step it answered: ``resend_after`` after it, or after its last copy."""
        lf = self.last_forward
        if lf is None or lf.time_boot_ms != last_ms or self.t_forward is None:
            return None
        return (self.t_resent or self.t_forward) + self.resend_after

    def repeat_unanswered(self, ms: int, now: float) -> bool:
        """A repeat of the sample stamped ``ms`` asks for the setpoint again: it is the step we
        answered, and not sooner than resend_after after the last copy (the vehicle answers a copy
        with a repeat, and a repeat answered at once with a copy would ping-pong on a duplicating
        link)."""
        lf = self.last_forward
        return lf is not None and lf.time_boot_ms == ms and now - (self.t_resent or self.t_forward) >= self.resend_after

    def resend(self, now: float) -> Forward:
        """The last setpoint again. Lockstep: a lost setpoint stalls the vehicle until its 1 Hz
        repeat, as long as its own setpoint timeout; the vehicle takes the copy only if it still
        waits at that step."""
        self.counters["resent"] += 1
        self.t_resent = now  # not t_forward: a resend does not make telemetry less overdue
        return msgspec.structs.replace(self.last_forward, resend=True)

    def decide(self, now: float, ms: int, x, decided=None) -> list[Action]:
        """Step k's decision at x_hat_k and the state, to publish; then its answers are awaited
        (``pending``), unless none is to be (no operator, internal autonomy): then the step is
        resolved at once, and its setpoint follows (:meth:`resolve`)."""
        if self.offboard is not None and decided is None:
            self._pilot(self.offboard.pilot_holds)
        authority = "H" if self.is_H else "A"
        k, episode = self.k, self.episode
        policy = self.propensity.policy
        if self.board is not None and decided is None:  # the request first; decided on the whole board
            return request_step(self, now, ms, x, authority, policy)
        choice, attention = decided or (policy.decide(k, x, authority), None)  # decided: (choice, value) on the board
        if self.attention is not None and decided is None:  # the value of attention, the person-aware choice
            choice, attention = self.attention.step(policy, k, x, authority, choice, now)
        self.counters["decisions"] += 1
        xs = x.tolist()
        # The decision first: the operator answers it, the state is for whoever watches. Both are
        # built from the core's own values, encoded once (P.Outbox.encode_decision).
        outbox = self.outbox
        key_expr, payload = outbox.encode_decision(k, episode, now, choice.pi_H, choice.pi_A,
                                                   REGIME_LABELS[choice.regime], authority, xs,
                                                   self.propensity.p_hat, self.policy_name,
                                                   *(() if attention is None else (attention,)))
        decision = Publish(key=key_expr, payload=payload)
        key_expr, payload = outbox.encode_state(k, episode, now, authority, xs, (ms - self.t0_ms) / 1000.0,
                                                *(("pilot",) if self.by_pilot else ()))
        self.pending = PendingStep(k, x, choice, now, ms, xs)
        actions = [decision, Publish(key=key_expr, payload=payload)]
        resolved = self.resolve(now)
        return actions if resolved is None else actions + resolved

    def _pilot(self, holds: bool) -> None:
        """The safety pilot's authority at this step: alpha_k = H from the first step after its takeover,
        A again from the first step after its switch back. The pilot is the human of eq. 24: an
        opportunity at step k - 1 that no console answered (``rc_opportunity``) has its outcome now,
        exercised if the pilot took over by step k; a takeover after no opportunity is spontaneous,
        counted apart (:mod:`arbiter.flipteam.estimators`)."""
        k, self.rc_opportunity = self.rc_opportunity, None
        if k is not None and k == self.k - 1:
            self.account.opportunity(k, holds)
            self.propensity.observe(k, holds)  # exercised=True: p_hat cannot fall (no alert)
        if holds and not self.by_pilot:
            self.takeovers += 1
            self.account.spontaneous += not self.is_H and k != self.k - 1
            self.account.switches += not self.is_H
            self.is_H = self.by_pilot = True
        elif not holds and self.by_pilot:
            self.is_H = self.by_pilot = False
            self.account.switches += 1

    def answer(self, msg: P.Intent | P.Setpoint, now: float) -> str | None:
        """File an answer to the pending step; the refusal reason if it is not one."""
        p = self.pending
        if p is None or msg.episode != self.episode or msg.k != p.k:
            return "step/not-awaited"  # late (after a timeout), early, or unasked for
        if isinstance(msg, P.Setpoint):
            return self.sources.accept(msg, p, now)
        self.sources.operator.t_heard = now
        if p.intent is not None:
            return "step/second-answer"
        if msg.intent == "release" and not self.is_H:
            return "step/release-without-authority"  # nothing to let go under A
        p.intent = msg if self.attention is None or self.is_H else self.attention.filed(msg, now)
        return None if p.intent is msg else BUSY_ELSEWHERE

    def resolve(self, now: float, force: bool = False) -> list[Action] | None:
        """Finish the pending step if its answers are in, or can no longer come (timeouts,
        operator gone, or ``force``: the next step is due): its actions (notes, alerts, then the
        setpoint forwarded); None while it is not finished."""
        p, sources = self.pending, self.sources
        if p.choice is None:
            return None  # the board's step, not yet decided (.board)
        op_gone = not sources.operator.alive
        op_expired = force or op_gone or sources.operator.expired(p, now)
        if p.intent is None and not op_expired:
            return None
        failsafe = None
        if self.by_pilot:  # the pilot holds: the console cannot take (R11), autonomy's setpoint at x_hat
            pi_H, release, next_H = 1, False, True  # is the bumpless stream for the switch back
        else:
            pi_H = p.intent.pi_H if p.intent is not None else 0
            release = p.intent is not None and p.intent.intent == "release"  # only filed under H
            next_H = False if release else bool(next_authority(self.is_H, pi_H, p.choice.pi_A, bool(pi_H)))
            if p.intent is None and self.is_H:
                failsafe = "operator lost" if op_gone else "operator timeout"
            elif next_H and "operator" not in p.setpoints:
                if not op_expired:
                    return None
                failsafe = "operator setpoint missing"
            if failsafe is not None:
                next_H = False
        sel = sources.select(p, next_H and not self.by_pilot, now, force)
        if sel is None:
            return None  # external autonomy may still answer
        counters = self.counters
        counters["held"] += sel.source == "hold"
        counters["clipped"] += sel.clipped
        actions = self._account(now, p, pi_H, next_H, failsafe, release)
        fwd = Forward(episode=self.episode, k=p.k, time_boot_ms=p.time_boot_ms, u=sel.u, source=sel.source)
        actions.append(fwd)
        counters["forwarded"] += 1
        counters["steps"] += 1
        self.last_forward, self.t_forward, self.t_resent = fwd, now, None
        self.u_applied = 0.0 if self.by_pilot else sel.u[0]  # the pilot flies, not our setpoint
        self.selected = "pilot" if self.by_pilot else sel.source
        self.is_H = next_H
        self.k += 1
        self.pending = None
        return actions

    def _account(self, now: float, p: PendingStep, pi_H: int, next_H: bool, failsafe: str | None,
                 release: bool = False) -> list[Action]:
        """Cost (eq. 5), metrics, propensity estimates (eqs. 24-25) of step k; its notes and alerts."""
        a, choice, k, actions = self.account, p.choice, p.k, []
        # h is paid when the team policy calls for the human (pi_H = 1, attempted or not, as
        # offline) and when the human acts uncalled for (a spontaneous override); a release is
        # a handoff the person makes: both agents act, h and a (pi_H = pi_A = 1).
        # x_hat in floats (p.xs): eq. 5 on the array would iterate numpy scalars
        a.step(k, p.xs, self.is_H, max(choice.pi_H, pi_H), 1 if release else choice.pi_A, next_H)
        if release:
            a.release_steps.append(k)
            self.releases += 1
            actions.append(Note(text=f"RELEASE episode {self.episode} step {k}: the operator let go: "
                                     f"authority to autonomy"))
        if failsafe is not None:
            a.failsafes += 1
            self.failsafes += 1
            actions.append(Note(text=f"FAILSAFE episode {self.episode} step {k}: {failsafe}: authority to autonomy"))
            actions.append(self.alert(now, f"failsafe: {failsafe}"))
        if not self.is_H and choice.regime is Regime.OVERRIDE and p.intent is None and self.offboard is not None \
                and self.offboard.active and not next_H:
            self.rc_opportunity = k  # the safety pilot's answer is the next step's mode (_pilot)
        elif not self.is_H and choice.regime is Regime.OVERRIDE and p.intent is not None \
                and self.attention is not None and not self.attention.may_take(now):
            self.attention.busy_calls += 1  # the busy context: p = 0 there (eq. 4 conditioned), no evidence of p_k
        elif not self.is_H and choice.regime is Regime.OVERRIDE and p.intent is not None:
            a.opportunity(k, bool(pi_H))
            if self.propensity.observe(k, bool(pi_H)):
                actions.append(self.alert(now, "p_hat below p_lower: do not rely on the operator's overrides"))
        elif not self.is_H and choice.pi_H == 0 and pi_H == 1:
            a.spontaneous += 1
        return actions
