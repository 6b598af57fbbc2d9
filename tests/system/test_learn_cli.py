"""``flipteam learn`` (its output as the issue specifies it, same seed same numbers, figures,
progress), the bad flags and ``[operator]`` sections (one line, exit 2), and the live learning
arbiter: ``flipteam demo --operator-p`` as real processes, live = offline learner, replay bit for bit."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

PY = [sys.executable, "-m", "arbiter"]
PRONE = "tests/scenarios/override-prone.toml"


def flipteam(*argv, timeout=300):
    return subprocess.run([*PY, *argv], capture_output=True, text=True, timeout=timeout)


def test_learn_json_is_the_issue_schema_and_repeats_with_the_seed(tmp_path):
    argv = ("learn", "--scenario", PRONE, "--believed", "0.2", "--operator-p", "0.9", "--episodes", "120",
            "--seed", "3", "--window", "50", "--json")
    r = flipteam(*argv)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out) == {"windows", "regret", "p_hat_final"}
    assert [(w["start"], w["end"]) for w in out["windows"]] == [(1, 50), (51, 100), (101, 120)]
    for w in out["windows"]:
        assert set(w) == {"start", "end", "learner", "oracle", "fixed", "true_p", "p_hat"}
        assert w["true_p"] == pytest.approx(0.9) and w["oracle"] <= w["fixed"]
    assert set(out["regret"]) == {"learner", "fixed"} and len(out["p_hat_final"]) == 30
    # The trap: the fixed belief (0.2) never calls an override; the learner leaves it.
    assert out["regret"]["learner"] < out["regret"]["fixed"] / 3
    assert out["windows"][-1]["p_hat"] > 0.7
    again = flipteam(*argv)
    assert again.stdout == r.stdout  # the same seed, the same numbers


def test_learn_table_plots_and_progress(tmp_path):
    r = flipteam("learn", "--scenario", PRONE, "--believed", "0.7", "--operator-p", "0.9",
                 "--operator-drift", "step:0.2:100", "--episodes", "200", "--window", "100", "--plots", str(tmp_path))
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert "drift step:0.2:100" in lines[0]
    assert lines[3].split()[0] == "1-100" and lines[4].split()[0] == "101-200"
    assert "cumulative regret over 200 episodes" in r.stdout
    assert (tmp_path / "p_hat.png").stat().st_size > 1000 and (tmp_path / "regret.png").stat().st_size > 1000
    assert "learner: 200/200 episodes" in r.stderr  # progress on a long run


@pytest.mark.parametrize("argv, message", [
    (("--believed", "1.2"), "--believed: 1.2 outside the open interval (0, 1)"),
    (("--operator-p", "0.1,0.2"), "--operator-p: 2 values, the horizon L is 30"),
    (("--operator-drift", "down:0.3:5"), "--operator-drift: drift 'down:0.3:5': expected"),
    (("--operator-drift", "step:0.3:0"), "--operator-drift: drift 'step:0.3:0': EPISODE must be a whole number"),
    (("--forgetting", "0"), "--forgetting: must lie in (0, 1]"),
    (("--episode-forgetting", "1.5"), "--episode-forgetting: must lie in (0, 1], got 1.5"),
    (("--episodes", "0"), "--episodes"),
    (("--explore", "random"), "--explore"),
    (("--scenario", "nowhere.toml"), "--scenario: nowhere.toml: no such file"),
    # the Beta prior's pseudo-count must be a positive finite number (0 would be eq. 24 with no
    # prior, where nothing is seen yet 0/0; nan and inf poison every estimate)
    (("--prior-weight", "0"), "--prior-weight: must be a positive number, got 0"),
    (("--prior-weight", "-1"), "--prior-weight: must be a positive number, got -1"),
    (("--prior-weight", "nan"), "--prior-weight: must be a positive number, got nan"),
    (("--prior-weight", "inf"), "--prior-weight: must be a positive number, got inf"),
    (("--window", "0"), "argument --window: must be >= 1, got '0'"),
    (("--seed", "-1"), "argument --seed: must be >= 0, got '-1'"),
    (("--believed", "0.5,0.5"), "--believed: 2 values, the horizon L is 30"),
])
def test_bad_learn_flags_get_one_line(argv, message):
    r = flipteam("learn", *argv, "--episodes", "5") if "--episodes" not in argv else flipteam("learn", *argv)
    _one_line(r, message)


def _one_line(r, message):
    """Exit 2, nothing on stdout, one line on stderr that names the problem (no traceback)."""
    assert r.returncode == 2 and r.stdout == "", (r.returncode, r.stdout)
    assert len(r.stderr.strip().splitlines()) == 1 and message in r.stderr, r.stderr
    assert r.stderr.startswith("flipteam learn: error: ") and "Traceback" not in r.stderr, r.stderr


def test_plots_naming_a_file_gets_one_line(tmp_path):
    f = tmp_path / "figures.png"
    f.write_bytes(b"not a directory")
    r = flipteam("learn", "--scenario", PRONE, "--episodes", "5", "--plots", str(f))
    _one_line(r, f"--plots: {f} is a file, not a directory")
    assert f.read_bytes() == b"not a directory"  # left as it was
    r = flipteam("learn", "--scenario", PRONE, "--episodes", "5", "--plots", str(f / "under"))
    _one_line(r, f"--plots: cannot create {f / 'under'}: Not a directory")


@pytest.mark.parametrize("section, message", [
    ("p = 0", "operator.p: 0 outside the open interval (0, 1)"),
    ("p = 0.5\ndrift = 'linear:0.2'", "operator.drift: drift 'linear:0.2': expected"),
    ("q = 0.5", "operator: unknown key(s) q"),
])
@pytest.mark.parametrize("command", ["learn", "operator"])
def test_bad_operator_sections_get_one_line(tmp_path, section, message, command):
    f = tmp_path / "s.toml"
    f.write_text(open(PRONE).read() + "\n[operator]\n" + section + "\n")
    r = flipteam(command, "--scenario", str(f), *(("--episodes", "5") if command == "learn" else ("--duration", "1")))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and message in r.stderr, r.stderr


def test_operator_reads_the_operator_section_and_refuses_a_bad_drift(tmp_path):
    r = flipteam("operator", "--drift", "exp:0.2:-3", "--duration", "1")
    assert r.returncode == 2 and r.stderr.strip() == \
        "flipteam operator: error: --drift: drift 'exp:0.2:-3': TAU must be a positive number of episodes"


@pytest.fixture(scope="module")
def learning_demo(tmp_path_factory):
    root = tmp_path_factory.mktemp("learn") / "rec"
    r = flipteam("demo", "--scenario", PRONE, "--operator-p", "0.2", "--policy", "optimal", "--episodes", "40",
                 "--seed", "2", "--json", "--record", str(root), timeout=600)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)[0], root


def test_live_learning_equals_the_offline_learner(learning_demo):
    """Three processes, the operator's true p (0.2) apart from the belief (0.7): the live
    episodes and the live p_hat are the offline learner's on the same draws."""
    row, _ = learning_demo
    assert row["episodes"] == 40 and row["failsafes"] == 0
    assert row["max_abs_dJ"] < 1e-3  # up to the float32 telemetry on the wire
    assert row["max_abs_d_p_hat"] < 1e-5 and row["max_abs_d_acted_on"] < 1e-5  # notes print 6 decimals
    assert row["prior_p_hat"] == pytest.approx(0.7) and row["live_p_hat_last"] < 0.45  # p_hat converging


def test_live_learning_recording_replays_identical(learning_demo):
    _, root = learning_demo
    r = flipteam("replay", str(root / "optimal"))
    assert r.returncode == 0, r.stderr
    assert "identical" in r.stdout
