"""The parts the arbitration core is built from, each on its own: the telemetry clock, the setpoint
sources and their selection, and the one definition of names and models they share with the
evaluation and the vehicle (strategies, regimes, eq. 24, eq. 26, the hold)."""

from __future__ import annotations

import numpy as np
import pytest

from arbiter.wire import protocol as P
from arbiter.core.sources import PendingStep, Sources
from arbiter.core.vehicle_clock import Verdict, VehicleClock
from arbiter.evaluation import strategies as evaluation_strategies
from arbiter.flipteam.policy import Choice
from arbiter.flipteam.estimators import EpisodeCounts, pooled
from arbiter.flipteam.learner import AdaptiveProfile
from arbiter.flipteam.quadrotor import double_integrator, hold_acceleration
from arbiter.flipteam.recursion import theorem1
from arbiter.flipteam.regime import Regime
from arbiter.io.scenario_file import load
from arbiter.flipteam.names import LivePolicy, Strategy
from arbiter.flipteam.strategies import make_policy
from plant_sim.dynamics import HoldController, transition_matrices


def test_vehicle_clock_new_repeat_stale_restarted():
    clock = VehicleClock()
    assert [clock.observe(ms) for ms in (0, 100, 100, 200)] == [Verdict.NEW, Verdict.NEW, Verdict.REPEAT, Verdict.NEW]
    assert clock.observe(100) is Verdict.STALE and clock.last_ms == 200  # a late copy: not acted on
    assert clock.observe(300) is Verdict.NEW and clock.went_back is None
    assert clock.observe(0) is Verdict.STALE  # restarted? the next sample tells
    assert clock.observe(100) is Verdict.RESTARTED and clock.last_ms is None
    assert clock.observe(100) is Verdict.NEW and clock.last_ms == 100


def test_vehicle_clock_after_a_reset_refuses_samples_from_before_it():
    clock = VehicleClock()
    assert [clock.observe(ms) for ms in (0, 100, 3100)] == [Verdict.NEW] * 3
    clock.restart(reset=True)  # the vehicle acknowledged a reset: its clock restarts at 0
    assert clock.observe(3100) is Verdict.STALE and clock.observe(3200) is Verdict.STALE  # in flight
    assert clock.observe(0) is Verdict.NEW and clock.before_reset is None
    assert clock.observe(3100) is Verdict.NEW  # later on the new clock: its own sample
    clock.restart()  # lost telemetry or a restart: no reset acknowledged, nothing refused
    assert clock.observe(5000) is Verdict.NEW
    clock = VehicleClock()
    clock.observe(0)
    clock.restart(reset=True)  # a reset right after a sample stamped 0: the new 0 is taken
    assert clock.observe(0) is Verdict.NEW


def _step(x=(1.0, -0.5)):
    return PendingStep(1, np.array(x), Choice.of(Regime.RETAIN), 10.0, 0)


def _setpoint(source, u):
    return P.Outbox("v1", "operator-test").make(P.Setpoint, k=1, episode=1, stamp=10.0, source=source, u=[u])


def test_sources_select_by_authority_then_hold():
    model = load("quadrotor-altitude").model
    internal = Sources(0.25, "internal", 0.25, 20.0, model)
    step = _step()
    assert internal.select(step, False, 10.0, False).source == "autonomy"
    assert internal.select(step, False, 10.0, False).u == [float(v) for v in model.W[0] @ step.x]
    assert internal.accept(_setpoint("autonomy", 1.0), step, 10.0) == "step/autonomy-is-internal"
    assert internal.accept(_setpoint("operator", 21.0), step, 10.0) == "step/over-limit"
    assert internal.accept(_setpoint("operator", 2.0), step, 10.0) is None
    assert internal.accept(_setpoint("operator", 2.0), step, 10.0) == "step/second-setpoint"
    assert internal.select(step, True, 10.0, False) == (([2.0]), "operator", False)

    external = Sources(0.25, "external", 0.25, 20.0, model)
    step = _step()
    held = external.select(step, False, 10.0, False)  # never heard: the hold at once
    assert held.source == "hold" and held.u == [hold_acceleration(1.0, -0.5)]
    external.autonomy.t_heard = 9.9
    assert external.select(step, False, 10.0, False) is None  # fresh: it may still answer
    assert external.select(step, False, 10.0, True).source == "hold"  # forced: the next step is due
    external.autonomy.t_heard = 10.1
    assert external.select(step, False, 10.2, False) is None  # within its own timeout (0.25 s)
    assert external.select(step, False, 10.25, False).source == "hold"  # its timeout is over
    assert not internal.operator.expired(step, 10.2) and internal.operator.expired(step, 10.25)
    assert external.wait_limit() == internal.wait_limit() == 0.25


def test_one_enum_of_strategies_and_the_live_names_derived_from_it():
    assert [p.value for p in LivePolicy] == ["theorem", "state", "optimal"]
    assert [p.strategy for p in LivePolicy] == [Strategy.FLIPTEAM_THEOREM, Strategy.FLIPTEAM_STATE,
                                                Strategy.FLIPTEAM_OPTIMAL]
    assert evaluation_strategies.STRATEGIES == tuple(Strategy) and "flipteam-adaptive" in evaluation_strategies.STRATEGIES
    assert evaluation_strategies.START_H == {"always-human": True}
    with pytest.raises(ValueError):
        make_policy("adaptive", load("quadrotor-altitude").model)


def test_regime_is_one_type_that_prints_its_name():
    schedule = theorem1(load("quadrotor-altitude").model)
    assert all(isinstance(r, Regime) for r in schedule.regime_H + schedule.regime_A)
    assert f"{Regime.OVERRIDE:>9}" == " override" and str(Regime.HANDOFF) == "handoff" and Regime.RETAIN == 0
    assert set(schedule.to_json()["regime_A"]) <= {"retain", "override", "handoff"}


def test_pooled_estimate_of_eq_24():
    assert pooled([2, 2], [1, 2]) == 0.75
    assert pooled([0, 0], [0, 0]) is None
    assert pooled([0, 0], [0, 0], prior=0.5, prior_weight=1.0) == 0.5
    assert pooled([3], [3], prior=0.5, prior_weight=1.0) == pytest.approx(3.5 / 4)


def test_adaptive_profile_re_solves_after_each_batch_on_the_learnt_profile():
    model = load("quadrotor-altitude").model
    solved = []
    profile = AdaptiveProfile(model, lambda m: solved.append(m) or m, 2, EpisodeCounts(model.L, 0.5, 1.0), clip=0.01)
    assert len(solved) == 1 and np.all(profile.believed.p == 0.5)
    profile.counts.observe(1, True)
    assert not profile.episodes_ended() and len(solved) == 1
    assert profile.episodes_ended() and len(solved) == 2 and profile.believed.p[0] == pytest.approx(1.5 / 2)


def test_the_vehicle_and_the_arbiter_share_eq_26_and_the_hold():
    for dt in (0.02, 0.1, 0.37):
        for a, b in zip(transition_matrices(dt), double_integrator(dt)):
            np.testing.assert_array_equal(a, b)
    hold = HoldController(limit=1e9)
    for h, v in ((10.5, 0.3), (9.0, -2.0)):
        assert hold((h, v), 10.0) == hold_acceleration(h - 10.0, v)


def test_the_diagnostics_format_what_the_parts_say_and_import_no_other_core_module():
    """core/diagnostics.py lays the payload out (its keys in their order: the recordings replay
    them) from a Snapshot the Arbiter fills; it imports nothing of the core, so no circle."""
    import ast
    from pathlib import Path

    from arbiter.core import diagnostics as D

    tree = ast.parse(Path(D.__file__).read_text())
    imported = [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    imported += [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    assert all(not m.startswith(("arbiter", ".")) and m for m in imported), imported
    assert all(n.level == 0 for n in ast.walk(tree) if isinstance(n, ast.ImportFrom))
    step = D.StepStatus(episode=2, k=3, authority="H", selected="operator", failsafes=1, releases=0, episodes_done=1)
    snap = D.Snapshot(phase="awaiting", step=step, sources={"operator": "fresh", "autonomy": "internal"},
                      telemetry="fresh", vehicle_mode=1, policy="optimal", p_hat=0.5, bounds=(0.1, 0.9),
                      rule="state-dependent", zenoh_refused={"stale": 2, "malformed": 0}, accepted=7,
                      refused={"step/not-awaited": 1}, counters=D.counters(
                          {"telemetry": 9, "telemetry_repeats": 0, "resets": 1, "episodes_aborted": 0},
                          {"steps": 4, "forwarded": 4, "resent": 0, "held": 0, "clipped": 0, "decisions": 5,
                           "alerts": 1}), shell={})
    fields = snap.fields()
    assert list(fields) == ["phase", "episode", "k", "authority", "selected", "sources", "vehicle_mode", "policy",
                            "p_hat", "p_lower", "p_upper", "rule", "refused", "accepted", "counters", "failsafes",
                            "episodes_done", "shell"]
    assert fields["sources"] == {"operator": "fresh", "autonomy": "internal", "telemetry": "fresh"}
    assert fields["refused"] == {"zenoh/stale": 2, "step/not-awaited": 1}
    assert list(fields["counters"]) == list(D.COUNTERS) and fields["counters"]["decisions"] == 5
    released = snap._replace(step=step._replace(releases=2))
    assert list(released.fields())[-1] == "releases" and released.fields()["releases"] == 2
