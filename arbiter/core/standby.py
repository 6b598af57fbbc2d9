"""The standby arbiter and the lease (issue 27 §1): a core in role ``standby`` follows the active
arbiter of its vehicle, and takes over when the active arbiter's lease goes.

The lease is the active arbiter's liveliness token ``flipteam/<v>/arbiter/active`` (the shell
declares it while :attr:`Follower.active`). Two roles, one rule set, all of it on recorded
events, so a standby's recording replays as the active's does:

- ``primary`` starts active. If the lease is held when it starts (the shell asks Zenoh before its
  first event and feeds the answer as a ``Liveliness`` of the lease), it has sent nothing yet and
  becomes the standby: a primary that comes back after a crash never takes the vehicle from the
  arbiter that took over from it.
- ``standby`` starts following. Once it has seen the lease held, the lease's loss (``Liveliness``
  alive False: the active arbiter's process or its Zenoh session is gone) makes it active at once.

While following, the core sends nothing (no Forward, no Publish, no reset, no mode request) and
answers no operator; the shell sends no HEARTBEAT. It keeps everything it needs to fly the next
step warm, from its own link and from the active's stream:

- its own telemetry: the vehicle clock and the Kalman filter (x_hat_k, eq. 26), with the input
  the vehicle flies (``u_applied``);
- the active's ``decision`` of step k (episode, k, alpha_k, (pi_H, pi_A), x_hat_k, p_hat of
  eq. 25): step k is opened here as it is there, and resolved by this core's own step cycle with
  the operator's answers, which reach both arbiters (their Zenoh inputs are the same). So the
  stage cost (eq. 5), the opportunity and its outcome (eqs. 24-25, the counts), alpha_{k+1}
  (eqs. 3-4) and the setpoint u_k are computed here as there, from the same numbers (x_hat in the
  decision's floats, exactly those the active decided on). Nothing of it is sent;
- the active's ``state`` of step k: the authority alpha_k and the episode's time base (t_0 of x_1),
  matched to this link's own sample of that step by its arrival time (the message's stamp is the
  active's arrival time of the same sample);
- the active's ``episode`` summaries: the ledger of the episodes closed.

On takeover the core continues the same episode at the same k, with the same authority and
counts. A step decided there whose answers were still awaited when the lease went may have been
sent already (its setpoint goes out the moment its answer comes, and the lease goes after): it is
resolved here as there, and not sent, and the core takes over once it is (within the operator's
timeout). If step k is due on the last sample, it is decided at once; else at its sample. A
takeover is a log line (``FAILOVER``) and an alert on Zenoh (``failover: ...``).

Two active arbiters (both started at once, a primary that could not reach its peers in time, or a
partition healed): each sees the other's stream; the one in the earlier episode yields (a newcomer
starts at episode 1), and in the same episode the one whose sender id is the greater (an alert,
then it follows). Until then both may send setpoints.

The hooks in :class:`arbiter.core.arbitration.Arbiter` are two: it builds a :class:`Follower`
(:func:`follower_for`, None in role ``solo``), and its ``handle`` gives each event to
:meth:`Follower.handle` first, which returns the event's actions, or None to leave the event to
the Arbiter (an active core's own events).
"""

from __future__ import annotations

from collections import deque

import msgspec
import numpy as np

from ..wire import protocol as P
from ..flipteam.policy import Choice
from ..flipteam.regime import Regime
from .events import (CommandAck, Forward, LandedState, Liveliness, MavlinkRefused, Note, Sample, StatusText,
                     Telemetry, Tick, VehicleHeartbeat)
from .sources import PendingStep
from .vehicle_clock import Verdict

#: own samples kept to find the one a followed message was decided on: 1.3 s at 50 Hz
RECENT_SAMPLES = 64
#: a sample matched to the active's within this (s) is the one it decided on: half a 50 Hz period
TRUSTED = 0.01
#: answers filed early (the operator's intent or setpoint before the active's decision reached us)
EARLY_ANSWERS = 16
#: how fast the least offset of the vehicle's clock (arrival - time_boot_ms) may rise, in s per s of
#: the vehicle's time: the vehicle's crystal and the host's clock drift apart (tens of ppm) and the
#: host's clock may be stepped; a sample read S late after an absence rose it by only 0.1 S
OFFSET_RISE = 0.1
_CHOICES = {(c.pi_H, c.pi_A): c for c in (Choice.of(r) for r in Regime)}
_CHOICES.setdefault((0, 1), Choice(Regime.RETAIN, 0, 1))  # a wire pair no policy gives, kept as sent


def follower_for(a) -> Follower | None:
    """The Arbiter ``a``'s follower: None in role ``solo`` (no lease, as before issue 27)."""
    return None if a.config.role == "solo" else Follower(a)


class Follower:
    """The lease and the followed stream of one Arbiter (see the module docstring).

    ``active``: this core sends (the shell holds the lease's token while it is); ``ready``: a
    standby that could take over now (the shell's ``arbiter/standby`` token); ``leader``: the
    sender followed; ``takeovers``, ``yields``, ``followed``, ``foreign`` count what it did."""

    def __init__(self, a):
        c = a.config
        self._a = a
        self.active = c.role == "primary"
        self.lease_key = a.keys.arbiter_active
        self.stream = {a.keys.state, a.keys.decision, a.keys.episode}
        self.inbox = P.Inbox(c.vehicle, max_age=c.max_age, future_tolerance=c.future_tolerance,
                             kinds=(P.State, P.Decision, P.Episode))
        self.samples: deque[tuple[float, int]] = deque(maxlen=RECENT_SAMPLES)  # (arrival, time_boot_ms)
        self.early: deque = deque(maxlen=EARLY_ANSWERS)
        self.leader: str | None = None
        # the episode whose time base t_1 is known (from its state), and how far in time the own
        # sample it was matched to arrived from the active's (the nearer, the surer)
        self.based: tuple[int, float] = (0, float("inf"))
        self.handing = False  # the lease went while a followed step awaited its answers
        self.lease_seen = False
        self.took_over = False
        self.shadowed = 0  # steps resolved while following: counted as forwarded by the cycle, never sent
        self.takeovers = self.yields = self.followed = self.foreign = 0
        self.silent_takeovers = self.steps_back = 0  # of the takeovers, on the active's silence; absent, stepped back
        self.silenced: tuple | None = None  # (sender, episode, k) of a silent takeover: its messages up to k are old
        self.silence = Silence(c.silence, a.cycle.dt_ms)
        self.standby_key = a.keys.arbiter_standby

    @property
    def ready(self) -> bool:
        return not self.active and self._a.estimator.initialised and self._a.phase != "lost"

    def flown(self, a) -> bool:
        """This core has sent a setpoint of its own (not one of a step it followed)."""
        return a.cycle.counters["forwarded"] > self.shadowed

    def handle(self, a, ev) -> list | None:
        """The actions of ``ev``, or None: an active core's event for the Arbiter's own dispatch."""
        quiet = self.silence
        quiet.event(ev.now)
        if isinstance(ev, Telemetry):
            quiet.sample(ev.now, ev.time_boot_ms)
        elif isinstance(ev, Liveliness) and ev.key == self.lease_key:
            return self._lease(a, ev)
        elif isinstance(ev, Liveliness) and ev.key == a.keys.arbiter_alive:
            quiet.cut_off = not ev.alive  # the shell: cut off from its router (and back, REJOIN_S after)
            return []
        # an active core that was absent follows from this event on, whichever it is
        stepped_back = _step_back(self, a, ev.now) if self.active and quiet.absent(a, ev) else []
        if isinstance(ev, Liveliness) and ev.key == self.standby_key:
            quiet.standby(ev.alive, self.active)
            return stepped_back
        stream = isinstance(ev, Sample) and ev.key in self.stream
        if self.active and not stream:
            return None
        failsafes = a.cycle.failsafes
        out = stepped_back + (self._from_stream(a, ev) if stream else self._follow(a, ev))
        if self.handing and a.cycle.pending is None:  # the step decided there is resolved here: ours from now
            out = out + self._take_over(a, ev.now, "lease")
        if not self.active:  # the run's count is of the steps this core flew: a standby that has not
            a.cycle.failsafes = failsafes  # yet heard the operator resolves its steps as failsafes
        return out

    def _follow(self, a, ev) -> list:
        a.out = []
        if isinstance(ev, Telemetry):
            if _telemetry(self, a, ev):
                return self._silent(a, []) + self._take_over(a, ev.now, "silent")
        elif isinstance(ev, Sample):
            self._answer(a, ev)
        elif isinstance(ev, Liveliness):
            a._on_liveliness(ev)  # the operator's token: its answers are awaited or not, as there
            return self._silent(a, [x for x in a.out if isinstance(x, Note) and x.text.startswith("operator")])
        elif isinstance(ev, Tick):
            _tick(a, ev)
        elif isinstance(ev, MavlinkRefused):
            a.refused[key] = a.refused.get(key := f"mavlink/{ev.reason}", 0) + ev.count
        elif isinstance(ev, (VehicleHeartbeat, LandedState, StatusText, CommandAck)):
            a.offboard.on_event(ev)  # the vehicle's mode, for the diagnostics; its requests are not sent
        # (a ResetAck: the active arbiter's reset, not ours)
        return self._silent(a, [])

    def _silent(self, a, own: list) -> list:
        """What a following core emits: its own notes only; the cycle's actions are the active's."""
        self.shadowed += sum(isinstance(x, Forward) and not x.resend for x in a.out)
        a.out = own
        return own

    # ------------------------------------------------------------------ the lease

    def _lease(self, a, ev: Liveliness) -> list:
        a.out = []
        if self.active:
            if ev.alive and not self.took_over and not self.flown(a):
                return self._yield(a, ev.now, "the lease is held by an active arbiter", alert=False)
            return []  # our own token, or (split brain) another's: its stream tells (_from_stream)
        if ev.alive:
            self.lease_seen = True
            return []
        if not self.lease_seen:
            return []  # no arbiter was ever active here: nothing to take over from
        p = a.cycle.pending
        if p is not None and ev.now < p.t_decided + a.sources.wait_limit():
            # Step k was decided there, and its setpoint may have gone out before the lease did:
            # it is resolved here as there (its answers reach us too), and not sent; the next
            # step is ours. (Sent again, the vehicle would have two senders' setpoints for k.)
            self.handing = True
            return []
        return self._take_over(a, ev.now, "lease")

    def _take_over(self, a, now: float, cause: str = "lease") -> list:
        c = a.cycle
        self.active = self.took_over = True
        self.handing = False
        self.takeovers += 1
        p = c.pending
        if p is not None and now >= p.t_decided + a.sources.wait_limit():
            c.abort()  # its answers are long overdue (a hung active arbiter): step k is decided afresh
        a.phase = _phase(a, c.pending is not None)
        led = c.ledger
        if c.pending is None and led.results and led.results[-1].episode == c.episode:
            a._start_episode(now)  # the active closed the episode: the next begins (or none, --episodes)
        who = self.leader or "the active arbiter"
        why = f"the lease of {who} went" if cause == "lease" else \
            f"{who} silent for {self.silence.quiet_ms(a.clock.last_ms)} ms of the vehicle's time"
        text = f"failover: {cause}: {why}; continuing episode {c.episode} at step {c.k}, authority {'H' if c.is_H else 'A'}"
        self.silence.taken_over()
        self.silent_takeovers += cause == "silent"
        self.silenced = (self.leader, c.episode, c.k) if cause == "silent" else None
        a.out = [Note(text=f"FAILOVER {text}"), c.alert(now, text[:256])]
        ms = a.clock.last_ms
        if a.phase == "idle" and ms is not None and c.due(ms) and a.estimator.initialised:
            a._step(now, ms, a.estimator.x_hat)  # step k is due on the last sample: decided now, not at the next
        return a.out

    def _yield(self, a, now: float, why: str, alert: bool = True) -> list:
        """Follow from now on; ``alert``: a split brain resolved (a primary that starts beside an
        active arbiter has nothing to tell the operator)."""
        c = a.cycle
        out = [Note(text=f"standby: {why}: following it, sending nothing")]
        if alert:
            out.append(c.alert(now, f"standby: {why}"[:256]))
        self.active = False
        self.lease_seen = True
        self.yields += 1
        if c.pending is not None:
            c.abort()
        a.phase = _phase(a, False)
        return out

    # ------------------------------------------------------------------ the followed stream

    def _from_stream(self, a, ev: Sample) -> list:
        a.out = []
        msg = self.inbox.receive(ev.payload, ev.key, ev.now)
        if isinstance(msg, P.Refusal) or msg.sender == a.outbox.sender:
            return []
        out = []
        if self.active:
            q = self.silenced  # a message of the silent one sent before its stop, on its way since
            if _behind(a, msg) or q is not None and msg.sender == q[0] and (msg.episode, msg.k) <= q[1:]:
                self.foreign += 1  # two active arbiters: the other one yields
                return []
            out = self._yield(a, ev.now, f"another active arbiter ({msg.sender})")
        if msg.sender != self.leader:
            out.append(Note(text=f"standby: following {msg.sender}"))
        self.leader = msg.sender
        self.lease_seen = True  # its stream flows: an active arbiter holds the lease
        self.followed += 1
        if isinstance(msg, P.Decision):
            self._decision(a, msg, ev.now)
        elif isinstance(msg, P.State):
            self._state(a, msg)
        else:
            led = a.cycle.ledger
            if not led.results or msg.episode > led.results[-1].episode:
                led.record(msg)
                if msg.counts is not msgspec.UNSET and len(msg.counts.N) == len(msg.counts.M) == a.L:
                    a.propensity.adopt(msg.counts)  # the episodes before this core started too
                elif msg.counts is not msgspec.UNSET:
                    a._refuse("episode/counts-not-L")
                a.propensity.episode_ended()  # the adaptive policy's re-solve, as there
        return self._silent(a, out)

    def _align(self, a, episode: int, k: int, ms: int, now: float) -> None:
        """Step k of the episode is the active's now: close what is open here, begin the episode."""
        c = a.cycle
        if c.pending is not None:
            a._resolve(now, force=True)  # as the active did when the next step came without its answers
            c.abort()
        if episode != c.episode:
            c.episode = episode - 1
            c.begin(ms - (k - 1) * c.dt_ms)  # its time base, corrected by the state (t)
        c.k = k

    def _decision(self, a, d: P.Decision, now: float) -> None:
        if (d.episode, d.k) <= _at(a):
            return  # late
        c = a.cycle
        ms = _sample_at(self.samples, d.stamp)[0]
        self._align(a, d.episode, d.k, ms, now)
        c.is_H = d.authority == "H"
        if d.p_hat is not None:
            a.propensity.smoothed.p_hat = d.p_hat  # eq. 25 as the active has it
        if self.based[0] == d.episode:
            ms = c.t_k()  # the grid's: the state that follows says it exactly
        c.pending = _pending(d, now, ms)
        self.silence.heard(a.clock.last_ms)
        a.phase = _phase(a, True)
        a._resolve(now)  # none of its answers is awaited here either (no operator, internal autonomy)
        early = [m for m in self.early if (m.episode, m.k) == (d.episode, d.k)]
        self.early = deque((m for m in self.early if (m.episode, m.k) > (d.episode, d.k)), maxlen=EARLY_ANSWERS)
        for m in early:
            a._file(m, now)

    def _state(self, a, s: P.State) -> None:
        at = _at(a)
        if (s.episode, s.k) < at:
            return  # late
        c = a.cycle
        ms, delta = _sample_at(self.samples, s.stamp)
        if (s.episode, s.k) > at:  # its decision did not reach us
            self._align(a, s.episode, s.k, ms, s.stamp)
            c.is_H = s.authority == "H"
            a.phase = _phase(a, False)
        t0 = ms - round(s.t * 1000)
        if s.episode != self.based[0] or delta < self.based[1] or (s.k == 1 or t0 < c.t0_ms) and delta <= TRUSTED:
            # t_1: the sample of x_1 (step 1 is decided on it; a step k > 1 may be on the grid
            # between two samples, t_k = t_1 + (k - 1) dt), or the best match so far: the samples
            # a core reads in a burst as it starts arrive long after the active's; or an earlier
            # one: a step is decided at its grid time or after it (steps caught up after a silence)
            c.t0_ms, self.based = t0, (s.episode, delta)
        if c.pending is not None and c.pending.k == s.k:
            c.pending.time_boot_ms = c.t0_ms + round(s.t * 1000)  # the step's time there
        self.silence.heard(a.clock.last_ms)

    # ------------------------------------------------------------------ own inputs, while following

    def _answer(self, a, ev: Sample) -> None:
        """The operator's (or autonomy's) answer: filed to the followed step, as the active files it."""
        msg = a.inbox.receive(ev.payload, ev.key, ev.now)
        if isinstance(msg, P.Refusal):
            return
        if isinstance(msg, (P.Intent, P.Setpoint)) and (msg.episode, msg.k) > _at(a):
            self.early.append(msg)  # the active's decision is on its way
            return
        a._file(msg, ev.now)


def _step_back(f: Follower, a, now: float) -> list:
    """This active core was absent (stopped, or cut off from the vehicle) for S - 2 dt, with a
    standby beside it: the standby takes over after S (or has), so this one follows; it flies
    again by the same rule if no one else does (:class:`Silence`)."""
    q = f.silence
    gone = q.late if q.gap >= q.absence else now - (a.clock.t_heard or now)
    out = f._yield(a, now, f"silent for {1000 * max(q.gap, gone):.0f} ms (this arbiter was stopped or cut "
                           f"off from the vehicle): its standby takes over")
    q.stepped_back()
    f.steps_back += 1
    return out


def _sample_at(samples, stamp: float) -> tuple[int, float]:
    """time_boot_ms of this link's sample that arrived nearest ``stamp`` (the active's arrival
    time of the sample it decided on: the vehicle sends both links the same sample at once),
    and how far from it."""
    best, ms = float("inf"), 0
    for t, m in samples:
        if abs(t - stamp) < best:
            best, ms = abs(t - stamp), m
    return ms, best


def _telemetry(f: Follower, a, ev: Telemetry) -> bool:
    """A sample while following: the vehicle's clock and the Kalman filter, as the active keeps them.
    True: the active arbiter has been silent for S of the vehicle's time (:class:`Silence`)."""
    a.own["telemetry"] += 1
    a.clock.t_heard = ev.now
    if a.phase == "lost":
        a.clock.restart()
        a.estimator.restart()
        a.phase = _phase(a, a.cycle.pending is not None)
        f.silence.rebase()
    verdict = a.clock.observe(ev.time_boot_ms)
    if verdict is Verdict.REPEAT:
        a.own["telemetry_repeats"] += 1
        return False
    if verdict is Verdict.STALE:
        a._refuse("telemetry/stale")
        return False
    if verdict is Verdict.RESTARTED:
        a._refuse("telemetry/time-went-back")
        a.estimator.restart()
        a.clock.observe(ev.time_boot_ms)
        f.silence.rebase()
    if f.silence.late < f.silence.fresh:  # a backlog's arrival times are not the vehicle's: matched to nothing
        f.samples.append((ev.now, ev.time_boot_ms))
    c, ms, est = a.cycle, ev.time_boot_ms, a.estimator
    if a.phase == "idle" and c.due(ms) and ms > c.t_k() and est.initialised and a.config.estimator_rate == "telemetry":
        est.predict_to(c.t_k(), c.u_applied)  # as the active does for its step k on the grid
    est.take(ms, c.u_applied, ev.altitude, ev.velocity)
    led, episodes = c.ledger, a.config.episodes
    flying = (not a.offboard.active or a.offboard.flying) and (episodes is None or led.episodes_done < episodes)
    return f.silence.judge(ms, flying) and est.initialised


def _tick(a, ev: Tick) -> None:
    """The deadlines a following core keeps (none of them sends anything)."""
    a.shell_stats = dict(ev.stats)
    now, c = ev.now, a.cycle
    if c.pending is not None and now >= c.pending.t_decided + a.sources.wait_limit():
        a._resolve(now)
    from .arbitration import resend_due, telemetry_due_since

    if (resend := resend_due(a)) is not None and now >= resend:
        c.t_resent = now  # nothing to send again: the active sends
    due = telemetry_due_since(a)
    if due is not None and now - due > a.config.telemetry_timeout:
        a.phase = "lost"
    if a.next_diagnostics is not None and now >= a.next_diagnostics:  # published by the active only
        a.next_diagnostics = max(a.next_diagnostics + a.config.diagnostics_period, now)


def _behind(a, msg) -> bool:
    """Two active arbiters: ``msg``'s sender is the one to yield. The one further along by more
    than a step stays (a hung arbiter that woke, its messages in flight, or a newcomer at episode 1);
    within a step, the one in the earlier episode yields, then the one whose sender id is the greater."""
    e, k = _at(a)
    d = (msg.episode - e) * a.L + msg.k - k
    return d < -1 or -1 <= d <= 1 and (-msg.episode, msg.sender) > (-e, a.outbox.sender)


def _at(a) -> tuple[int, int]:
    """(episode, k) of the last step the core knows of: pending, or the last one resolved."""
    c = a.cycle
    return c.episode, c.k - (c.pending is None)


def _pending(d: P.Decision, now: float, ms: int) -> PendingStep:
    return PendingStep(d.k, np.array(d.x_hat), _CHOICES[(d.pi_H, d.pi_A)], now, ms, list(d.x_hat))


def _phase(a, pending: bool):
    """The Arbiter's phase for what this core knows: a step awaiting its answers, or the next step
    awaited (idle), or no episode yet (starting: the next sample is x_1)."""
    from .arbitration import Phase

    if pending:
        return Phase.AWAITING
    return Phase.IDLE if a.cycle.episode else Phase.STARTING


class Silence:
    """The active arbiter's silence on the vehicle's clock (issue 27 §1, a hung active): its lease,
    a liveliness token, outlives a stopped process by Zenoh's lease (10 s by default), and the
    vehicle's setpoint timeout is 1 s (PX4's COM_OF_LOSS_T). Fed events only: the vehicle's time
    comes with its samples (time_boot_ms), and no clock is read here.

    - A following core takes over when its own samples' vehicle time passes ``S`` (``--silence``)
      beyond that of its last sample as the active's last decision or state came, the lease still
      held.
    - It judges on fresh samples only. A sample's lateness is its arrival behind the vehicle's
      clock, against the least offset (arrival - time_boot_ms) seen (:data:`OFFSET_RISE`). One a
      control step dt late or more is of a backlog: this core was behind, and the active's messages
      of that time may still be queued; one S - 2 dt late or more (this core was absent itself)
      restarts the count at the next fresh sample.
    - An active core that was absent, with a standby beside it (the standby's token seen while
      active), steps back and follows: an event S - 2 dt after the one before, with no sample for
      as long (a sample: read S - 2 dt late). The standby took over, or is about to: its count began
      at the active's last decision, which may be a step before the active's last event, and a
      step's margin is left beside that. This core takes over again by the rule above if no one
      flies. Without a standby seen it flies on, as before this rule.

    Not judged: before the first decision heard, while the vehicle is not engaged (PX4/ArduPilot),
    after the last of ``--episodes``, while the shell says this core is cut off from its router
    (a ``Liveliness`` of its own ``arbiter/alive`` gone; back once the router has been back
    REJOIN_S: a router's loss is not the lease's, and the active flies on over MAVLink meanwhile);
    ``S`` None (a recording made before the rule): never."""

    def __init__(self, seconds: float | None, dt_ms: int):
        self.s_ms = None if seconds is None else round(seconds * 1000)
        self.fresh = dt_ms / 1000  # s: a sample later than this is of a backlog
        # an active's last event may be a step before the standby's count began: two steps' margin
        self.absence = float("inf") if seconds is None else seconds - 2 * dt_ms / 1000
        self.ref: float | None = None  # the least offset of the vehicle's clock (s)
        self.prev_ms: int | None = None
        self.late = 0.0  # the last sample's lateness (s)
        self.gap = 0.0  # s since the event before
        self.last_now: float | None = None
        self.heard_ms: int | None = None  # None: counted from the next fresh sample
        self.armed = False  # judged: a decision was heard, or this core stepped back
        self.standby_seen = False
        self.cut_off = False  # from the router, which went: the active's stream cannot reach this core

    def event(self, now: float) -> None:
        self.gap = 0.0 if self.last_now is None else now - self.last_now
        self.last_now = now

    def sample(self, now: float, ms: int) -> None:
        o, prev = now - ms / 1000, self.prev_ms
        if self.ref is None or prev is None or ms < prev:
            self.ref = o  # the first sample, or the vehicle's clock restarted
        elif ms > prev:
            self.ref = min(o, self.ref + OFFSET_RISE * (ms - prev) / 1000)
        self.prev_ms = ms
        self.late = o - self.ref

    def standby(self, alive: bool, active: bool) -> None:
        """The standby's token (``arbiter/standby``), watched while active (else it is our own)."""
        if active and alive:
            self.standby_seen = True
        elif active and self.gap < self.absence:
            self.standby_seen = False  # gone as we watched; after an absence it may have taken over

    def absent(self, a, ev) -> bool:
        """This active core was absent for S - 2 dt in an episode, a standby beside it."""
        if not self.standby_seen or self.gap < self.absence or a.phase not in ("idle", "awaiting"):
            return False
        if isinstance(ev, Telemetry):
            return self.late >= self.absence
        return a.clock.t_heard is not None and ev.now - a.clock.t_heard >= self.absence

    def heard(self, last_ms: int | None) -> None:
        """The active's decision or state, this link's last sample at ``last_ms``: counted from it,
        or from the next fresh sample if that one was late (read from a backlog, its time is not now's)."""
        self.armed = True
        self.heard_ms = last_ms if self.late < self.fresh else None

    def judge(self, ms: int, flying: bool) -> bool:
        """A new sample of this link at ``ms`` while following: True, the active has been silent for S."""
        if not self.armed or self.s_ms is None:
            return False
        if not flying or self.late >= self.absence or self.cut_off:
            self.heard_ms = None
            return False
        if self.late >= self.fresh:
            return False
        if self.heard_ms is None:
            self.heard_ms = ms
            return False
        return ms - self.heard_ms >= self.s_ms

    def quiet_ms(self, ms: int | None) -> int | None:
        return None if ms is None or self.heard_ms is None else ms - self.heard_ms

    def rebase(self) -> None:
        self.heard_ms = None  # the vehicle's clock restarted, or this link's telemetry came back

    def stepped_back(self) -> None:
        self.armed, self.heard_ms = True, None

    def taken_over(self) -> None:
        self.armed, self.heard_ms = False, None
