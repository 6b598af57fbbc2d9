"""Control steps per second of the whole three-process loop in lockstep (issue 6: >= 1000).

The vehicle (plant_sim, lockstep), the arbiter and the simulated operator run as processes on
loopback, exactly as ``flipteam demo`` starts them; each control step is one telemetry sample ->
decision over Zenoh -> the operator's intent (and setpoint) -> the forwarded setpoint -> the
vehicle's next sample. The rate is taken from the arbiter's recording over the steady state
(first to last forwarded setpoint: start-up, solves and resets between episodes included, process
start-up excluded), and each step is split into its two round trips:

  decision -> answer   telemetry received ... the operator's intent received (Zenoh, both ways)
  answer -> sample     intent received ... the vehicle's next sample received (MAVLink, both ways)

    .venv/bin/python -m bench.throughput [--episodes 100] [--policy optimal] [--repeat 3] [--transport-ab]

With ``--transport-ab`` the runs alternate between Zenoh's low-latency transport (what flipteam
uses) and its default batched transport (``--no-lowlatency``), and both are reported.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from arbiter.flipteam.names import LivePolicy
from arbiter.core.arbitration import Forward, Sample, Telemetry
from arbiter.io.recording import read
from arbiter.tools.demo import run_live
from bench.common import HostLoad, alternate, conditions


def measure(record: Path) -> dict:
    _, records, _ = read(record)
    fwd = [r.event.now for r in records for a in r.actions if isinstance(a, Forward) and not a.resend]
    t_tel, to_answer, to_sample = None, [], []
    t_answer = None
    handle = [r for r in records]
    for r in handle:
        ev = r.event
        if isinstance(ev, Telemetry):
            if t_answer is not None:
                to_sample.append(ev.now - t_answer)
                t_answer = None
            t_tel = ev.now
        elif isinstance(ev, Sample) and ev.key.endswith("/operator/intent") and t_tel is not None:
            to_answer.append(ev.now - t_tel)
            t_answer, t_tel = ev.now, None
    span = fwd[-1] - fwd[0]
    return {"steps": len(fwd), "steps_per_s": (len(fwd) - 1) / span,
            "decision_to_answer_ms": 1e3 * float(np.median(to_answer)),
            "answer_to_sample_ms": 1e3 * float(np.median(to_sample))}


def run_once(args, i: int, tmp: Path, lowlatency: bool, label: str) -> dict:
    with HostLoad() as host:
        run = run_live(args.policy, args.episodes, "quadrotor-altitude", i, False, tmp / f"r{i}-{label}",
                       lowlatency=lowlatency)
    m = measure(run.record)
    steady = m["steps"] * (args.episodes - 1) / args.episodes  # after the first episode
    for name, cpu in run.cpu.items():
        m[f"cpu_us_per_step_{name}"] = 1e6 * cpu / steady
    m["steal"] = host.steal
    print(f"  run {i}{' ' + label if label else ''}: {m['steps']} steps, {m['steps_per_s']:.0f} steps/s; decision -> "
          f"answer {m['decision_to_answer_ms']:.3f} ms, answer -> next sample {m['answer_to_sample_ms']:.3f} ms; {host}")
    return m


def report(rows: list[dict], label: str = "") -> dict:
    med = {k: float(np.median([r[k] for r in rows])) for k in rows[0]}
    print(f"median{' ' + label if label else ''}: {med['steps_per_s']:.0f} control steps/s (goal >= 1000); "
          f"decision -> answer {med['decision_to_answer_ms']:.3f} ms, answer -> next sample "
          f"{med['answer_to_sample_ms']:.3f} ms; host steal {100 * med['steal']:.0f} %")
    cpu = {k.rsplit("_", 1)[1]: v for k, v in med.items() if k.startswith("cpu_us_per_step_")}
    print("  CPU per control step (median, us): " + ", ".join(f"{k} {v:.0f}" for k, v in cpu.items())
          + f"; total {sum(cpu.values()):.0f} us = at most {2e6 / sum(cpu.values()):.0f} steps/s on 2 cores")
    return med


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--policy", choices=[p.value for p in LivePolicy], default=LivePolicy.OPTIMAL.value)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--transport-ab", action="store_true",
                    help="alternate runs on Zenoh's low-latency transport (the default) and on its "
                         "default batched one (--no-lowlatency), and compare")
    args = ap.parse_args(argv)
    print(f"conditions: {conditions()}; lockstep, loopback; {args.episodes} episodes x 30 steps of "
          f"quadrotor-altitude, {args.policy} policy, recording on; {args.repeat} runs"
          + (" per transport, alternated" if args.transport_ab else ""))
    settings = {"lowlatency": True, "batched": False} if args.transport_ab else {"": True}  # label: lowlatency
    with tempfile.TemporaryDirectory() as tmp:
        rows = alternate(args.repeat, settings, lambda label, i: run_once(args, i, Path(tmp), settings[label], label))
    med = {label: report(rs, label) for label, rs in rows.items()}
    if args.transport_ab:
        a, b = med["lowlatency"], med["batched"]
        print(f"ratio lowlatency / batched: steps/s {a['steps_per_s'] / b['steps_per_s']:.2f}, decision -> answer "
              f"{a['decision_to_answer_ms'] / b['decision_to_answer_ms']:.2f}, answer -> next sample "
              f"{a['answer_to_sample_ms'] / b['answer_to_sample_ms']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
