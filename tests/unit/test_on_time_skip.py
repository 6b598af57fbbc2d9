"""Arbiter.handle skips _on_time while the event's ``now`` is before the deadline known after the last
event (issue 27; arbitration.UNKNOWN's comment says why that is safe). The skip changes no action: the
same events through a core that runs _on_time at every event (the deadline forgotten before each, as
after a follower's event) give the same actions, bit for bit, on the committed recordings, on a PX4
flight with the pilot's takeover, and on one with samples lost (the setpoint resent, telemetry lost
and restored)."""

from __future__ import annotations

import random
from pathlib import Path

import msgspec
import pytest

from arbiter.core import arbitration as A
from arbiter.core.computed import Recorded
from arbiter.core.events import Telemetry
from arbiter.io.recording import read
from arbiter.service.replay import build_core

FIXTURES = Path(__file__).parents[1] / "fixtures"


def _actions(core, events, computed=None, skip=True) -> list:
    out, ran = [], 0
    real = core._on_time

    def counted(now):
        nonlocal ran
        ran += 1
        real(now)

    core._on_time = counted
    for n, ev in enumerate(events):
        if computed is not None:
            computed[0].load(computed[1][n])
        if not skip:
            core._deadline = A.UNKNOWN
        out.append([msgspec.json.encode(a) for a in core.handle(ev)])
    return out, ran


def _both(make, events, computed=None, taken=0.5):
    (skipped, ran_skip), (full, ran_full) = (_actions(make(), events, computed, skip) for skip in (True, False))
    assert skipped == full
    assert ran_full >= len(events) and ran_skip <= (1 - taken) * ran_full  # the skip was taken (that often)
    return skipped


@pytest.mark.parametrize("name", ["recording-0.2.0", "recording-learn-0.2.0"])
def test_the_skip_changes_no_action_of_the_recordings(name):
    header, records, _ = read(FIXTURES / name)
    compute = [Recorded(), [r.computed for r in records]]
    _both(lambda: build_core(header, compute[0]), [r.event for r in records], compute)


def _px4():
    from arbiter.core.arbitration import Arbiter, ArbiterConfig
    from arbiter.io.scenario_file import load

    return Arbiter(load("quadrotor-altitude"), ArbiterConfig(autopilot="auto", engage="auto"), "arbiter-test")


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_skip_changes_no_action_with_samples_lost(seed):
    """A PX4 flight (10 Hz samples, the loop's Ticks) whose samples are lost at random (one in ten)
    and in two stretches, 0.5 s (the setpoint resent) and 2.5 s (telemetry lost, then restored)."""
    from tests.unit.test_pilot_authority import flight

    rng = random.Random(seed)
    short = rng.uniform(3.0, 4.0)
    gaps = ((short, short + 0.5), (7.0, 9.5))
    events = [ev for ev in flight(takeover_at=20.0, handback_at=21.0, end=14.0)
              if not (isinstance(ev, Telemetry) and (rng.random() < 0.1 or any(
                  a <= ev.now - 1.0e9 < b for a, b in gaps)))]
    out = _both(_px4, events, taken=0.3)
    sent = b"".join(a for actions in out for a in actions)
    assert b'"resend":true' in sent and b"telemetry lost" in sent and b"telemetry restored" in sent


def test_the_skip_changes_no_action_of_a_px4_flight():
    from tests.unit.test_pilot_authority import flight

    _both(_px4, flight(text=True))


def test_waiting_runs_at_every_event():
    """WAITING's step depends on more than time: an operator's token coming during --await-operator
    starts the episode (here the vehicle's reset) at that very event, not at the next deadline."""
    from arbiter.core.arbitration import Arbiter, ArbiterConfig, Liveliness, ResetVehicle
    from arbiter.io.scenario_file import load

    config = ArbiterConfig(autopilot="generic", reset_vehicle=True, await_operator=5.0)
    core = Arbiter(load("quadrotor-altitude"), config, "arbiter-test")
    assert not any(isinstance(a, ResetVehicle) for a in core.handle(
        Telemetry(now=1.0e9, time_boot_ms=20, altitude=10.0, velocity=0.0)))
    out = core.handle(Liveliness(now=1.0e9 + 0.1, key=core.keys.operator_alive, alive=True))
    assert any(isinstance(a, ResetVehicle) for a in out)
