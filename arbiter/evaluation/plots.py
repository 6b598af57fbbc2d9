"""The paper's two figures as PNG: the policy timeline per authority (Fig. 1) and the mean
cost-to-go over k with its 25-75 % band (Fig. 2)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..flipteam.regime import Regime
from ..flipteam.recursion import Schedule
from .montecarlo import Trajectories

COLOURS = {"retain": "#4c72b0", "override": "#dd8452", "handoff": "#c44e52"}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def policy_timeline(schedule: Schedule, optimal: Trajectories | None, path: Path) -> None:
    """Fig. 1: Theorem 1's regime at each k, top alpha = H, bottom alpha = A; with the share of
    Monte Carlo trajectories in which the exact optimum chose each regime (where given)."""
    plt = _pyplot()
    L = len(schedule.regime_H)
    k = np.arange(1, L + 1)
    fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for ax, alpha, regimes in ((axes[0], "H", schedule.regime_H), (axes[1], "A", schedule.regime_A)):
        for regime in Regime:
            sel = np.array([r == regime for r in regimes])
            ax.scatter(k[sel], np.full(sel.sum(), 1.08), marker="s", s=40, color=COLOURS[regime.label],
                       label=f"Theorem 1: {regime}")
        if optimal is not None:
            in_alpha = optimal.is_H[:, :L] == (alpha == "H")
            bottom = np.zeros(L)
            for regime in Regime:
                share = ((optimal.codes == regime) & in_alpha).sum(0) / np.maximum(in_alpha.sum(0), 1)
                ax.bar(k, share, bottom=bottom, color=COLOURS[regime.label], alpha=0.45, width=0.8,
                       label=f"exact optimum: {regime}")
                bottom += share
        ax.set_ylim(0, 1.15)
        ax.set_ylabel(f"alpha_k = {alpha}\nshare of trajectories")
    axes[0].set_title("Switching policy conditioned on the authority (squares: Theorem 1)")
    axes[1].set_xlabel("k")
    handles, labels = axes[1].get_legend_handles_labels()
    uniq = dict(zip(labels, handles))
    fig.legend(uniq.values(), uniq.keys(), loc="lower center", ncol=3, fontsize=7)
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def cost_to_go(results: dict[str, Trajectories], path: Path) -> None:
    """Fig. 2: mean cost-to-go J-bar over k, with the 25th-75th percentile band."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name, t in results.items():
        ctg = t.cost_to_go()
        k = np.arange(1, ctg.shape[1] + 1)
        line, = ax.plot(k, ctg.mean(0), label=f"{name} ({t.cost.mean():.1f})")
        ax.fill_between(k, np.percentile(ctg, 25, axis=0), np.percentile(ctg, 75, axis=0),
                        color=line.get_color(), alpha=0.12)
    ax.set_xlabel("k")
    ax.set_ylabel("mean cost-to-go")
    ax.set_title("Mean cost-to-go (band: 25-75 %)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
