"""The arbitration core without I/O (tests/support/pure_loop.py): the live decision path equals the
offline evaluation, and the safety rules (failsafe, refusals, hold, resend) do what they say."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from arbiter.wire import protocol as P
from arbiter.core.arbitration import (Arbiter, ArbiterConfig, ConfigurationError, Forward, Liveliness, Note,
                                      Publish, ResetAck, ResetVehicle, Sample, Telemetry, Tick)
from arbiter.evaluation.montecarlo import Draws, simulate
from arbiter.flipteam.scenario import episode_x1
from arbiter.io.scenario_file import load
from arbiter.flipteam.names import LivePolicy
from arbiter.flipteam.strategies import make_policy
from tests.support.pure_loop import PureLoop

EPISODES = 30
OVERRIDE_PRONE = str(Path(__file__).parents[1] / "scenarios" / "override-prone.toml")


def offline_same_draws(loop: PureLoop, policy: str, episodes: int):
    sc, m = loop.scenario, loop.scenario.model
    x1 = np.array([episode_x1(sc.x1_mean, sc.x1_cov, loop.core.config.seed, e) for e in range(1, episodes + 1)])
    U = np.array([[loop.human.uniform(e, k) for k in range(1, m.L + 1)] for e in range(1, episodes + 1)])
    return simulate(m, make_policy(policy, m), Draws(x1, U), start_H=False)


@pytest.mark.parametrize("policy", list(LivePolicy))
def test_live_core_equals_offline_monte_carlo(policy):
    """Same x_1, same operator draws: the same cost, switches and authority, episode by episode."""
    loop = PureLoop(ArbiterConfig(policy=policy, episodes=EPISODES, reset_vehicle=True, seed=5), human_seed=5)
    res = loop.run()
    assert len(res) == EPISODES
    off = offline_same_draws(loop, policy, EPISODES)
    np.testing.assert_allclose([e.J for e in res], off.cost, rtol=1e-9, atol=1e-9)
    assert [e.switches for e in res] == off.switches.tolist()
    np.testing.assert_allclose([e.human_fraction for e in res], off.human_fraction)
    assert [e.opportunity_steps for e in res] == [list(np.flatnonzero(o) + 1) for o in off.opportunities]


def test_without_reset_episodes_chain_on_the_same_vehicle():
    loop = PureLoop(ArbiterConfig(policy="state", episodes=3, reset_vehicle=False))
    res = loop.run()
    assert [e.episode for e in res] == [1, 2, 3]
    forwards = [a for a in loop.actions if isinstance(a, Forward)]
    assert len(forwards) == 3 * loop.scenario.model.L  # sample L+1 is also x_1 of the next episode


def test_each_episodes_log_line_is_the_cores_note_right_after_its_summary():
    """The core says the episode's line (the service only writes it): the Note follows the
    episode's publication, with its J, switches, share under H and p_hat as the summary has them."""
    loop = PureLoop(ArbiterConfig(policy="state", episodes=2, reset_vehicle=True, seed=3))
    res = loop.run()
    published = [i for i, a in enumerate(loop.actions) if isinstance(a, Publish) and a.key == loop.keys.episode]
    assert len(published) == 2
    for i, e in zip(published, res):
        note = loop.actions[i + 1]
        assert isinstance(note, Note) and note.text == (
            f"episode {e.episode}/2: J = {e.J:.3f}, {e.switches} switches, {100 * e.human_fraction:.0f} % human, "
            f"p_hat = {e.p_hat:.3f}" + (f", {e.failsafes} failsafes" if e.failsafes else ""))


def _drop_operator_when(loop: PureLoop, predicate):
    """Run until predicate(core) holds, then withdraw the operator's liveliness token."""
    while not predicate(loop.core):
        if not loop.queue:
            loop.queue.append(Tick(now=loop.now + 1e-3))
        loop.feed(loop.queue.popleft())
    loop.operator_on = False
    loop.push(Liveliness, key=loop.keys.operator_alive, alive=False)
    return len(loop.actions)


def test_operator_lost_while_holding_authority_is_a_failsafe_to_autonomy():
    loop = PureLoop(ArbiterConfig(policy="theorem", episodes=2, reset_vehicle=True, seed=1), human_seed=1)
    mark = _drop_operator_when(loop, lambda c: c.is_H and c.k > 3)
    loop.run()
    after = loop.actions[mark:]
    fwd = [a for a in after if isinstance(a, Forward)]
    assert fwd and all(a.source == "autonomy" for a in fwd)
    assert any(isinstance(a, Note) and "FAILSAFE" in a.text for a in after)
    assert loop.core.failsafes == 1
    alerts = [P.decode(a.payload) for a in after if isinstance(a, Publish) and a.key.endswith("/alert")]
    assert any(a.reason.startswith("failsafe") for a in alerts)
    assert loop.core.diagnostics(loop.now)["sources"]["operator"] == "lost"


def test_silent_operator_times_out_and_authority_returns_to_autonomy():
    loop = PureLoop(ArbiterConfig(policy="theorem", episodes=1, reset_vehicle=True, seed=1), human_seed=1)
    while not (loop.core.is_H and loop.core.k > 3):
        loop.feed(loop.queue.popleft())
    loop.operator_on = False  # alive, but answers nothing from now on (what is queued still lands)
    mark = len(loop.timeline)
    loop.run()
    after = loop.timeline[mark:]
    decided = {(d.episode, d.k): t for t, acts in after for d in
               [P.decode(a.payload) for a in acts if isinstance(a, Publish) and a.key.endswith("/decision")]}
    fails = [(t, acts) for t, acts in after if any(isinstance(a, Note) and "FAILSAFE" in a.text for a in acts)]
    assert len(fails) == 1 and loop.core.failsafes == 1, fails
    t_fail, acts = fails[0]
    first_after = next(a for a in acts if isinstance(a, Forward))  # the failsafe's own step
    assert first_after.source == "autonomy" and "operator timeout" in next(a.text for a in acts if isinstance(a, Note))
    # That step was decided after the silence and given up only once the operator's timeout ran out ...
    assert t_fail - decided[(first_after.episode, first_after.k)] >= loop.core.config.operator_timeout
    # ... every step before it was one the operator had answered already, and none after it is his.
    fwd = [(t, a) for t, acts in after for a in acts if isinstance(a, Forward)]
    assert all(a.source == "operator" and (a.episode, a.k) not in decided for t, a in fwd if t < t_fail)
    assert all(a.source == "autonomy" for t, a in fwd if t >= t_fail)


def test_spontaneous_override_is_honoured():
    """The human has the higher authority: an override the policy did not call for (decision
    pi_H = 0 under autonomy) is obeyed at that very step: the operator's setpoint is forwarded."""
    loop = PureLoop(ArbiterConfig(policy="optimal", episodes=5, reset_vehicle=True), spontaneous_rate=0.2)
    res = loop.run()
    intents = {(m.episode, m.k): m for m in (P.decode(e.payload) for e in loop.events
                                             if isinstance(e, Sample) and e.key == loop.keys.operator_intent)}
    decisions = {(d.episode, d.k): d for d in (P.decode(a.payload) for a in loop.actions
                                               if isinstance(a, Publish) and a.key == loop.keys.decision)}
    steps = {(a.episode, a.k): a.source for a in loop.actions if isinstance(a, Forward) and not a.resend}
    spontaneous = [ek for ek, m in intents.items() if m.spontaneous]
    assert len(spontaneous) >= 5, len(spontaneous)
    for ek in spontaneous:
        assert (decisions[ek].authority, decisions[ek].pi_H) == ("A", 0), decisions[ek]
        assert steps[ek] == "operator", (ek, steps[ek])
    assert sum(e.spontaneous for e in res) == len(spontaneous)  # each counted once, and each obeyed
def _core(**kw) -> tuple[Arbiter, P.Outbox]:
    core = Arbiter(load("quadrotor-altitude"), ArbiterConfig(**kw), "arbiter-test")
    return core, P.Outbox("v1", "operator-test")


def _start(core, now=100.0):
    keys = core.keys
    core.handle(Liveliness(now=now, key=keys.operator_alive, alive=True))
    return core.handle(Telemetry(now=now, time_boot_ms=0, altitude=11.0, velocity=1.0))


def _idle(core, op, now=100.01, k=1):
    """The operator's idle answer to the decision of step k of episode 1."""
    payload = P.encode(op.make(P.Intent, k=k, episode=1, stamp=now, intent="idle", pi_H=0))
    return core.handle(Sample(now=now, key=core.keys.operator_intent, payload=payload))


def _diagnostics_times(core, times) -> list[float]:
    return [t for t in times for a in core.handle(Tick(now=t, stats={}))
            if isinstance(a, Publish) and a.key == core.keys.diagnostics]


def test_the_first_diagnostics_come_a_phase_after_the_first_event_then_once_a_period():
    """With diagnostics_phase 0.25 the first diagnostics go out 0.25 s after the core's first
    event, then every diagnostics_period (1 s); with the default 0, at the first event."""
    ticks = [100.0 + 0.05 * j for j in range(60)]  # 3 s
    late, _ = _core(diagnostics_phase=0.25)
    assert _diagnostics_times(late, ticks) == pytest.approx([100.25, 101.25, 102.25])
    now, _ = _core()
    assert _diagnostics_times(now, ticks) == pytest.approx([100.0, 101.0, 102.0])
    with pytest.raises(ConfigurationError, match="diagnostics-phase"):
        Arbiter(load("quadrotor-altitude"), ArbiterConfig(diagnostics_phase=1.0), "a")


def test_refusals_are_counted_and_never_acted_on():
    core, op = _core()
    out = _start(core)
    assert core.phase == "awaiting" and any(isinstance(a, Publish) and a.key.endswith("/decision") for a in out)
    k = core.keys
    now = 100.001
    bad = [
        (k.operator_intent, b"\x00garbage"),
        (k.operator_intent, P.encode(op.make(P.Intent, k=1, episode=1, stamp=now - 10, intent="idle", pi_H=0))),
        (k.operator_intent, P.encode(op.make(P.Intent, k=1, episode=1, stamp=now + 10, intent="idle", pi_H=0))),
        (k.operator_intent, P.encode(P.Outbox("v2", "operator-x").make(P.Intent, k=1, episode=1, stamp=now,
                                                                        intent="idle", pi_H=0))),
        (k.operator_intent, P.encode(op.make(P.Intent, k=7, episode=1, stamp=now, intent="idle", pi_H=0))),
        (k.operator_setpoint, P.encode(op.make(P.Setpoint, k=1, episode=1, stamp=now, u=[1.0, 2.0], source="operator"))),
        (k.operator_setpoint, P.encode(op.make(P.Setpoint, k=1, episode=1, stamp=now, u=[1e6], source="operator"))),
        (k.autonomy_setpoint, P.encode(op.make(P.Setpoint, k=1, episode=1, stamp=now, u=[0.0], source="autonomy"))),
    ]
    for key, payload in bad:
        assert not any(isinstance(a, Forward) for a in core.handle(Sample(now=now, key=key, payload=payload)))
    good = P.encode(op.make(P.Intent, k=1, episode=1, stamp=now, intent="idle", pi_H=0))
    out = core.handle(Sample(now=now, key=k.operator_intent, payload=good))
    assert [a.source for a in out if isinstance(a, Forward)] == ["autonomy"]
    core.handle(Sample(now=now, key=k.operator_intent, payload=good))  # the same message again
    refused = core.diagnostics(now)["refused"]
    assert refused == {"zenoh/malformed": 1, "zenoh/stale": 1, "zenoh/from-the-future": 1,
                       "zenoh/foreign-vehicle": 1, "zenoh/duplicate": 1, "step/not-awaited": 1,
                       "step/wrong-dimension": 1, "step/over-limit": 1, "step/autonomy-is-internal": 1}


def test_lost_setpoint_is_resent_when_the_vehicle_repeats_its_step():
    core, op = _core()
    _start(core)
    out = _idle(core, op)
    fwd = next(a for a in out if isinstance(a, Forward))
    again = core.handle(Telemetry(now=101.0, time_boot_ms=0, altitude=11.0, velocity=1.0))
    assert [a for a in again if isinstance(a, Forward)] == [Forward(**{**_fields(fwd), "resend": True})]


def _fields(s):
    return {f: getattr(s, f) for f in s.__struct_fields__}


def test_external_autonomy_missing_gives_a_hold_setpoint():
    """No usable source: a stale (here: never heard) external autonomy is not waited for."""
    core, op = _core(autonomy="external")
    _start(core)
    out = _idle(core, op)
    fwd = [a for a in out if isinstance(a, Forward)]
    assert [a.source for a in fwd] == ["hold"] and fwd[0].u == [-(1.0 * 1.0 + 2.0 * 1.0)]
    assert core.diagnostics(100.02)["sources"]["autonomy"] == "never"


def test_external_autonomy_setpoint_is_forwarded():
    core, op = _core(autonomy="external")
    _start(core)
    auto = P.Outbox("v1", "autonomy-test")
    core.handle(Sample(now=100.01, key=core.keys.autonomy_setpoint,
                       payload=P.encode(auto.make(P.Setpoint, k=1, episode=1, stamp=100.01, u=[0.5], source="autonomy"))))
    out = core.handle(Sample(now=100.02, key=core.keys.operator_intent,
                             payload=P.encode(op.make(P.Intent, k=1, episode=1, stamp=100.02, intent="idle", pi_H=0))))
    assert [(a.source, a.u) for a in out if isinstance(a, Forward)] == [("autonomy", [0.5])]


def test_telemetry_loss_is_detected_and_reported():
    core, op = _core()
    _start(core)
    _idle(core, op)
    assert core.next_deadline() <= 100.01 + core.config.telemetry_timeout
    out = core.handle(Tick(now=100.02 + core.config.telemetry_timeout))
    assert core.phase == "lost"
    assert any(isinstance(a, Note) and "telemetry lost" in a.text for a in out)
    assert any(isinstance(a, Publish) and a.key.endswith("/alert") and b"telemetry-lost" in a.payload for a in out)
    assert core.diagnostics(102.0)["sources"]["telemetry"] == "lost"
    core.handle(Telemetry(now=103.0, time_boot_ms=100, altitude=10.5, velocity=0.0))
    assert core.phase == "awaiting" and core.episode == 2  # restarted on the restored telemetry


def test_vehicle_restart_aborts_the_episode():
    core, op = _core()
    _start(core)
    _idle(core, op)
    core.handle(Telemetry(now=100.1, time_boot_ms=100, altitude=11.0, velocity=1.0))
    core.handle(Telemetry(now=100.2, time_boot_ms=0, altitude=5.0, velocity=0.0))
    assert core.refused["telemetry/stale"] == 1 and core.counters["episodes_aborted"] == 0  # a late copy?
    core.handle(Telemetry(now=101.2, time_boot_ms=0, altitude=5.0, velocity=0.0))  # no: the clock restarted
    assert core.refused["telemetry/time-went-back"] == 1 and core.counters["episodes_aborted"] == 1
    assert core.episode == 2 and core.k == 1


def test_low_propensity_raises_the_alert():
    loop = PureLoop(ArbiterConfig(policy="theorem", episodes=3, reset_vehicle=True), scenario=OVERRIDE_PRONE,
                    p_true=np.full(30, 0.05))
    loop.run()
    alerts = [P.decode(a.payload) for a in loop.actions if isinstance(a, Publish) and a.key.endswith("/alert")]
    low = [a for a in alerts if a.reason.startswith("p_hat")]
    assert low and all(a.p_hat < a.p_lower for a in low), alerts


def test_counts_learn_the_true_profile_from_overrides():
    """The policy believes p = 0.7; the operator's true p is 0.3: eq. 24 finds 0.3."""
    p = np.full(30, 0.3)
    loop = PureLoop(ArbiterConfig(policy="theorem", episodes=60, reset_vehicle=True), scenario=OVERRIDE_PRONE, p_true=p)
    loop.run()
    c = loop.core.propensity.counts
    seen = c.N > 20
    assert seen.sum() >= 3
    # eq. 24 with a Beta(1) prior of 0.5: within 4 binomial standard errors of the true p
    se = np.sqrt(p * (1 - p) / np.maximum(c.N, 1))
    assert np.all(np.abs(c.p_hat - p)[seen] < 4 * se[seen] + 0.5 / c.N[seen])


def test_adaptive_decides_on_the_learnt_profile():
    loop = PureLoop(ArbiterConfig(policy="state", adaptive=True, adapt_every=5, episodes=10, reset_vehicle=True),
                    scenario=OVERRIDE_PRONE, p_true=np.full(30, 0.3))
    loop.run()
    core = loop.core
    np.testing.assert_array_equal(core.propensity.believed.p, np.clip(core.propensity.counts.p_hat, 0.01, 0.99))
    assert core.propensity.counts.N.sum() > 0 and not np.allclose(core.propensity.believed.p, core.model.p)
    assert sum(isinstance(a, Note) and a.text.startswith("adaptive") for a in loop.actions) == 2


def test_configuration_errors_are_one_line():
    with pytest.raises(ConfigurationError, match="operator-timeout"):
        Arbiter(load("quadrotor-altitude"), ArbiterConfig(operator_timeout=0.0), "a")


def test_unanswered_setpoint_is_resent_before_the_vehicle_failsafe():
    core, op = _core()
    _start(core)
    out = _idle(core, op)
    fwd = next(a for a in out if isinstance(a, Forward))
    assert core.next_deadline() == pytest.approx(100.01 + core.config.resend_after)
    out = core.handle(Tick(now=100.01 + core.config.resend_after))
    assert [a for a in out if isinstance(a, Forward)] == [Forward(**{**_fields(fwd), "resend": True})]
    core.handle(Telemetry(now=100.3, time_boot_ms=100, altitude=11.1, velocity=1.0))
    assert core.counters["resent"] == 1 and core.phase == "awaiting"


def test_a_repeat_right_after_a_copy_is_not_answered_with_another_copy():
    """A duplicating link: the vehicle answers each setpoint copy with a repeat of its sample; the
    arbiter must not answer each repeat with a copy at once (a ping-pong), only after resend_after."""
    core, op = _core()
    _start(core)
    _idle(core, op)
    core.handle(Telemetry(now=100.05, time_boot_ms=100, altitude=11.1, velocity=1.0))
    _idle(core, op, now=100.06, k=2)
    for i in range(20):  # repeats of the step just answered, 1 ms apart
        core.handle(Telemetry(now=100.07 + i * 1e-3, time_boot_ms=100, altitude=11.1, velocity=1.0))
    assert core.counters["resent"] == 0 and core.counters["telemetry_repeats"] == 20
    core.handle(Telemetry(now=100.06 + core.config.resend_after, time_boot_ms=100, altitude=11.1, velocity=1.0))
    assert core.counters["resent"] == 1


def _realtime_forwards(estimator_rate: str) -> list:
    """50 Hz noise-free telemetry, 10 Hz control, no operator: the forwarded setpoints."""
    from plant_sim.dynamics import AltitudeDynamics

    core, _ = _core(estimator_rate=estimator_rate, episodes=2)
    dyn = AltitudeDynamics(0.02, (11.0, 0.5))
    u, out = 0.0, []
    for i in range(2 * 31 * 5 + 5):
        h, v = dyn.x
        for a in core.handle(Telemetry(now=100.0 + 0.02 * i, time_boot_ms=20 * i, altitude=float(h), velocity=float(v))):
            if isinstance(a, Forward):
                u = a.u[0]
                out.append(a)
        dyn.step(u)
    return out


def test_estimating_at_the_control_rate_gives_the_same_steps_without_noise():
    every, control = _realtime_forwards("telemetry"), _realtime_forwards("control")
    assert len(every) == len(control) == 2 * 30
    assert [(a.k, a.time_boot_ms) for a in every] == [(a.k, a.time_boot_ms) for a in control]
    np.testing.assert_allclose([a.u[0] for a in every], [a.u[0] for a in control], rtol=1e-6, atol=1e-6)



class _LateCopyAfterReset(PureLoop):
    """A link that delivers, after the vehicle's reset acknowledgement, a copy of the last sample
    it sent before the reset (a duplicated datagram, reordered behind the acknowledgement), then
    the reset vehicle's first sample, stamped 0 on its new clock."""

    def push_telemetry(self):
        h, v = self.dyn.measure()
        self.last = (self.ms, float(h), float(v))
        self.push(Telemetry, time_boot_ms=self.ms, altitude=float(h), velocity=float(v))

    def react(self, a):
        if isinstance(a, ResetVehicle) and self.core.episode >= 1:
            ms, h, v = self.last
            self.dyn.reset((a.altitude, a.velocity))
            self.ms = 0
            self.push(ResetAck, accepted=True)
            self.push(Telemetry, time_boot_ms=ms, altitude=h, velocity=v)  # from before the reset
            self.push_telemetry()
        else:
            super().react(a)


def test_a_copy_of_a_sample_from_before_the_reset_is_not_the_next_episodes_x1():
    """It is refused as stale: episode 2 starts at the reset vehicle's first sample (stamped 0),
    from its reset state, and nothing is aborted (taken as x_1, the copy made the new clock's
    samples look like a restarted vehicle: episode 2 aborted at step 1)."""
    loop = _LateCopyAfterReset(ArbiterConfig(policy="state", episodes=3, reset_vehicle=True, seed=2), operator=False)
    res = loop.run(max_events=50_000)  # ~1500 suffice; without the check the loop never ends
    assert [e.episode for e in res] == [1, 2, 3]
    assert loop.core.counters["episodes_aborted"] == 0 and loop.core.refused.get("telemetry/stale") == 2
    firsts = [a for a in loop.actions if isinstance(a, Forward) and a.k == 1]
    assert [(f.episode, f.time_boot_ms) for f in firsts] == [(1, 0), (2, 0), (3, 0)]
    assert loop.core.counters["steps"] == 3 * loop.scenario.model.L


def _grid_run(period_ms: int, phase_ms: int, jitter_ms: int, seed: int = 4):
    """Realtime telemetry at its own rate, phase and jitter (a real autopilot's LOCAL_POSITION_NED),
    10 Hz control, no operator: every sample, the forwards and the published states."""
    from plant_sim.dynamics import AltitudeDynamics

    rng = np.random.default_rng(seed)
    core, _ = _core(episodes=1)
    dyn = AltitudeDynamics(0.001, (11.0, 0.5))
    samples, forwards, states, u, ms = [], [], [], 0.0, phase_ms
    while not core.done and ms < 10_000:
        h, v = dyn.x
        h, v = float(h + rng.normal(0, 0.01)), float(v + rng.normal(0, 0.01))
        samples.append((ms, h, v))
        for a in core.handle(Telemetry(now=100.0 + ms / 1000, time_boot_ms=ms, altitude=h, velocity=v)):
            if isinstance(a, Forward):
                forwards.append(a)
                u = a.u[0]
            elif isinstance(a, Publish) and a.key == core.keys.state:
                states.append(P.decode(a.payload))
        gap = period_ms + (int(rng.integers(-jitter_ms, jitter_ms + 1)) if jitter_ms else 0)
        for _ in range(gap):
            dyn.step(u)
        ms += gap
    return core, samples, forwards, states


@pytest.mark.parametrize("period_ms, phase_ms, jitter_ms", [(33, 7, 0), (20, 13, 3), (250, 40, 30)],
                         ids=["30Hz", "50Hz-jitter", "4Hz"])
def test_each_step_is_on_the_grid_with_the_estimate_at_its_grid_time(period_ms, phase_ms, jitter_ms):
    """Issue 25 section 2: step k is at t_k = t_1 + (k - 1) dt whatever the telemetry's rate and
    phase, and its x_hat is the Kalman filter's at t_k: filterpy's filter, fed the same samples,
    predicted to t_k under the input the vehicle flew, updated at each sample."""
    from filterpy.common import Q_continuous_white_noise
    from filterpy.kalman import KalmanFilter

    from arbiter.core.estimation import double_integrator

    core, samples, forwards, states = _grid_run(period_ms, phase_ms, jitter_ms)
    L, dt_ms, t1 = core.L, 100, samples[0][0]
    assert [s.t for s in states] == [(k - 1) * dt_ms / 1000 for k in range(1, L + 2)][:len(states)]
    assert len(states) == L and [f.k for f in forwards] == list(range(1, L + 1))
    assert [f.time_boot_ms for f in forwards] == [t1 + (k - 1) * dt_ms for k in range(1, L + 1)]
    cfg = core.config
    kf = KalmanFilter(dim_x=2, dim_z=2, dim_u=1)
    kf.H, kf.R = np.eye(2), np.diag(np.square(cfg.measurement_sigma))
    target, q = core.target, cfg.process_noise

    def predict(tau_ms, u):
        if tau_ms > 0:
            F, B = double_integrator(tau_ms / 1000)
            kf.predict(u=np.array([[u]]), B=B, F=F, Q=Q_continuous_white_noise(2, tau_ms / 1000, q))

    def check(k):
        np.testing.assert_allclose(states[k - 1].x_hat, kf.x[:, 0], rtol=0, atol=1e-9, err_msg=f"step {k}")

    setpoint = {f.k: f.u[0] for f in forwards}
    k, t_last, u = 1, None, 0.0
    for ms, h, v in samples:
        decided = []  # the steps this sample answered: the vehicle flies u until then
        while t_last is not None and k <= L and t1 + (k - 1) * dt_ms < ms:  # grid times between samples
            predict(t1 + (k - 1) * dt_ms - t_last, u)
            t_last = t1 + (k - 1) * dt_ms
            check(k)
            decided.append(k)
            k += 1
        if t_last is None:
            kf.x, kf.P = np.array([[h - target], [v]]), kf.R.copy()
        else:
            predict(ms - t_last, u)
            kf.update(np.array([h - target, v]))
        t_last = ms
        if k <= L and t1 + (k - 1) * dt_ms == ms:  # a sample at the grid time: its own estimate
            check(k)
            decided.append(k)
            k += 1
        if decided:
            u = setpoint[decided[-1]]
    assert k == L + 1
