"""A person's release (Intent ``release``) at the core: authority to autonomy at the next step,
counted apart from failsafes, priced like a handoff, reproduced by the offline Monte Carlo and by
replay; without a release every path keeps its bytes (the replay fixture, the Monte Carlo)."""

from __future__ import annotations

import numpy as np
import pytest

from arbiter.wire import protocol as P
from arbiter.core.arbitration import ArbiterConfig, Forward, Note, Publish, Sample
from arbiter.evaluation.montecarlo import Draws, simulate
from arbiter.flipteam.scenario import episode_x1
from arbiter.io.scenario_file import read_text
from arbiter.flipteam.strategies import make_policy
from arbiter.io import recording
from arbiter.service.replay import replay
from tests.support.pure_loop import PureLoop

EPISODES = 12


def scripted(episode: int, k: int) -> bool:
    """Where the person lets go, if holding authority at that step: a fixed pattern."""
    return (3 * episode + k) % 5 == 0


class ReleasingLoop(PureLoop):
    """The pure loop whose operator, when it holds authority at a ``scripted`` step, answers
    ``release`` (and no setpoint) instead of the human model's answer."""

    def react(self, a):
        if isinstance(a, Publish) and a.key == self.keys.decision and self.operator_on:
            d = P.decode(a.payload)
            if d.authority == "H" and scripted(d.episode, d.k):
                self.push(Sample, key=self.keys.operator_intent, payload=P.encode(self.operator.make(
                    P.Intent, k=d.k, episode=d.episode, stamp=self.now, intent="release", pi_H=1)))
                return
        super().react(a)


def _loop(policy="theorem") -> ReleasingLoop:
    return ReleasingLoop(ArbiterConfig(policy=policy, episodes=EPISODES, reset_vehicle=True, seed=3), human_seed=3)


def _offline(loop: PureLoop, policy: str, releases):
    sc, m = loop.scenario, loop.scenario.model
    x1 = np.array([episode_x1(sc.x1_mean, sc.x1_cov, loop.core.config.seed, e) for e in range(1, EPISODES + 1)])
    U = np.array([[loop.human.uniform(e, k) for k in range(1, m.L + 1)] for e in range(1, EPISODES + 1)])
    return simulate(m, make_policy(policy, m), Draws(x1, U), start_H=False, releases=releases)


def _mask(L: int) -> np.ndarray:
    return np.array([[scripted(e, k) for k in range(1, L + 1)] for e in range(1, EPISODES + 1)])


@pytest.mark.parametrize("policy", ["theorem", "optimal"])
def test_live_core_with_releases_equals_offline_monte_carlo(policy):
    """The same x_1, operator draws and releases: the same J (a release priced as a handoff,
    (1, 1) of eq. 5, on both sides), switches, authority and release steps, episode by episode;
    the releases change the episodes (they are not a no-op)."""
    loop = _loop(policy)
    res = loop.run()
    L = loop.scenario.model.L
    off = _offline(loop, policy, _mask(L))
    released = [sorted(getattr(e, "release_steps", None) or []) for e in res]
    assert sum(map(len, released)) >= 3, released
    assert released == [list(np.flatnonzero(r) + 1) for r in _mask(L) & off.is_H[:, :L]]
    np.testing.assert_allclose([e.J for e in res], off.cost, rtol=1e-9, atol=1e-9)
    assert [e.switches for e in res] == off.switches.tolist()
    np.testing.assert_allclose([e.human_fraction for e in res], off.human_fraction)
    without = _offline(loop, policy, None)
    assert not np.allclose(without.cost, off.cost)


def test_a_release_passes_authority_to_autonomy_at_the_next_step_and_is_no_failsafe():
    loop = _loop()
    res = loop.run()
    core = loop.core
    n = sum(len(getattr(e, "release_steps", None) or []) for e in res)
    assert n > 0 and core.cycle.releases == n and core.failsafes == 0
    assert sum(e.failsafes for e in res) == 0
    notes = [a.text for a in loop.actions if isinstance(a, Note)]
    assert sum("RELEASE" in t for t in notes) == n and not any("FAILSAFE" in t for t in notes)
    # Every released step is forwarded from autonomy, and the next decision is under A.
    decisions = {(d.episode, d.k): d for d in (P.decode(a.payload) for a in loop.actions
                                               if isinstance(a, Publish) and a.key == loop.keys.decision)}
    forwards = {(a.episode, a.k): a for a in loop.actions if isinstance(a, Forward) and not a.resend}
    for e in res:
        for k in getattr(e, "release_steps", None) or []:
            assert decisions[(e.episode, k)].authority == "H"
            assert forwards[(e.episode, k)].source == "autonomy"
            if k < loop.scenario.model.L:
                assert decisions[(e.episode, k + 1)].authority == "A"
    diag = core.diagnostics(loop.now)
    assert diag["releases"] == n and diag["failsafes"] == 0


def test_a_release_under_autonomy_is_refused_and_counted():
    loop = PureLoop(ArbiterConfig(policy="theorem", episodes=1, reset_vehicle=True, seed=3), human_seed=3)
    while loop.core.pending is None or loop.core.is_H:
        loop.feed(loop.queue.popleft())
    d = loop.core.pending
    loop.feed(Sample(now=loop.now, key=loop.keys.operator_intent, payload=P.encode(loop.operator.make(
        P.Intent, k=d.k, episode=loop.core.episode, stamp=loop.now, intent="release", pi_H=1))))
    assert loop.core.refused.get("step/release-without-authority") == 1
    assert loop.core.cycle.releases == 0


def test_the_release_intent_on_the_wire():
    op = P.Outbox("v1", "operator-test")
    msg = P.decode(P.encode(op.make(P.Intent, k=1, episode=1, stamp=1.0, intent="release", pi_H=1)))
    assert msg.intent == "release" and msg.pi_H == 1
    with pytest.raises(P.ProtocolError):  # a release is the person acting: pi_H = 1
        P.decode(P.encode(msg).replace(b'"pi_H":1', b'"pi_H":0'))
    # An episode without a release encodes as before (no release_steps key); with one, it carries them.
    plain = P.encode(op.make(P.Episode, k=2, episode=1, stamp=1.0, J=1.0, switches=0, human_fraction=0.0))
    assert b"release_steps" not in plain
    with_release = op.make(P.Episode, k=2, episode=1, stamp=1.0, J=1.0, switches=1, human_fraction=0.5,
                           release_steps=[3])
    assert P.decode(P.encode(with_release)).release_steps == [3]


def test_a_recording_with_releases_replays_identically(tmp_path):
    loop = _loop()
    label, text = read_text("quadrotor-altitude")
    recorder = recording.EventLog(tmp_path, recording.header(loop.core, label, text, 1.0e9))
    feed = loop.feed

    def recorded(ev):
        n = len(loop.actions)
        feed(ev)
        recorder.write(ev, loop.actions[n:], loop.core.compute.take())

    loop.feed = recorded
    loop.run()
    recorder.close()
    assert loop.core.cycle.releases > 0
    result = replay(tmp_path)
    assert result.difference is None, result.difference
    assert result.records == len(loop.events)


def test_without_releases_the_monte_carlo_is_bit_identical():
    loop = _loop()
    m = loop.scenario.model
    a = _offline(loop, "optimal", None)
    b = _offline(loop, "optimal", np.zeros((EPISODES, m.L), dtype=bool))
    assert a.cost.tobytes() == b.cost.tobytes() and (a.is_H == b.is_H).all()
