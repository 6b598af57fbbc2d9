"""The standby arbiter's core (arbiter/core/standby.py, issue 27 §1) without I/O: two cores, the
active and the standby, on one simulated vehicle (plant_sim's pure dynamics, lockstep) and one
simulated operator (operator_sim's human model), wired by a deterministic event queue as the
shells wire them: the vehicle's samples reach both cores, the operator's answers reach both, the
active's state, decision and episode reach the standby, and the lease is a Liveliness event."""

from __future__ import annotations

from collections import deque
from pathlib import Path

import msgspec
import numpy as np
import pytest

from arbiter.wire import protocol as P
from arbiter.core.arbitration import Arbiter, ArbiterConfig, Forward, Liveliness, Note, Publish, Sample, Telemetry, Tick
from arbiter.io.scenario_file import load
from operator_sim.human import HumanModel
from plant_sim.dynamics import AltitudeDynamics
from tests.support.pure_loop import answers

LATENCY = 1e-4  # s of simulated time per hop
#: a scenario where the policy calls for overrides (opportunities, eq. 24's counts)
OVERRIDE_PRONE = str(Path(__file__).parents[1] / "scenarios" / "override-prone.toml")
STREAM = ("state", "decision", "episode")


class Duo:
    """Cores by name (their sender ids), one vehicle, one operator; ``kill(name)`` stops a core
    (kill -9: it handles nothing more) and tells the others its lease went."""

    def __init__(self, roles: dict[str, str], policy="theorem", human_seed=1, scenario=OVERRIDE_PRONE,
                 episodes=None):
        self.episodes = episodes
        self.sc = sc = load(scenario)
        self.cores: dict[str, Arbiter] = {}
        self.keys = P.VehicleKeys("v1")
        self.human = HumanModel(sc.model.p, sc.model.K, seed=human_seed)
        self.dyn = AltitudeDynamics(sc.dt, (sc.target_altitude + 1.0, 0.0))
        self.dt_ms = int(round(sc.dt * 1000))
        self.ms = 0
        self.now = 1.0e9
        self.operator = P.Outbox("v1", "operator-test")
        self.queue: deque = deque()  # (core name, event)
        self.out: dict[str, list] = {}  # every action of each core, in order
        self.policy = policy
        for name, role in roles.items():
            self.start(name, role)
        self.telemetry()

    def start(self, name: str, role: str, lease_held: bool = False) -> Arbiter:
        """A core; ``lease_held``: the lease is held when it starts (what its shell tells it first)."""
        self.cores[name] = Arbiter(self.sc, ArbiterConfig(policy=self.policy, role=role, autopilot="generic",
                                                               episodes=self.episodes), name)
        self.out[name] = []
        if lease_held:  # its shell asks before anything else reaches the core
            self.push(name, Liveliness, key=self.keys.arbiter_active, alive=True)
        self.push(name, Liveliness, key=self.keys.operator_alive, alive=True)
        return self.cores[name]

    def push(self, name, kind, **fields):
        self.now += LATENCY
        self.queue.append((name, kind(now=self.now, **fields)))

    def everyone(self, kind, **fields):
        self.now += LATENCY
        for name in self.cores:
            self.queue.append((name, kind(now=self.now, **fields)))  # the same instant on both links

    def telemetry(self):
        h, v = self.dyn.measure()
        self.everyone(Telemetry, time_boot_ms=self.ms, altitude=float(h), velocity=float(v))

    def kill(self, name: str, first: bool = False) -> None:
        """``first``: the lease's loss reaches the others before what is queued for them."""
        del self.cores[name]
        self.queue = deque((n, ev) for n, ev in self.queue if n != name)
        self.everyone(Liveliness, key=self.keys.arbiter_active, alive=False)
        if first:
            self.queue.rotate(len(self.cores))

    def step(self) -> None:
        if not self.queue:
            deadlines = [d for d in (c.next_deadline() for c in self.cores.values()) if d is not None]
            self.now = max(self.now + LATENCY, min(deadlines, default=self.now))
            for name in self.cores:
                self.queue.append((name, Tick(now=self.now)))
        name, ev = self.queue.popleft()
        if name not in self.cores:
            return
        out = self.cores[name].handle(ev)
        self.out[name].extend(out)
        for a in out:
            self.react(name, a)

    def react(self, name, a):
        if isinstance(a, Forward) and a.time_boot_ms == self.ms and not a.resend:
            self.dyn.step(a.u[0])
            self.ms += self.dt_ms
            self.telemetry()
        elif isinstance(a, Publish) and a.key.rsplit("/", 1)[1] in STREAM:
            for other in self.cores:
                if other != name:
                    self.push(other, Sample, key=a.key, payload=a.payload)
            if a.key == self.keys.decision:
                for key, payload in answers(self.human, self.operator, P.decode(a.payload), self.now):
                    self.everyone(Sample, key=key, payload=payload)

    def until(self, predicate, limit=200000):
        for _ in range(limit):
            if predicate():
                return
            self.step()
        raise AssertionError("the condition never held")

    def forwards(self, name):
        return [a for a in self.out[name] if isinstance(a, Forward) and not a.resend]

    def sent(self, name):
        """What a core asked its shells to send: setpoints and publications."""
        return [a for a in self.out[name] if isinstance(a, (Forward, Publish))]


def _same_step(a, b) -> bool:
    """Both cores have resolved the same step and await the next one."""
    return a.pending is None and b.pending is None and b.follow.followed and (a.episode, a.k) == (b.episode, b.k)


def _counts(core):
    c = core.propensity.counts
    return c.N.tolist(), c.M.tolist()


def test_the_standby_follows_the_active_and_sends_nothing():
    """While the primary lives, the standby's core knows the episode, k, the authority, p_hat and
    the counts of eq. 24 as the primary has them, at every step; its filter is warm on its own
    samples; and it asks for nothing to be sent: no setpoint, no publication."""
    duo = Duo({"arbiter-a": "primary", "arbiter-b": "standby"})
    duo.push("arbiter-b", Liveliness, key=duo.keys.arbiter_active, alive=True)
    a, b = duo.cores["arbiter-a"], duo.cores["arbiter-b"]
    checked = 0
    for _ in range(200000):
        if a.cycle.ledger.episodes_done >= 3:
            break
        duo.step()
        if _same_step(a, b):  # both have resolved the same step
            assert (b.episode, b.k, b.is_H) == (a.episode, a.k, a.is_H)
            assert _counts(b) == _counts(a) and b.propensity.p_hat == a.propensity.p_hat
            assert b.cycle.u_applied == a.cycle.u_applied
            checked += 1
    assert checked > 60 and any(e.override_steps for e in a.results), "no opportunity was exercised"
    duo.until(lambda: len(b.results) == 3, limit=100)  # the third summary on its way to the standby
    assert duo.sent("arbiter-b") == [] and len(duo.forwards("arbiter-a")) >= 3 * a.L
    assert [e.episode for e in b.results] == [e.episode for e in a.results] == [1, 2, 3]
    np.testing.assert_allclose(b.estimator.x_hat, a.estimator.x_hat, atol=1e-9)
    assert b.follow.active is False and b.follow.ready and a.follow.active


def _taken_over(duo, holding: bool, stop) -> tuple:
    """Mid-episode (under H or A), ``stop`` the active arbiter-a; once arbiter-b took over, it is at
    the step after a's last with its authority and counts. (episode, k, is_H, a's last setpoint)."""
    a, b = duo.cores["arbiter-a"], duo.cores["arbiter-b"]
    duo.until(lambda: a.episode >= 2 and a.k >= (9 if holding else 2) and a.is_H == holding and _same_step(a, b))
    episode, k, is_H, counts = a.episode, a.k, a.is_H, _counts(a)
    last = duo.forwards("arbiter-a")[-1]
    stop("arbiter-a")
    duo.until(lambda: b.follow.active)
    assert (b.episode, b.k, b.is_H) == (episode, k, is_H) and _counts(b) == counts
    return episode, k, is_H, last


@pytest.mark.parametrize("holding", [True, False], ids=["under-H", "under-A"])
def test_the_standby_takes_over_at_the_same_step_with_the_same_authority_and_counts(holding):
    """The primary is killed mid-episode; the lease's loss makes the standby active at once: its
    first setpoint is for the primary's next step, on the vehicle's current sample (lockstep: the
    vehicle takes it, no failsafe), under the same authority, with the same counts; the episode
    goes on and closes under the standby, which alerts and logs the failover. No step is sent by both."""
    duo = Duo({"arbiter-a": "primary", "arbiter-b": "standby"})
    duo.push("arbiter-b", Liveliness, key=duo.keys.arbiter_active, alive=True)
    a, b = duo.cores["arbiter-a"], duo.cores["arbiter-b"]
    episode, k, is_H, last = _taken_over(duo, holding, duo.kill)
    duo.until(lambda: b.cycle.ledger.episodes_done >= episode + 1)
    out = duo.out["arbiter-b"]
    i = next(i for i, x in enumerate(out) if isinstance(x, Note) and x.text.startswith("FAILOVER"))
    taken = out[i:i + 2]
    alert = P.decode(taken[1].payload)
    assert alert.reason.startswith("failover:") and (alert.episode, alert.k) == (episode, k)
    first = duo.forwards("arbiter-b")[0]
    assert (first.episode, first.k) == (last.episode, last.k + 1) and first.time_boot_ms == last.time_boot_ms + duo.dt_ms
    decided = [P.decode(x.payload) for x in duo.sent("arbiter-b") if isinstance(x, Publish) and x.key == duo.keys.decision]
    assert (decided[0].episode, decided[0].k, decided[0].authority) == (episode, k, "H" if is_H else "A")
    steps_a = {(f.episode, f.k) for f in duo.forwards("arbiter-a")}
    steps_b = [(f.episode, f.k) for f in duo.forwards("arbiter-b")]
    assert not steps_a & set(steps_b) and len(steps_b) == len(set(steps_b))
    # the killed primary's episodes and the standby's are one stream; the episode of the kill was closed
    # by the standby, on its whole account (every step of it, followed then flown)
    assert [e.episode for e in b.results] == list(range(1, episode + 2))
    assert b.results[episode - 1].human_fraction * a.L == pytest.approx(round(b.results[episode - 1].human_fraction * a.L))
    assert duo.sent("arbiter-b")[0] is taken[1]  # nothing sent before it


def test_a_primary_that_comes_back_is_the_standby_and_the_failovers_alternate():
    """kill -9 of the active, again and again, alternating: the killed one comes back as a
    primary, finds the lease held, and follows (sending nothing); the next kill makes it active.
    The steps go on without a gap or a step sent twice."""
    duo = Duo({"arbiter-a": "primary", "arbiter-b": "standby"})
    duo.push("arbiter-b", Liveliness, key=duo.keys.arbiter_active, alive=True)
    active, standby, n = "arbiter-a", "arbiter-b", 0
    for i in range(6):
        duo.until(lambda: duo.cores[active].k > 3 + 3 * (i % 4)
                  and _same_step(duo.cores[active], duo.cores[standby]))
        duo.kill(active)
        duo.until(lambda: duo.cores[standby].follow.active)
        n += 1
        back = f"arbiter-{'ac'[i % 2]}{i}"
        core = duo.start(back, "primary", lease_held=True)  # its shell found the lease held
        duo.until(lambda: not core.follow.active)
        assert core.follow.yields == 1
        active, standby = standby, back
    duo.until(lambda: duo.cores[active].k > 10)
    steps = sorted((f.episode, f.k) for name in duo.out for f in duo.forwards(name))
    assert len(steps) == len(set(steps)), "a step sent twice"
    L = duo.cores[active].L
    assert all((e2, k2) in ((e1, k1 + 1), (e1 + 1, 1)) and (k2 > 1 or k1 == L)
               for (e1, k1), (e2, k2) in zip(steps, steps[1:])), "a step missing"
    for name, out in duo.out.items():  # each sent only once it had taken over (the first primary: from the start)
        if name != "arbiter-a":
            took = next((i for i, x in enumerate(out) if isinstance(x, Note) and x.text.startswith("FAILOVER")), len(out))
            assert not [x for x in out[:took] if isinstance(x, (Forward, Publish))], name


def test_two_active_arbiters_one_yields():
    """Two primaries that both found the lease free (started at once): at the first message of the
    other's stream, the one with the greater sender id alerts and follows; the other flies on."""
    duo = Duo({"arbiter-a": "primary", "arbiter-b": "primary"})
    a, b = duo.cores["arbiter-a"], duo.cores["arbiter-b"]
    duo.until(lambda: not b.follow.active)
    assert a.follow.active and b.follow.yields == 1
    alerts = [P.decode(x.payload).reason for x in duo.sent("arbiter-b") if isinstance(x, Publish) and x.key.endswith("/alert")]
    assert alerts == ["standby: another active arbiter (arbiter-a)"]
    mark = len(duo.out["arbiter-b"])
    duo.until(lambda: a.k > 10)
    assert [x for x in duo.out["arbiter-b"][mark:] if isinstance(x, (Forward, Publish))] == []
    assert a.follow.active and a.follow.yields == 0 and a.follow.foreign >= 1  # it saw b's stream, and flew on


def test_a_step_the_killed_arbiter_decided_is_resolved_by_the_standby_and_not_sent_again():
    """The primary is killed between its decision of step k and its setpoint: that setpoint may
    have gone out (it was on its way when the lease went). The standby resolves step k as the
    primary would (the operator's answer reaches it too), sends nothing for it, and takes over
    with step k + 1 under the authority that answer gave."""
    duo = Duo({"arbiter-a": "primary", "arbiter-b": "standby"})
    duo.push("arbiter-b", Liveliness, key=duo.keys.arbiter_active, alive=True)
    a, b = duo.cores["arbiter-a"], duo.cores["arbiter-b"]
    duo.until(lambda: a.episode >= 2 and a.k >= 5 and a.pending is not None and b.pending is not None
              and (b.episode, b.k) == (a.episode, a.k))
    episode, k = a.episode, a.k
    assert any(isinstance(ev, Sample) and ev.key == duo.keys.operator_intent for n, ev in duo.queue if n == "arbiter-b")
    duo.kill("arbiter-a", first=True)  # the operator's answer to step k is queued: it reaches b after the lease's loss
    duo.step()
    assert b.follow.handing and not b.follow.active  # step k is resolved first, here
    duo.until(lambda: b.follow.active)
    assert b.follow.handing is False and (b.episode, b.k) == (episode, k + 1) and b.pending is None
    assert [f for f in duo.forwards("arbiter-b") if (f.episode, f.k) == (episode, k)] == []
    assert b.is_H == (b.cycle.last_forward.source == "operator")  # alpha_{k+1} from the operator's answer


def test_a_primary_that_missed_the_lease_yields_to_the_arbiter_further_along():
    """A primary that could not ask for the lease in time (its peers not yet connected) starts
    active beside the flying arbiter: at the first message of its stream it sees an arbiter in a
    later episode and yields, whatever the sender ids (its own here the smaller); the incumbent
    flies on without a gap."""
    duo = Duo({"arbiter-a": "primary"})
    a = duo.cores["arbiter-a"]
    duo.until(lambda: a.episode == 2 and a.k > 3)
    newcomer = duo.start("arbiter-0", "primary")  # no answer from the lease: it is active
    duo.until(lambda: not newcomer.follow.active)
    assert newcomer.follow.yields == 1 and a.follow.active and a.follow.yields == 0
    mark = len(duo.forwards("arbiter-a"))
    duo.until(lambda: a.episode == 3)
    assert len(duo.forwards("arbiter-a")) > mark and newcomer.follow.active is False
    assert [x for x in duo.forwards("arbiter-0")] == []  # it had sent nothing: its first step awaited the operator


def test_an_active_that_ran_its_episodes_and_stopped_leaves_none_to_close_again():
    """``--episodes 2``: the primary closes episode 2 and stops (its lease goes as it exits); the
    standby takes over after the last summary: it does not close episode 2 again, and is done."""
    duo = Duo({"arbiter-a": "primary", "arbiter-b": "standby"}, episodes=2)
    duo.push("arbiter-b", Liveliness, key=duo.keys.arbiter_active, alive=True)
    a, b = duo.cores["arbiter-a"], duo.cores["arbiter-b"]
    duo.until(lambda: a.done)
    duo.until(lambda: len(b.results) == 2, limit=100)
    duo.kill("arbiter-a")
    duo.until(lambda: b.follow.active)
    duo.until(lambda: b.done, limit=1000)
    assert [e.episode for e in b.results] == [1, 2] and duo.forwards("arbiter-b") == []


# ---------------------------------------------------------------------- a hung active (its silence)

SAMPLE_MS = 20  # the realtime vehicle's telemetry: 50 Hz


class Realtime(Duo):
    """The vehicle realtime at 50 Hz, as PX4 or plant_sim --clock realtime: its clock runs whether a
    setpoint comes or not (the last one is flown on), and a sample every 20 ms reaches every core.
    ``hang(name)`` stops a core as SIGSTOP does: its events wait (its shell reads nothing) and it gets
    no Tick; ``wake(name)`` hands them over as its shell reads them then, stamped at that time."""

    def __init__(self, roles, **kw):
        self.u, self.hung, self.held = 0.0, set(), {}
        super().__init__(roles, **kw)
        self.t_sample = self.now + SAMPLE_MS / 1000

    def react(self, name, a):
        if isinstance(a, Forward):
            self.u = a.u[0]  # flown from now on: the vehicle does not wait for it
        elif isinstance(a, Publish):
            super().react(name, a)

    def step(self) -> None:
        if not self.queue:
            deadlines = [d for n, c in self.cores.items() if n not in self.hung and (d := c.next_deadline()) is not None]
            t = min(deadlines, default=self.t_sample)
            if self.t_sample <= t:
                self.now = max(self.now + LATENCY, self.t_sample)
                self.t_sample += SAMPLE_MS / 1000
                self.dyn.step(self.u, SAMPLE_MS / 1000)
                self.ms += SAMPLE_MS
                self.telemetry()
            else:
                self.now = max(self.now + LATENCY, t)
                self.queue.extend((n, Tick(now=self.now)) for n in self.cores if n not in self.hung)
        name, ev = self.queue.popleft()
        if name in self.hung:
            self.held[name].append(ev)
            return
        if name in self.cores:
            out = self.cores[name].handle(ev)
            self.out[name].extend(out)
            for a in out:
                self.react(name, a)

    def hang(self, name):
        self.hung.add(name)
        self.held[name] = []

    def wake(self, name, samples_first=False):
        """``samples_first``: its link's backlog is read before the Zenoh samples that came meanwhile."""
        self.hung.discard(name)
        backlog, held = [], self.held.pop(name)
        if samples_first:
            held.sort(key=lambda ev: not isinstance(ev, Telemetry))
        for ev in held:  # read now, in the order they came, before anything newer
            self.now += LATENCY / 10
            backlog.append((name, msgspec.structs.replace(ev, now=self.now)))
        self.queue = deque(backlog + list(self.queue))


def _realtime_pair(**kw) -> Realtime:
    """A primary and its standby; each has seen the other (the lease held, the standby's token)."""
    duo = Realtime({"arbiter-a": "primary", "arbiter-b": "standby"}, **kw)
    duo.push("arbiter-b", Liveliness, key=duo.keys.arbiter_active, alive=True)
    duo.push("arbiter-a", Liveliness, key=duo.keys.arbiter_standby, alive=True)
    return duo


def _failover(out) -> str:
    return next(x.text for x in out if isinstance(x, Note) and x.text.startswith("FAILOVER"))


@pytest.mark.parametrize("samples_first", [False, True], ids=["in-order", "samples-first"])
@pytest.mark.parametrize("holding", [True, False], ids=["under-H", "under-A"])
def test_a_hung_active_is_taken_over_on_its_silence_and_steps_back_when_it_wakes(holding, samples_first):
    """SIGSTOP of the active mid-episode: its lease stays held, its decisions stop. Once S (0.5 s) of
    the vehicle's time passed without one, the standby takes over (FAILOVER, cause silent), before the
    vehicle's setpoint timeout (1 s), at the step after the active's last, with its authority and
    counts. Woken, the old active finds it was absent and steps back before it sends anything, its
    backlog read in order or its link's first; it follows, and no step is sent by both."""
    duo = _realtime_pair()
    a, b = duo.cores["arbiter-a"], duo.cores["arbiter-b"]
    episode, k, _, last = _taken_over(duo, holding, duo.hang)
    assert b.follow.silent_takeovers == 1 and "failover: silent: arbiter-a silent for" in _failover(duo.out["arbiter-b"])
    duo.until(lambda: duo.forwards("arbiter-b"), limit=1000)
    first = duo.forwards("arbiter-b")[0]
    assert (first.episode, first.k) == (last.episode, last.k + 1)
    assert 500 <= first.time_boot_ms - last.time_boot_ms < 1000  # the vehicle's clock: S passed, not its timeout
    mark = len(duo.out["arbiter-a"])
    duo.wake("arbiter-a", samples_first)
    duo.until(lambda: not a.follow.active, limit=1000)
    followed = a.follow.followed
    duo.until(lambda: a.follow.followed >= followed + 24 and _same_step(b, a))
    if b.episode == episode:  # its time base t_1 from fresh samples only: a backlog's arrival times are not the vehicle's
        assert a.cycle.t0_ms == b.cycle.t0_ms
    duo.until(lambda: b.cycle.ledger.episodes_done >= episode + 1)
    assert [x for x in duo.out["arbiter-a"][mark:] if isinstance(x, (Forward, Publish)) and "alert" not in getattr(x, "key", "")] == []
    assert a.follow.steps_back == 1 and a.follow.takeovers == 0 and a.follow.leader == "arbiter-b" and b.follow.active
    steps_a = {(f.episode, f.k) for f in duo.forwards("arbiter-a")}
    steps_b = [(f.episode, f.k) for f in duo.forwards("arbiter-b")]
    assert not steps_a & set(steps_b) and len(steps_b) == len(set(steps_b))
    assert [e.episode for e in b.results] == list(range(1, episode + 2))


def test_a_slow_active_within_the_silence_is_not_taken_over():
    """The active stops for 0.2 s of the vehicle's time (under S - 2 dt), five times, and decides the
    steps it missed as it wakes: the standby never takes over, the active never steps back."""
    duo = _realtime_pair()
    a, b = duo.cores["arbiter-a"], duo.cores["arbiter-b"]
    for _ in range(5):
        n = len(duo.forwards("arbiter-a"))
        duo.until(lambda: len(duo.forwards("arbiter-a")) >= n + 4 and _same_step(a, b))
        end = duo.ms + 200
        duo.hang("arbiter-a")
        duo.until(lambda: duo.ms >= end)
        duo.wake("arbiter-a", samples_first=True)
    n = len(duo.forwards("arbiter-a"))
    duo.until(lambda: len(duo.forwards("arbiter-a")) >= n + 20)
    assert b.follow.takeovers == 0 and not b.follow.active and duo.sent("arbiter-b") == []
    assert a.follow.active and a.follow.steps_back == 0 and b.follow.followed > 60


def test_a_hung_standby_that_wakes_does_not_take_over():
    """The standby stops for 1 s; woken, it reads its link's backlog first (the active's decisions of
    that second come after): it was behind, not the active silent, and it follows on."""
    duo = _realtime_pair()
    a, b = duo.cores["arbiter-a"], duo.cores["arbiter-b"]
    duo.until(lambda: a.episode >= 2 and _same_step(a, b))
    end = duo.ms + 1000
    duo.hang("arbiter-b")
    duo.until(lambda: duo.ms >= end)
    duo.wake("arbiter-b", samples_first=True)
    n = len(duo.forwards("arbiter-a"))
    duo.until(lambda: len(duo.forwards("arbiter-a")) >= n + 20 and _same_step(a, b))
    assert b.follow.takeovers == 0 and duo.sent("arbiter-b") == [] and a.follow.active


def test_a_hung_active_without_a_standby_flies_on_when_it_wakes():
    """No standby's token seen: an active that was stopped for 0.6 s has no one to step back for; it
    flies on as it wakes (as before the rule)."""
    duo = Realtime({"arbiter-a": "primary"})
    a = duo.cores["arbiter-a"]
    duo.until(lambda: a.episode >= 2 and a.pending is None)
    end = duo.ms + 600
    duo.hang("arbiter-a")
    duo.until(lambda: duo.ms >= end)
    n = len(duo.forwards("arbiter-a"))
    duo.wake("arbiter-a", samples_first=True)
    duo.until(lambda: len(duo.forwards("arbiter-a")) >= n + 10)
    assert a.follow.active and a.follow.steps_back == 0



@pytest.mark.parametrize("flown", [0, 3])
def test_a_stopped_actives_messages_in_flight_do_not_make_the_new_active_yield(flown):
    """The active is stopped with its decision of step k on its way: the standby, which has not seen
    it, takes over at step k on the silence; the decision reaches it as it takes over, or once it has
    flown three steps (the woken process's queue going out). It is older than the takeover (of its
    step k or before) and behind by more than a step: the new active does not yield to it, whatever
    the ids (the new active's the greater here)."""
    duo = _realtime_pair()
    a, b = duo.cores["arbiter-a"], duo.cores["arbiter-b"]
    to_b = lambda n, ev: n == "arbiter-b" and isinstance(ev, Sample) and ev.key == duo.keys.decision
    duo.until(lambda: a.episode >= 2 and 3 < a.k < 15 and any(to_b(n, ev) for n, ev in duo.queue))
    inflight = [ev for n, ev in duo.queue if to_b(n, ev)]
    duo.queue = deque((n, ev) for n, ev in duo.queue if not to_b(n, ev))
    duo.hang("arbiter-a")
    duo.until(lambda: b.follow.active)
    n = len(duo.forwards("arbiter-b"))
    duo.until(lambda: len(duo.forwards("arbiter-b")) >= n + flown)
    for ev in inflight:
        duo.push("arbiter-b", Sample, key=ev.key, payload=ev.payload)
    n = len(duo.forwards("arbiter-b"))
    duo.until(lambda: len(duo.forwards("arbiter-b")) >= n + 10)
    assert b.follow.active and b.follow.yields == 0 and b.follow.foreign == len(inflight) == 1


# ---------------------------------------------------------------------- a standby started late


def test_a_standby_started_late_takes_over_with_the_full_counts():
    """The standby starts after three episodes of the primary: the counts of eq. 24 of those are on
    its episode summaries (``counts``, with a lease). Once it has followed a summary, its counts are
    the primary's at every step; killed mid-episode, the standby takes over with them and p_hat."""
    duo = Duo({"arbiter-a": "primary"})
    a = duo.cores["arbiter-a"]
    duo.until(lambda: a.cycle.ledger.episodes_done >= 3 and a.k > 5)
    assert sum(_counts(a)[0]) > 0  # opportunities before the standby
    b = duo.start("arbiter-b", "standby", lease_held=True)
    duo.until(lambda: b.results and a.k > 12 and _same_step(a, b))
    counts, p_hat = _counts(a), a.propensity.p_hat
    assert _counts(b) == counts and b.propensity.p_hat == p_hat
    duo.kill("arbiter-a")
    duo.until(lambda: b.follow.active)
    assert _counts(b) == counts and b.propensity.p_hat == p_hat
    episodes = [x.payload for x in duo.sent("arbiter-a") if isinstance(x, Publish) and x.key == duo.keys.episode]
    assert all(b'"counts":{"N":[' in e for e in episodes)
    solo = Duo({"arbiter-s": "solo"})  # without a lease: the summary's bytes as before
    solo.until(lambda: solo.cores["arbiter-s"].cycle.ledger.episodes_done >= 1)
    episodes = [x.payload for x in solo.sent("arbiter-s") if isinstance(x, Publish) and x.key == solo.keys.episode]
    assert episodes and not any(b"counts" in e for e in episodes)
