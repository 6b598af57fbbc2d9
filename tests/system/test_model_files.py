"""Model files: the packaged scenario, and one clear error per bad input."""

import subprocess
import sys

import numpy as np
import pytest

from arbiter.flipteam.model import ModelError
from arbiter.io.scenario_file import load

GOOD = """
E = [[1.0, 0.1], [0.0, 1.0]]
B = [[0.005], [0.1]]
C = [[0.005], [0.1]]
K = [[-1.0, -2.0]]
W = [[-0.5, -1.0]]
G_H = 1.0
G_A = [[0.5, 0.0], [0.0, 0.5]]
H = 0.3
A = 0.2
p = 0.4
horizon = 5
"""


def write(tmp_path, text):
    f = tmp_path / "m.toml"
    f.write_text(text)
    return str(f)


def test_good_file_and_scalar_shorthands(tmp_path):
    sc = load(write(tmp_path, GOOD))
    assert sc.model.L == 5 and np.allclose(sc.model.H[0], 0.3 * np.eye(2)) and np.allclose(sc.model.p, 0.4)
    assert np.allclose(sc.model.G_H_terminal, np.eye(2))  # terminal defaults to the stage cost


def test_packaged_scenario_gains_are_lqr():
    sc = load("quadrotor-altitude")
    assert np.allclose(sc.model.K[0], [[-1.63558709, -2.43850759]])
    assert np.allclose(sc.model.W[0], [[-0.4728199, -1.0812948]])
    assert sc.model.L == 30 and sc.dt == 0.1


@pytest.mark.parametrize("edit, field", [
    (("K = [[-1.0, -2.0]]", "K = [[-1.0, -2.0, 3.0]]"), "K"),
    (("G_A = [[0.5, 0.0], [0.0, 0.5]]", "G_A = [[0.5, 0.2], [0.0, 0.5]]"), "G_A: not symmetric"),
    (("G_A = [[0.5, 0.0], [0.0, 0.5]]", "G_A = [[0.5, 0.0], [0.0, -0.5]]"), "G_A: not positive semidefinite"),
    (("p = 0.4", "p = 1.0"), "p: "),
    (("p = 0.4\nhorizon = 5", "p = [0.4, 0.0]"), "p: "),
    (("H = 0.3", "H = nan"), "H: contains NaN"),
    (("E = [[1.0, 0.1], [0.0, 1.0]]", "E = [[1.0, 0.1], [0.0, inf]]"), "E: contains NaN"),
    (("horizon = 5", "horizon = 5\nGain = 3"), "unknown key(s) Gain"),
    (("horizon = 5", ""), "horizon"),
    (("B = [[0.005], [0.1]]", "B = \"x\""), "B: not a numeric"),
    (("W = [[-0.5, -1.0]]", ""), "W: missing"),
    (("horizon = 5", "horizon = 5\nQ_H = 1.0"), "not both"),
])
def test_bad_model_names_the_field(tmp_path, edit, field):
    with pytest.raises(ModelError) as info:
        load(write(tmp_path, GOOD.replace(*edit)))
    assert field in str(info.value)
    assert "\n" not in str(info.value)


def test_invalid_toml_and_missing_file(tmp_path):
    with pytest.raises(ModelError, match="invalid TOML"):
        load(write(tmp_path, "E = [[1"))
    with pytest.raises(ModelError, match="no such file"):
        load(str(tmp_path / "absent.toml"))


def test_cli_bad_model_is_one_line_and_exit_2(tmp_path):
    path = write(tmp_path, GOOD.replace("p = 0.4", "p = 7"))
    r = subprocess.run([sys.executable, "-m", "arbiter", "solve", "--model", path], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stdout == "" and len(r.stderr.strip().splitlines()) == 1 and "p_" in r.stderr
    assert "Traceback" not in r.stderr
