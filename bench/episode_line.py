"""The episode's log line, where its cost went (issue 24 §3): before, the service decoded the core's
Episode payload and formatted the line; now the core formats it from the Episode it made (the Note),
and the service only writes it. Median and range of 5 rounds, each the best of 5 x 2000 calls.

    .venv/bin/python -m bench.episode_line
"""

from __future__ import annotations

import argparse
import timeit

from arbiter.core.step import episode_line
from arbiter.wire import protocol as P
from bench.common import conditions, median_range

EPISODE = P.Outbox("v1", "arbiter-bench").make(
    P.Episode, k=31, episode=3, stamp=1.0e9, policy="optimal", p_hat=0.61, J=14.63, switches=2, human_fraction=0.13,
    opportunity_steps=[3, 4], override_steps=[4], spontaneous=0, failsafes=0)
PAYLOAD = P.encode(EPISODE)


def before() -> str:
    """The service of ac473dd (Service._publish): the summary decoded, then the same line."""
    e = P.decode(PAYLOAD)
    return (f"episode {e.episode}/10: J = {e.J:.3f}, {e.switches} switches, {100 * e.human_fraction:.0f} % human, "
            f"p_hat = {e.p_hat:.3f}" + (f", {e.failsafes} failsafes" if e.failsafes else ""))


def now() -> str:
    return episode_line(EPISODE, 10)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args(argv)
    assert before() == now()
    print(f"the episode's log line, per episode; {conditions()}")
    for name, fn in (("service before: decode + format", before), ("core now: format", now)):
        us = [min(timeit.repeat(fn, number=2000, repeat=5)) / 2000 * 1e6 for _ in range(args.rounds)]
        print(f"  {name:<34} {median_range(us, '{:.2f}', ' us')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
