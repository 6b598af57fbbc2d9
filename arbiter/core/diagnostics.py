"""The 1 Hz diagnostics of the arbiter: sources fresh or stale, the selection, refusals, p_hat,
counters. A view of the core's state, published as :class:`arbiter.wire.protocol.Diagnostics`."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from .sources import freshness

if TYPE_CHECKING:
    from .arbitration import Arbiter


def diagnostics(core: "Arbiter", now: float) -> dict[str, Any]:
    c = core.config
    k = min(max(core.k, 1), core.L)
    p_lower, p_upper = core.propensity.bounds(k)
    telemetry = "lost" if core.phase == "lost" else freshness(core.clock.t_heard, c.telemetry_timeout, now)
    return {
        "phase": core.phase, "episode": core.episode, "k": core.k,
        "authority": "H" if core.is_H else "A", "selected": core.cycle.selected,
        "sources": {"operator": core.sources.operator.status(now), "autonomy": core.sources.autonomy.status(now),
                    "telemetry": telemetry},
        "vehicle_mode": core.vehicle_mode,
        "policy": c.policy + (" (adaptive)" if c.adaptive else ""),
        "p_hat": core.propensity.p_hat, "p_lower": p_lower, "p_upper": p_upper, "rule": core.propensity.rule(k),
        "refused": {**{f"zenoh/{r}": n for r, n in core.inbox.refusals.items() if n}, **core.refused},
        "accepted": core.inbox.accepted, "counters": dict(core.counters), "failsafes": core.failsafes,
        "episodes_done": core.episodes_done, "shell": core.shell_stats,
        # Only once there is one: the diagnostics of a run without releases keep their bytes, so
        # earlier recordings replay identically.
        **({"releases": core.cycle.releases} if core.cycle.releases else {}),
    }
