"""``flipteam demo``: the whole system on this machine, then the live table beside the offline one.

For each policy it starts three processes on loopback: the vehicle (plant_sim, lockstep unless
``--realtime``), the arbiter (embedded Zenoh, listening) and the simulated operator (connecting),
runs ``--episodes`` of the scenario, stops everything (no orphan: children also get SIGTERM if
the demo dies) and reads the arbiter's recording. The offline columns are the vectorised Monte
Carlo of the same policy on the same random inputs (x_1 of each episode and the operator's
uniforms: the live run's "seed") and on 10^4 fresh trajectories.

With ``--learn`` (implied by ``--operator-p`` / ``--operator-drift``: a true operator apart from the
belief) the arbiter learns the operator (``flipteam arbiter --learn``) and the offline column is
the offline learner of ``flipteam learn`` on the same draws: the demo shows the live p_hat
converging beside the offline one, episode windows side by side, and the alerts when p_hat falls
below p_lower.

With ``--autopilot px4|ardupilot`` (realtime) each policy is one whole flight of the emulated autopilot
(arbiter/tools/flight.py): arm, take off to the task altitude, the arbiter engages OFFBOARD/GUIDED, the
episodes, a scripted safety-pilot takeover and hand-back on the vehicle's ``--gcs`` link, land; the
recording is replayed (``flipteam replay``) and must be identical. The default ``generic`` is the demo above.
"""

from __future__ import annotations

import argparse
import json
import re
import signal
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..flipteam.names import LivePolicy
from ..io.cli import ConfigError, OneLineParser, non_negative, non_negative_int, positive_int, run_command
from .processes import Child, free_endpoint, free_port, run_until_done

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
    ap.add_argument("--learn", action="store_true", help="the arbiter learns the operator (flipteam arbiter --learn)")
    ap.add_argument("--operator-p", type=float, metavar="P",
                    help="the simulated operator's true propensity, apart from the scenario's belief (implies --learn)")
    ap.add_argument("--operator-drift", metavar="SPEC",
                    help="the true propensity drifts: linear:END:EPISODE, exp:END:TAU, step:END:EPISODE (implies --learn)")
    ap.add_argument("--autopilot", choices=("generic", "px4", "ardupilot"), default="generic",
                    help="generic: the paper's vehicle (default); px4/ardupilot: a whole realtime flight of the "
                         "emulated autopilot with a safety pilot's takeover (docs/autopilots.md)")
    ap.add_argument("--vehicles", type=positive_int, metavar="N",
                    help="a fleet of N vehicles and one person (issue 26): N lockstep plants, one arbiter --fleet N "
                         "--board N, the lockstep person; per fleet-episode the live J beside the offline fleet's")
    ap.add_argument("--people", type=positive_int, metavar="P", help="with --vehicles: 1 (one person; the default)")
    ap.add_argument("--person", choices=("aware", "blind"),
                    help="with --vehicles: the person-aware rule or today's blind policy (default aware)")
    ap.add_argument("--switch-time", type=non_negative, metavar="S",
                    help="with --vehicles: the person's attention switch, seconds (default 0)")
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
    learnt: list = field(default_factory=list)  # --learn: (p_hat, acted on) at each episode's start
    low_alerts: int = 0  # alerts "p_hat below p_lower"


def run_live(policy: str, episodes: int, scenario: str, seed: int, realtime: bool, record: Path,
             progress=None, lowlatency: bool = True, arbiter_args: tuple = (), operator_args: tuple = ()) -> Run:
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
                                    *(() if realtime else ("--operator-timeout", "2")), *arbiter_args], on_arbiter_line)
        children.append(arbiter)
        children.append(Child("operator", ["operator", "--scenario", scenario, "--connect", endpoint,
                                           "--seed", str(seed), "--quiet", *transport, *operator_args]))
        children.append(Child("plant", ["plant", "--scenario", scenario, "--mavlink", f"udpout:127.0.0.1:{udp}",
                                        "--clock", "realtime" if realtime else "lockstep", "--quiet",
                                        *(() if realtime else ("--setpoint-timeout", "5"))]))
        limit = 120.0 + episodes * (10.0 if realtime else 0.5)
        def sample_cpu():
            for c in children:
                t = c.cpu_seconds()
                if t is not None:
                    cpu_last[c.name] = t

        run_until_done(arbiter, children[1:], limit, "live run", t0, sample_cpu)
    finally:
        for c in reversed(children):
            c.stop()
    seconds = time.monotonic() - t0
    from ..wire import protocol as P
    from ..core.events import Publish
    from ..io.recording import read

    _, records, _ = read(record)
    actions = [a for r in records for a in r.actions]
    eps = [P.decode(a.payload) for a in actions if isinstance(a, Publish) and a.key.endswith("/episode")]
    steps = sum(1 for a in actions if type(a).__name__ == "Forward" and not a.resend)
    cpu = {name: cpu_last[name] - cpu_first[name] for name in cpu_last
           if cpu_first.get(name) is not None}
    # --learn: what the learner knew and acted on at each episode's start (the core's notes), and
    # the alerts of p_hat falling below p_lower
    learnt = [tuple(float(v) for v in re.search(r"p_hat ([0-9.]+), acting on ([0-9.]+)", a.text).groups())
              for a in actions if type(a).__name__ == "Note" and a.text.startswith("learn: episode")]
    alerts = [P.decode(a.payload) for a in actions if isinstance(a, Publish) and a.key.endswith("/alert")]
    return Run(policy, eps, seconds, steps, record, cpu, learnt,
               sum(1 for al in alerts if al.reason.startswith("p_hat below")))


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
    from ..flipteam.estimators import pooled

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


def compare_learning(run: Run, scenario, seed: int, truth, window: int = 25) -> dict:
    """The live learning run beside the offline learner of ``flipteam learn`` on the same draws."""
    from ..evaluation.learning import LearnSettings, episode_draws, run_learning

    n = len(run.episodes)
    m = scenario.model
    off = run_learning(m, truth, episode_draws(scenario.x1_mean, scenario.x1_cov, m.L, seed, n), seed,
                       LearnSettings(policy=run.policy))
    J = np.array([e.J for e in run.episodes])
    live_p = np.array([p for p, _ in run.learnt[:n]])
    windows = []
    for s0 in range(0, n, window):
        sl = slice(s0, s0 + window)
        windows.append({"start": s0 + 1, "end": min(s0 + window, n), "live_J": float(J[sl].mean()),
                        "offline_J": float(off.learner[sl].mean()), "oracle_J": float(off.oracle[sl].mean()),
                        "true_p": float(off.true_p[sl].mean()), "live_p_hat": float(live_p[sl].mean())})
    return {"policy": run.policy, "episodes": n, "steps": run.steps, "seconds": run.seconds,
            "steps_per_s": run.steps / run.seconds, "max_abs_dJ": float(np.max(np.abs(J - off.learner))),
            "max_abs_d_acted_on": float(np.max(np.abs(np.array([a for _, a in run.learnt[:n]]) - off.acted_on))),
            "max_abs_d_p_hat": float(np.max(np.abs(live_p - off.p_start))),
            "prior_p_hat": float(off.p_start[0]), "live_p_hat_last": float(live_p[-1]),
            "offline_p_hat_last": float(off.p_start[-1]), "windows": windows,
            "low_alerts": run.low_alerts, "failsafes": int(sum(e.failsafes for e in run.episodes)),
            "regret": {"live": float(np.sum(J - off.oracle)), "fixed": float(np.sum(off.fixed - off.oracle))}}


def learning_table(rows: list[dict]) -> str:
    lines = ["live: the learning arbiter (--learn) and the operator's true propensity apart from the belief; "
             "offline: flipteam learn's learner on the same x_1 and operator draws; p_hat at each episode's start"]
    for r in rows:
        lines.append(f"{r['policy']}: {r['episodes']} episodes, max |live J - offline J| {r['max_abs_dJ']:.1e}, "
                     f"max |live - offline p_hat| {r['max_abs_d_p_hat']:.1e}, acted-on p {r['max_abs_d_acted_on']:.1e}; "
                     f"p_hat {r['prior_p_hat']:.3f} (prior) -> {r['live_p_hat_last']:.3f} live / "
                     f"{r['offline_p_hat_last']:.3f} offline (at the last episode's start), "
                     f"{r['low_alerts']} alerts p_hat < p_lower, {r['failsafes']} failsafes")
        head = f"  {'episodes':>9} {'live J':>8} {'offline J':>9} {'oracle J':>9} {'true p':>7} {'live p_hat':>10}"
        lines += [head, "  " + "-" * (len(head) - 2)]
        for w in r["windows"]:
            lines.append(f"  {w['start']:>4}-{w['end']:<4} {w['live_J']:>8.2f} {w['offline_J']:>9.2f} {w['oracle_J']:>9.2f} "
                         f"{w['true_p']:>7.3f} {w['live_p_hat']:>10.3f}")
        lines.append(f"  regret against the oracle: live learner {r['regret']['live']:.1f}, fixed belief "
                     f"{r['regret']['fixed']:.1f}; {r['steps']} control steps in {r['seconds']:.1f} s")
    return "\n".join(lines)


TITLE = ("live: the three processes on loopback; offline: the Monte Carlo of the same policy on the same x_1 and "
         "operator draws, and on 10^4 fresh trajectories")


def table(rows: list[dict], summaries: bool = True, title: str = TITLE) -> str:
    head = (f"{'policy':<8} {'episodes':>8} {'live J (95% CI)':>17} {'offline J':>10} {'max|dJ|':>8} "
            f"{'offline 1e4':>13} {'switches':>11} {'% human':>11}  p_hat (true p, opportunities)")
    lines = [title, head, "-" * len(head)]
    for r in rows:
        ph = ", ".join(f"{'-' if v is None else f'{v:.2f}'} ({lv:g}, {n})" for lv, v, n in r["p_hat"])
        lines.append(
            f"{r['policy']:<8} {r['episodes']:>8} {r['live_J']:>9.2f} ± {r['live_J_ci95']:<5.2f} "
            f"{r['offline_same_J']:>10.2f} {r['max_abs_dJ']:>8.1e} {r['offline_fresh_J']:>7.2f} ± {r['offline_fresh_ci95']:<4.2f}"
            f" {r['live_switches']:>5.2f}/{r['offline_switches']:<5.2f} {100 * r['live_human']:>5.1f}/{100 * r['offline_human']:<5.1f}"
            f"  {ph}")
    for r in rows if summaries else ():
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
    from ..io.scenario_file import load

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
    if args.vehicles is not None:
        return _fleet(args, argv, scenario, root)
    for flag in ("--people", "--person", "--switch-time"):
        if getattr(args, flag[2:].replace("-", "_")) is not None:
            raise ConfigError(f"{flag} needs --vehicles N (a fleet of one person)")
    flight = args.autopilot != "generic"
    if flight and (args.learn or args.operator_p is not None or args.operator_drift is not None):
        raise ConfigError(f"--autopilot {args.autopilot}: not with --learn, --operator-p or --operator-drift "
                          f"(a flight's table is the policy's, beside the offline Monte Carlo)")
    episodes = args.episodes or (4 if flight else 5 if args.realtime else 200)
    if args.operator_p is not None and not 0.0 < args.operator_p < 1.0:
        raise ConfigError(f"--operator-p: {args.operator_p:g} outside the open interval (0, 1)")
    learn = args.learn or args.operator_p is not None or args.operator_drift is not None
    arbiter_args, operator_args, truth = (), (), None
    if learn:
        from ..flipteam.operator_truth import OperatorTruth
        from ..flipteam.scenario import drift_of

        try:
            drift = drift_of(scenario, args.operator_drift)
        except ValueError as exc:
            raise ConfigError(f"--operator-drift: {exc}") from None
        p0 = (np.full(scenario.model.L, args.operator_p) if args.operator_p is not None
              else scenario.operator.p if scenario.operator is not None else scenario.model.p)
        truth = OperatorTruth(p0, drift)
        arbiter_args = ("--learn",)
        operator_args = (("--propensity", repr(args.operator_p)) if args.operator_p is not None else ()) + \
            (("--drift", args.operator_drift) if args.operator_drift is not None else ())
    previous = signal.signal(signal.SIGTERM, _interrupt)  # SIGTERM stops the demo as Ctrl-C does

    def progress(policy, n, total):
        if n == total or n % max(1, total // 10) == 0:
            print(f"  {policy}: {n}/{total} episodes", file=sys.stderr, flush=True)

    rows = []
    if flight:
        return _flights(args, scenario, episodes, root, progress, previous)

    def one(policy: str, base: Path) -> None:
        print(f"{PROG}: {policy}: {episodes} episodes of {scenario.name}, "
              f"{'realtime' if args.realtime else 'lockstep'}, seed {args.seed}", file=sys.stderr, flush=True)
        run = run_live(policy, episodes, args.scenario, args.seed, args.realtime, base / policy, progress,
                       arbiter_args=arbiter_args, operator_args=operator_args)
        rows.append(compare_learning(run, scenario, args.seed, truth) if learn else compare(run, scenario, args.seed))

    rc = _each_policy(args.policy, root, "flipteam-demo-", one, previous)
    if rc is not None:
        return rc
    if args.json:
        print(json.dumps(rows, indent=1))
    else:
        print(learning_table(rows) if learn else table(rows))
        if root is not None:
            print(f"recordings: {root}/<policy>/ (flipteam replay {root}/{args.policy[0]})")
    return 0


def _flights(args, scenario, episodes: int, root: Path | None, progress, previous) -> int:
    """``--autopilot px4|ardupilot``: one whole flight per policy (arbiter/tools/flight.py), its table."""
    from .flight import FLIGHT_TITLE, compare_flight, fly, flight_footer

    rows, flights = [], []

    def one(policy: str, base: Path) -> None:
        base.mkdir(parents=True, exist_ok=True)  # the vehicle's tlog goes beside the recordings
        print(f"{PROG}: {policy}: a {args.autopilot} flight, {episodes} episodes of {scenario.name} at "
              f"{scenario.target_altitude:g} m, realtime, seed {args.seed}", file=sys.stderr, flush=True)
        f = fly(args.autopilot, policy, episodes, args.scenario, args.seed, scenario.target_altitude,
                base / policy, base / f"{policy}-vehicle.tlog", progress=progress)
        flights.append(f)
        rows.append(compare_flight(f, policy, scenario, args.seed))

    rc = _each_policy(args.policy, root, "flipteam-flight-", one, previous)
    if rc is not None:
        return rc
    if args.json:
        print(json.dumps([{"autopilot": f.autopilot, "phases": f.phases, "pilot_steps": f.pilot_steps,
                           "replay": f.replay, "rows": r} for f, r in zip(flights, rows)], indent=1))
        return 0
    print(table([r for rs in rows for r in rs], summaries=False, title=FLIGHT_TITLE))
    for f, rs in zip(flights, rows):
        policy = rs[0]["policy"].rstrip("*")
        print(f"{policy}: {f.steps} control steps in {f.seconds:.1f} s (the whole flight), "
              f"{sum(r['failsafes'] for r in rs)} failsafes")
        print(flight_footer(f, rs))
    if root is not None:
        print(f"recordings: {root}/<policy>/ (flipteam replay {root}/{args.policy[0]}), the vehicle's tlog "
              f"{root}/<policy>-vehicle.tlog")
    return 0


def _each_policy(policies, root: Path | None, prefix: str, one, previous) -> int | None:
    """``one(policy, base)`` for each policy, the recordings under ``root`` (else a temporary directory);
    the exit status of an interruption (130) or a failed run (1), None when all ran; SIGTERM's handler
    restored."""
    try:
        with tempfile.TemporaryDirectory(prefix=prefix) as tmp:
            for policy in policies:
                one(policy, root or Path(tmp))
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; all processes stopped", file=sys.stderr)
        return 130
    except RuntimeError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGTERM, previous)
    return None


def _fleet(args, argv, scenario, root: Path | None) -> int:
    """``--vehicles N --people 1 --person aware|blind``: one live fleet, its table beside the offline one
    (arbiter/tools/fleet_demo.py)."""
    from .fleet_demo import compare_fleet, fleet_table, run_fleet

    if args.people not in (None, 1):
        raise ConfigError(f"--people {args.people}: the fleet demo has one person (--people 1)")
    if args.learn or args.operator_p is not None or args.operator_drift is not None or args.realtime \
            or args.autopilot != "generic":
        raise ConfigError("--vehicles: not with --learn, --operator-p, --operator-drift, --realtime or --autopilot "
                          "(the fleet's board is lockstep, on the scenario's p)")
    given = any(a == "--policy" or a.startswith("--policy=") for a in argv or ())
    policies = args.policy if given else ("state",)
    if len(policies) != 1 or policies[0] not in ("state", "optimal"):
        raise ConfigError("--vehicles: one table policy, --policy state or --policy optimal (default state)")
    if scenario.operator is not None:
        raise ConfigError(f"--vehicles: {scenario.name} has an [operator] section apart from its p; the offline "
                          f"fleet decides and draws on p")
    rule, switch, episodes = args.person or "aware", args.switch_time or 0.0, args.episodes or 5
    previous = signal.signal(signal.SIGTERM, _interrupt)
    result: dict = {}

    def progress(_rule, n, total):
        print(f"  {_rule}: {n}/{total} fleet-episodes", file=sys.stderr, flush=True)

    def one(_policy: str, base: Path) -> None:
        print(f"{PROG}: one person, {args.vehicles} vehicles, {rule}: {episodes} fleet-episodes of {scenario.name}, "
              f"lockstep, seed {args.seed}", file=sys.stderr, flush=True)
        live = run_fleet(args.vehicles, episodes, args.scenario, args.seed, rule, switch, policies[0], base / rule,
                         progress)
        result.update(compare_fleet(live, scenario, args.seed, rule, switch, policies[0]))

    rc = _each_policy(policies, root, "flipteam-fleet-", one, previous)
    if rc is not None:
        return rc
    print(json.dumps(result, indent=1) if args.json else fleet_table(result))
    if root is not None and not args.json:
        print(f"recordings: {root}/{rule}/v<i>/ (flipteam replay {root}/{rule}/v1)")
    return 0
