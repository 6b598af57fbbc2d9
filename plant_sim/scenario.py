"""What the vehicle takes from a scenario: the step ``dt`` and the task's target altitude,
through the project's one loader, ``arbiter.io.scenario_file.load`` (which validates the file)."""

from __future__ import annotations

from dataclasses import dataclass

from arbiter.io import scenario_file as project_scenario


class ScenarioError(ValueError):
    """The scenario cannot be used; the message is one line."""


@dataclass(frozen=True)
class PlantScenario:
    dt: float
    target_altitude: float | None


def load(source: str) -> PlantScenario:
    try:
        s = project_scenario.load(source)
    except ValueError as e:
        raise ScenarioError(f"--scenario {source!r}: {e}") from None
    if s.dt is None:
        raise ScenarioError(f"--scenario {source!r}: dt is missing (the vehicle needs the step length)")
    return PlantScenario(s.dt, s.target_altitude)
