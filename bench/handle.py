"""In-process cost of Arbiter.handle per event kind, on replayed recordings (issue 17).

Issue 17's Core goal: a control-step telemetry sample at most 20 us p50.

    .venv/bin/python -m bench.handle [--recording DIR ...] [--rounds 5] [--repeat 3] [--against REV]
                                     [--callgrind]

Without ``--recording`` it first records two runs on loopback (real processes, as a user runs them):
``autonomy``, the vehicle on the wall clock (50 Hz telemetry, 10 Hz control) and internal autonomy,
no operator, so each control step's sample is decided, published and forwarded in one ``handle``;
``operator``, lockstep with ``flipteam operator`` answering every decision over Zenoh (intents,
setpoints). Each round replays every recording ``--repeat`` times through a fresh core in a fresh
process (:func:`worker`), checks that the actions are the recorded ones bit for bit, and times each
``handle`` call with ``perf_counter_ns``. The kinds are read from the recording (so every side
counts the same events):

- ``control step``: a telemetry sample that decides step k (its actions publish a decision),
  ``+forward`` when the setpoint goes out in the same call (no answer awaited) or ``awaiting``;
- ``episode close``: the sample x_{L+1} that closes an episode (its terminal cost and summary);
  without a reset it is also x_1 of the next and decides its step 1 in the same call;
- ``telemetry``: a sample that is no control step (filter only, or a repeat);
- ``intent``, ``setpoint``: the operator's Zenoh samples; ``other``: the rest (ticks, liveliness...).

``--against REV`` runs the same rounds on the core of git revision REV (its ``arbiter/`` exported
with ``git archive`` into a temporary directory and put first on the worker's ``PYTHONPATH``),
alternated with this tree's, and prints both side by side with the ratio. ``--callgrind`` adds the
instructions of each ``handle`` call by kind, median and p90 (valgrind's callgrind, one replay per
side: repeatable where the host's timing is not, see :func:`callgrind`).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

KINDS = ("control step +forward", "control step awaiting", "episode close", "telemetry", "intent", "setpoint",
         "other")
GOAL = "control step +forward"


def kind_of(record) -> str:
    """The kind of a recorded event, from the event and the actions it caused (see the docstring)."""
    tag = record.event.__struct_config__.tag
    if tag == "telemetry":
        types = [a.__struct_config__.tag for a in record.actions]
        published = [a.key.rsplit("/", 1)[-1] for a in record.actions if a.__struct_config__.tag == "publish"]
        if "episode" in published:
            return "episode close"
        decided = "decision" in published
        if not decided:
            return "telemetry"
        return "control step +forward" if "forward" in types else "control step awaiting"
    if tag == "sample":
        channel = record.event.key.rsplit("/", 1)[-1]
        return channel if channel in ("intent", "setpoint") else "other"
    return "other"


def worker(directories: list[str], repeat: int, check: bool = True) -> dict:
    """Replay each recording ``repeat`` times through a fresh core; ``{kind: [ns, ...]}`` and where
    ``arbiter`` was imported from. Only the recording's reader and ``build_core`` are used, so that
    the core of another revision can be timed by the same code. ``check``: the actions must be the recorded ones
    (:func:`_decided`: the notes apart)
    (not under valgrind, whose floating point differs from the CPU's in the last bit: numpy's
    products use fused multiply-adds)."""
    import msgspec

    import arbiter
    from arbiter.io.recording import read
    try:  # replay in the service (issue 24)
        from arbiter.service.replay import build_core
    except ImportError:  # a revision before it
        from arbiter.io.recording import build_core
    try:  # recording version 2: the core built with the recorded tables
        from arbiter.core.computed import Recorded
    except ImportError:  # a revision before it (its recordings hold no tables; it reads no others)
        Recorded = None

    enc = msgspec.json.Encoder()
    times: dict[str, list[int]] = {k: [] for k in KINDS}
    clock = time.perf_counter_ns
    for d in directories:
        header, records, _ = read(d)
        kinds = [kind_of(r) for r in records]
        wanted = [[enc.encode(a) for a in r.actions] for r in records]
        for _ in range(repeat):
            compute = Recorded() if Recorded else None
            core = build_core(header, compute) if compute else build_core(header)
            got = []
            for rec, kind in zip(records, kinds):
                if compute:
                    compute.load(rec.computed)  # the event's draws, if any (outside the timed call)
                t0 = clock()
                actions = core.handle(rec.event)
                t1 = clock()
                times[kind].append(t1 - t0)
                got.append(actions)
            for rec, g, w in zip(records, got, wanted):  # outside the timed calls
                if check and _decided([enc.encode(a) for a in g]) != _decided(w):
                    raise SystemExit(f"{d}: record {rec.i} replayed differently: the bench times a wrong core")
    return {"times": times, "arbiter": str(Path(arbiter.__file__).parent)}


def _decided(encoded: list[bytes]) -> list[bytes]:
    """The actions but the log's notes: what the check compares, so that a core that writes a line
    more or less (the episode's Note, since issue 24) times the same decisions on the same recordings."""
    return [a for a in encoded if not a.startswith(b'{"type":"note"')]


# ---------------------------------------------------------------------- recording


def record(directory: Path, operator: bool, episodes: int) -> Path:
    """One recording of ``flipteam arbiter`` with the simulated vehicle (and operator): see the docstring."""
    from bench.common import Stack

    args = ["--await-operator", "10", "--operator-timeout", "2"] if operator else []
    with Stack("--episodes", str(episodes), "--reset-vehicle", "--record", str(directory), "--quiet", *args) as st:
        if operator:
            st.operator("--quiet")
        st.plant("--quiet", *(["--clock", "lockstep", "--setpoint-timeout", "5"] if operator else ["--clock", "realtime"]))
        rc = st.arbiter.proc.wait(120 + 10 * episodes)
        if rc != 0:
            raise SystemExit(f"bench.handle: the arbiter exited {rc} while recording: {st.arbiter.tail()}")
    return directory


# ---------------------------------------------------------------------- the rounds


def run_worker(tree: Path | None, directories: list[str], repeat: int, prefix: tuple = (),
               check: bool = True) -> dict:
    """:func:`worker` in a fresh process (under ``prefix``, e.g. valgrind); ``tree``: a directory whose
    ``arbiter/`` is imported instead of this tree's."""
    env = dict(os.environ)
    if tree is not None:
        env["PYTHONPATH"] = os.pathsep.join(filter(None, (str(tree), env.get("PYTHONPATH"))))
    argv = [*prefix, sys.executable, str(Path(__file__).resolve()), "--worker", "--repeat", str(repeat),
            *(() if check else ("--unchecked",)), *directories]
    out = subprocess.run(argv, env=env, capture_output=True, text=True)
    if out.returncode != 0:  # one line: the worker's last (a replay that differed, an import error)
        last = (out.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise SystemExit(f"bench.handle: the worker for {tree or 'this tree'} failed: {last}")
    return json.loads(out.stdout.splitlines()[-1])


def callgrind(tree: Path | None, directories: list[str]) -> dict[str, list[int]]:
    """Instructions of each ``handle`` call, by kind: :func:`worker` replays every recording once
    under valgrind's callgrind, which dumps its counters at every ``time.perf_counter_ns`` (the
    worker calls it just before and just after each ``handle``, and nothing else does), so the
    dumps alternate: a ``handle`` call, the bookkeeping between two."""
    from arbiter.io.recording import read

    kinds = [kind_of(r) for d in directories for r in read(d)[1]]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "callgrind.out"
        run_worker(tree, directories, 1, ("valgrind", "--tool=callgrind", "--dump-before=time_perf_counter_ns",
                                          "--dump-instr=no", f"--callgrind-out-file={out}"), check=False)

        def total(n: int) -> int:
            text = Path(f"{out}.{n}").read_text()
            return int(text[text.index("\ntotals:") + 8:].split(None, 1)[0])

        # dump 1: the start, up to the first call; then 2, 4, ...: the handle calls
        counts: dict[str, list[int]] = {k: [] for k in KINDS}
        for i, kind in enumerate(kinds):
            counts[kind].append(total(2 + 2 * i))
    return counts


def export(rev: str) -> tuple[Path, str]:
    """``arbiter/`` of git revision ``rev`` in a new temporary directory, and the revision's short hash."""
    from bench.common import ROOT

    short = subprocess.run(["git", "rev-parse", "--short", rev], cwd=ROOT, check=True, capture_output=True,
                           text=True).stdout.strip()
    tree = Path(tempfile.mkdtemp(prefix=f"bench-handle-{short}-"))
    archive = subprocess.run(["git", "archive", rev, "arbiter"], cwd=ROOT, check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
    return tree, short


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recording", nargs="*", help=argparse.SUPPRESS)  # the worker's
    ap.add_argument("--recording", dest="recordings", action="append", metavar="DIR",
                    help="replay this recording (repeatable; default: record the two runs of the docstring)")
    ap.add_argument("--episodes", type=int, default=5,
                    help="episodes of the autonomy recording made (default 5; the operator's: 4x)")
    ap.add_argument("--rounds", type=int, default=5, help="rounds, each side in a fresh process (default 5)")
    ap.add_argument("--repeat", type=int, default=3, help="replays of every recording per round (default 3)")
    ap.add_argument("--against", metavar="REV", help="also time the core of git revision REV, rounds alternated")
    ap.add_argument("--callgrind", action="store_true", help="add the instructions of each call, by kind (valgrind)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--unchecked", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args.recording, args.repeat, not args.unchecked)))
        return 0
    return _bench(args)


def older_copies(dirs: list[str], into: Path) -> list[str]:
    """Copies of the recordings ``dirs`` whose headers lack the configuration fields added since
    recordings were first made (:data:`arbiter.core.config.ADDED_FIELDS`), for a core older than
    them; only recordings that do not learn, where those fields have no effect."""
    import msgspec

    from arbiter.core.config import ADDED_FIELDS

    out = []
    for i, d in enumerate(dirs):
        head, rest = (Path(d) / "events.jsonl").read_bytes().split(b"\n", 1)
        doc = msgspec.json.decode(head)
        if doc["config"].get("learn"):
            raise SystemExit(f"bench.handle: {d} learns: an older core would not replay it as recorded")
        doc["config"] = {k: v for k, v in doc["config"].items() if k not in ADDED_FIELDS}
        (into / str(i)).mkdir(parents=True)
        (into / str(i) / "events.jsonl").write_bytes(msgspec.json.encode(doc) + b"\n" + rest)
        out.append(str(into / str(i)))
    return out


def _bench(args) -> int:
    import shutil
    import statistics

    from bench.common import HostLoad, conditions, percentile, rounds_in_order, spread

    tmp = Path(tempfile.mkdtemp(prefix="bench-handle-"))
    sides: list[tuple[str, Path | None]] = [("this tree", None)]
    try:
        if args.against:
            tree, short = export(args.against)
            sides.insert(0, (short, tree))
        dirs = args.recordings or [str(record(tmp / "autonomy", False, args.episodes)),
                                   str(record(tmp / "operator", True, args.episodes * 4))]
        # The older core cannot read fields added since (its header decoding is strict): it gets
        # copies without them, which changes nothing for these recordings (learning off).
        older = {name: (older_copies(dirs, tmp / "older") if tree is not None else dirs) for name, tree in sides}
        loadavg = open("/proc/loadavg").read().split()[:3]
        # per side, per kind: the p50/p90/p99 of each round (a round: one fresh process)
        figures = {name: {k: {q: [] for q in (50, 90, 99)} for k in KINDS} for name, _ in sides}
        counts: dict[str, int] = {}
        with HostLoad() as host:
            for _, ordered in rounds_in_order(args.rounds, sides):  # alternated: A B A B ...
                for name, tree in ordered:
                    out = run_worker(tree, older[name], args.repeat)
                    for k, t in out["times"].items():
                        counts[k] = len(t) // args.repeat
                        for q in (50, 90, 99):
                            if t:
                                figures[name][k][q].append(percentile(t, q) / 1e3)
        print(f"Arbiter.handle per event kind, in process, replayed recordings {', '.join(dirs)}; "
              f"{args.rounds} rounds x {args.repeat} replays, sides alternated, each round a fresh process; "
              f"{conditions()}; load average {' '.join(loadavg)} at the start, {host}")
        print("figures: the median over the rounds of each round's percentile, in us (min..max over the rounds)")
        head = f"{'kind':<24} {'events':>6}"
        for name, _ in sides:
            head += f" | {name + ' p50':>22} {'p90':>7} {'p99':>7}"
        if len(sides) == 2:
            head += f" | {'p50 ratio':>9}"
        print(head)
        for k in KINDS:
            if not counts.get(k):
                continue
            row = f"{k:<24} {counts[k]:>6}"
            p50s = []
            for name, _ in sides:
                f = figures[name][k]
                p50s.append(statistics.median(f[50]))
                row += (f" | {p50s[-1]:7.1f} ({min(f[50]):5.1f}..{max(f[50]):5.1f})"
                        f" {statistics.median(f[90]):7.1f} {statistics.median(f[99]):7.1f}")
            if len(sides) == 2:
                row += f" | {p50s[1] / p50s[0]:9.2f}"
            print(row)
        goal = [statistics.median(figures[name][GOAL][50]) for name, _ in sides if figures[name][GOAL][50]]
        if goal:
            print(f"goal: {GOAL} p50 <= 20 us: {spread(figures[sides[-1][0]][GOAL][50], '{:.1f}', ' us')} "
                  f"-> {'met' if goal[-1] <= 20 else 'NOT met'}")
        if args.callgrind:
            instructions = {name: callgrind(tree, dirs) for name, tree in sides}
            print("callgrind: instructions per handle call, median (p90) over one replay of the recordings")
            for k in KINDS:
                if counts.get(k):
                    row = f"{k:<24} {counts[k]:>6}"
                    for name, _ in sides:
                        c = instructions[name][k]
                        row += f" | {name:>10} {statistics.median(c):>9,.0f} ({percentile(c, 90):>9,.0f})"
                    if len(sides) == 2:
                        a, b = (statistics.median(instructions[name][k]) for name, _ in sides)
                        row += f" | ratio {b / a:.2f}"
                    print(row)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        for _, tree in sides:
            if tree is not None:
                shutil.rmtree(tree, ignore_errors=True)
    return 0


if __name__ == "__main__":
    if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
        sys.path.pop(0)  # run as a script (the worker): bench/'s modules must not shadow any other
    raise SystemExit(main())
