"""Two arbiters of one vehicle, the active and its standby, as real processes (issue 27 §1), for
tests/system/test_standby.py and bench/failover.py: plant_sim realtime at 50 Hz with a MAVLink
link to each arbiter (``--mavlink`` twice) and a .tlog, the arbiters on Zenoh (peers that
connect to each other, or clients of a ``flipteam router``), and operator_sim connected to both.

:meth:`Pair.cycle` kills the active arbiter with SIGKILL, waits for the standby's takeover, and
starts the killed one again as a primary (it finds the lease held and follows). What is judged
is read from the vehicle's own .tlog (who sent each setpoint, the vehicle's HEARTBEAT mode) and
from the arbiters' recordings.
"""

from __future__ import annotations

import json
import os
import secrets
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

from pymavlink import mavutil

from arbiter.tools.processes import Child, free_endpoint, free_port
from arbiter.wire import protocol as P
from tests.support.processes import wait_for_router
from tests.support.stack import RecordTail, forwards, published, wait_until

FAILSAFE_MODE = 2  # the generic vehicle's HEARTBEAT custom_mode in failsafe (docs/wire.md)
COMPONENTS = {"a": 191, "b": 192}


@dataclass
class Kill:
    """One kill -9 (or SIGSTOP) of the active arbiter: who, when (unix time), and the standby that took over."""

    victim: str
    t: float
    heir: str
    under: str  # the authority the victim's last state said
    victim_record: Path
    heir_record: Path
    back: str = ""  # the killed one's line as it came back: it found the lease held, or saw the heir's stream
    woken: float | None = None  # a hung one's SIGCONT (unix time)


@dataclass
class Pair:
    tmp: Path
    router: bool = False
    args: tuple = ("--policy", "theorem")
    kills: list[Kill] = field(default_factory=list)
    #: with ``router``: the router's access control (docker/acl.py's JSON); each role then presents
    #: its identity's credentials (``arbiter-v1``, ``operator-v1``), the router holds the users
    acl: dict | None = None

    def __post_init__(self):
        self.tmp = Path(self.tmp)
        self.ports = {n: free_port() for n in COMPONENTS}
        self.endpoints = {n: free_endpoint() for n in COMPONENTS}
        self.children: dict[str, Child] = {}
        self.records: list[Path] = []  # every arbiter's recording, in start order
        self.record_of: dict[str, Path] = {}
        self._tails: dict[Path, RecordTail] = {}
        self.hub = None
        self.auth: dict[str, list[str]] = {"arbiter": [], "operator": []}
        if self.router:
            self.hub_endpoint, secured = free_endpoint(), []
            if self.acl is not None:
                users = {role: f"{role}-v1:{secrets.token_hex(8)}\n" for role in self.auth}
                for role, line in users.items():
                    self.auth[role] = ["--auth-file", _secret(self.tmp / f"auth-{role}", line)]
                (self.tmp / "acl.json").write_text(json.dumps(self.acl))
                secured = ["--users", _secret(self.tmp / "users", "".join(users.values())),
                           "--acl", str(self.tmp / "acl.json")]
            self.hub = Child("router", ["router", "--listen", self.hub_endpoint, *secured])
            wait_for_router(self.hub_endpoint, self.hub.proc, auth_file=(self.auth["arbiter"] or [None, None])[1])
        self.start("a", "primary")
        self.wait_line("a", "role primary")
        self.start("b", "standby")
        self.active = "a"
        zen = ["--mode", "client", "--connect", self.hub_endpoint] if self.router else \
            ["--connect", self.endpoints["a"], "--connect", self.endpoints["b"]]
        self.operator = Child("operator", ["operator", *zen, *self.auth["operator"], "--lease-ms", "1000"])
        self.tlog = self.tmp / "plant.tlog"
        self.plant = Child("plant", ["plant", *(x for n in COMPONENTS for x in ("--mavlink", f"udpout:127.0.0.1:{self.ports[n]}")),
                                     "--clock", "realtime", "--tlog", str(self.tlog)])

    def zenoh(self, name: str) -> list[str]:
        if self.router:
            return ["--mode", "client", "--connect", self.hub_endpoint]
        other = "b" if name == "a" else "a"
        return ["--listen", self.endpoints[name], "--connect", self.endpoints[other]]

    def start(self, name: str, role: str) -> Child:
        rec = self.tmp / f"{name}{len(self.records)}"
        self.records.append(rec)
        self.record_of[name] = rec
        self.children[name] = Child(name, ["arbiter", "--role", role, "--component-id", str(COMPONENTS[name]),
                                           "--mavlink", f"udpin:127.0.0.1:{self.ports[name]}", *self.zenoh(name),
                                           *self.auth["arbiter"],
                                           "--record", str(rec), *self.args])
        return self.children[name]

    def wait_line(self, name: str, fragment: str, timeout: float = 60.0, after: int = 0) -> int:
        child = self.children[name]

        def found():
            if child.proc.poll() is not None:
                raise AssertionError(f"{name} exited {child.proc.returncode}: {child.tail(5)}")
            return next((i + 1 for i, ln in enumerate(child.lines[after:], start=after) if fragment in ln), None)

        return wait_until(found, timeout, f"{name}: {fragment!r}") - 1

    def records_of(self, rec: Path) -> list:
        tail = self._tails.get(rec)
        if tail is None:
            tail = self._tails[rec] = RecordTail(rec)
        return tail.records()

    def cycle(self, under: str | None = None, steps: int = 5, phase: float = 0.0, timeout: float = 60.0,
              hang: bool = False) -> Kill:
        """Once the standby follows and the active has sent ``steps`` more setpoints (and, if
        ``under``, its last state has that authority), and ``phase`` s after that setpoint (where in
        the 0.1 s step the kill falls): kill -9 the active, wait for the standby's takeover, start
        the killed one again as a primary and wait until it follows. ``hang``: SIGSTOP instead (the
        process hangs, its lease held), and once the standby took over, SIGCONT: the same process
        wakes, and is waited for until it steps back."""
        victim, heir = self.active, "b" if self.active == "a" else "a"
        self.wait_line(heir, "standby: following", timeout)
        self.wait_line(heir, "operator alive", timeout)  # it hears the operator (a peer reconnects in seconds)
        rec = self.record_of[victim]
        n0 = len(forwards(self.records_of(rec)))

        def ready():
            records = self.records_of(rec)
            states = published(records[-200:], "state")
            last = states[-1][1].authority if states else None
            return len(forwards(records)) >= n0 + steps and (under is None or last == under) and last

        last = wait_until(ready, timeout, f"{steps} steps of {victim}" + (f" under {under}" if under else ""), poll=0.005)
        time.sleep(phase)  # not for correctness: where the kill falls in the step
        mark = len(self.children[heir].lines)
        t, proc = time.time(), self.children[victim].proc
        os.kill(proc.pid, signal.SIGSTOP if hang else signal.SIGKILL)
        if not hang:
            proc.wait(10)
        self.wait_line(heir, "FAILOVER", timeout, after=mark)
        kill = Kill(victim, t, heir, last, rec, self.record_of[heir])
        self.kills.append(kill)
        if hang:
            back = len(self.children[victim].lines)
            kill.woken = time.time()
            os.kill(proc.pid, signal.SIGCONT)
        else:
            back = 0
            self.start(victim, "primary")
        kill.back = self.children[victim].lines[self.wait_line(victim, "standby: ", timeout, after=back)]
        self.active = heir
        return kill

    def stop(self) -> None:
        for c in self.children.values():  # one left hung (a failed cycle) would not hear SIGTERM
            if c.proc.poll() is None:
                os.kill(c.proc.pid, signal.SIGCONT)
        for c in (self.plant, self.operator, *self.children.values(), self.hub):
            if c is not None:
                c.stop()


def _secret(path: Path, text: str) -> str:
    path.write_text(text)
    os.chmod(path, 0o600)
    return str(path)


def tlog_setpoints(tlog) -> list[tuple[float, int, int]]:
    """(unix time, time_boot_ms, component) of every SET_POSITION_TARGET_LOCAL_NED the vehicle received."""
    log = mavutil.mavlink_connection(str(tlog))
    out = []
    while (m := log.recv_match(type="SET_POSITION_TARGET_LOCAL_NED")) is not None:
        out.append((m._timestamp, m.time_boot_ms, m.get_srcComponent()))
    return out


def tlog_heartbeats(tlog, component: int) -> list[float]:
    """Unix times of the HEARTBEATs the vehicle received from ``component``."""
    log = mavutil.mavlink_connection(str(tlog))
    out = []
    while (m := log.recv_match(type="HEARTBEAT")) is not None:
        if m.get_srcComponent() == component:
            out.append(m._timestamp)
    return out


def tlog_failsafes(tlog) -> int:
    """HEARTBEATs of the vehicle (component 1) in failsafe mode."""
    log = mavutil.mavlink_connection(str(tlog))
    n = 0
    while (m := log.recv_match(type="HEARTBEAT")) is not None:
        n += m.get_srcComponent() == 1 and m.custom_mode == FAILSAFE_MODE
    return n


def senders_per_step(setpoints) -> dict[int, set[int]]:
    """time_boot_ms of a step -> the components whose setpoints for it the vehicle received."""
    by: dict[int, set[int]] = {}
    for _, ms, comp in setpoints:
        by.setdefault(ms, set()).add(comp)
    return by


@dataclass
class Takeover:
    """One takeover as the vehicle saw it: the last step of the old sender and the first of the
    new, the steps neither sent between them (held: the vehicle flew the last setpoint on), the
    new sender's setpoints for steps the old had sent (resent), and the time from the kill to the
    vehicle's first setpoint of the new sender."""

    held: int
    resent: int
    seconds: float


def takeovers(setpoints, kills: list[Kill], dt_ms: int = 100) -> list[Takeover]:
    out = []
    for kill in kills:
        old, new = COMPONENTS[kill.victim], COMPONENTS[kill.heir]
        before = [(t, ms) for t, ms, c in setpoints if c == old and t <= kill.t]
        after = [(t, ms) for t, ms, c in setpoints if c == new and t > kill.t]
        if not before or not after:
            continue
        last_ms, (t_first, first_ms) = max(ms for _, ms in before), after[0]
        resent = len({ms for _, ms in after if ms <= last_ms})
        out.append(Takeover(max(0, (first_ms - last_ms) // dt_ms - 1), resent, t_first - kill.t))
    return out


def first_decisions(records) -> list:
    """The Decision messages a recording published, in order."""
    return [m for _, m in published(records, "decision") if isinstance(m, P.Decision)]
