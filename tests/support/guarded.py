"""A numpy that refuses what is not the same on every machine, for the core's step path.

docs/arbiter.md ("Replay on any machine"): the tables a decision reads (and the draws) are
computed once and recorded; everything else the core computes is IEEE 754 arithmetic in a
stated order, so it gives the same bits on every CPU, BLAS kernel and numpy. What breaks that is
a matrix product or a dot (BLAS: SIMD width, FMA and the order of the sum vary by kernel), a
reduction (numpy's pairwise sum, its blocking by version), and a transcendental function (the C
library's or numpy's own SIMD exp and log differ in the last bit).

:func:`guard` makes every ``np`` of the modules under ``arbiter.core`` and ``arbiter.flipteam``
a namespace whose array constructors (while the core runs) return :class:`Guarded` arrays and whose products,
reductions, ``linalg`` and transcendental functions raise :class:`MachineDependent`; a
:class:`Guarded` array refuses ``@``, ``.dot``, ``.sum`` and the like in the same way, and so does
every array computed from it. Plain floats (Python's ``+ - * /``, each rounded once) pass.

Three things run unguarded, on purpose: the computations the core asks for
(:class:`arbiter.core.computed.Computations`: the solves and draws that are recorded, so replay
does not redo them), the scenario file's checks, and :class:`TeamModel`'s (its eigenvalue test
that a cost is positive semi-definite: a refusal of bad input, not a number a decision reads).
"""

from __future__ import annotations

import contextlib
import importlib
import pkgutil
import types

import numpy as np

#: ufuncs whose last bit is the machine's: a BLAS product, and the C library's or SIMD maths.
BANNED_UFUNCS = {np.matmul, np.exp, np.log, np.power, np.sin, np.cos, np.tan, np.tanh, np.expm1, np.log1p,
                 np.exp2, np.log2, np.log10, np.arctan, np.arctan2, np.arcsin, np.arccos, np.sinh, np.cosh,
                 np.float_power, np.cbrt}
if hasattr(np, "vecdot"):  # numpy >= 2
    BANNED_UFUNCS.add(np.vecdot)
#: ufuncs whose reductions (``reduce``, ``accumulate``) sum in numpy's own order.
SUMMING = {np.add, np.subtract, np.multiply}
#: numpy functions of the same kinds (``np.NAME`` and ``__array_function__``).
BANNED_FUNCTIONS = {"dot", "vdot", "inner", "outer", "einsum", "tensordot", "matmul", "kron", "sum", "mean",
                    "prod", "cumsum", "cumprod", "trace", "average", "std", "var", "nansum", "nanmean",
                    "exp", "log", "power", "polyval", "convolve", "correlate", "interp"}
CONSTRUCTORS = ("array", "asarray", "asanyarray", "ascontiguousarray", "zeros", "ones", "empty", "full",
                "zeros_like", "ones_like", "empty_like", "full_like", "stack", "concatenate", "vstack", "hstack",
                "column_stack", "eye", "identity", "diag", "atleast_1d", "atleast_2d", "where", "copy")


class MachineDependent(AssertionError):
    """The step's code used arithmetic whose bits depend on the machine."""


_state = {"in": 0, "off": 0, "arrays": 0}


def _on() -> bool:
    return _state["in"] > 0 and _state["off"] == 0


@contextlib.contextmanager
def guarded():
    _state["in"] += 1
    try:
        yield
    finally:
        _state["in"] -= 1


@contextlib.contextmanager
def unguarded():
    _state["off"] += 1
    try:
        yield
    finally:
        _state["off"] -= 1


def _plain(x):
    return x.view(np.ndarray) if isinstance(x, Guarded) else x


def _wrapped(r):
    if isinstance(r, np.ndarray) and not isinstance(r, Guarded):
        return r.view(Guarded)
    if isinstance(r, tuple):
        return tuple(_wrapped(x) for x in r)
    return r


class Guarded(np.ndarray):
    """An array that refuses machine-dependent arithmetic on itself and on what comes of it."""

    def __array_ufunc__(self, ufunc, method, *inputs, **kwargs):
        if _on() and (ufunc in BANNED_UFUNCS or (method in ("reduce", "accumulate", "reduceat") and ufunc in SUMMING)):
            raise MachineDependent(f"np.{ufunc.__name__}.{method} on the step's path")
        _state["arrays"] += 1
        if "out" in kwargs:
            kwargs["out"] = tuple(_plain(o) for o in kwargs["out"])
        return _wrapped(getattr(ufunc, method)(*(_plain(i) for i in inputs), **kwargs))

    def __array_function__(self, func, types_, args, kwargs):
        if _on() and func.__name__ in BANNED_FUNCTIONS:
            raise MachineDependent(f"np.{func.__name__} on the step's path")
        return super().__array_function__(func, types_, args, kwargs)

    def dot(self, *args, **kwargs):
        if _on():
            raise MachineDependent("ndarray.dot on the step's path")
        return _plain(self).dot(*args, **kwargs)


def _namespace() -> types.ModuleType:
    ns = types.ModuleType("numpy (guarded)")
    ns.__getattr__ = lambda name: getattr(np, name)

    def constructor(f):
        return lambda *a, **k: _wrapped(f(*a, **k)) if _on() else f(*a, **k)

    def refused(name):
        def f(*a, **k):
            if _on():
                raise MachineDependent(f"np.{name} on the step's path")
            return getattr(np, name)(*a, **k)
        return f

    for name in CONSTRUCTORS:
        setattr(ns, name, constructor(getattr(np, name)))
    for name in BANNED_FUNCTIONS:
        if hasattr(np, name):
            setattr(ns, name, refused(name))

    class Linalg:
        def __getattr__(self, name):
            if _on():
                raise MachineDependent(f"np.linalg.{name} on the step's path")
            return getattr(np.linalg, name)

    ns.linalg = Linalg()
    return ns


def _run(monkeypatch, owner, name, context) -> None:
    f = getattr(owner, name)

    def g(*a, **k):
        with context():
            return f(*a, **k)

    monkeypatch.setattr(owner, name, g)


def guard(monkeypatch) -> dict:
    """Guard ``arbiter.core`` and ``arbiter.flipteam`` (see the module docstring) while the core
    (``Arbiter``) is built and handles events, until the test ends (the plant and the human of a
    test's loop are not the core: they are not guarded); returns the guard's state, whose ``arrays`` counts the guarded operations that passed."""
    import arbiter.core
    import arbiter.flipteam
    from arbiter.core.arbitration import Arbiter
    from arbiter.core.computed import Computations
    from arbiter.flipteam import scenario
    from arbiter.flipteam.model import TeamModel

    ns = _namespace()
    for pkg in (arbiter.core, arbiter.flipteam):
        for info in pkgutil.iter_modules(pkg.__path__):
            module = importlib.import_module(f"{pkg.__name__}.{info.name}")
            if getattr(module, "np", None) is np:
                monkeypatch.setattr(module, "np", ns)
    for name in ("__init__", "handle", "next_deadline"):  # the core's face: guarded while it runs
        _run(monkeypatch, Arbiter, name, guarded)
    _run(monkeypatch, scenario, "from_dict", unguarded)
    _run(monkeypatch, TeamModel, "__post_init__", unguarded)
    call = Computations.__call__

    def computations(self, kind, request, compute, build, *a, **k):
        def solve():
            with unguarded():
                return compute()
        return call(self, kind, request, solve, build, *a, **k)

    monkeypatch.setattr(Computations, "__call__", computations)
    _state["arrays"] = 0
    return _state
