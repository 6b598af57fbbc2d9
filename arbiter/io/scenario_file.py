"""Scenario files: a packaged scenario by name or a model/scenario TOML file by path, read and
handed to :func:`arbiter.flipteam.scenario.loads` (which parses and validates the text; the
mathematics reads no file).

``load("quadrotor-altitude")`` reads the packaged scenario; ``load("path/to/file.toml")`` a file.
Every problem raises :class:`~arbiter.flipteam.model.ModelError` whose one-line message names the
file and the field."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from ..flipteam.model import ModelError
from ..flipteam.scenario import Scenario, loads


def packaged() -> list[str]:
    """Names of the scenarios shipped with the package."""
    files = resources.files("arbiter.scenarios")
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))


def read_text(source: str) -> tuple[str, str]:
    """``(label, TOML text)`` of a packaged scenario name or a file path."""
    if source in packaged():
        return source, resources.files("arbiter.scenarios").joinpath(source + ".toml").read_text()
    path = Path(source)
    if not path.is_file():
        known = ", ".join(packaged())
        raise ModelError(f"{source}: no such file, and not a packaged scenario (known: {known})")
    try:
        return str(path), path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ModelError(f"{source}: cannot read: {exc}") from None


def load(source: str) -> Scenario:
    """Load a packaged scenario by name, or a model/scenario TOML file by path."""
    return loads(*read_text(source))
