"""operator_sim over real Zenoh on loopback: a test peer in this process drives a real operator
process (python -m operator_sim) with decisions and watches its intents, setpoints, liveliness."""

import math
import os
import queue
import signal
import subprocess
import sys
import time
from contextlib import contextmanager

import numpy as np
import pytest
import zenoh

from arbiter.wire import protocol as P
from arbiter.flipteam.authority import next_authority
from arbiter.io.scenario_file import load
from arbiter.io.zenoh_session import ZenohOptions, session
from arbiter.tools.processes import die_with_parent, free_port
from tests.support.processes import stop_checked

SC = load("quadrotor-altitude")
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def start_operator(*args: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONFAULTHANDLER="1")  # SIGABRT dumps the threads' stacks
    return subprocess.Popen([sys.executable, "-m", "operator_sim", *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=die_with_parent())


class DecisionPeer:
    """The arbiter's side of the wire: publishes decisions, collects intents and setpoints."""

    def __init__(self, s: zenoh.Session, vehicle="v1"):
        self.s = s
        self.keys = P.VehicleKeys(vehicle)
        self.outbox = P.Outbox(vehicle, P.new_sender_id("testpeer"))
        self.inbox = P.Inbox(vehicle, kinds=(P.Intent, P.Setpoint))
        self.intents: queue.Queue = queue.Queue()
        self.setpoints: queue.Queue = queue.Queue()
        self.alive: queue.Queue = queue.Queue()
        self._subs = [s.declare_subscriber(self.keys.operator_intent, self._on),
                      s.declare_subscriber(self.keys.operator_setpoint, self._on),
                      s.liveliness().declare_subscriber(self.keys.operator_alive, self._on_alive, history=True)]
        self.pub = s.declare_publisher(self.keys.decision, congestion_control=zenoh.CongestionControl.BLOCK)

    def _on(self, sample):
        msg = self.inbox.receive(sample.payload.to_bytes(), str(sample.key_expr), time.time())
        assert not isinstance(msg, P.Refusal), (msg, self.inbox.last_detail)
        (self.intents if isinstance(msg, P.Intent) else self.setpoints).put(msg)

    def _on_alive(self, sample):
        self.alive.put((sample.kind, time.monotonic()))

    def wait_alive(self, timeout=60.0):
        kind, _ = self.alive.get(timeout=timeout)
        assert kind == zenoh.SampleKind.PUT

    def decide(self, *, k, episode, authority, pi_H, pi_A, x_hat=(1.0, -0.5), timeout=60.0):
        d = self.outbox.make(P.Decision, k=k, episode=episode, stamp=time.time(), pi_H=pi_H, pi_A=pi_A,
                             regime=P.regime_of(authority, pi_H, pi_A), authority=authority,
                             x_hat=list(x_hat), policy="test")
        self.pub.put(P.encode(d))
        return self.answer(k, episode, authority, pi_A, timeout)

    def answer(self, k, episode, authority, pi_A, timeout=60.0):
        """The intent for (episode, k) and, when the human then holds authority (eqs. 3-4), its
        setpoint. Zenoh does not order samples across keys: match by (episode, k)."""
        intent = self.intents.get(timeout=timeout)
        assert (intent.k, intent.episode) == (k, episode)
        setpoint = None
        if next_authority(authority == "H", intent.pi_H, pi_A, True):
            setpoint = self.setpoints.get(timeout=timeout)
            assert (setpoint.k, setpoint.episode, setpoint.source) == (k, episode, "operator")
        assert self.setpoints.empty()
        return intent, setpoint


@contextmanager
def operator_and_peer(*extra: str, vehicle="v1"):
    with peer_and_operator(lambda s: DecisionPeer(s, vehicle), "--vehicle", vehicle, *extra) as (peer, proc):
        yield peer, proc


@contextmanager
def peer_and_operator(make_peer, *args: str):
    """A Zenoh peer listening on a fresh port, ``make_peer(session)`` on it, and an operator process
    (``args``) connected to it; yields (peer, process) once the peer has seen the operator alive."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    with session(ZenohOptions(mode="peer", listen=(ep,))) as s:
        peer = make_peer(s)
        proc = start_operator("--connect", ep, *args)
        try:
            peer.wait_alive()
            yield peer, proc
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.communicate()


def within(hits, n, p, sigmas=4.0):
    return abs(hits / n - p) <= sigmas * math.sqrt(p * (1 - p) / n)


def test_override_rate_matches_true_propensity_and_setpoints():
    """~600 called-for overrides at p = 0.7 (k 10..22) and 180 at p = 0.3 (k 1..9), scenario profile."""
    with operator_and_peer("--seed", "7") as (peer, proc):
        counts = {0.7: [0, 0], 0.3: [0, 0]}
        rng = np.random.default_rng(0)
        for episode in range(47):
            for k in range(1, 23):
                if k < 10 and episode >= 20:
                    continue
                x = rng.normal(size=2)
                intent, sp = peer.decide(k=k, episode=episode, authority="A", pi_H=1, pi_A=0, x_hat=x)
                assert intent.intent in ("override", "idle") and not intent.spontaneous
                c = counts[SC.model.p[k - 1]]
                c[0] += intent.pi_H
                c[1] += 1
                if intent.intent == "override":
                    assert sp is not None and sp.u == pytest.approx(SC.model.K[k - 1] @ x)
                else:
                    assert sp is None
        assert counts[0.7][1] == 611 and counts[0.3][1] == 180
        for p, (hits, n) in counts.items():
            assert within(hits, n, p), (p, hits, n)
        rc, err = stop_checked(proc)
        assert rc == 0, err
        hits = counts[0.7][0] + counts[0.3][0]
        assert "791 decisions" in err and f"{hits} setpoints" in err, err


def test_handoff_and_idle_handling():
    with operator_and_peer() as (peer, proc):
        x = (0.8, 0.1)
        u = pytest.approx(SC.model.K[4] @ np.array(x))
        i, sp = peer.decide(k=5, episode=1, authority="A", pi_H=1, pi_A=1, x_hat=x)
        assert (i.intent, i.pi_H) == ("override", 1) and sp.u == u
        i, sp = peer.decide(k=5, episode=1, authority="A", pi_H=0, pi_A=0, x_hat=x)
        assert (i.intent, i.pi_H, sp) == ("idle", 0, None)
        i, sp = peer.decide(k=5, episode=1, authority="A", pi_H=0, pi_A=1, x_hat=x)
        assert (i.intent, sp) == ("idle", None)
        i, sp = peer.decide(k=5, episode=1, authority="H", pi_H=1, pi_A=1, x_hat=x)
        assert (i.intent, i.pi_H, sp) == ("request-handoff", 1, None)
        i, sp = peer.decide(k=5, episode=1, authority="H", pi_H=0, pi_A=0, x_hat=x)
        assert (i.intent, i.pi_H) == ("idle", 0) and sp.u == u
        i, sp = peer.decide(k=5, episode=1, authority="H", pi_H=1, pi_A=0, x_hat=x)
        assert i.intent == "request-handoff" and sp.u == u
        # a step outside the scenario's horizon is still answered (idle), never left hanging
        i, sp = peer.decide(k=31, episode=1, authority="A", pi_H=1, pi_A=0, x_hat=x)
        assert (i.intent, sp) == ("idle", None)
        rc, err = stop_checked(proc, sig=signal.SIGINT)
        assert rc == 0, err
        assert "1 unanswerable" in err


def test_spontaneous_overrides_and_response_delay():
    with operator_and_peer("--spontaneous-rate", "0.25", "--response-delay", "0.02", "--seed", "1") as (peer, proc):
        n, hits = 120, 0
        for i in range(n):
            t = time.monotonic()
            intent, sp = peer.decide(k=1 + i % 30, episode=i // 30, authority="A", pi_H=0, pi_A=0)
            assert time.monotonic() - t >= 0.018
            if intent.intent == "override":
                assert intent.spontaneous and sp is not None
                hits += 1
            else:
                assert sp is None
        assert within(hits, n, 0.25), hits
        rc, _ = stop_checked(proc)
        assert rc == 0


def test_invalid_decisions_are_refused_and_counted():
    with operator_and_peer() as (peer, proc):
        o = peer.outbox
        good = dict(k=1, episode=0, pi_H=0, pi_A=0, regime="retain", authority="A", x_hat=[0.0, 0.0])
        peer.pub.put(b"garbage")
        peer.pub.put(P.encode(o.make(P.Decision, stamp=time.time() - 60, **good)))      # stale
        peer.pub.put(P.encode(o.make(P.Decision, stamp=time.time() + 60, **good)))      # future
        foreign = P.Outbox("v2", o.sender).make(P.Decision, stamp=time.time(), **good)
        peer.pub.put(P.encode(foreign))                                                  # foreign
        d = o.make(P.Decision, stamp=time.time(), **good)
        peer.pub.put(P.encode(d))
        peer.pub.put(P.encode(d))                                                        # duplicate
        i, _ = peer.answer(1, 0, "A", 0)
        assert i.intent == "idle"
        # Nothing refused was answered. The fence: one more valid decision from the same
        # publisher; the operator takes decisions in order and answers on one key, so an answer
        # to a refused one would come before the fence's (answer() checks that the next is it).
        i, _ = peer.decide(k=2, episode=0, authority="A", pi_H=0, pi_A=0)
        assert i.intent == "idle" and peer.intents.empty()
        rc, err = stop_checked(proc)
        assert rc == 0, err
        line = err.strip().splitlines()[-1]
        assert "2 decisions" in line  # the good one and the fence
        for reason in ("'malformed': 1", "'stale': 1", "'from-the-future': 1", "'foreign-vehicle': 1",
                       "'duplicate': 1"):
            assert reason in line, line


def test_kill_9_removes_liveliness_token():
    with operator_and_peer("--quiet") as (peer, proc):
        proc.send_signal(signal.SIGKILL)
        kind, _ = peer.alive.get(timeout=60)  # how soon is bench's (and docs/faults.md's) figure
        assert kind == zenoh.SampleKind.DELETE


def test_sigterm_closes_and_removes_token():
    with operator_and_peer("--quiet") as (peer, proc):
        rc, err = stop_checked(proc)
        assert rc == 0 and err == ""
        kind, _ = peer.alive.get(timeout=60)
        assert kind == zenoh.SampleKind.DELETE


def test_duration_exits_zero():
    port = free_port()
    proc = start_operator("--listen", f"tcp/127.0.0.1:{port}", "--duration", "0.3", "--quiet")
    try:
        _, err = proc.communicate(timeout=15)
        assert proc.returncode == 0, err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
