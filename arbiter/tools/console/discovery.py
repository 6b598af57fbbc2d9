"""``flipteam console --discover``: every vehicle of every arbiter the console's Zenoh session
reaches (issue 27 section 2: a fleet served by several processes behind a router).

Every arbiter declares ``flipteam/<vehicle>/arbiter/alive`` for each vehicle it serves, active or
standby (docs/wire.md). The console subscribes to the liveliness of ``flipteam/*/arbiter/alive``
with history (the tokens declared before it are seen too): a token that appears adds its vehicle
to the fleet view and the selector (:meth:`bridge.Console.add_vehicle`); one that goes marks the
vehicle gone, its row and what the pages hold of it kept; a token again marks it back.

:class:`Roster` is the rule, sans-I/O: the vehicle id of the key validated as the wire's
(``P.VEHICLE_RE``; a bad key is refused, counted, never shown), and at most :data:`MAX_VEHICLES`
vehicles (the wire's fleet cap: beyond it, refused and counted), gone ones included (their history
is kept). :class:`Discovery` is its I/O: the liveliness subscriber, and a thread of its own that
adds the vehicles (declaring a vehicle's subscribers is not done on the Zenoh thread that delivers
the token).
"""

from __future__ import annotations

import re
import threading

import zenoh

from arbiter.io.zenoh_session import on_zenoh_thread
from arbiter.wire import protocol as P

ALIVE = f"{P.PREFIX}/*/arbiter/alive"
MAX_VEHICLES = 1024  # the wire's fleet cap (a Person's fleet: 1..1024 vehicles)
REFUSALS = ("bad-key", "over-cap")


def fleet_key(vehicle: str):
    """The place of a discovered vehicle in the fleet: the ids' numbers as numbers (v2 before v10),
    so that the order does not depend on which arbiter's token came first."""
    return [(0, int(t), "") if t.isdigit() else (1, 0, t) for t in re.split(r"([0-9]+)", vehicle) if t]


def vehicle_of(key_expr: str) -> str | None:
    """The vehicle of an arbiter's liveliness key, or None when the key is not one (its vehicle id
    is not the wire's ``[A-Za-z0-9_-]{1,64}``)."""
    parts = key_expr.split("/")
    if (len(parts) == 4 and parts[0] == P.PREFIX and parts[2:] == ["arbiter", "alive"]
            and P.VEHICLE_RE.fullmatch(parts[1]) is not None):
        return parts[1]
    return None


class Roster:
    """The vehicles discovered (``alive[v]``: its arbiter's token is held) and the tokens refused."""

    def __init__(self, cap: int = MAX_VEHICLES):
        self.cap = cap
        self.alive: dict[str, bool] = {}
        self.refusals = dict.fromkeys(REFUSALS, 0)

    def seen(self, key_expr: str, alive: bool) -> tuple[str, str] | str | None:
        """A token appeared (``alive``) or went on ``key_expr``: ``("new" | "back" | "gone",
        vehicle)``, a refusal reason (counted), or None for nothing to do (a token going that was
        never admitted, a token already known)."""
        vehicle = vehicle_of(key_expr)
        known = self.alive.get(vehicle) if vehicle is not None else None
        if not alive:
            if not known:
                return None  # never admitted (a bad key, beyond the cap) or gone already
            self.alive[vehicle] = False
            return "gone", vehicle
        why = "bad-key" if vehicle is None else "over-cap" if known is None and len(self.alive) >= self.cap else None
        if why is not None:
            self.refusals[why] += 1
            return why
        if known:
            return None
        self.alive[vehicle] = True
        return ("back" if known is False else "new"), vehicle


class Discovery:
    """The liveliness subscriber of :data:`ALIVE` (history on) and the thread applying what it sees
    to ``console``: :meth:`bridge.Console.add_vehicle` and :meth:`bridge.Console.mark_gone`."""

    def __init__(self, console, cap: int = MAX_VEHICLES):
        self.console = console
        self.roster = Roster(cap)
        self._lock = threading.Lock()
        self._changes: dict[str, bool] = {}  # vehicle -> alive, not yet applied (bounded by the cap)
        self._wake = threading.Event()
        self._stop = False
        self._told: set[str] = set()
        self._sub = None
        self._thread = threading.Thread(target=self._run, name="console-discovery", daemon=True)

    def open(self, session: zenoh.Session) -> None:
        self._thread.start()
        self._sub = session.liveliness().declare_subscriber(ALIVE, on_zenoh_thread(self._on_token), history=True)

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
        self._stop = True
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)

    def _on_token(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._lock:
            out = self.roster.seen(key, sample.kind == zenoh.SampleKind.PUT)
            if isinstance(out, tuple):
                self._changes[out[1]] = out[0] != "gone"
                self._wake.set()
            elif out is not None and out not in self._told:  # once per reason: the counts say how often
                self._told.add(out)
                self.console.say(f"console: refused ({out}): the arbiter token {key!r}"
                                 + (" is not flipteam/<vehicle>/arbiter/alive with a vehicle id [A-Za-z0-9_-]{1,64}"
                                    if out == "bad-key" else f": {self.roster.cap} vehicles discovered already"))

    def _run(self) -> None:
        while True:
            self._wake.wait()
            with self._lock:
                self._wake.clear()
                changes, self._changes = self._changes, {}
            if self._stop:
                return
            for vehicle, alive in changes.items():
                try:
                    if vehicle not in self.console.lanes:
                        self.console.add_vehicle(vehicle)
                        self.console.say(f"console: discovered {vehicle} (its arbiter's token)")
                    self.console.mark_gone(vehicle, not alive)
                except Exception as exc:  # noqa: BLE001 - this thread serves every later token too: said, and on
                    self.console.say(f"console: discovery of {vehicle} failed: {type(exc).__name__}: {exc}")

    def status(self) -> dict:
        with self._lock:
            return {"vehicles": len(self.roster.alive), "gone": sorted(v for v, a in self.roster.alive.items() if not a),
                    "refused": {r: n for r, n in self.roster.refusals.items() if n}}
