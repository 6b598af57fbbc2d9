"""`flipteam evaluate --vehicles N --people 1`: the fleet's figures per policy (issue 26), the JSON's
keys, the figures equal to the module's, the exact optimum where feasible, and the refusals."""

from __future__ import annotations

import json
import subprocess
import sys
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from arbiter.evaluation import fleet
from arbiter.flipteam.strategies import Solved, policy_for
from arbiter.io.scenario_file import load

KEYS = {"J", "ci", "switches", "human_share", "contention"}
PRONE = str(Path(__file__).parents[1] / "scenarios" / "override-prone.toml")


def run(*args):
    return subprocess.run([sys.executable, "-m", "arbiter", "evaluate", *args], capture_output=True, text=True,
                          timeout=300)


def test_json_keys_and_figures_are_the_modules():
    r = run("--vehicles", "3", "--people", "1", "--trajectories", "60", "--seed", "4", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out) == {"policies", "vehicles", "people", "trajectories", "seed"}
    assert (out["vehicles"], out["people"], out["trajectories"], out["seed"]) == (3, 1, 60, 4)
    assert set(out["policies"]) == {"ideal", "blind", "aware"}  # N = 3: no exact optimum
    assert all(set(m) == KEYS for m in out["policies"].values())
    sc = load("quadrotor-altitude")
    draws = fleet.fleet_draws(60, 3, sc.model.L, sc.x1_mean, sc.x1_cov, 4)
    runs = fleet.evaluate(sc.model, policy_for("flipteam-optimal", Solved(sc.model)), draws, 3, 5)
    assert out["policies"] == {name: r.summary() for name, r in runs.items()}
    assert out["policies"]["blind"]["contention"] > 0 and out["policies"]["aware"]["contention"] == 0
    assert out["policies"]["ideal"]["contention"] == 0


def test_the_table_prints_the_same_figures():
    r = run("--vehicles", "2", "--people", "1", "--trajectories", "40", "--switch-time", "0")
    assert r.returncode == 0, r.stderr
    j = json.loads(run("--vehicles", "2", "--people", "1", "--trajectories", "40", "--switch-time", "0",
                       "--json").stdout)
    assert "2 vehicles, 1 person, switch time 0 s = 0 steps, 40 fleet episodes, seed 0" in r.stdout
    rows = {line.split()[0]: line.split()[1:] for line in r.stdout.splitlines()[3:6]}
    for name, m in j["policies"].items():
        assert rows[name] == [f"{m['J']:.2f}", f"±{m['ci']:.2f}", f"{m['switches']:.2f}",
                              f"{m['human_share'] * 100:.1f}%", f"{m['contention']:.2f}"]


def test_the_exact_fleet_optimum_where_feasible(tmp_path):
    f = tmp_path / "short.toml"  # the paper scenario cut to L = 6
    src = resources.files("arbiter.scenarios").joinpath("quadrotor-altitude.toml").read_text()
    f.write_text(src.split("p = [")[0] + "p = [" + ", ".join(["0.7"] * 6) + "]\n[task]\n"
                 + src.split("[task]")[1])
    r = run("--scenario", str(f), "--vehicles", "2", "--people", "1", "--trajectories", "50", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)["policies"]
    assert set(out) == {"ideal", "blind", "aware", "optimal"} and out["optimal"]["contention"] == 0
    # The same x_1 and override draws: the optimum's exact expectation per episode is no more than
    # aware's Monte Carlo on average beyond the sampling error, and ideal's mean is the lowest.
    assert out["ideal"]["J"] <= min(m["J"] for m in out.values()) + 1e-9
    assert out["optimal"]["J"] <= out["aware"]["J"] + 2 * out["aware"]["ci"]


@pytest.mark.parametrize("args,message", [
    (("--vehicles", "0"), "--vehicles: must be >= 1"),
    (("--vehicles", "2", "--people", "2"), "--people: one person is modelled, got 2"),
    (("--people", "1"), "--people and --switch-time go with --vehicles"),
    (("--switch-time", "1"), "--people and --switch-time go with --vehicles"),
    (("--vehicles", "2", "--exact"), "--exact does not go with --vehicles"),
    (("--vehicles", "2", "--strategies", "always-human"), "--strategies does not go with --vehicles"),
    (("--vehicles", "2", "--switch-time", "-1"), "--switch-time: must be >= 0"),
])
def test_bad_values_are_refused_in_one_line(args, message):
    r = run(*args)
    assert r.returncode == 2 and r.stdout == ""
    assert len(r.stderr.strip().splitlines()) == 1 and message in r.stderr and "Traceback" not in r.stderr


def test_ideal_is_a_lower_bound_in_the_mean():
    """Ideal (a person per vehicle) against blind and aware on override-prone, where one person is
    scarce: well below both, beyond the sampling error."""
    r = run("--scenario", PRONE, "--vehicles", "4", "--people", "1",
            "--trajectories", "200", "--json")
    out = json.loads(r.stdout)["policies"]
    for name in ("blind", "aware"):
        assert out["ideal"]["J"] + out["ideal"]["ci"] < out[name]["J"] - out[name]["ci"]
    assert np.isfinite([m["ci"] for m in out.values()]).all()


def test_one_episode_has_no_interval():
    r = run("--vehicles", "2", "--people", "1", "--trajectories", "1", "--json")
    assert r.returncode == 0, r.stderr
    assert all(m["ci"] is None for m in json.loads(r.stdout)["policies"].values())  # strict JSON: null, not NaN
    assert "n/a" in run("--vehicles", "2", "--people", "1", "--trajectories", "1").stdout
