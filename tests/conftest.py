"""Suite-wide settings.

* hypothesis: the ``ci`` profile when the environment variable ``CI`` is set (``.ci/run``, which CI
  runs with CI=true), ``dev`` otherwise.
* Under CI nothing may skip: a skipped test is reported as a failure naming the skip's reason
  (a missing tool must be installed by the test command, not silently left out;
  tests/support/tools.py).
* The two tiers: tests/unit is marked ``unit`` (pure, fast), tests/system ``system`` (processes,
  sockets), so that ``pytest -m unit`` and ``pytest -m system`` run one tier each (.ci/run runs both).
"""

from pathlib import Path

import pytest
from hypothesis import settings

from tests.support.tools import in_ci

settings.register_profile("ci", max_examples=60, deadline=None)
settings.register_profile("dev", max_examples=40, deadline=None)
settings.load_profile("ci" if in_ci() else "dev")

_HERE = Path(__file__).resolve().parent


def pytest_collection_modifyitems(config, items):
    for item in items:
        tier = Path(str(item.fspath)).resolve().relative_to(_HERE).parts[0]
        if tier in ("unit", "system"):
            item.add_marker(getattr(pytest.mark, tier))


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if report.skipped and in_ci() and not hasattr(report, "wasxfail"):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        report.outcome = "failed"
        report.longrepr = f"skipped under CI, where nothing may skip: {reason}"
