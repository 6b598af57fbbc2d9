"""Arbiter.next_deadline, which the service's loop asks after every event, written out per phase for
speed (issue 27): after every event of the committed recordings (a reset before each episode, the
operator's waits, resends, the diagnostics) and of a PX4 vehicle's engagement, the deadline is the
earliest of the seven the core had before, each taken as it was then."""

from __future__ import annotations

from pathlib import Path

import pytest

from arbiter.core import arbitration as A
from arbiter.core.computed import Recorded
from arbiter.io.recording import read
from arbiter.service.replay import build_core

FIXTURES = Path(__file__).parents[1] / "fixtures"


def _reference(a) -> float | None:
    """The deadline as the core computed it before: every candidate, then their minimum."""
    c, pending, due = a.config, a.cycle.pending, A.telemetry_due_since(a)
    candidates = (a.next_diagnostics, A.resend_due(a),
                  None if pending is None else pending.t_decided + a.sources.wait_limit(),
                  a.t_reset + c.reset_timeout if a.phase is A.RESETTING and a.t_reset is not None else None,
                  a.t_first + c.await_operator if a.phase is A.WAITING and a.t_first is not None
                  and c.await_operator > 0 else None,
                  None if due is None else due + c.telemetry_timeout, a.offboard.next_deadline())
    present = [t for t in candidates if t is not None]
    return min(present) if present else None


@pytest.mark.parametrize("name", ["recording-0.2.0", "recording-learn-0.2.0"])
def test_the_deadline_after_every_recorded_event_is_the_earliest_candidate(name):
    header, records, _ = read(FIXTURES / name)
    compute = Recorded()
    core = build_core(header, compute)
    phases = set()
    for rec in records:
        compute.load(rec.computed)
        core.handle(rec.event)
        phases.add(core.phase)
        assert core.next_deadline() == _reference(core), (rec.event, core.phase)
    assert {A.RESETTING, A.IDLE, A.AWAITING} <= phases  # the phases whose deadlines differ were met


def test_a_px4_vehicle_s_deadlines_are_the_earliest_candidate():
    """The offboard manager's deadlines (confirmations, retries, the stream's second) among them: a PX4
    flight with the pilot's takeover and hand-back (tests/unit/test_pilot_authority.py's)."""
    from arbiter.core.arbitration import Arbiter, ArbiterConfig
    from arbiter.io.scenario_file import load
    from tests.unit.test_pilot_authority import flight

    core = Arbiter(load("quadrotor-altitude"), ArbiterConfig(autopilot="auto", engage="auto"), "arbiter-test")
    offboard = 0
    for ev in flight(text=True):
        core.handle(ev)
        offboard += core.offboard.active and core.offboard.next_deadline() is not None
        assert core.next_deadline() == _reference(core), (ev, core.phase)
    assert offboard > 0  # the manager's own deadlines were among the candidates


@pytest.mark.parametrize("phase", ["resetting", "waiting"])
def test_the_reset_s_and_the_operator_wait_s_deadlines_when_they_are_the_earliest(phase):
    """The phases whose own deadline the recordings never had earliest: a reset not acknowledged
    (RESETTING) and the wait for an operator before the first episode (WAITING)."""
    from arbiter.core.arbitration import Arbiter, ArbiterConfig, Telemetry
    from arbiter.io.scenario_file import load

    config = ArbiterConfig(autopilot="generic", diagnostics_period=10.0, reset_vehicle=phase == "resetting",
                           await_operator=0.0 if phase == "resetting" else 0.4, reset_timeout=0.3)
    core = Arbiter(load("quadrotor-altitude"), config, "arbiter-test")
    core.handle(Telemetry(now=1.0e9, time_boot_ms=20, altitude=10.0, velocity=0.0))
    assert core.phase == phase
    assert core.next_deadline() == _reference(core) == 1.0e9 + (0.3 if phase == "resetting" else 0.4)


@pytest.mark.parametrize("phase", ["awaiting", "idle"])
def test_the_answers_and_the_telemetry_s_deadlines_when_they_are_the_earliest(phase):
    """The recordings' diagnostics (1 Hz) always came before the operator's timeout (2 s) and the
    telemetry's (1.5 s): with them 10 s apart, step 1 awaiting its operator (AWAITING: the answers'
    deadline), or forwarded at once with no operator and resends 5 s apart (IDLE: the telemetry's)."""
    from arbiter.core.arbitration import Arbiter, ArbiterConfig, Liveliness, Telemetry
    from arbiter.io.scenario_file import load

    config = ArbiterConfig(autopilot="generic", diagnostics_period=10.0, resend_after=5.0, operator_timeout=2.0,
                           telemetry_timeout=1.5)
    core = Arbiter(load("quadrotor-altitude"), config, "arbiter-test")
    if phase == "awaiting":
        core.handle(Liveliness(now=1.0e9, key=core.keys.operator_alive, alive=True))
    core.handle(Telemetry(now=1.0e9 + 0.01, time_boot_ms=20, altitude=10.0, velocity=0.0))
    assert core.phase == phase
    assert core.next_deadline() == _reference(core) == 1.0e9 + 0.01 + (2.0 if phase == "awaiting" else 1.5)
