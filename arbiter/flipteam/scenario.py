"""Model and scenario files (TOML).

A scenario file is a model file (keys ``E B C K W G_H G_A G_H_terminal G_A_terminal H A p``, or
``Q_H R_H Q_A R_A`` in place of ``K W``; ``p`` a list of length L or a number with ``horizon``)
plus optional metadata (``name``, ``dt``, ``description``) and a ``[task]`` table for the
evaluation and the live vehicle (``x1_mean``, ``x1_cov``, ``target_altitude``), and an optional
``[operator]`` table, the simulated operator's TRUE propensity where it differs from the belief
``p`` (``p``: a number or L values; ``drift``: a SPEC of :class:`.operator_truth.OperatorTruth`),
read by ``flipteam operator`` and the offline evaluation, never by the arbiter. A square cost
matrix may be given as a number s, meaning s I. Unknown keys are errors: a typo must not silently
fall back to a default.

:func:`loads` parses a scenario's text and :func:`from_dict` a parsed document: the mathematics
reads no file (a packaged scenario or a file by path: :mod:`arbiter.io.scenario_file`). Every
problem raises :class:`ModelError` whose one-line message names the file and the field.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import PurePath

import numpy as np

from . import lqr
from .model import ModelError, TeamModel, _as_steps, _check_cost
from .operator_truth import OperatorTruth

MODEL_KEYS = {"E", "B", "C", "K", "W", "G_H", "G_A", "G_H_terminal", "G_A_terminal", "H", "A", "p",
              "horizon", "Q_H", "R_H", "Q_A", "R_A"}
META_KEYS = {"name", "dt", "description", "task", "operator"}
TASK_KEYS = {"x1_mean", "x1_cov", "target_altitude"}
OPERATOR_KEYS = {"p", "drift"}
_SQUARE_N = {"G_H", "G_A", "G_H_terminal", "G_A_terminal", "H", "A", "Q_H", "Q_A"}


@dataclass(frozen=True, eq=False)
class Scenario:
    """A model with its metadata and task (initial-state distribution, live target)."""

    name: str
    model: TeamModel
    dt: float | None = None
    description: str = ""
    x1_mean: np.ndarray = field(default=None)  # type: ignore[assignment]
    x1_cov: np.ndarray = field(default=None)  # type: ignore[assignment]
    target_altitude: float = 0.0
    source: str = ""
    operator: OperatorTruth | None = None  # the [operator] table: the simulated operator's true p


def drift_of(scenario: Scenario, spec: str | None):
    """The true operator's drift: ``spec`` (a command line's) parsed if given, else the scenario's
    ``[operator] drift`` (None: no drift). ValueError with one line for a bad spec."""
    if spec is not None:
        return OperatorTruth.parse_drift(spec)
    return scenario.operator.drift if scenario.operator is not None else None


def operator_truth(p, drift, L: int, where: str = "operator") -> OperatorTruth:
    """An :class:`OperatorTruth` from a number or L values and an optional drift SPEC; raises
    :class:`ModelError` naming ``where`` (``operator.p`` in a file, a flag on a command line)."""
    if isinstance(p, bool) or not isinstance(p, (int, float, list, tuple, np.ndarray)):
        raise ModelError(f"{where}.p: must be a number or a list of {L} numbers")
    try:
        arr = np.broadcast_to(np.asarray(p, dtype=float), (L,)) if np.ndim(p) == 0 else np.asarray(p, dtype=float)
    except (TypeError, ValueError):
        raise ModelError(f"{where}.p: must be a number or a list of {L} numbers") from None
    if arr.shape != (L,):
        raise ModelError(f"{where}.p: {arr.size} values, the horizon L is {L}")
    bad = [v for v in arr if not (np.isfinite(v) and 0.0 < v < 1.0)]
    if bad:
        raise ModelError(f"{where}.p: {bad[0]:g} outside the open interval (0, 1)")
    if drift is None:
        return OperatorTruth(arr.copy())
    if not isinstance(drift, str):
        raise ModelError(f"{where}.drift: must be a string such as \"linear:0.3:500\"")
    try:
        return OperatorTruth(arr.copy(), OperatorTruth.parse_drift(drift))
    except ValueError as exc:
        raise ModelError(f"{where}.drift: {exc}") from None


def episode_x1(mean: np.ndarray, cov: np.ndarray, seed: int, episode: int) -> np.ndarray:
    """x_1 of one live episode, from the task's N(x1_mean, x1_cov) (the arbiter resets the
    simulated vehicle to it; the demo's offline column replays the same draws): drawn from
    ``default_rng([seed, episode])`` so that it does not depend on how many episodes run."""
    rng = np.random.default_rng([int(seed), int(episode)])
    return rng.multivariate_normal(np.asarray(mean, float), np.asarray(cov, float), method="cholesky")


def loads(label: str, text: str) -> Scenario:
    """A scenario from its TOML text (``label`` names it in errors)."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ModelError(f"{label}: invalid TOML: {exc}") from None
    try:
        return from_dict(doc, label)
    except ModelError as exc:
        raise ModelError(f"{label}: {exc}") from None


def from_dict(doc: dict, label: str = "<dict>") -> Scenario:
    """Build a :class:`Scenario` from a parsed TOML document."""
    unknown = sorted(set(doc) - MODEL_KEYS - META_KEYS)
    if unknown:
        raise ModelError(f"unknown key(s) {', '.join(unknown)} (allowed: {', '.join(sorted(MODEL_KEYS | META_KEYS))})")
    for key in ("E", "B", "C", "H", "A", "G_H", "G_A", "p"):
        if key not in doc:
            raise ModelError(f"{key}: missing")
    has_gains = "K" in doc or "W" in doc
    has_weights = any(k in doc for k in ("Q_H", "R_H", "Q_A", "R_A"))
    if has_gains and has_weights:
        raise ModelError("give either the gains K, W or the LQR weights Q_H, R_H, Q_A, R_A, not both")
    if not has_gains and not has_weights:
        raise ModelError("K, W: missing (or give Q_H, R_H, Q_A, R_A to compute them by LQR)")
    needed = ("K", "W") if has_gains else ("Q_H", "R_H", "Q_A", "R_A")
    for key in needed:
        if key not in doc:
            raise ModelError(f"{key}: missing")

    p = doc["p"]
    horizon = doc.get("horizon")
    if isinstance(p, bool) or not isinstance(p, (int, float, list)):
        raise ModelError("p: must be a number or a list of numbers")
    L = len(p) if isinstance(p, list) else (horizon if isinstance(horizon, int) else None)
    if L is None:
        raise ModelError("p: a single number needs 'horizon' (the number of steps L), an integer")
    E = _as_steps("E", doc["E"], L, 2)
    n = E.shape[-1]

    def matrix(key):
        value = doc[key]
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if key in _SQUARE_N:
                return float(value) * np.eye(n)
            if key in ("R_H", "R_A"):
                m = (doc["B"] if key == "R_H" else doc["C"])
                m = np.asarray(m, dtype=float).shape[-1]
                return float(value) * np.eye(m)
        return value

    if has_gains:
        K, W = doc["K"], doc["W"]
    else:
        B = _as_steps("B", doc["B"], L, 2)
        C = _as_steps("C", doc["C"], L, 2)
        Q_H, R_H = _as_steps("Q_H", matrix("Q_H"), L, 2), _as_steps("R_H", matrix("R_H"), L, 2)
        Q_A, R_A = _as_steps("Q_A", matrix("Q_A"), L, 2), _as_steps("R_A", matrix("R_A"), L, 2)
        for key, M in (("Q_H", Q_H), ("Q_A", Q_A), ("R_H", R_H), ("R_A", R_A)):
            _check_cost(key, M)
        K = lqr.gains(E, B, Q_H, R_H, "Q_H/R_H")
        W = lqr.gains(E, C, Q_A, R_A, "Q_A/R_A")

    model = TeamModel.from_arrays(
        E=E, B=doc["B"], C=doc["C"], K=K, W=W, G_H=matrix("G_H"), G_A=matrix("G_A"),
        H=matrix("H"), A=matrix("A"), p=p, horizon=horizon,
        G_H_terminal=matrix("G_H_terminal") if "G_H_terminal" in doc else None,
        G_A_terminal=matrix("G_A_terminal") if "G_A_terminal" in doc else None)

    task = doc.get("task", {})
    if not isinstance(task, dict):
        raise ModelError("task: must be a table")
    unknown = sorted(set(task) - TASK_KEYS)
    if unknown:
        raise ModelError(f"task: unknown key(s) {', '.join(unknown)} (allowed: {', '.join(sorted(TASK_KEYS))})")
    x1_mean = _as_steps("task.x1_mean", task.get("x1_mean", np.ones(n)), 1, 1)[0]
    x1_cov = _as_steps("task.x1_cov", task.get("x1_cov", np.eye(n)), 1, 2)[0]
    if x1_mean.shape != (n,):
        raise ModelError(f"task.x1_mean: expected {n} values, got {x1_mean.shape[0]}")
    if x1_cov.shape != (n, n):
        raise ModelError(f"task.x1_cov: expected {n}x{n}, got {x1_cov.shape}")
    _check_cost("task.x1_cov", x1_cov)
    target = task.get("target_altitude", 0.0)
    if isinstance(target, bool) or not isinstance(target, (int, float)) or not np.isfinite(target):
        raise ModelError("task.target_altitude: must be a finite number")
    dt = doc.get("dt")
    if dt is not None and (isinstance(dt, bool) or not isinstance(dt, (int, float)) or not dt > 0
                           or not np.isfinite(dt)):
        raise ModelError(f"dt: must be a positive number, got {dt!r}")
    operator = doc.get("operator")
    if operator is not None:
        if not isinstance(operator, dict):
            raise ModelError("operator: must be a table")
        unknown = sorted(set(operator) - OPERATOR_KEYS)
        if unknown:
            raise ModelError(f"operator: unknown key(s) {', '.join(unknown)} (allowed: {', '.join(sorted(OPERATOR_KEYS))})")
        if "p" not in operator:
            raise ModelError("operator.p: missing (the operator's true propensity)")
        operator = operator_truth(operator["p"], operator.get("drift"), model.L)
    name = doc.get("name", PurePath(label).stem)
    if not isinstance(name, str):
        raise ModelError("name: must be a string")
    return Scenario(name=name, model=model, dt=None if dt is None else float(dt),
                    description=str(doc.get("description", "")), x1_mean=x1_mean, x1_cov=x1_cov,
                    target_altitude=float(target), source=label, operator=operator)
