"""The 1 Hz diagnostics of the arbiter: sources fresh or stale, the selection, refusals, p_hat,
counters; published as :class:`arbiter.wire.protocol.Diagnostics` (docs/arbiter.md, "Diagnostics").

What is here is the format, not the reading: each part says its own status (the step cycle's
:class:`StepStatus`, the sources' ``status``, the inbox's refusals), the
:class:`arbiter.core.arbitration.Arbiter` fills a :class:`Snapshot` with them, and
:meth:`Snapshot.fields` lays the payload out, its keys in their order. This module imports no other
module of the core.
"""

from __future__ import annotations

from typing import Any, NamedTuple

#: The core's counters, in the diagnostics' order (each part counts its own: the Arbiter and the
#: step cycle).
COUNTERS = ("telemetry", "telemetry_repeats", "steps", "forwarded", "resent", "held", "clipped", "decisions",
            "alerts", "resets", "episodes_aborted")


def freshness(t_heard: float | None, timeout: float, now: float) -> str:
    """``never``, ``fresh`` (heard within ``timeout``) or ``stale``: a source in the diagnostics."""
    return "never" if t_heard is None else ("fresh" if now - t_heard <= timeout else "stale")


def snapshot(a, now: float, lost: bool) -> dict[str, Any]:
    """The diagnostics' fields of the :class:`arbiter.core.arbitration.Arbiter` ``a`` (``lost``: its telemetry)."""
    c, k, propensity = a.config, min(max(a.cycle.k, 1), a.L), a.propensity
    return Snapshot(
        phase=a.phase, step=a.cycle.status(), sources=a.sources.status(now),
        telemetry="lost" if lost else freshness(a.clock.t_heard, c.telemetry_timeout, now),
        vehicle_mode=a.offboard.vehicle_mode, policy=c.policy + (" (adaptive)" if c.adaptive else ""),
        p_hat=propensity.p_hat, bounds=propensity.bounds(k), rule=propensity.rule(k),
        zenoh_refused=a.inbox.refusals, accepted=a.inbox.accepted, refused=a.refused,
        counters=a.counters, shell=a.shell_stats).fields()


def counters(*parts: dict[str, int]) -> dict[str, int]:
    """The parts' counters (each counts its own names) as one, in the diagnostics' order."""
    merged: dict[str, int] = {}
    for part in parts:
        merged.update(part)
    return {name: merged[name] for name in COUNTERS}


class StepStatus(NamedTuple):
    """What the step cycle says of itself (:meth:`arbiter.core.step.StepCycle.status`)."""

    episode: int
    k: int
    authority: str  # alpha_k: H or A
    selected: str  # the source of the last setpoint: operator, autonomy, hold (none before one)
    failsafes: int  # over the run
    releases: int  # over the run
    episodes_done: int  # closed (an aborted episode is not)


class Snapshot(NamedTuple):
    """The arbiter's state at one time, as its parts give it (a tuple: a frozen dataclass of these
    fields took 4.4 us to build, a NamedTuple takes a fraction of it)."""

    phase: str
    step: StepStatus
    sources: dict[str, str]  # operator, autonomy (:meth:`arbiter.core.sources.Sources.status`)
    telemetry: str  # fresh, stale, never, or lost
    vehicle_mode: int | None
    policy: str
    p_hat: float | None
    bounds: tuple[float, float]  # (p_lower_k, p_upper_k) of Theorem 2
    rule: str
    zenoh_refused: dict[str, int]  # the inbox's refusals by reason (zero counts too)
    accepted: int  # by the inbox
    refused: dict[str, int]  # the core's own refusals, by "kind/reason"
    counters: dict[str, int]
    shell: dict[str, Any]  # the shell's own figures, from its last Tick

    def fields(self) -> dict[str, Any]:
        """The payload's fields, in their order: the recordings replay these bytes."""
        step = self.step
        return {
            "phase": self.phase, "episode": step.episode, "k": step.k,
            "authority": step.authority, "selected": step.selected,
            "sources": {**self.sources, "telemetry": self.telemetry},
            "vehicle_mode": self.vehicle_mode, "policy": self.policy,
            "p_hat": self.p_hat, "p_lower": self.bounds[0], "p_upper": self.bounds[1], "rule": self.rule,
            "refused": {**{f"zenoh/{r}": n for r, n in self.zenoh_refused.items() if n}, **self.refused},
            "accepted": self.accepted, "counters": dict(self.counters), "failsafes": step.failsafes,
            "episodes_done": step.episodes_done, "shell": self.shell,
            # Only once there is one: the diagnostics of a run without releases keep their bytes, so
            # earlier recordings replay identically.
            **({"releases": step.releases} if step.releases else {}),
        }
