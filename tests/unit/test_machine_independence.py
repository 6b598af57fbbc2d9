"""The core's step uses no arithmetic whose bits depend on the machine (docs/arbiter.md, "Replay
on any machine"): every decision, live and in replay, runs with a numpy that refuses BLAS
products, numpy's reductions and transcendental functions on the step's path
(tests/support/guarded.py), and gives the same actions as unguarded.

A replay under two BLAS kernels (tests/system/test_replay_anywhere.py) can only show what those
two kernels happen to do; this shows the arithmetic that could differ is not there at all."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from arbiter.core.arbitration import ArbiterConfig
from arbiter.service.replay import replay
from tests.support.guarded import MachineDependent, guard, guarded
from tests.support.pure_loop import PureLoop

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
PRONE = "tests/scenarios/override-prone.toml"


@pytest.mark.parametrize("fixture", ["recording-0.2.0", "recording-learn-0.2.0"])
def test_a_recording_replays_identically_with_no_machine_dependent_arithmetic(monkeypatch, fixture):
    state = guard(monkeypatch)
    result = replay(FIXTURES / fixture)
    assert result.difference is None, result.difference
    assert state["arrays"] > 100  # the recorded tables were guarded arrays, and the step used them


@pytest.mark.parametrize("config", [
    dict(policy="optimal", episodes=3, reset_vehicle=True, seed=5),
    dict(policy="state", episodes=3, reset_vehicle=True, seed=6),
    dict(policy="theorem", episodes=2, reset_vehicle=True, seed=7),
    dict(policy="optimal", episodes=6, reset_vehicle=True, seed=8, learn=True, explore="thompson"),
], ids=["optimal", "state", "theorem", "learning"])
def test_the_live_core_decides_with_no_machine_dependent_arithmetic(monkeypatch, config):
    """Live: the tables are solved (unguarded: they are recorded), then every event is handled
    under the guard, and the actions are the unguarded core's."""
    scenario = PRONE if config.get("learn") else "quadrotor-altitude"
    plain = PureLoop(ArbiterConfig(**config), scenario=scenario, human_seed=3)
    plain.run()
    state = guard(monkeypatch)
    loop = PureLoop(ArbiterConfig(**config), scenario=scenario, human_seed=3)
    loop.run()
    assert loop.core.done and len(loop.core.results) == config["episodes"]
    assert state["arrays"] > 0
    assert repr(loop.actions) == repr(plain.actions)


def test_the_guard_refuses_a_matrix_product_on_a_recorded_table(monkeypatch):
    """The guard itself: ``@``, ``np.dot`` and a sum on what the recorded tables give are refused
    (so a step that used them would fail the tests above)."""
    from arbiter.flipteam import tables
    from arbiter.io.scenario_file import load

    data = tables.model_data(load("quadrotor-altitude").model)
    guard(monkeypatch)
    with guarded():  # as inside the core
        model = tables.model_of(data)
        x = np.array([1.0, 0.5])
        with pytest.raises(MachineDependent, match="matmul"):
            model.K[0] @ x
        with pytest.raises(MachineDependent, match="dot"):
            model.K[0].dot(x)
        with pytest.raises(MachineDependent, match="add.reduce"):
            model.W[0].sum()
        with pytest.raises(MachineDependent, match="exp"):
            np.exp(model.p)
        assert (model.K[0] * 2.0)[0, 0] == 2.0 * float(model.K[0][0, 0])  # element-wise arithmetic passes
    model.K[0] @ x  # outside the core: not the step's path
