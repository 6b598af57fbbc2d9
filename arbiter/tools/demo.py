"""``flipteam demo``: the whole system on this machine, then the live table beside the offline one.

For each policy it starts three processes on loopback: the vehicle (plant_sim, lockstep unless
``--realtime``), the arbiter (embedded Zenoh, listening) and the simulated operator (connecting),
runs ``--episodes`` of the scenario, stops everything (no orphan: children also get SIGTERM if
the demo dies) and reads the arbiter's recording. The offline columns are the vectorised Monte
Carlo of the same policy on the same random inputs (x_1 of each episode and the operator's
uniforms: the live run's "seed") and on 10^4 fresh trajectories.
"""

from __future__ import annotations

import argparse
import signal
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..flipteam.names import LivePolicy
from ..io.cli import ConfigError, OneLineParser, non_negative_int, run_command
from .processes import Child, free_endpoint, free_port

PROG = "flipteam demo"
POLICIES = tuple(p.value for p in LivePolicy)


def _policies(text: str) -> tuple[str, ...]:
    names = tuple(t.strip() for t in text.split(",") if t.strip())
    bad = [n for n in names if n not in POLICIES]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"expected a comma-separated subset of {','.join(POLICIES)}, got {text!r}")
    return names


def build_parser() -> argparse.ArgumentParser:
    ap = OneLineParser(prog=PROG, description="Run vehicle, operator and arbiter as processes on loopback and "
                                        "compare the live results with the offline Monte Carlo.")
    ap.add_argument("--episodes", type=int, help="episodes per policy (default 200 in lockstep, 5 with --realtime)")
    ap.add_argument("--policy", type=_policies, default=POLICIES, metavar="P[,P...]",
                    help=f"policies to run, a subset of {','.join(POLICIES)} (default all)")
    ap.add_argument("--scenario", default="quadrotor-altitude", help="packaged scenario or TOML file")
    ap.add_argument("--seed", type=non_negative_int, default=0, help="x_1 draws and the operator's draws (default 0)")
    ap.add_argument("--realtime", action="store_true", help="the vehicle runs on the wall clock (50 Hz telemetry)")
    ap.add_argument("--record", metavar="DIR", help="keep the recordings: DIR/<policy>/ (a new directory)")
    ap.add_argument("--json", action="store_true", help="print the table as JSON")
    return ap


# ---------------------------------------------------------------------------------------------
# one live run and its offline twin


@dataclass
class Run:
    policy: str
    episodes: list  # protocol.Episode of each finished episode
    seconds: float
    steps: int
    record: Path
    cpu: dict = field(default_factory=dict)  # process -> CPU s from the end of episode 1 to the last sample


def run_live(policy: str, episodes: int, scenario: str, seed: int, realtime: bool, record: Path,
             progress=None, lowlatency: bool = True) -> Run:
    udp, endpoint = free_port(), free_endpoint()
    transport = () if lowlatency else ("--no-lowlatency",)
    done = [0]

    cpu_first: dict = {}
    cpu_last: dict = {}

    def on_arbiter_line(line: str) -> None:
        if line.startswith("flipteam arbiter: episode "):
            done[0] += 1
            if done[0] == 1:
                cpu_first.update({c.name: c.cpu_seconds() for c in children})
            if progress is not None:
                progress(policy, done[0], episodes)

    children: list[Child] = []
    t0 = time.monotonic()
    try:
        arbiter = Child("arbiter", ["arbiter", "--scenario", scenario, "--policy", policy,
                                    "--mavlink", f"udpin:127.0.0.1:{udp}", "--listen", endpoint,
                                    "--episodes", str(episodes), "--reset-vehicle", "--seed", str(seed),
                                    "--await-operator", "10", "--record", str(record), *transport,
                                    # Lockstep is simulated time: waiting longer costs nothing, and a
                                    # loaded machine must not turn a slow answer into a failsafe.
                                    *(() if realtime else ("--operator-timeout", "2"))], on_arbiter_line)
        children.append(arbiter)
        children.append(Child("operator", ["operator", "--scenario", scenario, "--connect", endpoint,
                                           "--seed", str(seed), "--quiet", *transport]))
        children.append(Child("plant", ["plant", "--scenario", scenario, "--mavlink", f"udpout:127.0.0.1:{udp}",
                                        "--clock", "realtime" if realtime else "lockstep", "--quiet",
                                        *(() if realtime else ("--setpoint-timeout", "5"))]))
        limit = 120.0 + episodes * (10.0 if realtime else 0.5)
        while arbiter.proc.poll() is None:
            for c in children:
                t = c.cpu_seconds()
                if t is not None:
                    cpu_last[c.name] = t
            for c in children[1:]:
                if c.proc.poll() is not None:
                    raise RuntimeError(f"the {c.name} exited early ({c.proc.returncode}): {c.tail()}")
            if time.monotonic() - t0 > limit:
                raise RuntimeError(f"the live run took over {limit:.0f} s: {arbiter.tail()}")
            time.sleep(0.05)
        if arbiter.proc.returncode != 0:
            arbiter.stop()
            raise RuntimeError(f"the arbiter exited with {arbiter.proc.returncode}: {arbiter.tail()}")
    finally:
        for c in reversed(children):
            c.stop()
    seconds = time.monotonic() - t0
    from ..core import protocol as P
    from ..core.arbitration import Publish
    from ..io.recording import read

    _, records, _ = read(record)
    eps = [P.decode(a.payload) for r in records for a in r.actions
           if isinstance(a, Publish) and a.key.endswith("/episode")]
    steps = sum(1 for r in records for a in r.actions if type(a).__name__ == "Forward" and not a.resend)
    cpu = {name: cpu_last[name] - cpu_first[name] for name in cpu_last
           if cpu_first.get(name) is not None}
    return Run(policy, eps, seconds, steps, record, cpu)


def offline(policy: str, scenario, seed: int, episodes: int):
    """The same policy offline: on the live run's random inputs, and on 10^4 fresh draws."""
    from operator_sim.human import HumanModel

    from ..evaluation.montecarlo import Draws, draw, simulate
    from ..flipteam.scenario import episode_x1
    from ..flipteam.strategies import make_policy

    m = scenario.model
    human = HumanModel(m.p, m.K, seed=seed)
    x1 = np.array([episode_x1(scenario.x1_mean, scenario.x1_cov, seed, e) for e in range(1, episodes + 1)])
    U = np.array([[human.uniform(e, k) for k in range(1, m.L + 1)] for e in range(1, episodes + 1)])
    pol = make_policy(policy, m)
    same = simulate(m, pol, Draws(x1, U), start_H=False)
    fresh = simulate(m, pol, draw(10_000, m.L, scenario.x1_mean, scenario.x1_cov, seed), start_H=False)
    return same, fresh


def p_hat_by_level(run: Run, p: np.ndarray) -> list[tuple[float, float | None, int]]:
    """Pooled p_hat (eq. 24) over the steps of each distinct true propensity: (p, p_hat, N)."""
    from ..flipteam.propensity import pooled

    N = np.zeros(len(p), int)
    M = np.zeros(len(p), int)
    for e in run.episodes:
        for k in e.opportunity_steps:
            N[k - 1] += 1
        for k in e.override_steps:
            M[k - 1] += 1
    out = []
    for level in sorted(set(np.round(p, 12))):
        sel = np.isclose(p, level)
        out.append((float(level), pooled(N[sel], M[sel]), int(N[sel].sum())))
    return out


def compare(run: Run, scenario, seed: int) -> dict:
    same, fresh = offline(run.policy, scenario, seed, len(run.episodes))
    J = np.array([e.J for e in run.episodes])
    n = len(J)
    ci = 1.96 * J.std(ddof=1) / np.sqrt(n) if n > 1 else float("nan")
    fresh_ci = 1.96 * fresh.cost.std(ddof=1) / np.sqrt(len(fresh.cost))
    return {
        "policy": run.policy, "episodes": n, "steps": run.steps, "seconds": run.seconds,
        "steps_per_s": run.steps / run.seconds,
        "live_J": float(J.mean()), "live_J_ci95": float(ci),
        "offline_same_J": float(same.cost.mean()), "max_abs_dJ": float(np.max(np.abs(J - same.cost))),
        "offline_fresh_J": float(fresh.cost.mean()), "offline_fresh_ci95": float(fresh_ci),
        "live_switches": float(np.mean([e.switches for e in run.episodes])),
        "offline_switches": float(same.switches.mean()),
        "live_human": float(np.mean([e.human_fraction for e in run.episodes])),
        "offline_human": float(same.human_fraction.mean()),
        "failsafes": int(sum(e.failsafes for e in run.episodes)),
        "p_hat": p_hat_by_level(run, scenario.model.p),
    }


def table(rows: list[dict]) -> str:
    head = (f"{'policy':<8} {'episodes':>8} {'live J (95% CI)':>17} {'offline J':>10} {'max|dJ|':>8} "
            f"{'offline 1e4':>13} {'switches':>11} {'% human':>11}  p_hat (true p, opportunities)")
    lines = ["live: the three processes on loopback; offline: the Monte Carlo of the same policy on the "
             "same x_1 and operator draws, and on 10^4 fresh trajectories", head, "-" * len(head)]
    for r in rows:
        ph = ", ".join(f"{'-' if v is None else f'{v:.2f}'} ({lv:g}, {n})" for lv, v, n in r["p_hat"])
        lines.append(
            f"{r['policy']:<8} {r['episodes']:>8} {r['live_J']:>9.2f} ± {r['live_J_ci95']:<5.2f} "
            f"{r['offline_same_J']:>10.2f} {r['max_abs_dJ']:>8.1e} {r['offline_fresh_J']:>7.2f} ± {r['offline_fresh_ci95']:<4.2f}"
            f" {r['live_switches']:>5.2f}/{r['offline_switches']:<5.2f} {100 * r['live_human']:>5.1f}/{100 * r['offline_human']:<5.1f}"
            f"  {ph}")
    for r in rows:
        lines.append(f"{r['policy']}: {r['steps']} control steps in {r['seconds']:.1f} s "
                     f"({r['steps_per_s']:.0f} steps/s including start-up), {r['failsafes']} failsafes")
    return "\n".join(lines)


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    # signals=False: the demo turns SIGTERM into KeyboardInterrupt itself, to stop its children.
    return run_command(PROG, build_parser, _main, argv, signals=False)


def _main(argv: list[str], stop) -> int:
    from ..flipteam.model import ModelError
    from ..flipteam.scenario import load

    args = build_parser().parse_args(argv)
    if args.episodes is not None and args.episodes < 2:
        raise ConfigError("--episodes: must be >= 2 (a confidence interval needs two)")
    try:
        scenario = load(args.scenario)
    except ModelError as exc:
        raise ConfigError(f"--scenario: {str(exc).splitlines()[0]}") from None
    if scenario.x1_mean is None:
        raise ConfigError(f"--scenario: {scenario.name} has no [task] x1_mean to reset the vehicle to")
    root = None
    if args.record:
        root = Path(args.record)
        if root.exists() and any(root.iterdir()):
            raise ConfigError(f"--record: {root} exists and is not empty; choose a new directory")
    episodes = args.episodes or (5 if args.realtime else 200)
    previous = signal.signal(signal.SIGTERM, _interrupt)  # SIGTERM stops the demo as Ctrl-C does

    def progress(policy, n, total):
        if n == total or n % max(1, total // 10) == 0:
            print(f"  {policy}: {n}/{total} episodes", file=sys.stderr, flush=True)

    rows = []
    try:
        with tempfile.TemporaryDirectory(prefix="flipteam-demo-") as tmp:
            base = root or Path(tmp)
            for policy in args.policy:
                print(f"{PROG}: {policy}: {episodes} episodes of {scenario.name}, "
                      f"{'realtime' if args.realtime else 'lockstep'}, seed {args.seed}", file=sys.stderr, flush=True)
                run = run_live(policy, episodes, args.scenario, args.seed, args.realtime, base / policy, progress)
                rows.append(compare(run, scenario, args.seed))
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; all processes stopped", file=sys.stderr)
        return 130
    except RuntimeError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGTERM, previous)
    if args.json:
        import json

        print(json.dumps(rows, indent=1))
    else:
        print(table(rows))
        if root is not None:
            print(f"recordings: {root}/<policy>/ (flipteam replay {root}/{args.policy[0]})")
    return 0
