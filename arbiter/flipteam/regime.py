"""The three regimes of a switching decision (Theorem 1, eqs. 15-18) and their action pairs.

One type for both the recursion (a regime per (k, alpha)) and the policies (a regime per state):
an :class:`enum.IntEnum`, so that a batch of decisions is an int8 array of codes indexing
:data:`PI_H` and :data:`PI_A`, while one regime prints as its name (``retain`` ...), as the wire
message (:class:`arbiter.wire.protocol.Decision`) and the reports spell it.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np


class Regime(IntEnum):
    """RETAIN (0, 0), OVERRIDE (1, 0), HANDOFF (1, 1): (pi_H, pi_A). Ties between regimes go to the
    lower code: no switch when nothing is gained."""

    RETAIN = 0
    OVERRIDE = 1
    HANDOFF = 2

    @property
    def label(self) -> str:
        """``retain``, ``override`` or ``handoff``: the name on the wire and in the reports."""
        return self.name.lower()

    def __str__(self) -> str:
        return self.label

    def __format__(self, spec: str) -> str:
        return format(self.label, spec)


#: pi_H and pi_A of each regime code (rows of the 2x2 tables: human; columns: autonomy).
PI_H = np.array([0, 1, 1], dtype=np.int8)
PI_A = np.array([0, 0, 1], dtype=np.int8)
