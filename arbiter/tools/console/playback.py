"""``flipteam console --recording DIR``: a recorded run (:mod:`arbiter.io.recording`) in the live
views, with a timeline to scrub and play back. Read-only: no Zenoh session, nobody to fly.

What the page gets, per vehicle: every message the arbiter published on the keys the live console
shows (state, decision, alert, diagnostics, episode), stamped with the ``now`` of the event that
caused it, and for each forwarded setpoint who applied it and its value (the recording has the
actual u_k and source, where the live view derives autonomy's from the scenario's gain). DIR is
one vehicle's recording, or a fleet's (``DIR/v<i>/``, one per vehicle).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import msgspec

from arbiter.wire import protocol as P
from arbiter.core.events import Forward, Publish, Sample
from arbiter.io.recording import EVENTS, read

from .bridge import Page, Queries, checked
from .pilot import REFUSALS, Input

SHOWN = {"state", "decision", "alert", "diagnostics", "episode"}


def vehicles_of(directory: str | Path) -> dict[str, Path]:
    """The recordings under ``directory``: itself (one vehicle, named by its header), or its
    subdirectories holding one each (a fleet). Raises RecordingError (a ValueError) if none."""
    d = Path(directory)
    if (d / EVENTS).exists():
        header, _, _ = read(d)
        return {header.config.vehicle: d}
    found = {p.name: p for p in sorted(d.glob("*")) if (p / EVENTS).exists()} if d.is_dir() else {}
    if not found:
        read(d)  # the one-line RecordingError naming what is missing
    return found


def timeline(directory: Path) -> list[list[Any]]:
    """``[t, message]`` of the recording, in order: the published messages the views show, and
    ``applied`` for each setpoint forwarded (not the resends), ``answer`` for each intent received."""
    _, records, _ = read(directory)
    out: list[list[Any]] = []
    for r in records:
        t, ev = r.event.now, r.event
        if isinstance(ev, Sample) and ev.key.endswith("/operator/intent"):
            try:  # the operator's answers as received (a refused one is not shown)
                m = P.decode(ev.payload)
            except P.ProtocolError:
                m = None
            if isinstance(m, P.Intent):
                out.append([t, {"type": "answer", "episode": m.episode, "k": m.k, "intent": m.intent, "u": None}])
        for a in r.actions:
            if isinstance(a, Publish):
                parsed = P.parse_key(a.key)
                if parsed is None or parsed[1] not in SHOWN:
                    continue
                msg = P.decode(a.payload)
                out.append([t, {"type": parsed[1], "vehicle": parsed[0], "data": msgspec.to_builtins(msg)}])
            elif isinstance(a, Forward) and not a.resend:
                by = "H" if a.source == "operator" else "A"
                out.append([t, {"type": "applied", "episode": a.episode, "k": a.k, "by": by, "u": a.u[0],
                                "source": a.source}])
    return out


class _RecordedVehicle:
    def __init__(self, vehicle: str, directory: Path):
        self.vehicle, self.directory = vehicle, directory
        self.pilot = None
        self._text: str | None = None

    def text(self) -> str:
        """The recording message, built once (a recording does not change)."""
        if self._text is None:
            msg = {"type": "recording", "vehicle": self.vehicle, "timeline": timeline(self.directory)}
            self._text = json.dumps(msg, separators=(",", ":"))
        return self._text


class Playback:
    """The interface of :class:`.bridge.Console` that :mod:`.app` uses, over recordings."""

    def __init__(self, directory: str | Path, *, target: float, u_limit: float, L: int):
        self.lanes = {v: _RecordedVehicle(v, p) for v, p in vehicles_of(directory).items()}
        self.vehicles = list(self.lanes)
        self.target, self.u_limit, self.L = float(target), float(u_limit), L
        self.refused: dict[str, int] = {r: 0 for r in REFUSALS}
        self.counters = {"pages": 0, "selections": 0}
        self.pages: set[Page] = set()
        self.queries = Queries()
        self.loop = None

    def open(self) -> None:
        for lane in self.lanes.values():
            lane.text()  # read now: a bad recording is an error at start, not on the page

    def close(self) -> None:
        pass

    def other_operator(self, vehicle: str) -> bool:
        return False

    def refuse(self, reason: str) -> None:
        self.refused[reason] += 1

    def _show(self, page: Page, vehicle: str) -> None:
        page.lane, page.role = self.lanes[vehicle], "playback"
        page.queue.append(json.dumps({"type": "hello", "vehicle": vehicle, "vehicles": self.vehicles,
                                      "role": "playback", "why": "playback of a recording: read-only",
                                      "u_limit": self.u_limit, "target": self.target, "L": self.L}))
        page.queue.append(page.lane.text())
        page.ready.set()

    def join(self, ws, vehicle: str, other_operator: bool) -> Page:
        self.counters["pages"] += 1
        page = Page(ws, self.lanes[vehicle])
        self.pages.add(page)
        self._show(page, vehicle)
        return page

    def select(self, page: Page, vehicle: str, other_operator: bool) -> None:
        self.counters["selections"] += 1
        self._show(page, vehicle)

    def leave(self, page: Page) -> None:
        self.pages.discard(page)

    def receive(self, page: Page, raw) -> str | None:
        msg = checked(self, page, raw)
        if isinstance(msg, Input):
            self.refuse("read-only")
            return None
        return msg

    def watch(self, stop, period: float = 0.02) -> None:
        stop.wait()

    def status(self) -> dict[str, Any]:
        return {"recording": {v: str(lane.directory) for v, lane in self.lanes.items()},
                "refused": dict(self.refused), "counters": dict(self.counters), "pages": len(self.pages)}
