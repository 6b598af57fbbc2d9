"""The live system on loopback for the integration and fault tests: plant_sim, the arbiter and
operator_sim as real processes (``flipteam`` subcommands), real UDP MAVLink, real Zenoh sessions.
What the tests read back is the arbiter's own recording (:mod:`arbiter.io.recording`) and the
processes' ``stats`` lines."""

from __future__ import annotations

import contextlib
import json
import os
import socket
import time
from pathlib import Path

import msgspec

from arbiter.wire import protocol as P
from arbiter.core.arbitration import Forward, Note, Publish
from arbiter.tools.processes import Child, free_port
from arbiter.io import recording
from arbiter.io.zenoh_session import ZenohOptions, ZenohSetupError, close_session, open_session


def wait_until(predicate, timeout: float, what: str = "condition", poll: float = 0.02):
    """Poll ``predicate`` until it returns something true; AssertionError after ``timeout`` s."""
    end = time.monotonic() + timeout
    while True:
        v = predicate()
        if v:
            return v
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(poll)


def stats_line(child: Child, prog: str) -> dict:
    """The JSON of a process's last ``flipteam PROG: stats {...}`` line (printed at exit)."""
    head = f"flipteam {prog}: stats "
    line = next(ln for ln in reversed(child.lines) if ln.startswith(head))
    return json.loads(line[len(head):])


class RecordTail:
    """A recording being written, read incrementally: each :meth:`records` call parses only the
    complete lines appended since the last one (the file offset and the records parsed so far
    are kept), so polling a growing ``events.jsonl`` costs what is new, not the whole file again.
    A last line not yet ended by its newline (the recorder is writing it, or was killed while it
    did) is left for the next call. What it returns is what ``recording.read(directory)[1]``
    returns for the complete lines: the same validation (the header's format and version, each
    record's index), the same :class:`~arbiter.io.recording.RecordingError` when there is no
    recording (yet)."""

    def __init__(self, directory) -> None:
        self.directory = Path(directory)
        self.path = self.directory / recording.EVENTS
        self.offset = 0  # bytes of the file parsed: complete lines only
        self.header: recording.Header | None = None
        self._records: list[recording.Record] = []
        self._identity: tuple[int, int] | None = None  # (st_dev, st_ino) of the file read

    def records(self) -> list:
        """Every record so far (a new list each call: the caller may keep or slice it)."""
        try:
            with open(self.path, "rb") as f:
                st = os.fstat(f.fileno())
                identity = (st.st_dev, st.st_ino)
                if identity != self._identity or st.st_size < self.offset:  # another file now: start over
                    self._identity, self.offset, self.header, self._records = identity, 0, None, []
                f.seek(self.offset)
                data = f.read()
        except FileNotFoundError:
            raise recording.RecordingError(f"{self.directory}: no recording here ({recording.EVENTS} not found)") from None
        end = data.rfind(b"\n") + 1  # the complete lines; the rest waits for its newline
        for line in data[:end].split(b"\n")[:-1]:
            self._parse(line)
        self.offset += end
        return list(self._records)

    def _parse(self, line: bytes) -> None:
        where = f"{self.path}:{len(self._records) + (2 if self.header is not None else 1)}"
        if self.header is None:
            try:
                header = recording._decode_header(line)
            except (msgspec.DecodeError, msgspec.ValidationError) as exc:
                raise recording.RecordingError(f"{where}: not a recording header: {exc}") from None
            if header.format != recording.FORMAT or header.version not in recording.READABLE:
                raise recording.RecordingError(f"{where}: format {header.format!r} version {header.version}")
            self.header = header
            return
        try:
            rec = recording._record_decoder.decode(line)
        except (msgspec.DecodeError, msgspec.ValidationError) as exc:
            raise recording.RecordingError(f"{where}: corrupt record: {exc}") from None
        if rec.i != len(self._records):
            raise recording.RecordingError(f"{where}: record {rec.i} where {len(self._records)} was expected")
        self._records.append(rec)


class Stack:
    """plant + arbiter (+ operator) on fresh loopback ports.

    ``mavlink_port``: the port the plant sends to (default: the arbiter's; a fault proxy's
    vehicle port to put one in between). ``router``: a Zenoh router endpoint; both sessions then
    run in client mode through it instead of the arbiter's embedded peer listener.
    """

    def __init__(self, tmp_path, *arbiter_args, clock="lockstep", operator=True, operator_args=(),
                 plant_args=(), udp=None, mavlink_port=None, router=None, reset_vehicle=True,
                 await_operator=10, start=True):
        self.tmp_path = Path(tmp_path)
        self.udp = udp if udp is not None else free_port()
        self.mavlink_port = self.udp if mavlink_port is None else mavlink_port
        self.endpoint = router or f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
        self.router = router
        self.record = self.tmp_path / "rec"
        self.arbiter_args = list(arbiter_args) + (["--reset-vehicle"] if reset_vehicle else []) \
            + ["--await-operator", str(await_operator)]
        self.operator_args = list(operator_args)
        self.plant_args = ["--clock", clock, *plant_args]
        self.arbiter = self.operator = self.plant = None
        self.plants: list[Child] = []  # every plant started, the current one last
        self._tails: dict[Path, RecordTail] = {}  # records(): one incremental reader per directory
        if start:
            self.start_arbiter()
            if operator:
                self.start_operator()
            self.start_plant()

    def zenoh_args(self, role: str) -> list[str]:
        if self.router is not None:
            return ["--mode", "client", "--connect", self.router]
        return ["--listen" if role == "arbiter" else "--connect", self.endpoint]

    def start_arbiter(self, record=None, args=None) -> Child:
        """The arbiter (again, after a crash: ``record`` a new directory; ``args`` instead of the
        constructor's)."""
        self.record = Path(record) if record is not None else self.record
        self.arbiter = Child("arbiter", ["arbiter", "--mavlink", f"udpin:127.0.0.1:{self.udp}",
                                         *self.zenoh_args("arbiter"), "--record", str(self.record),
                                         *(self.arbiter_args if args is None else args)])
        return self.arbiter

    def start_operator(self) -> Child:
        self.operator = Child("operator", ["operator", *self.zenoh_args("operator"), "--lease-ms", "1000",
                                           *self.operator_args])
        return self.operator

    def start_plant(self, extra=()) -> Child:
        self.plant = Child("plant", ["plant", "--mavlink", f"udpout:127.0.0.1:{self.mavlink_port}",
                                     *self.plant_args, *extra])
        self.plants.append(self.plant)
        return self.plant

    def wait_line(self, child: Child, fragment: str, timeout: float = 30.0, after: int = 0) -> int:
        """Index of the first stderr line of ``child`` from ``after`` on holding ``fragment``."""
        def found():
            if child.proc.poll() is not None and not any(fragment in ln for ln in child.lines[after:]):
                raise AssertionError(f"{child.name} exited {child.proc.returncode} before "
                                     f"{fragment!r}: {child.tail(5)}")
            return next((i + 1 for i, ln in enumerate(child.lines[after:], start=after) if fragment in ln), None)

        return wait_until(found, timeout, f"{child.name}: {fragment!r}") - 1

    def wait_arbiter(self, timeout=60.0) -> int:
        self.arbiter.proc.wait(timeout)
        return self.arbiter.stop()

    def stop(self):
        for c in (*self.plants, self.operator, self.arbiter):
            if c is not None:
                c.stop()

    def records(self, record=None):
        """The records of the arbiter's recording (``record``: another directory) so far, read
        incrementally (:class:`RecordTail`): a test may poll it every 20 ms."""
        d = Path(record if record is not None else self.record)
        tail = self._tails.get(d)
        if tail is None:
            tail = self._tails[d] = RecordTail(d)
        return tail.records()

    def stats(self) -> dict:
        return stats_line(self.arbiter, "arbiter")


def fly_fleet(arbiter_args: list[str], peers: list[tuple[str, list[str]]], n: int, base: int,
              timeout: float) -> tuple[Child, list[dict]]:
    """``flipteam arbiter ARBITER_ARGS`` (``--fleet n``, udpin from port ``base``), the Zenoh ``peers``
    ((name, flipteam arguments): the operators) and a lockstep plant per vehicle: run until the arbiter
    exits 0, stop everything; the arbiter and its per-vehicle exit stats."""
    procs = [Child("arbiter", ["arbiter", *arbiter_args])]
    try:
        procs += [Child(name, argv) for name, argv in peers]
        procs += [Child(f"plant{i}", ["plant", "--mavlink", f"udpout:127.0.0.1:{base + i - 1}", "--clock", "lockstep",
                                      "--setpoint-timeout", "5", "--quiet"]) for i in range(1, n + 1)]
        assert procs[0].proc.wait(timeout) == 0, procs[0].tail(10)
    finally:
        for c in reversed(procs):
            c.stop()
    return procs[0], [json.loads(ln.split(" stats ", 1)[1]) for ln in procs[0].lines if " stats " in ln]


def fly_split_fleet(arbiters: list[list[str]], person: list[str], bases: list[int], per: int, router,
                    timeout: float = 600) -> tuple[int | None, str]:
    """A fleet served by several arbiter processes (``arbiters``: each one's flipteam arguments, its
    vehicles on the udpin ports from ``bases[j]``, ``per`` each), one person (``person``: its flipteam
    arguments) and a lockstep plant per vehicle: run until every arbiter exits 0, then stop
    everything, the ``router`` process last: its exit status and stderr (:func:`stop_checked`)."""
    from tests.support.processes import stop_checked

    procs = []
    try:
        procs += [Child(f"arbiter{j + 1}", argv) for j, argv in enumerate(arbiters)]
        procs.append(Child("person", person))
        for j, base in enumerate(bases):
            procs += [Child(f"plant{1 + per * j + i}", ["plant", "--mavlink", f"udpout:127.0.0.1:{base + i}", "--clock",
                                                        "lockstep", "--setpoint-timeout", "5", "--quiet"])
                      for i in range(per)]
        for arbiter in procs[:len(arbiters)]:
            assert arbiter.proc.wait(timeout) == 0, arbiter.tail(10)
    finally:
        for c in reversed(procs):
            c.stop()
        stopped = stop_checked(router)
    return stopped


@contextlib.contextmanager
def client(endpoint: str, timeout: float = 30.0):
    """A client session to the arbiter's embedded Zenoh (or a router), once it listens."""
    end = time.monotonic() + timeout
    while True:
        try:
            s = open_session(ZenohOptions(mode="client", connect=(endpoint,)))
            break
        except ZenohSetupError:
            if time.monotonic() > end:
                raise
            time.sleep(0.1)
    try:
        yield s
    finally:
        close_session(s)


class Refusals:
    """The arbiter's refusal counts as its ``diagnostics`` publications give them (at 1 Hz, so
    only for a run that goes on until stopped): ``with Refusals(endpoint) as refused: ...``, then
    ``refused.wait(predicate, what)`` polls the latest ``refused`` map."""

    def __init__(self, endpoint: str, auth_file: str | None = None, vehicle: str = "v1"):
        self.endpoint, self.auth_file, self.key = endpoint, auth_file, f"flipteam/{vehicle}/diagnostics"
        self.last: dict = {}

    def __enter__(self) -> "Refusals":
        opts = ZenohOptions(mode="client", connect=(self.endpoint,), auth_file=self.auth_file)
        self.session = wait_until(lambda: _try_open(opts), 60, f"a Zenoh session to {self.endpoint}")
        self._sub = self.session.declare_subscriber(self.key, self._on)
        return self

    def _on(self, smp) -> None:
        self.last = dict(P.decode(smp.payload.to_bytes()).fields.get("refused") or {})

    def wait(self, predicate, what: str, timeout: float = 120.0, arbiter: Child | None = None) -> dict:
        """Poll until ``predicate(refused)``; AssertionError at once if ``arbiter`` has exited."""
        def ready():
            if arbiter is not None and arbiter.proc.poll() is not None:
                raise AssertionError(f"the arbiter exited {arbiter.proc.returncode} before {what}: {arbiter.tail(5)}")
            return predicate(self.last)

        try:
            wait_until(ready, timeout, what, poll=0.05)
        except AssertionError as e:
            raise AssertionError(f"{e} (refused at the end: {self.last})") from None
        return self.last

    def __exit__(self, *exc) -> None:
        self._sub.undeclare()
        close_session(self.session)


def _try_open(opts: ZenohOptions):
    try:
        return open_session(opts)
    except ZenohSetupError:
        return None


def published(records, channel):
    """``(now, message)`` of every publication of the core on ``flipteam/<v>/<channel>``."""
    return [(r.event.now, P.decode(a.payload)) for r in records for a in r.actions
            if isinstance(a, Publish) and a.key.endswith("/" + channel)]


def forwards(records):
    """``(now, Forward)`` of every setpoint the core forwarded (resends included)."""
    return [(r.event.now, a) for r in records for a in r.actions if isinstance(a, Forward)]


def notes(records):
    return [(r.event.now, a.text) for r in records for a in r.actions if isinstance(a, Note)]


REPORT_ENV = "FLIPTEAM_FAULT_REPORT"


def report(test: str, fault: str, behaviour: str, recovery: str, lost: str, **figures) -> None:
    """One row of docs/faults.md: appended as a JSON line to the file named by
    ``$FLIPTEAM_FAULT_REPORT`` when it is set (``bench/fault_report.py`` sets it and assembles the
    table); always printed."""
    row = {"test": test, "fault": fault, "behaviour": behaviour, "recovery": recovery, "lost": lost,
           "figures": figures}
    print(f"fault report: {json.dumps(row)}")
    path = os.environ.get(REPORT_ENV)
    if path:
        with open(path, "a", encoding="utf-8") as f:
            f.write(json.dumps(row) + "\n")
