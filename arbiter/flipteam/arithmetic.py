"""Arithmetic that gives the same bits on every machine, for what a recorded decision depends on.

A recording replays bit for bit only if every number the core computes comes out the same on
the replaying machine: another CPU, BLAS kernel or numpy version. IEEE 754's basic operations
(+, -, *, /, sqrt) are correctly rounded everywhere, so a fixed sequence of them on Python
floats is; what is not: numpy's matrix products and dot (BLAS: the kernel chosen for the CPU
sums in another order and may fuse a multiply and an add, FMA), numpy's reductions (SIMD
widths), Python's own ``sum`` of floats (compensated from Python 3.12 on, plain before), and the
C library's transcendental functions (exp, log, pow), which are not correctly rounded and differ
between libraries. These helpers are the core's products and sums in floats, in a stated order.
docs/arbiter.md, "Replay on any machine", says what is recorded instead where no such formula
will do (the solved tables, the learner's draws).
"""

from __future__ import annotations

import math


def dot(a, b) -> float:
    """``a_0 b_0 + a_1 b_1 + ...``, summed left to right from the first product."""
    total = None
    for x, y in zip(a, b):
        total = x * y if total is None else total + x * y
    return 0.0 if total is None else total


def matvec(M, x) -> list[float]:
    """``M x`` for nested rows ``M``: each entry :func:`dot` of a row with x."""
    return [dot(row, x) for row in M]


def total(values) -> float:
    """The correctly rounded sum (``math.fsum``): exact, whatever the order and the machine."""
    return math.fsum(values)


def mean(values) -> float:
    """:func:`total` over the count."""
    values = list(values)
    return math.fsum(values) / len(values)
