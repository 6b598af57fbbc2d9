"""The layers' import contracts (pyproject.toml, [tool.importlinter]; docs/architecture.md).

The contracts are run by import-linter on the checkout, and once on a copy of it with one import
that breaks a layer, to show that the check can fail.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("arbiter", "plant_sim", "operator_sim", "tests")


def _lint(cwd: Path) -> subprocess.CompletedProcess:
    # In a child: grimp imports the root packages to find them, and it must find the copy's,
    # not the editable install's, so the copy goes first on PYTHONPATH.
    code = "import sys; from importlinter.cli import lint_imports; sys.exit(lint_imports(no_cache=True))"
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=120,
                          env={"PYTHONPATH": str(cwd), "PATH": "/usr/bin:/bin"})


def test_the_checkout_keeps_every_contract():
    r = _lint(ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "BROKEN" not in r.stdout and " 0 broken" in r.stdout, r.stdout


@pytest.mark.parametrize("module, line, contract", [
    ("arbiter/core/estimation.py", "from ..io import tlog", "core, the sans-I/O arbiter, imports only flipteam"),
    ("arbiter/flipteam/cost.py", "from ..core import protocol", "flipteam, the mathematics, imports nothing"),
    ("plant_sim/dynamics.py", "from arbiter.service import loop", "the simulators use flipteam"),
    ("arbiter/io/tlog.py", "from tests.support import models", "nothing outside tests/ and bench/"),
])
def test_a_wrong_import_breaks_its_contract(tmp_path, module, line, contract):
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__", "fixtures"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    target = tmp_path / module
    target.write_text(target.read_text() + f"\n{line}  # deliberately wrong\n")
    r = _lint(tmp_path)
    assert r.returncode == 1, r.stdout + r.stderr
    broken = r.stdout.split("Broken contracts")[-1]
    assert contract in broken and module.replace("/", ".").removesuffix(".py") in broken, r.stdout


def test_no_class_is_over_250_lines_without_a_reason():
    """Issue 12's rule: a class over ~250 lines says why in its docstring ("Long because ...")."""
    import ast

    long = []
    for path in sorted(p for pkg in PACKAGES[:3] for p in (ROOT / pkg).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef) and node.end_lineno - node.lineno + 1 > 250:
                if "Long because" not in (ast.get_docstring(node) or ""):
                    long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name}")
    assert not long, long
