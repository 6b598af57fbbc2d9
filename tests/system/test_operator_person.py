"""``flipteam operator --fleet 3 --people 1`` over real Zenoh on loopback (issue 26): a test peer in
this process plays the three vehicles' arbiters (eqs. 3-4 applied to the person's intents, a
release passing authority to A), as tests/system/test_operator_zenoh.py drives one operator; the
person's state is read on the three ``flipteam/<v>/person`` keys; the ACL admits the person's
identity and refuses everyone else's state."""

import queue
import secrets
import time

import msgspec
import numpy as np
import pytest
import zenoh

from arbiter.io.zenoh_session import ZenohOptions, close_session, open_session
from arbiter.wire import protocol as P
from tests.support.processes import stop_checked
from tests.system.test_operator_cli import one_line_error, run
from tests.system.test_operator_zenoh import peer_and_operator, start_operator
from tests.system.test_security import _acl, _router, _router_stats

FLEET = ("v1", "v2", "v3")
S = 0.3  # the switch time of the runs


def next_alpha(alpha: str, pi_A: int, intent: str) -> str:
    """The arbiter's authority after the person's intent (eqs. 3-4; a release passes to A)."""
    if alpha == "A":
        return "H" if intent == "override" else "A"
    return "A" if intent == "release" or (intent == "request-handoff" and pi_A) else "H"


class FleetPeer:
    """The three arbiters' side of the wire: decisions out; intents, setpoints and the person's
    state in, each validated by its vehicle's Inbox (a refusal fails the test)."""

    def __init__(self, s: zenoh.Session, fleet=FLEET):
        self.fleet = fleet
        self.keys = {v: P.VehicleKeys(v) for v in fleet}
        self.outbox = {v: P.Outbox(v, P.new_sender_id("testpeer")) for v in fleet}
        self.inbox = {v: P.Inbox(v, kinds=(P.Intent, P.Setpoint, P.Person)) for v in fleet}
        self.intents = {v: queue.Queue() for v in fleet}
        self.setpoints = {v: queue.Queue() for v in fleet}
        self.states: queue.Queue = queue.Queue()
        self.alive: queue.Queue = queue.Queue()
        self.refused: list = []
        self.alpha = dict.fromkeys(fleet, "A")
        self.pubs = {v: s.declare_publisher(k.decision, congestion_control=zenoh.CongestionControl.BLOCK)
                     for v, k in self.keys.items()}
        self._subs = [s.declare_subscriber(k, self._on) for kk in self.keys.values()
                      for k in (kk.operator_intent, kk.operator_setpoint, kk.person)]
        self._subs += [s.liveliness().declare_subscriber(k.operator_alive, self._on_alive, history=True)
                       for k in self.keys.values()]

    def _on(self, sample):
        vehicle = P.parse_key(str(sample.key_expr))[0]
        msg = self.inbox[vehicle].receive(sample.payload.to_bytes(), str(sample.key_expr), time.time())
        if isinstance(msg, P.Refusal):
            self.refused.append((msg, self.inbox[vehicle].last_detail))
        elif isinstance(msg, P.Person):
            self.states.put(msg)
        else:
            (self.intents if isinstance(msg, P.Intent) else self.setpoints)[vehicle].put(msg)

    def _on_alive(self, sample):
        self.alive.put(str(sample.key_expr))

    def wait_alive(self, timeout=60.0):
        seen = set()
        while len(seen) < len(self.fleet):
            seen.add(self.alive.get(timeout=timeout))

    def decide(self, v, *, k, episode, pi_H, pi_A, attention=None, timeout=60.0):
        """v's decision under its authority now; returns (intent, setpoint or None) and applies
        the intent to v's authority. Zenoh does not order samples across keys: match by (episode, k)."""
        authority = self.alpha[v]
        fields = {} if attention is None else {"attention": attention}
        d = self.outbox[v].make(P.Decision, k=k, episode=episode, stamp=time.time(), pi_H=pi_H, pi_A=pi_A,
                                regime=P.regime_of(authority, pi_H, pi_A), authority=authority,
                                x_hat=[1.0, -0.5], policy="test", **fields)
        self.pubs[v].put(P.encode(d))
        intent = self.intents[v].get(timeout=timeout)
        assert (intent.k, intent.episode) == (k, episode)
        self.alpha[v] = next_alpha(authority, pi_A, intent.intent)
        setpoint = None
        if self.alpha[v] == "H" and intent.intent != "release":
            setpoint = self.setpoints[v].get(timeout=timeout)
            assert (setpoint.k, setpoint.episode) == (k, episode)
        assert self.setpoints[v].empty(), v
        return intent, setpoint

    def drain_states(self) -> list:
        out = []
        while True:
            try:
                out.append(self.states.get_nowait())
            except queue.Empty:
                return out


def person_and_peer(*extra: str, switch_time: float = S):
    return peer_and_operator(FleetPeer, "--fleet", "3", "--people", "1", "--switch-time", str(switch_time), *extra)


def test_the_person_never_flies_two_vehicles_and_switches_only_after_a_release_and_S():
    """400 rounds of random decisions on three vehicles, 20 ms apart (random order, attention values
    half the time), the switch time 0.1 s: the test's authorities, driven only by the person's intents, never have H on two; a
    setpoint comes only from the vehicle under H; a vehicle other than the last one flown is taken
    only S after the hold ended, by the intents' stamps; the published states agree with the
    intents and pass the wire's rules; releases, switches and contention all happened."""
    rng = np.random.default_rng(5)
    switch = 0.1
    with person_and_peer("--seed", "4", switch_time=switch) as (peer, proc):
        log = []  # (intent stamp, vehicle, authority before, intent, H vehicle after)
        end_of_hold, last_flown = None, None
        for rnd in range(400):
            time.sleep(0.02)  # pacing only: a switch spans a few rounds, as in a fleet's control steps
            for v in [FLEET[i] for i in rng.permutation(3)]:
                pi_H, pi_A = int(rng.random() < 0.5), int(rng.random() < 0.5)
                value = float(rng.normal()) if rng.random() < 0.5 else None
                before = peer.alpha[v]
                intent, sp = peer.decide(v, k=1 + rnd % 30, episode=rnd // 30, pi_H=pi_H, pi_A=pi_A, attention=value)
                under_H = [w for w in FLEET if peer.alpha[w] == "H"]
                assert len(under_H) <= 1, (rnd, peer.alpha)
                assert (sp is not None) == (peer.alpha[v] == "H")  # setpoints only under H
                if before == "H" and peer.alpha[v] == "A":
                    end_of_hold, last_flown = intent.stamp, v
                if before == "A" and peer.alpha[v] == "H" and last_flown not in (None, v):
                    assert intent.stamp >= end_of_hold + switch, (intent.stamp - end_of_hold, switch)
                log.append((intent.stamp, v, before, intent.intent, under_H[0] if under_H else None))
        rc, err = stop_checked(proc)
    assert rc == 0, err
    assert peer.refused == [], peer.refused
    intents = [i for _, _, _, i, _ in log]
    assert intents.count("release") >= 5 and intents.count("override") >= 20, {i: intents.count(i) for i in set(intents)}
    summary = err.strip().splitlines()[-1]
    assert summary.startswith("person p1: ") and " 0 switches" not in summary, summary
    # The published states: each vehicle's copies carry what the person holds after its last intent.
    states = peer.drain_states()
    assert {s.vehicle for s in states} == set(FLEET) and {s.activity for s in states} >= {"flying", "free", "switching"}
    stamps = [t for t, *_ in log]
    for s in states:
        i = int(np.searchsorted(stamps, s.stamp, side="right")) - 1
        assert s.holding == (log[i][4] if i >= 0 else None), (s, log[i] if i >= 0 else None)
        assert s.person == "p1" and s.fleet == list(FLEET) and s.switch_time == switch


def test_release_before_the_switch_and_the_state_shows_it():
    """v1 taken (a handoff call, value 1); v3 calls with value 5: answered idle while v1 is flown,
    the state flying v1 with v3 pending; v1's next decision is answered release, no setpoint; the
    state is switching v1 -> v3 until the release + S; v3 is taken no sooner."""
    with person_and_peer() as (peer, proc):
        intent, sp = peer.decide("v1", k=1, episode=0, pi_H=1, pi_A=1, attention=1.0)
        assert intent.intent == "override" and sp is not None
        intent, sp = peer.decide("v3", k=1, episode=0, pi_H=1, pi_A=1, attention=5.0)
        assert intent.intent == "idle" and sp is None
        release, sp = peer.decide("v1", k=2, episode=0, pi_H=0, pi_A=0, attention=1.0)
        assert (release.intent, release.pi_H, sp) == ("release", 1, None) and peer.alpha["v1"] == "A"
        k, taken = 2, None
        while taken is None:
            intent, sp = peer.decide("v3", k=k, episode=0, pi_H=1, pi_A=1, attention=5.0)
            if intent.intent == "override":
                taken = intent
            k += 1
            assert k < 10000
            time.sleep(0.01)  # pacing only: the calls go on through the switch
        assert taken.stamp >= release.stamp + S and sp is not None and k > 3  # idle at least once meanwhile
        states = []
        while not any(s.activity == "flying" and s.holding == "v3" for s in states):
            states.append(peer.states.get(timeout=60))  # the take's state, published after its intent
        rc, err = stop_checked(proc)
    assert rc == 0, err
    flying_v1 = [s for s in states if s.activity == "flying" and s.holding == "v1" and s.pending]
    assert flying_v1 and flying_v1[-1].pending[0].vehicle == "v3" and flying_v1[-1].pending[0].value == 5.0
    switching = [s for s in states if s.activity == "switching"]
    assert switching and all((s.attending, s.switch_to) == ("v1", "v3") for s in switching)
    assert all(s.switch_until == pytest.approx(release.stamp + S, abs=1e-6) for s in switching)
    assert {s.vehicle for s in switching} == set(FLEET)  # every vehicle's arbiter is told


def test_the_state_is_refreshed_every_second_without_decisions():
    with person_and_peer() as (peer, proc):
        first = peer.states.get(timeout=60)
        later = [peer.states.get(timeout=60) for _ in range(6)]
        rc, err = stop_checked(proc)
    assert rc == 0, err
    assert first.activity == "free" and first.holding is None and first.pending == []
    assert max(s.stamp for s in later) - first.stamp >= 0.9  # a second copy round, no decision sent


BAD_FLAGS = [
    (["--fleet", "3", "--people", "0"], "--people"),
    (["--fleet", "3", "--people", "2"], "--people 2"),
    (["--fleet", "3", "--people", "1", "--switch-time", "-1"], "--switch-time"),
    (["--people", "1"], "--people needs --fleet"),
    (["--fleet", "3", "--switch-time", "1"], "--switch-time needs --people 1"),
    (["--fleet", "3", "--people", "1", "--person", "a/b"], "--person"),
]


@pytest.mark.parametrize("args,words", BAD_FLAGS)
def test_bad_person_flags_one_line_exit_2(args, words):
    assert words in one_line_error(run(*args))


def test_the_acl_admits_the_persons_identity_and_refuses_everyone_elses_state(tmp_path):
    """Through a router with docker/acl.py --vehicles v1,v2 --person p1: the real person process
    (identity person-p1) answers v1's decision and its state reaches arbiter-v1 on
    flipteam/v1/person; operator-v1's and the monitor's puts of a state there are dropped at the
    router and counted."""
    users = {u: f"{u}-" + secrets.token_hex(8) for u in ("person-p1", "arbiter-v1", "operator-v1", "monitor")}
    router, ep, creds = _router(tmp_path, _acl("--vehicles", "v1,v2", "--person", "p1"), users)
    proc = None
    try:
        arb = open_session(ZenohOptions(mode="client", connect=(ep,), auth_file=creds["arbiter-v1"]))
        others = {u: open_session(ZenohOptions(mode="client", connect=(ep,), auth_file=creds[u]))
                  for u in ("operator-v1", "monitor")}
        try:
            peer = FleetPeer(arb, fleet=("v1",))
            proc = start_operator("--mode", "client", "--connect", ep, "--auth-file", creds["person-p1"],
                                  "--fleet", "2", "--people", "1")
            peer.wait_alive()
            first = peer.states.get(timeout=60)
            assert first.vehicle == "v1" and first.fleet == ["v1", "v2"]
            forged = msgspec.structs.replace(first, sender="person-impostor", seq=1, stamp=time.time())
            for u, s in others.items():
                s.put("flipteam/v1/person", P.encode(forged))
            # a fence: the person's intent to a decision and its next state, after the forged puts
            intent, sp = peer.decide("v1", k=1, episode=0, pi_H=1, pi_A=1)
            assert intent.intent == "override" and sp is not None
            wait = time.monotonic() + 60
            while True:
                s = peer.states.get(timeout=60)
                assert s.sender != "person-impostor", s
                if s.holding == "v1":
                    break
                assert time.monotonic() < wait
        finally:
            for s in (arb, *others.values()):
                close_session(s)
    finally:
        if proc is not None:
            prc, perr = stop_checked(proc)
            assert prc == 0, perr
        rc, err = stop_checked(router)
    assert rc == 0, err
    assert peer.refused == [], peer.refused
    assert _router_stats(err)["acl_denied_by"] == {"operator-v1 put (ingress) flipteam/v1/person": 1,
                                                   "monitor put (ingress) flipteam/v1/person": 1}, err


def test_without_people_each_vehicle_has_its_own_human():
    """--fleet 3 alone: one independent simulated human per vehicle (as one operator process per
    vehicle), vehicle i drawing with seed --seed + i - 1: three vehicles under H at once, v2's
    overrides those of a HumanModel of seed 9 + 1, and no person state published."""
    from arbiter.io.scenario_file import load
    from operator_sim.human import HumanModel

    model = load("quadrotor-altitude").model
    twin = HumanModel(model.p, model.K, seed=10)
    with peer_and_operator(FleetPeer, "--fleet", "3", "--seed", "9") as (peer, proc):
        for v in FLEET:
            intent, sp = peer.decide(v, k=1, episode=0, pi_H=1, pi_A=1)
            assert intent.intent == "override" and sp is not None
        assert all(a == "H" for a in peer.alpha.values())
        for v in FLEET:
            peer.decide(v, k=2, episode=0, pi_H=1, pi_A=1)  # every one handed back
        for e in range(1, 6):
            for k in range(10, 23):
                intent, _ = peer.decide("v2", k=k, episode=e, pi_H=1, pi_A=0)
                assert intent.intent == twin.respond(k=k, episode=e, authority="A", pi_H=1, pi_A=0,
                                                     x_hat=[1.0, -0.5]).intent
                if peer.alpha["v2"] == "H":
                    peer.decide("v2", k=k, episode=e, pi_H=1, pi_A=1)
        rc, err = stop_checked(proc)
    assert rc == 0, err
    assert peer.states.empty() and peer.refused == []
    assert "person" not in err and err.count("operator v") == 3, err
