"""Without the browser, tests/system/test_console_browser.py fails (never skips), each test with
one line saying how to get it, and no traceback; without Playwright the same, and the other
system tests are still collected. Runs that module's tests in a pytest of their own."""

from __future__ import annotations

import os
import re
import subprocess
import sys

from tests.support.processes import ROOT

MODULE = "tests/system/test_console_browser.py"
INSTALL = "`bash .ci/install-browser`"


def _pytest(*args, env=None, timeout=300):
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-rf", "-p", "no:cacheprovider", *args],
                          cwd=ROOT, env={**os.environ, **(env or {})}, capture_output=True, text=True,
                          timeout=timeout)


def _tests_of_module() -> int:
    r = _pytest("--collect-only", MODULE)
    assert r.returncode == 0, r.stdout + r.stderr
    return len([ln for ln in r.stdout.splitlines() if ln.startswith(MODULE + "::")])


def _fails_with_one_line(r, why: str):
    out = r.stdout + r.stderr
    n = _tests_of_module()
    assert r.returncode == 1, out
    assert re.search(rf"\b{n} failed\b", out) and not re.search(r"\b(passed|skipped|errors?)\b", out), out
    assert "Traceback" not in out and "raise " not in out, out
    # Each failure's report: its header, then the one line.
    reports = re.findall(r"^_+ (test_\w+) _+\n(.*?)(?=^_+ test_|^=+ )", r.stdout, re.M | re.S)
    assert len(reports) == n, out
    for name, body in reports:
        lines = body.strip().splitlines()
        assert len(lines) == 1 and why in lines[0] and INSTALL in lines[0], (name, body)
    summary = [ln for ln in r.stdout.splitlines() if ln.startswith("FAILED ")]
    assert len(summary) == n, out


def test_without_chromium_each_browser_test_fails_with_one_line():
    r = _pytest(MODULE, env={"FLIPTEAM_CHROMIUM": "/nonexistent/chromium"})
    _fails_with_one_line(r, "no chromium at /nonexistent/chromium")


def test_without_playwright_each_browser_test_fails_with_one_line_and_the_others_collect(tmp_path):
    fake = tmp_path / "playwright"  # first on the path: `import playwright` fails as if not installed
    fake.mkdir()
    (fake / "__init__.py").write_text("raise ImportError(\"No module named 'playwright' (simulated)\")\n")
    env = {"PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
    r = _pytest(MODULE, env=env)
    _fails_with_one_line(r, "Playwright is missing")
    r = _pytest("--collect-only", "tests/system/test_console.py", MODULE, env=env)
    assert r.returncode == 0 and "error" not in r.stdout.lower(), r.stdout + r.stderr
