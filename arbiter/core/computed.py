"""What the core's decisions depend on that no fixed formula gives alike on every machine.

A policy's tables (an LQR solve, Theorem 1, the exact optimum, Theorem 2's eigenvalues, the
learner's grid), and the learner's and the reset's draws (a Beta draw, a quantile, a normal
draw use the C library's log and exp) come out with other last bits under another BLAS kernel,
C library or numpy. So the core does not compute them itself: it asks a :class:`Computations`
for each, by ``kind`` and ``request`` (plain data that names what is wanted), and gets back the
result as plain data, which it turns into the object it uses. Everything else the core computes
is IEEE 754 arithmetic in a stated order (:mod:`arbiter.flipteam.arithmetic`).

* Live, :class:`Computations` computes each (or takes it from a fleet's shared memo, for the
  tables solved before the first event) and keeps a :class:`Computed` entry of it, which the
  recording stores: those of the core's construction in the header, those of an event in its
  record (docs/arbiter.md, "Replay on any machine").
* In replay, :class:`Recorded` answers from those entries, in the order the core asks, after
  checking that it asks for the same thing; and optionally computes each afresh on the
  replaying machine, to report how far the fresh result is from the recorded one (a note, never
  a failure: the decisions replay from the recorded numbers).

The live service decides with the object rebuilt from the plain data, not with the one solved:
the same numbers replay rebuilds (floats survive JSON exactly).
"""

from __future__ import annotations

from collections import deque
from typing import Any, Callable, TypeVar

import msgspec

from ..flipteam.tables import Difference, differences

T = TypeVar("T")

#: The kinds, and what each is (docs/arbiter.md names them too).
KINDS = {
    "model": "the team model with its LQR gains",
    "thresholds": "Theorem 2's p_lower_k, p_upper_k",
    "policy": "a policy's tables",
    "grid": "the learner's policy grid",
    "draw": "the learner's exploration draw",
    "x1": "an episode's x_1 for the vehicle's reset",
}


class Computed(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """One computation the core asked for: its kind, what was asked, and the result, as plain data."""

    kind: str
    request: Any
    result: Any


_encode = msgspec.json.Encoder().encode


class Unrecorded(Exception):
    """Replay: the core asked for a computation that the recording does not hold next."""


class Computations:
    """Live: computes what the core asks for and keeps an entry of each (see :meth:`take`).

    ``memo``: shared by the cores of a fleet, so that the tables solved before the first event
    (``shared=True``) are solved once for all of them; each core still keeps its own entry."""

    def __init__(self, memo: dict | None = None):
        self.memo = {} if memo is None else memo
        self.entries: list[Computed] = []

    def __call__(self, kind: str, request: Any, compute: Callable[[], Any], build: Callable[[Any], T],
                 shared: bool = False) -> T:
        """The object ``build(data)`` of the result ``data = compute()`` asked for as (kind, request)."""
        key = (kind, _encode(request)) if shared else None
        hit = self.memo.get(key) if shared else None
        if hit is None:
            data = msgspec.json.decode(_encode(compute()))  # plain data, as a recording gives it back
            hit = (data, build(data))
            if shared:
                self.memo[key] = hit
        self.entries.append(Computed(kind=kind, request=request, result=hit[0]))
        return hit[1]

    def take(self) -> list[Computed]:
        """The entries kept since the last call (the service writes them to the recording)."""
        entries, self.entries = self.entries, []
        return entries


class Recorded(Computations):
    """Replay: the recorded results, in the order the core asks for them. With ``fresh``, each is
    also computed again here and compared (:attr:`fresh`: a :class:`Difference` per kind)."""

    def __init__(self, fresh: bool = False):
        super().__init__()
        self.queue: deque[Computed] = deque()
        self.check_fresh = fresh
        self.fresh: dict[str, Difference] = {}
        self._built: dict = {}  # (kind, request) -> object: a grid is rebuilt once, not per vehicle

    def load(self, entries: list[Computed]) -> None:
        self.queue.extend(entries)

    def __call__(self, kind, request, compute, build, shared=False):
        if not self.queue:
            raise Unrecorded(f"the core asked for {KINDS.get(kind, kind)} ({kind}), which the recording "
                             f"does not hold here")
        entry = self.queue.popleft()
        asked = _encode(request)
        if entry.kind != kind or _encode(entry.request) != asked:
            raise Unrecorded(f"the core asked for {kind} {asked.decode()[:200]}; the recording holds "
                             f"{entry.kind} {_encode(entry.request).decode()[:200]} here")
        if self.check_fresh:
            fresh = msgspec.json.decode(_encode(compute()))
            d = differences(entry.result, fresh)
            total = self.fresh.setdefault(kind, Difference())
            total.numbers += d.numbers
            total.differing += d.differing
            total.max_ulps = max(total.max_ulps, d.max_ulps)
            total.max_relative = max(total.max_relative, d.max_relative)
            total.structure.extend(d.structure[: 3 - len(total.structure)])
        key = (kind, asked)
        if shared and key in self._built:
            return self._built[key]
        obj = build(entry.result)
        if shared:
            self._built[key] = obj
        return obj

    def left(self) -> int:
        """Entries not asked for (a recording that holds more than the core asked: a difference)."""
        return len(self.queue)
