"""Soak: the live loop (vehicle, arbiter, operator as processes on loopback) for a long time.

    .venv/bin/python -m bench.soak [--minutes 10] [--clock lockstep|realtime] [--policy optimal]
                                   [--warmup 30] [--record DIR]

Prints, with the conditions: the RSS of each process after the warm-up and at the end (and its
range over the run, sampled every 5 s), the message counts, the drops (setpoints forwarded by the
arbiter but not taken by the vehicle, beyond those explained by aborted episodes; the arbiter is
stopped first, so no setpoint is in flight when the vehicle stops, and those sent but not received
are printed), the decision
latency (the core's handle time per event, p50/p99, from the arbiter's 1 Hz diagnostics; with
--record also telemetry in -> setpoint out per step, from the recording). Goal: < 5 % RSS growth
after the warm-up, zero unexplained drops. Not part of the tests.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from arbiter.flipteam.names import LivePolicy
from arbiter.wire import protocol as P
from arbiter.core.arbitration import RECENT_EPISODES
from arbiter.io.zenoh_session import ZenohOptions, ZenohSetupError, close_session, open_session
from bench.common import Stack, conditions, percentile, stats

SETTLE = 1.0  # s between the arbiter's exit and the vehicle's stop (loopback: microseconds needed)


def rss_kib(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _session(endpoint: str, timeout: float = 30.0):
    end = time.monotonic() + timeout
    while True:
        try:
            return open_session(ZenohOptions(mode="client", connect=(endpoint,)))
        except ZenohSetupError:
            if time.monotonic() > end:
                raise
            time.sleep(0.2)


def step_latencies(record: Path) -> list[float]:
    """Seconds from each step's telemetry sample to its forwarded setpoint (first copy)."""
    from arbiter.core.arbitration import Forward, Publish, Telemetry
    from arbiter.io.recording import read

    _, records, _ = read(record)
    t_state: dict[tuple[int, int], float] = {}
    out = []
    for r in records:
        for a in r.actions:
            if isinstance(a, Publish) and a.key.endswith("/state") and isinstance(r.event, Telemetry):
                m = P.decode(a.payload)
                t_state[(m.episode, m.k)] = r.event.now
            elif isinstance(a, Forward) and not a.resend and (a.episode, a.k) in t_state:
                out.append(r.event.now - t_state.pop((a.episode, a.k)))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="length of the run (default 10)")
    ap.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    ap.add_argument("--policy", choices=[p.value for p in LivePolicy], default=LivePolicy.OPTIMAL.value)
    ap.add_argument("--warmup", type=float, default=30.0, help="seconds before the first RSS figure (default 30)")
    ap.add_argument("--record", metavar="DIR", help="record the arbiter (grows ~1.5 kB per step on disk)")
    args = ap.parse_args(argv)

    record = Path(args.record) if args.record else None
    stack = Stack("--policy", args.policy, "--reset-vehicle", "--await-operator", "10", "--quiet",
                  *(("--record", str(record)) if record is not None else ()))
    procs = {"arbiter": stack.arbiter, "operator": stack.operator("--quiet"), "plant": stack.plant("--clock", args.clock)}
    diags: list[dict] = []
    session = _session(stack.endpoint)
    sub = session.declare_subscriber("flipteam/v1/diagnostics",
                                     lambda s: diags.append(P.decode(s.payload.to_bytes()).fields))
    t0 = time.monotonic()
    end = t0 + 60 * args.minutes
    samples: dict[str, list[int]] = {n: [] for n in procs}
    warm: dict[str, int | None] = {}
    warm_diag = None
    try:
        while time.monotonic() < end:
            for name, c in procs.items():
                if c.proc.poll() is not None:
                    raise SystemExit(f"soak: {name} exited {c.proc.returncode}: {c.tail(5)}")
            if not warm and time.monotonic() - t0 >= args.warmup:
                warm = {n: rss_kib(c.proc.pid) for n, c in procs.items()}
                warm_diag = diags[-1] if diags else None
            if warm:
                for n, c in procs.items():
                    samples[n].append(rss_kib(c.proc.pid) or 0)
            time.sleep(min(5.0, max(0.0, end - time.monotonic())))
        final = {n: rss_kib(c.proc.pid) for n, c in procs.items()}
        last_diag = diags[-1] if diags else None
    finally:
        sub.undeclare()
        close_session(session)
        # The arbiter first: once its process has exited, every setpoint it forwarded is in the
        # vehicle's socket (loopback UDP is delivered inside sendto), and the lockstep vehicle,
        # still running, takes it. So no frame is in flight when the vehicle stops, and a
        # forwarded step the vehicle did not take is a drop, not the shutdown.
        procs["arbiter"].stop()
        time.sleep(SETTLE)  # for the vehicle to read what is queued
        stack.stop()  # the plant, then the operator
    seconds = time.monotonic() - t0
    a, p = stats(procs["arbiter"].lines, "arbiter"), stats(procs["plant"].lines, "plant")
    c = a.get("counters", {})
    print(f"soak: {args.clock}, {args.policy} policy, {seconds / 60:.1f} min ({seconds:.0f} s), warm-up {args.warmup:g} s, "
          f"{conditions()}; record {'on' if record else 'off'}")
    print(f"{'process':<10}{'RSS warm MiB':>14}{'RSS end MiB':>13}{'growth':>9}{'min..max MiB':>18}")
    for n in procs:
        w, f = warm.get(n), final.get(n)
        g = f"{100 * (f - w) / w:+.1f} %" if w and f else "-"
        rng = f"{min(samples[n]) / 1024:.1f}..{max(samples[n]) / 1024:.1f}" if samples[n] else "-"
        print(f"{n:<10}{(w or 0) / 1024:>14.1f}{(f or 0) / 1024:>13.1f}{g:>9}{rng:>18}")
    steps, forwarded, resent = c.get("steps", 0), c.get("forwarded", 0), c.get("resent", 0)
    accepted, received = p.get("setpoints_accepted", 0), p.get("setpoints_received", 0)
    aborted = c.get("episodes_aborted", 0)
    # Lockstep: each forwarded step is taken exactly once; an aborted episode's last one may be
    # lost (1 each). The frames still in flight at the vehicle's stop (sent, not received) are
    # counted, not assumed: with the arbiter stopped first there should be none.
    in_flight = forwarded + resent - received
    unexplained = max(0, forwarded - accepted - aborted)
    print(f"messages: arbiter telemetry {c.get('telemetry')}, decisions {c.get('decisions')}, steps {steps} "
          f"({steps / seconds:.0f}/s), episodes {a.get('episodes')}, events {last_diag and last_diag['shell'].get('events')}, "
          f"frames in/out {last_diag and last_diag['shell'].get('frames_in')}/{last_diag and last_diag['shell'].get('frames_out')}, "
          f"published {last_diag and last_diag['shell'].get('published')}")
    print(f"setpoints: forwarded {forwarded} + resent {resent} = {forwarded + resent} sent; vehicle received "
          f"{received}, accepted {accepted}, stale {p.get('setpoints_stale')}, rejected "
          f"{sum((p.get('setpoints_rejected') or {}).values())}; vehicle steps {p.get('steps')}, failsafes "
          f"{p.get('failsafe_engagements')} (the arbiter's stop may engage one: no setpoint during the settle)")
    print(f"drops: {in_flight} setpoint frames sent and not received at the vehicle's stop (the arbiter "
          f"stopped first, {SETTLE:g} s before it), {forwarded - accepted} forwarded steps not taken ({aborted} "
          f"aborted episodes); unexplained {unexplained}; refused {a.get('refused')}; "
          f"failsafes {a.get('failsafes')}")
    p50s = [d["shell"]["handle_p50_us"] for d in diags if d.get("shell", {}).get("handle_p50_us") is not None]
    p99s = [d["shell"]["handle_p99_us"] for d in diags if d.get("shell", {}).get("handle_p99_us") is not None]
    if p50s:
        print(f"decision (core handle per event, per 1 s window over {len(p50s)} windows): p50 median "
              f"{statistics.median(p50s):.0f} us, p99 median {statistics.median(p99s):.0f} us, worst window p99 "
              f"{max(p99s):.0f} us, worst event {a.get('worst_handle_us')} us")
    if record is not None:
        lat = step_latencies(record)
        if lat:
            print(f"step latency (telemetry in -> setpoint out, incl. the operator's answer over Zenoh), "
                  f"{len(lat)} steps: p50 {1e3 * percentile(lat, 50):.2f} ms, p99 {1e3 * percentile(lat, 99):.2f} ms, "
                  f"max {1e3 * max(lat):.2f} ms")
    if warm_diag is not None and last_diag is not None:
        print(f"episodes done after warm-up: {last_diag['episodes_done'] - warm_diag['episodes_done']} "
              f"({last_diag['episodes_done']} in all; the core keeps the last {RECENT_EPISODES} summaries)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
