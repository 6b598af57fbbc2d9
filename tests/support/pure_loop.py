"""A closed loop without I/O: the arbitration core, plant_sim's pure dynamics and operator_sim's
pure human model, wired by a deterministic event queue (a fixed step of simulated wall time per
message). Fast enough for property tests; the loopback tests run the same parts as processes."""

from __future__ import annotations

from collections import deque

from arbiter.wire import protocol as P
from arbiter.core.arbitration import (Arbiter, ArbiterConfig, Forward, Liveliness, Publish, ResetAck,
                                 ResetVehicle, Sample, Telemetry, Tick)
from arbiter.io.scenario_file import load
from operator_sim.human import HumanModel
from plant_sim.dynamics import AltitudeDynamics

LATENCY = 1e-4  # s of simulated time per hop


def answers(human: HumanModel, outbox: P.Outbox, d: P.Decision, now: float) -> list[tuple[str, bytes]]:
    """The simulated operator's answer to a decision: its setpoint if it holds authority, then its intent."""
    r, keys, out = human.respond_to(d), outbox.keys, []
    if r.holds_authority:
        out.append((keys.operator_setpoint, P.encode(outbox.make(
            P.Setpoint, k=d.k, episode=d.episode, stamp=now, u=list(r.u), source="operator"))))
    out.append((keys.operator_intent, P.encode(outbox.make(
        P.Intent, k=d.k, episode=d.episode, stamp=now, intent=r.intent, pi_H=r.pi_H, spontaneous=r.spontaneous))))
    return out


class PureLoop:
    def __init__(self, config: ArbiterConfig, scenario="quadrotor-altitude", human_seed=0, p_true=None,
                 spontaneous_rate=0.0, operator=True):
        self.scenario = sc = load(scenario)
        self.core = Arbiter(sc, config, "arbiter-test")
        self.human = HumanModel(sc.model.p if p_true is None else p_true, sc.model.K, seed=human_seed,
                                spontaneous_rate=spontaneous_rate)
        self.dyn = AltitudeDynamics(sc.dt, (sc.target_altitude, 0.0))
        self.dt_ms = int(round(sc.dt * 1000))
        self.ms = 0
        self.now = 1.0e9
        self.operator = P.Outbox(config.vehicle, "operator-test")
        self.keys = P.VehicleKeys(config.vehicle)
        self.queue: deque = deque()
        self.actions: list = []
        self.events: list = []
        self.timeline: list = []  # (event.now, the actions it gave), in order
        self.operator_on = operator
        if operator:
            self.push(Liveliness, key=self.keys.operator_alive, alive=True)
        self.push_telemetry()

    def push(self, kind, **fields):
        self.now += LATENCY
        self.queue.append(kind(now=self.now, **fields))

    def push_telemetry(self):
        h, v = self.dyn.measure()
        self.push(Telemetry, time_boot_ms=self.ms, altitude=float(h), velocity=float(v))

    def feed(self, ev):
        self.events.append(ev)
        out = self.core.handle(ev)
        self.actions.extend(out)
        self.timeline.append((ev.now, out))
        for a in out:
            self.react(a)

    def react(self, a):
        if isinstance(a, ResetVehicle):
            self.dyn.reset((a.altitude, a.velocity))
            self.ms = 0
            self.push(ResetAck, accepted=True)
            self.push_telemetry()
        elif isinstance(a, Forward):
            if a.time_boot_ms == self.ms:
                self.dyn.step(a.u[0])
                self.ms += self.dt_ms
                self.push_telemetry()
        elif isinstance(a, Publish) and a.key == self.keys.decision and self.operator_on:
            for key, payload in answers(self.human, self.operator, P.decode(a.payload), self.now):
                self.push(Sample, key=key, payload=payload)

    def run(self, max_events=10**7):
        n = 0
        while not self.core.done and n < max_events:
            if not self.queue:
                deadline = self.core.next_deadline()
                self.now = max(self.now + LATENCY, deadline if deadline is not None else self.now)
                self.queue.append(Tick(now=self.now))
            self.feed(self.queue.popleft())
            n += 1
        return list(self.core.results)
