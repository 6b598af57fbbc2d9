"""The evaluation: Monte Carlo against its loop reference and exact expectations; the CLI."""

import json
import math
import re
import subprocess
import sys
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]

from arbiter.evaluation import exact, montecarlo, strategies
from arbiter.flipteam.model import TeamModel
from arbiter.flipteam.optimum import solve_optimum
from arbiter.io.scenario_file import load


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


def test_optimum_is_21_6_percent_below_the_theorem(paper):
    """docs/mathematics.md: the optimum's value 33.11 against the theorem's 42.25, exact
    expectations over x_1 ~ N(1, I) (exact.gaussian_min_quadratic, checked here on the theorem's
    own quadratic against m'Pm + tr(PS)): 21.6 % less."""
    sc, solved = paper
    P = solved.schedule.P_A[0]
    thm = exact.gaussian_quadratic(P, sc.x1_mean, sc.x1_cov)
    assert exact.gaussian_min_quadratic(P[None], sc.x1_mean, sc.x1_cov) == pytest.approx(thm, rel=1e-12)
    opt = exact.gaussian_min_quadratic(solved.optimum.V_A[0].pieces, sc.x1_mean, sc.x1_cov)
    # the angular rule has converged: four times the angles moves the value by < 1e-9
    finer = exact.gaussian_min_quadratic(solved.optimum.V_A[0].pieces, sc.x1_mean, sc.x1_cov, count=1 << 18)
    assert opt == pytest.approx(finer, rel=1e-9)
    assert (round(opt, 2), round(thm, 2), round(100 * (1 - opt / thm), 1)) == (33.11, 42.25, 21.6)


def test_default_directions_are_within_4e_6_of_8192(paper):
    """docs/mathematics.md, "The exact optimum", item 4: the default 2048-direction value of the
    paper scenario within 4e-6 (relative) of an 8192-direction solve at k = 1 (3.5e-6 measured), and
    within 2e-5 at every k (1.8e-5 at k = 13), at 20000 random states, under both authorities."""
    sc, solved = paper
    fine = solve_optimum(sc.model, n_directions=8192)
    X = np.random.default_rng(0).normal(size=(20000, 2))
    for k in range(1, sc.model.L + 1):
        for alpha in "HA":
            rel = np.abs(solved.optimum.value(k, X, alpha) / fine.value(k, X, alpha) - 1).max()
            assert rel < (4e-6 if k == 1 else 2e-5), (k, alpha, rel)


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


def _doc_table(path: Path) -> dict[str, list[str]]:
    """The rows of the first markdown table of a doc: strategy -> its cells."""
    rows = {}
    for line in path.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("| ") and cells[0] in strategies.STRATEGIES:
            rows[cells[0]] = cells[1:]
    return rows


def test_cli_evaluate_prints_the_documented_table():
    """docs/evaluation.md's table (seed 0, 1000 trajectories) is what `flipteam evaluate` prints, to
    the digits it shows: the Monte Carlo J, the exact E[J], the switches and the human share of
    every strategy, among them the state policy's 1.80 switches and 55.5 % human, the paper's."""
    r = run("evaluate", "--scenario", "quadrotor-altitude", "--trajectories", "1000", "--seed", "0", "--json")
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)["strategies"]
    table = _doc_table(ROOT / "docs" / "evaluation.md")
    assert set(table) == set(strategies.STRATEGIES)
    for name, (J, exact_J, switches, human, *_paper) in table.items():
        m = got[name]
        assert f"{m['cost_mean']:.2f}" == J, name
        assert (f"{m['cost_exact']:.2f}" if "cost_exact" in m else "") == exact_J, name
        assert float(switches) == round(m["switches_mean"], len(switches.partition(".")[2])), name
        assert float(human.rstrip(" %")) == round(100 * m["human_fraction"], len(human.rstrip(" %").partition(".")[2])), name
    assert (f"{got['flipteam-state']['switches_mean']:.2f}", f"{100 * got['flipteam-state']['human_fraction']:.1f}") \
        == ("1.80", "55.5")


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


#: The outputs of `flipteam ARGS`, recorded at commit 2955a47 (before the start-up work of issue 13)
#: into tests/fixtures/cli-outputs-0.1.0/NAME. Every float printed in full (the JSON's 17 digits).
RECORDED = [
    ("evaluate-seed3.json", ("evaluate", "--trajectories", "1000", "--seed", "3", "--json")),
    ("evaluate-seed0.json", ("evaluate", "--trajectories", "1000", "--seed", "0", "--json")),
    ("evaluate-override-prone.json", ("evaluate", "--scenario", str(ROOT / "tests" / "scenarios" / "override-prone.toml"),
                                      "--trajectories", "1000", "--seed", "0", "--json")),
    ("evaluate.txt", ("evaluate",)),
    ("solve.txt", ("solve",)),
    ("solve.json", ("solve", "--json")),
    ("threshold.txt", ("threshold",)),
    ("threshold.json", ("threshold", "--json")),
    ("threshold-x.json", ("threshold", "--x", "1,-2", "--json")),
]

#: How far the offline numbers may be from the recorded ones: relative 1e-12. They come from
#: LAPACK and BLAS (the Riccati and Theorem 1 recursions over 30 steps, the Monte Carlo's
#: vectorised costs), whose last bits differ between BLAS kernels and numpy builds; measured
#: against these fixtures (docs/measurements.md, "The offline numbers on other machines"): at
#: most 2.8e-14 (this CPU's default kernel), 7.7e-15 (OPENBLAS_CORETYPE=Prescott), 8.2e-15
#: (numpy 1.26.0 / scipy 1.11.1). 1e-12 is 35 times the largest and still nine orders of magnitude
#: below the smallest change a reader of these numbers would see (their fourth digit). Integers
#: (counts, k) and every word must be exact; exact bytes are for replay (test_replay_anywhere.py).
REL = 1e-12
_NUMBER = re.compile(r"-?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?")


def _same_json(got, want, where="$"):
    """Equal structure and keys; floats within :data:`REL`; the rest exact."""
    assert type(got) is type(want) or {type(got), type(want)} <= {int, float}, f"{where}: {got!r} against {want!r}"
    if isinstance(want, dict):
        assert list(got) == list(want), f"{where}: keys {list(got)} against {list(want)}"
        for k in want:
            _same_json(got[k], want[k], f"{where}.{k}")
    elif isinstance(want, list):
        assert len(got) == len(want), f"{where}: {len(got)} items against {len(want)}"
        for i, (g, w) in enumerate(zip(got, want)):
            _same_json(g, w, f"{where}[{i}]")
    elif isinstance(want, float) or isinstance(got, float):
        assert math.isclose(got, want, rel_tol=REL, abs_tol=0.0), f"{where}: {got!r} against {want!r} (rel {REL})"
    else:
        assert got == want, f"{where}: {got!r} against {want!r}"


def _same_text(got: str, want: str) -> None:
    """The same words; each printed number within :data:`REL` or one unit of its last printed
    digit (a value that moved by 1e-14 may round the other way when printed to 2 decimals)."""
    words = lambda text: _NUMBER.split(text)
    assert words(got) == words(want), "the words of the output differ"
    for g, w in zip(_NUMBER.findall(got), _NUMBER.findall(want)):
        if "." not in w and "e" not in w.lower():
            assert g == w, f"{g} against {w}"
            continue
        decimals = len(w.split(".")[1].split("e")[0].split("E")[0]) if "." in w else 0
        assert math.isclose(float(g), float(w), rel_tol=REL) or abs(float(g) - float(w)) <= 1.0001 * 10.0 ** -decimals, \
            f"{g} against {w}"


@pytest.mark.parametrize("name, args", RECORDED, ids=[name for name, _ in RECORDED])
def test_cli_outputs_are_the_recorded_numbers(name, args):
    """Speed work changes no output: the numbers of solve, threshold and evaluate (every strategy,
    the adaptive one's re-solves included) are those recorded before it, within :data:`REL`.
    The table's one wall-clock figure ("Monte Carlo 0.53 s") is masked."""
    r = run(*args)
    assert r.returncode == 0, r.stderr
    recorded = (ROOT / "tests" / "fixtures" / "cli-outputs-0.1.0" / name).read_text()
    if name.endswith(".json"):
        _same_json(json.loads(r.stdout), json.loads(recorded))
    else:
        mask = lambda text: re.sub(r"Monte Carlo \d+\.\d+ s", "Monte Carlo * s", text)
        _same_text(mask(r.stdout), mask(recorded))


def test_the_offline_guard_fails_on_a_change_beyond_its_tolerance():
    """The comparison itself: 1e-13 relative passes, 1e-11 fails; a word or a count that differs fails."""
    _same_json({"J": [1.0, 2.5]}, {"J": [1.0 * (1 + 1e-13), 2.5]})
    with pytest.raises(AssertionError):
        _same_json({"J": [1.0 * (1 + 1e-11), 2.5]}, {"J": [1.0, 2.5]})
    with pytest.raises(AssertionError):
        _same_json({"switches": 3}, {"switches": 4})
    _same_text("J 43.25 (3 switches)", "J 43.24 (3 switches)")
    with pytest.raises(AssertionError):
        _same_text("J 43.27 (3 switches)", "J 43.24 (3 switches)")
    with pytest.raises(AssertionError):
        _same_text("J 43.24 (4 switches)", "J 43.24 (3 switches)")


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


def _modules_after(argv: list[str]) -> set[str]:
    """The top-level packages and the scipy subpackages a `flipteam ARGV` process has imported."""
    code = ("import contextlib, io, sys\nfrom arbiter.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            "    try:\n        main(sys.argv[1:])\n    except SystemExit:\n        pass\n"
            "print(' '.join(sorted(m for m in sys.modules if m.split('.')[0] in ('numpy', 'scipy', 'filterpy') "
            "and m.count('.') <= 1)))")
    r = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    return set(r.stdout.split())


def test_cli_start_up_imports_only_what_the_command_needs():
    """Start-up (bench/startup.py times it): `flipteam --help` imports no numpy, `flipteam arbiter
    --help` no numpy, scipy or filterpy, and the paper scenario's evaluation (n = 2) not scipy.stats,
    which only the Sobol directions of n >= 3 need."""
    assert not {m for m in _modules_after(["--help"]) if m.startswith(("numpy", "scipy", "filterpy"))}
    assert not {m for m in _modules_after(["arbiter", "--help"]) if m.startswith(("numpy", "scipy", "filterpy"))}
    evaluate = _modules_after(["evaluate", "--trajectories", "20", "--json"])
    assert "numpy" in evaluate and "scipy.linalg" in evaluate  # the probe sees imports
    assert "scipy.stats" not in evaluate
