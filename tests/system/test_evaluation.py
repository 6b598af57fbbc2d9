"""The evaluation: Monte Carlo against its loop reference and exact expectations; the CLI."""

import json
import subprocess
import sys
from importlib import resources

import numpy as np
import pytest

from arbiter.evaluation import exact, montecarlo, strategies
from arbiter.flipteam.model import TeamModel
from arbiter.flipteam.scenario import load


@pytest.fixture(scope="module")
def paper():
    sc = load("quadrotor-altitude")
    return sc, strategies.Solved(sc.model)


def test_single_agent_exact_costs_are_the_papers(paper):
    sc, _ = paper
    for human, value in ((True, 43.2), (False, 45.6)):
        M = exact.fixed_authority_matrix(sc.model, human)
        assert round(exact.gaussian_quadratic(M, sc.x1_mean, sc.x1_cov), 1) == value


@pytest.mark.parametrize("name", [s for s in strategies.STRATEGIES if s != "flipteam-adaptive"])
def test_vectorised_equals_per_trajectory_loop(paper, name):
    sc, solved = paper
    d = montecarlo.draw(25, sc.model.L, sc.x1_mean, sc.x1_cov, seed=3)
    pol = strategies.policy_for(name, solved)
    start = strategies.START_H.get(name, False)
    vec = montecarlo.simulate(sc.model, pol, d, start).cost
    assert np.allclose(vec, montecarlo.simulate_loop(sc.model, pol, d, start), rtol=1e-12)


def test_monte_carlo_agrees_with_exact_expectations(paper):
    sc, solved = paper
    d = montecarlo.draw(20000, sc.model.L, sc.x1_mean, sc.x1_cov, seed=1)
    for name, M in (("always-human", exact.fixed_authority_matrix(sc.model, True)),
                    ("flipteam-theorem", solved.schedule.P_A[0])):
        c = montecarlo.simulate(sc.model, strategies.policy_for(name, solved), d,
                                strategies.START_H.get(name, False)).cost
        assert abs(c.mean() - exact.gaussian_quadratic(M, sc.x1_mean, sc.x1_cov)) < 4 * c.std() / np.sqrt(len(c))


def test_optimum_is_about_20_percent_below_the_theorem(paper):
    sc, solved = paper
    rng = np.random.default_rng(0)
    X = rng.multivariate_normal(sc.x1_mean, sc.x1_cov, size=50000)
    opt = solved.optimum.value(1, X, "A").mean()
    thm = exact.gaussian_quadratic(solved.schedule.P_A[0], sc.x1_mean, sc.x1_cov)
    assert 0.15 < 1 - opt / thm < 0.25


def test_seeded_runs_are_reproducible(paper):
    sc, solved = paper
    a = strategies.run_all(sc.model, montecarlo.draw(200, 30, sc.x1_mean, sc.x1_cov, 7), solved=solved)
    b = strategies.run_all(sc.model, montecarlo.draw(200, 30, sc.x1_mean, sc.x1_cov, 7), solved=solved)
    for name in a:
        assert a[name].metrics() == b[name].metrics()


def test_adaptive_learns_the_profile_where_overrides_are_called(paper):
    sc, _ = paper
    # A costly autonomy request (A = I) and p = 0.8 make overrides worth calling early on.
    m = sc.model
    model = TeamModel(m.E, m.B, m.C, m.K, m.W, m.G_H, m.G_A, m.G_H_terminal, m.G_A_terminal, m.H,
                      np.broadcast_to(np.eye(2), m.A.shape).copy(), np.full(m.L, 0.8))
    d = montecarlo.draw(2000, model.L, sc.x1_mean, sc.x1_cov, seed=2)
    traj, history = strategies.simulate_adaptive(model, d)
    assert traj.cost.shape == (2000,)
    seen = traj.opportunities.sum(0)
    k = seen >= 100
    assert k.any()
    sd = np.sqrt(0.8 * 0.2 / seen[k])
    assert np.all(np.abs(history[-1][k] - 0.8) < 5 * sd + 0.01)


def run(*args):
    return subprocess.run([sys.executable, "-m", "arbiter", *args], capture_output=True, text=True, timeout=300)


def test_cli_evaluate_json_and_plots(tmp_path):
    r = run("evaluate", "--scenario", "quadrotor-altitude", "--trajectories", "300", "--seed", "0", "--json",
            "--plots", str(tmp_path))
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out["strategies"]) == set(strategies.STRATEGIES)
    for m in out["strategies"].values():
        assert {"cost_mean", "cost_p25", "cost_p75", "switches_mean", "human_fraction"} <= set(m)
    s = out["strategies"]
    assert s["flipteam-optimal"]["cost_mean"] < s["flipteam-theorem"]["cost_mean"]
    for png in ("policy_timeline.png", "cost_to_go.png"):
        assert (tmp_path / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_exact(tmp_path):
    # The paper scenario cut to L = 12, the horizon the exhaustive evaluator must handle.
    f = tmp_path / "short.toml"
    src = resources.files("arbiter.scenarios").joinpath("quadrotor-altitude.toml").read_text()
    f.write_text(src.split("p = [")[0] + "p = [" + ", ".join(["0.7"] * 12) + "]\n")
    r = run("evaluate", "--model", str(f), "--x1", "1.0,1.0", "--alpha1", "A", "--exact", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["optimum"] <= min(out["strategies"].values()) + 1e-9
    assert out["strategies"]["flipteam-optimal"] == pytest.approx(out["optimum"], rel=1e-5)


def test_cli_solve_and_threshold_json():
    r = run("solve", "--model", "quadrotor-altitude", "--json")
    out = json.loads(r.stdout)
    assert len(out["P_H"]) == 31 and len(out["regime_A"]) == 30
    assert set(out["regime_H"]) <= {"retain", "handoff"} and set(out["regime_A"]) <= {"retain", "override", "handoff"}
    r = run("threshold", "--model", "quadrotor-altitude", "--json", "--x", "1,-2")
    out = json.loads(r.stdout)
    assert np.allclose(out["p_lower"], 0.6) and np.allclose(out["p_star"], 0.6)


@pytest.mark.parametrize("args, words", [
    (("evaluate", "--trajectories", "0"), "--trajectories"),
    (("evaluate", "--strategies", "bogus"), "bogus"),
    (("evaluate", "--exact", "--x1", "1,2,3"), "--x1"),
    (("threshold", "--x", "1,nan"), "--x"),
    (("frobnicate",), "invalid choice"),
])
def test_cli_bad_flags_one_line(args, words):
    r = run(*args)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and words in r.stderr and "Traceback" not in r.stderr
