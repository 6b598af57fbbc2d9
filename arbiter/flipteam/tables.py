"""What a solve produced, as plain data (nested lists of floats and ints), and back.

A recording carries the tables its decisions were taken with (docs/arbiter.md, "Replay on any
machine"): the model with its LQR gains, the policy's forms, Theorem 2's thresholds, the
learner's grid. Solving them again elsewhere gives other last bits (BLAS, LAPACK, the C
library's exp and log differ between machines and builds), so replay reads them instead, and
:func:`differences` says by how much a fresh solve on the replaying machine differs.

Each ``*_data`` function gives JSON-ready data; the matching ``*_of`` rebuilds the object from
it. Floats survive JSON exactly (shortest round-trip repr), so the object rebuilt from its own
data decides exactly as the one rebuilt from a recording: the live service decides with the
rebuilt one too.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field

import numpy as np

from .model import TeamModel
from .policy import OptimalPolicy, Policy, StatePolicy, TablePolicy, TheoremPolicy

MODEL_FIELDS = ("E", "B", "C", "K", "W", "G_H", "G_A", "G_H_terminal", "G_A_terminal", "H", "A", "p")


def model_data(model: TeamModel) -> dict:
    """The model's arrays (eq. 1's E, B, C, the gains K, W of eq. 9, the costs of eq. 5, p)."""
    return {name: getattr(model, name).tolist() for name in MODEL_FIELDS}


def model_of(data: dict) -> TeamModel:
    return TeamModel(*(np.array(data[name], dtype=float) for name in MODEL_FIELDS))


_TABLE_KINDS = {"flipteam-state": StatePolicy, "flipteam-optimal": OptimalPolicy}


def policy_data(policy: Policy) -> dict:
    """A live policy (theorem, state, optimal) as the numbers it decides with."""
    if isinstance(policy, TheoremPolicy):
        regime_H, regime_A = policy.regimes
        return {"kind": policy.name, "regime_H": regime_H, "regime_A": regime_A}
    if isinstance(policy, TablePolicy):
        forms, split = policy.forms
        return {"kind": policy.name, "split": split, "forms": [f.tolist() for f in forms]}
    raise TypeError(f"not a live policy: {policy.name}")


def policy_of(model: TeamModel, data: dict) -> Policy:
    kind = data["kind"]
    if kind == TheoremPolicy.name:
        return TheoremPolicy.restored(data["regime_H"], data["regime_A"])
    return _TABLE_KINDS[kind].restored(model, [np.array(f, dtype=float) for f in data["forms"]], data["split"])


# -- how far a fresh solve is from the recorded one ---------------------------------------------

def _ordered(x: float) -> int:
    """The float's bits as an integer that orders like the floats (the ulps between two floats
    are the difference of theirs)."""
    i = struct.unpack("<q", struct.pack("<d", x))[0]
    return i if i >= 0 else -(i & 0x7FFFFFFFFFFFFFFF)


@dataclass
class Difference:
    """The numbers of one kind of table compared: how many, how many differ, the largest
    difference in ulps and relative terms; ``structure``: where the two differ in shape, in an
    integer (a regime, a count of pieces) or a string, which no rounding explains."""

    numbers: int = 0
    differing: int = 0
    max_ulps: int = 0
    max_relative: float = 0.0
    structure: list[str] = field(default_factory=list)

    def add(self, recorded, fresh, where: str = "") -> None:
        if isinstance(recorded, bool) or isinstance(fresh, bool) or isinstance(recorded, (int, str)) \
                or recorded is None:
            if recorded != fresh and len(self.structure) < 3:
                self.structure.append(f"{where or 'value'}: recorded {recorded!r}, fresh {fresh!r}")
            return
        if isinstance(recorded, float):
            if not isinstance(fresh, (float, int)):
                self.add("float", type(fresh).__name__, where)
                return
            fresh = float(fresh)
            self.numbers += 1
            if recorded != fresh and not (math.isnan(recorded) and math.isnan(fresh)):
                self.differing += 1
                self.max_ulps = max(self.max_ulps, abs(_ordered(recorded) - _ordered(fresh)))
                scale = max(abs(recorded), abs(fresh))
                self.max_relative = max(self.max_relative, abs(recorded - fresh) / scale)
            return
        if isinstance(recorded, dict):
            if not isinstance(fresh, dict) or recorded.keys() != fresh.keys():
                self.add("a table", "another table", where)
                return
            for key in recorded:
                self.add(recorded[key], fresh[key], f"{where}.{key}" if where else key)
            return
        if not isinstance(fresh, list) or len(recorded) != len(fresh):
            self.add(f"{len(recorded)} entries", f"{len(fresh) if isinstance(fresh, list) else 'none'}", where)
            return
        for i, (r, f) in enumerate(zip(recorded, fresh)):
            self.add(r, f, f"{where}[{i}]")

    def text(self) -> str:
        if self.structure:
            return "differ in structure: " + "; ".join(self.structure)
        if not self.differing:
            return f"identical ({self.numbers} numbers)"
        return (f"{self.differing} of {self.numbers} numbers differ, by at most {self.max_ulps} ulps "
                f"(relative {self.max_relative:.1e})")


def differences(recorded, fresh) -> Difference:
    """How a fresh solve's data differs from the recorded data (see :class:`Difference`)."""
    d = Difference()
    d.add(recorded, fresh)
    return d


# -- the learner's grid and Theorem 2's thresholds ----------------------------------------------

def grid_data(grid) -> dict:
    """A solved :class:`.learner.PolicyGrid`: its thetas, odds bounds, each point's profile p
    (the belief shifted in log-odds: exp and log) and policy."""
    return {"thetas": grid.thetas.tolist(), "clip": grid.clip, "odds_bounds": list(grid.odds_bounds),
            "p": [m.p.tolist() for m in grid.models], "policies": [policy_data(grid.policy(i)) for i in range(len(grid))]}


def grid_of(model: TeamModel, data: dict):
    from .learner import PolicyGrid

    models = [model.with_p(p) for p in data["p"]]
    policies = [policy_of(m, d) for m, d in zip(models, data["policies"])]
    return PolicyGrid.restored(model, data["thetas"], data["p"], data["odds_bounds"], policies, data["clip"])


def thresholds_data(model: TeamModel) -> dict:
    """Theorem 2's p_lower_k and p_upper_k (eq. 21: generalised eigenvalues, LAPACK)."""
    from .threshold import thresholds

    p_lower, p_upper = thresholds(model)
    return {"p_lower": p_lower.tolist(), "p_upper": p_upper.tolist()}


def thresholds_of(data: dict) -> tuple[np.ndarray, np.ndarray]:
    return np.array(data["p_lower"], dtype=float), np.array(data["p_upper"], dtype=float)
