"""``flipteam demo --vehicles N --people 1 --person aware|blind``: one person for a fleet, live beside
offline, fleet-episode by fleet-episode (issue 26, "live equals offline").

Live: N lockstep plants, one arbiter process serving them (``--fleet N --board N --person RULE``: each
step decided on the fleet's lockstep board, :mod:`arbiter.core.board`) and the lockstep simulated
person (``flipteam operator --fleet N --people 1 --lockstep``), all through Zenoh on loopback.
Offline: :func:`arbiter.evaluation.fleet.simulate_fleet_loop` of the same rule on the same draws:
vehicle j (0-based) of fleet-episode t starts from the arbiter's reset draw ``episode_x1(..., seed + j,
t)`` and its override at step k is exercised iff the person's draw ``override_uniform(seed + j, t, k)``
is below p_k: the numbers the live processes draw, as the single-vehicle demo's offline column.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .processes import Child, free_endpoint, free_ports, run_until_done

RULES = ("aware", "blind")


def live_draws(scenario, N: int, episodes: int, seed: int):
    """The live fleet's draws as :class:`arbiter.evaluation.montecarlo.Draws` of ``episodes`` N rows
    (vehicle j of episode t is row t N + j, as :func:`arbiter.evaluation.fleet.fleet_draws`)."""
    from ..evaluation.montecarlo import Draws
    from ..flipteam.operator_truth import override_uniform
    from ..flipteam.scenario import episode_x1

    L = scenario.model.L
    rows = [(t, j) for t in range(1, episodes + 1) for j in range(N)]
    x1 = np.array([episode_x1(scenario.x1_mean, scenario.x1_cov, seed + j, t) for t, j in rows])
    U = np.array([[override_uniform(seed + j, t, k) for k in range(1, L + 1)] for t, j in rows])
    return Draws(x1, U)


def run_fleet(N: int, episodes: int, scenario: str, seed: int, rule: str, switch_time: float, policy: str,
              record: Path, progress=None, timeout: float | None = None) -> list[list]:
    """The live fleet: its processes started, run to the end, stopped; per vehicle (v1..vN), its
    episodes' summaries (:class:`arbiter.wire.protocol.Episode`) from the arbiter's recordings."""
    from ..core.events import Publish
    from ..io.recording import read
    from ..wire import protocol as P

    base = free_ports(N)  # N consecutive free UDP ports
    endpoint = free_endpoint()
    done = [0]

    def on_line(line: str) -> None:
        if ": episode " in line and progress is not None:
            done[0] += 1
            if done[0] % N == 0:
                progress(rule, done[0] // N, episodes)

    switch = ("--switch-time", repr(switch_time))
    children: list[Child] = []
    try:
        arbiter = Child("arbiter", ["arbiter", "--fleet", str(N), "--board", str(N), "--person", rule, *switch,
                                    "--policy", policy, "--scenario", scenario, "--mavlink", f"udpin:127.0.0.1:{base}",
                                    "--listen", endpoint, "--episodes", str(episodes), "--reset-vehicle", "--seed",
                                    str(seed), "--await-operator", "20", "--operator-timeout", "2",
                                    "--record", str(record)], on_line)
        children.append(arbiter)
        children.append(Child("person", ["operator", "--fleet", str(N), "--people", "1", "--lockstep", *switch,
                                         "--scenario", scenario, "--connect", endpoint, "--seed", str(seed), "--quiet"]))
        children += [Child(f"plant{i + 1}", ["plant", "--scenario", scenario, "--mavlink", f"udpout:127.0.0.1:{base + i}",
                                             "--clock", "lockstep", "--setpoint-timeout", "5", "--quiet"])
                     for i in range(N)]
        limit = timeout if timeout is not None else 120.0 + episodes * N * 1.0
        run_until_done(arbiter, children[1:], limit, "live fleet")
    finally:
        for c in reversed(children):
            c.stop()
    out = []
    for i in range(1, N + 1):
        _, records, _ = read(record / f"v{i}")
        out.append([P.decode(a.payload) for r in records for a in r.actions
                    if isinstance(a, Publish) and a.key == f"flipteam/v{i}/episode"])
    return out


def compare_fleet(live: list[list], scenario, seed: int, rule: str, switch_time: float, policy: str) -> dict:
    """Per fleet-episode: the live J (per vehicle and the fleet's mean) beside the offline one on the
    same draws, the switches, the contention and the most vehicles under H at any step."""
    from ..evaluation.fleet import simulate_fleet_loop
    from ..flipteam.person import switch_steps
    from ..flipteam.strategies import make_policy

    N, episodes = len(live), min(len(eps) for eps in live)
    m = scenario.model
    off = simulate_fleet_loop(m, make_policy(policy, m), live_draws(scenario, N, episodes, seed), N, rule,
                              switch_steps(switch_time, scenario.dt))
    rows = []
    for t in range(episodes):
        es = [live[j][t] for j in range(N)]
        J = [e.J for e in es]
        rows.append({"episode": t + 1, "live_J": J, "offline_J": off.cost[t].tolist(),
                     "max_abs_dJ": float(max(abs(a - b) for a, b in zip(J, off.cost[t]))),
                     "live_switches": [e.switches for e in es], "offline_switches": off.switches[t].astype(int).tolist(),
                     "live_contention": [e.contention if isinstance(e.contention, int) else None for e in es],
                     "offline_contention": off.contention[t].astype(int).tolist(),
                     "live_human": [e.human_fraction for e in es], "offline_human": off.human[t].tolist(),
                     "offline_H_count": int(off.H_count[t].max()), "failsafes": sum(e.failsafes for e in es)})
    return {"person": rule, "vehicles": N, "episodes": episodes, "seed": seed, "switch_time": switch_time,
            "policy": policy, "max_abs_dJ": max(r["max_abs_dJ"] for r in rows), "fleet_episodes": rows}


def fleet_table(result: dict) -> str:
    lines = [f"one person, {result['vehicles']} vehicles, rule {result['person']}, policy {result['policy']}, "
             f"switch {result['switch_time']:g} s, seed {result['seed']}: live (lockstep board, Zenoh) beside offline "
             f"(simulate_fleet_loop on the same x_1 and override draws)"]
    head = (f"{'episode':>7} {'live J':>9} {'offline J':>9} {'max|dJ|':>8} {'switches live/off':>19} "
            f"{'contention live/off':>21} {'failsafes':>9}")
    lines += [head, "-" * len(head)]
    for r in result["fleet_episodes"]:
        lines.append(f"{r['episode']:>7} {np.mean(r['live_J']):>9.3f} {np.mean(r['offline_J']):>9.3f} "
                     f"{r['max_abs_dJ']:>8.1e} {sum(r['live_switches']):>9}/{sum(r['offline_switches']):<9} "
                     f"{sum(c or 0 for c in r['live_contention']):>10}/{sum(r['offline_contention']):<10} "
                     f"{r['failsafes']:>9}")
    lines.append(f"J: the fleet's mean per vehicle-episode; max|dJ| over the vehicles; max over all "
                 f"{result['episodes']} fleet-episodes {result['max_abs_dJ']:.1e}")
    return "\n".join(lines)
