"""Child processes and loopback ports: what ``flipteam demo``, the tests and the benchmarks share.

Here rather than in tests/ because the demo needs them too (``arbiter.*`` never imports tests);
tests/ and bench/ import them from here.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A port on 127.0.0.1 that was free a moment ago: UDP (MAVLink) by default, ``socket.SOCK_STREAM``
    for TCP (a Zenoh endpoint). Another process may take it before it is used: good enough on loopback."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_endpoint() -> str:
    """A Zenoh TCP endpoint on loopback that was free a moment ago: ``tcp/127.0.0.1:PORT``."""
    return f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"


def free_ports(n: int, kind: int = socket.SOCK_DGRAM) -> int:
    """A base port with ``n`` consecutive free ports (probed): a fleet's vehicle i is on base + i - 1.
    The candidates start at a random port (not always 20000): several test runs on one host would
    otherwise probe the same base at the same moment and collide (seen in CI: "address already in use")."""
    start = random.randrange(20000, 60000)
    for base in range(start, start + 40000, 997):
        base = 20000 + (base - 20000) % (60000 - 20000)
        if base + n > 65536:
            continue
        socks = []
        try:
            for i in range(n):
                s = socket.socket(socket.AF_INET, kind)
                socks.append(s)
                s.bind(("127.0.0.1", base + i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError(f"no {n} consecutive free ports")


def die_with_parent(sig: int = signal.SIGTERM):
    """A ``preexec_fn``: the child gets ``sig`` when its parent dies, even by SIGKILL (Linux prctl
    PR_SET_PDEATHSIG; elsewhere nothing), so no run leaves orphans behind."""
    def arm() -> None:  # runs in the child between fork and exec
        try:
            ctypes.CDLL(None, use_errno=True).prctl(1, sig)
        except (OSError, AttributeError):
            pass
    return arm if sys.platform.startswith("linux") else None


def stop(proc: subprocess.Popen, timeout: float = 10.0, sig: int = signal.SIGTERM, *, then: int = signal.SIGKILL,
         read: bool = False) -> tuple[int | None, str | None]:
    """End a child: ``sig``, ``timeout`` s for it to exit, then ``then`` (SIGKILL; SIGABRT makes a
    child run with PYTHONFAULTHANDLER print its threads' stacks first) and wait for it. A child that
    leads a process group of its own (started in a session of its own, as bench/common.py's
    ``spawn`` does) is signalled as that group, so that what it started ends with it. The one way
    the tools, the tests and the benchmarks stop a child.

    Returns ``(exit status, stderr)``: the status None if it did not exit in time and ``then`` ended
    it; with ``read`` its pipes are read meanwhile (``Popen.communicate``, so that a full pipe does
    not hold it up) and stderr is what it wrote there, else None (its pipes are someone else's)."""
    def send(s: int) -> None:
        with contextlib.suppress(ProcessLookupError):
            if os.getpgid(proc.pid) == proc.pid != os.getpgrp():
                os.killpg(proc.pid, s)
            else:
                proc.send_signal(s)

    def wait(t: float | None) -> str | None:
        if read:
            return proc.communicate(timeout=t)[1]
        proc.wait(t)
        return None

    if proc.poll() is None:
        send(sig)
    try:
        err = wait(timeout)
    except subprocess.TimeoutExpired:
        send(then)
        return None, wait(None)
    return proc.returncode, err


def stat_cpu_seconds(path: str) -> float | None:
    """CPU time (user + system) in a Linux ``/proc/.../stat`` file (a process's or a thread's),
    None once it has gone."""
    try:
        with open(path) as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def cpu_seconds(pid: int) -> float | None:
    """CPU time (user + system) process ``pid`` has used so far (Linux /proc), None once it has gone."""
    return stat_cpu_seconds(f"/proc/{pid}/stat")


class Child:
    """A ``flipteam`` subcommand as a process (``python -m arbiter ARGV``); stderr read line by line
    on a thread (so the pipe never fills), ``on_line`` called with each line."""

    def __init__(self, name: str, argv: list[str], on_line=None):
        self.name = name
        self.lines: list[str] = []
        self.on_line = on_line
        self.proc = subprocess.Popen([sys.executable, "-m", "arbiter", *argv], stdin=subprocess.DEVNULL,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                     preexec_fn=die_with_parent())
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            line = line.rstrip("\n")
            self.lines.append(line)
            if self.on_line is not None:
                self.on_line(line)

    def stop(self, timeout: float = 10.0) -> int | None:
        """SIGTERM, SIGKILL after ``timeout`` s (:func:`stop`); the exit status, None if killed."""
        rc, _ = stop(self.proc, timeout)
        self._reader.join(2.0)
        return rc

    def cpu_seconds(self) -> float | None:
        return cpu_seconds(self.proc.pid)

    def tail(self, n: int = 3) -> str:
        return " | ".join(self.lines[-n:])


def run_until_done(arbiter: Child, others: list[Child], limit: float, what: str, t0: float | None = None,
                   each=None) -> None:
    """Wait for ``arbiter`` to exit 0 while ``others`` (vehicles, operators) keep running: a
    RuntimeError, one line, if one of them exits first, if ``limit`` s pass since ``t0`` (default:
    now), or if the arbiter exits non-zero. ``each()`` is called at every poll (e.g. to sample CPU)."""
    t0 = time.monotonic() if t0 is None else t0
    while arbiter.proc.poll() is None:
        if each is not None:
            each()
        for c in others:
            if c.proc.poll() is not None:
                raise RuntimeError(f"the {c.name} exited early ({c.proc.returncode}): {c.tail()}")
        if time.monotonic() - t0 > limit:
            raise RuntimeError(f"the {what} took over {limit:.0f} s: {arbiter.tail()}")
        time.sleep(0.05)
    if arbiter.proc.returncode != 0:
        arbiter.stop()
        raise RuntimeError(f"the arbiter exited with {arbiter.proc.returncode}: {arbiter.tail()}")
