"""A recording replays bit for bit on another machine (docs/arbiter.md, "Replay on any machine").

Two stand-ins for another machine, both real processes:
* another BLAS kernel on this CPU (``OPENBLAS_CORETYPE``: Prescott and Sandybridge have no FMA,
  Haswell has; numpy's wheels ship OpenBLAS, which reads the variable at start-up);
* another numpy and scipy: a venv with the oldest the pins of pyproject.toml allow, built here
  by pip (once; kept in ``.venv-oldest`` beside the checkout's ``.venv``, rebuilt when the pins
  change).
A recording made under one replays identical under the others, in both directions; and the
fresh-solve note shows that the solve itself does differ there (so the kernels really were
other ones), while the decisions do not."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
FIXTURES = ROOT / "tests" / "fixtures"
DEMO = ["demo", "--policy", "optimal", "--episodes", "2", "--seed", "11"]
LEARN = ["demo", "--policy", "state", "--learn", "--operator-p", "0.9", "--episodes", "6", "--seed", "12"]


def flipteam(python: str | Path, *args, kernel: str | None = None, check: bool = True) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_CORETYPE"}
    if kernel:
        env["OPENBLAS_CORETYPE"] = kernel
    p = subprocess.run([str(python), "-m", "arbiter", *map(str, args)], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=600)
    if check:
        assert p.returncode == 0, f"flipteam {' '.join(map(str, args))} (kernel {kernel}) exit {p.returncode}: {p.stderr[-2000:]}"
    return p


def replays_identically(python, directory, kernel=None) -> dict[str, str]:
    """Replay ``directory``; assert it is identical; return the fresh-solve notes by kind."""
    p = flipteam(python, "replay", directory, kernel=kernel, check=False)
    assert p.returncode == 0 and "identical:" in p.stdout, (kernel, python, p.stdout, p.stderr)
    return dict(re.findall(r"a fresh solve on this machine, (\w+): (.*)", p.stderr))


def _has_fma() -> bool:
    try:
        return " fma " in Path("/proc/cpuinfo").read_text()
    except OSError:
        return False


def test_a_recording_made_under_one_blas_kernel_replays_identically_under_others(tmp_path):
    flipteam(sys.executable, *DEMO, "--record", tmp_path, kernel="Prescott")
    recording = tmp_path / "optimal"
    for kernel in ("Sandybridge", "Haswell", None):
        notes = replays_identically(sys.executable, recording, kernel)
        assert set(notes) == {"model", "thresholds", "policy", "x1"}, notes
        if kernel != "Sandybridge" and _has_fma():  # an FMA kernel solves otherwise: the kernel did change
            assert not notes["model"].startswith("identical"), (kernel, notes)


def test_a_learning_recording_replays_identically_under_another_kernel(tmp_path):
    flipteam(sys.executable, *LEARN, "--record", tmp_path)
    notes = replays_identically(sys.executable, tmp_path / "state", "Prescott")
    assert {"grid", "draw", "x1"} <= set(notes), notes


# ------------------------------------------------ the oldest numpy and scipy the pins allow

def _oldest() -> list[str]:
    """``numpy==A``, ``scipy==B`` from pyproject.toml's ``>=`` pins (the lower bounds)."""
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    pins = []
    for name in ("numpy", "scipy"):
        lower = next(m.group(1) for d in deps if (m := re.match(name + r"\s*>=\s*([\w.]+)", d)))
        pins.append(f"{name}=={lower}")
    return pins


@pytest.fixture(scope="module")
def oldest() -> Path:
    """The python of a venv with the oldest numpy and scipy (built once, by pip, here)."""
    pins = _oldest()
    venv = ROOT / ".venv-oldest"
    python = venv / "bin" / "python"
    stamp = venv / "pins.txt"
    if not (python.exists() and stamp.exists() and stamp.read_text() == " ".join(pins)):
        base = getattr(sys, "_base_executable", sys.executable)
        subprocess.run([base, "-m", "venv", "--clear", str(venv)], check=True, timeout=300)
        p = subprocess.run([str(python), "-m", "pip", "install", "-q", "-e", str(ROOT), *pins],
                           capture_output=True, text=True, timeout=1200)
        assert p.returncode == 0, f"pip could not build the oldest-pins venv ({' '.join(pins)}): {p.stderr[-1500:]}"
        stamp.write_text(" ".join(pins))
    versions = subprocess.run([str(python), "-c", "import numpy, scipy; print(f'numpy=={numpy.__version__} "
                               "scipy=={scipy.__version__}')"], capture_output=True, text=True, check=True).stdout
    assert versions.split() == pins, (versions, pins)
    return python


@pytest.mark.parametrize("fixture", ["recording-0.2.0", "recording-learn-0.2.0"])
def test_the_fixtures_replay_identically_with_the_oldest_numpy_and_scipy(oldest, fixture):
    replays_identically(oldest, FIXTURES / fixture)


def test_recordings_cross_between_the_newest_and_the_oldest_numpy(oldest, tmp_path):
    """Made under the oldest numpy, replayed under this one, and the other way round."""
    flipteam(oldest, *DEMO, "--record", tmp_path / "old")
    flipteam(sys.executable, *DEMO, "--record", tmp_path / "new")
    replays_identically(sys.executable, tmp_path / "old" / "optimal")
    replays_identically(oldest, tmp_path / "new" / "optimal")
