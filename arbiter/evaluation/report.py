"""Tables and JSON of an evaluation, with the paper's Table I beside."""

from __future__ import annotations

from .montecarlo import Trajectories
from .paper import TABLE_I


def metrics_json(results: dict[str, Trajectories], exact: dict[str, float] | None = None) -> dict:
    out = {"strategies": {name: t.metrics() for name, t in results.items()}}
    for name, value in (exact or {}).items():
        out["strategies"][name]["cost_exact"] = value
    return out


def table(results: dict[str, Trajectories], exact: dict[str, float], conditions: str) -> str:
    """A text table: our Monte Carlo, the exact expectation where one exists, the paper."""
    head = (f"{'strategy':<22} {'J mean':>8} {'J p25':>7} {'J p75':>7} {'E[J] exact':>10} {'switches':>8} "
            f"{'% human':>7} | {'paper J':>7} {'sw.':>5} {'% H':>4}")
    lines = [conditions, head, "-" * len(head)]
    for name, t in results.items():
        m = t.metrics()
        ex = f"{exact[name]:10.2f}" if name in exact else f"{'':>10}"
        paper = TABLE_I.get(name)
        ref = (f"{paper['cost']:7.1f} {paper['switches']:5.2f} {paper['human'] * 100:3.0f}%" if paper
               else f"{'':>7} {'':>5} {'':>4}")
        lines.append(f"{name:<22} {m['cost_mean']:8.2f} {m['cost_p25']:7.2f} {m['cost_p75']:7.2f} {ex} "
                     f"{m['switches_mean']:8.2f} {m['human_fraction'] * 100:6.1f}% | {ref}")
    lines.append("paper: Table I of the Flip-Team paper (its Flip-Team row is Theorem 1's policy); "
                 "see docs/evaluation.md for what matches and why.")
    return "\n".join(lines)
