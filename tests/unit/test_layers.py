"""The layers' import contracts (pyproject.toml, [tool.importlinter]; docs/architecture.md).

The contracts are run by import-linter on the checkout, and on copies of it, each with one
import that breaks one contract, to show that every contract can fail: each layer's, and the
sans-I/O one (core/, wire/ and flipteam/ import no socket, selector, clock, thread, event loop, Zenoh or
pymavlink), once per module it forbids.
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


#: One deliberately wrong import per contract of pyproject.toml (each contract's name, as far as
#: lint-imports prints it on one line), and one per outside module the sans-I/O contract forbids.
WRONG_IMPORTS = [
    ("arbiter/flipteam/cost.py", "from ..wire import protocol", "flipteam, the mathematics, imports nothing"),
    ("arbiter/evaluation/exact.py", "from ..core import events", "evaluation imports only flipteam"),
    ("arbiter/core/estimation.py", "from ..io import tlog", "core, the sans-I/O arbiter, imports only flipteam"),
    ("arbiter/io/tlog.py", "from ..core.arbitration import Arbiter", "io never imports the core's Arbiter"),
    ("arbiter/service/replay.py", "from ..evaluation import exact", "the service never imports the tools or the evaluation"),
    ("arbiter/io/tlog.py", "from ..service import replay", "arbiter's folders are layers"),
    ("plant_sim/dynamics.py", "from arbiter.core import step", "the simulators use flipteam"),
    ("plant_sim/dynamics.py", "from operator_sim import human", "the two simulators are independent"),
    ("arbiter/io/tlog.py", "from tests.support import models", "nothing outside tests/ and bench/"),
]
SANS_IO = "core, wire and flipteam are sans-I/O"
#: the sans-I/O contract: each outside module it forbids, imported once in core/, wire/ or flipteam/,
#: in the forms an import takes (plain, from, a submodule, inside a function)
SANS_IO_IMPORTS = [
    ("arbiter/core/arbitration.py", "import socket", "socket"),
    ("arbiter/core/events.py", "import select", "select"),
    ("arbiter/wire/protocol.py", "import selectors", "selectors"),
    ("arbiter/core/estimation.py", "from time import monotonic", "time"),
    ("arbiter/flipteam/cost.py", "import threading", "threading"),
    ("arbiter/flipteam/model.py", "def _later():\n    import asyncio", "asyncio"),
    ("arbiter/core/arbitration.py", "import zenoh", "zenoh"),
    ("arbiter/flipteam/strategies.py", "from pymavlink.dialects.v20 import common", "pymavlink"),
]
CONTRACTS = 10  # in pyproject.toml; each has a wrong import above


def _copy(tmp_path: Path) -> Path:
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__", "fixtures"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    return tmp_path


def _broken_by(tmp_path: Path, module: str, line: str) -> str:
    """lint-imports on a copy of the tree with ``line`` appended to ``module``: the part of its
    report after "Broken contracts" (it must exit 1)."""
    target = _copy(tmp_path) / module
    target.write_text(target.read_text() + f"\n{line}  # deliberately wrong\n")
    r = _lint(tmp_path)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "Broken contracts" in r.stdout, r.stdout
    return r.stdout.split("Broken contracts")[-1]


def test_every_contract_has_a_wrong_import_here():
    """The list above covers every contract of pyproject.toml, the sans-I/O one included: a
    contract added without its deliberate break fails here."""
    import tomllib

    names = [c["name"] for c in tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]]
    assert len(names) == CONTRACTS, names
    for name in names:
        assert sum(name.startswith(c) for _, _, c in WRONG_IMPORTS) + name.startswith(SANS_IO) == 1, name


@pytest.mark.parametrize("module, line, contract", WRONG_IMPORTS, ids=[c for _, _, c in WRONG_IMPORTS])
def test_a_wrong_import_breaks_its_contract(tmp_path, module, line, contract):
    broken = _broken_by(tmp_path, module, line)
    assert contract in broken and module.replace("/", ".").removesuffix(".py") in broken, broken


@pytest.mark.parametrize("module, line, forbidden", SANS_IO_IMPORTS, ids=[m for _, _, m in SANS_IO_IMPORTS])
def test_core_and_flipteam_import_no_socket_clock_thread_zenoh_or_mavlink(tmp_path, module, line, forbidden):
    """docs/architecture.md: core/ is the sans-I/O arbiter (events in, actions out; the time is
    the event's) and flipteam/ the mathematics below it. An import of a socket, a selector, the
    clock, a thread, an event loop, Zenoh or pymavlink there breaks the sans-I/O contract, and
    only it."""
    broken = _broken_by(tmp_path, module, line)
    assert SANS_IO in broken and module.replace("/", ".").removesuffix(".py") in broken, broken
    layer = ".".join(module.split("/")[:2])  # arbiter.core, arbiter.wire or arbiter.flipteam
    assert f"{layer} is not allowed to import {forbidden}:" in broken, broken
    others = [c for _, _, c in WRONG_IMPORTS if c in broken]
    assert not others, broken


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


def test_a_new_folder_under_arbiter_must_be_given_its_layer(tmp_path):
    """The layers contract is exhaustive: a folder added under arbiter/ that it does not list
    breaks it (so no new room is unconstrained), even one that imports nothing."""
    root = _copy(tmp_path)
    (root / "arbiter" / "newroom").mkdir()
    (root / "arbiter" / "newroom" / "__init__.py").write_text('"""A room the contracts do not know."""\n')
    r = _lint(root)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "arbiter's folders are layers" in r.stdout.split("Broken contracts")[-1] and "newroom" in r.stdout, r.stdout
