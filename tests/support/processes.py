"""Real processes on loopback for the router and docker tests: start, wait until a Zenoh router
admits a session, stop (the tools' one way) and check that nothing was left behind."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from arbiter.io.zenoh_session import ZenohOptions, ZenohSetupError, open_session
from arbiter.tools.processes import die_with_parent, free_endpoint, free_port, stop  # noqa: F401  (the tests take them from here)

ROOT = Path(__file__).resolve().parents[2]


def flipteam_command() -> list[str]:
    """The installed ``flipteam`` script (what the image's ENTRYPOINT runs), else ``python -m arbiter``."""
    script = Path(sys.executable).with_name("flipteam")
    if script.exists():
        return [str(script)]
    found = shutil.which("flipteam")
    return [found] if found else [sys.executable, "-m", "arbiter"]


def start(args: list[str]) -> subprocess.Popen:
    """``flipteam ARGS`` as a child process, stdout/stderr captured; it gets SIGTERM if the test
    process dies (so a crashed or killed pytest leaves no router behind)."""
    env = dict(os.environ, PYTHONFAULTHANDLER="1")
    return subprocess.Popen(flipteam_command() + list(args), cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=die_with_parent())


def descendants(pid: int) -> set[int]:
    """Every live process below ``pid`` (read from /proc)."""
    parents: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            parents.setdefault(ppid, []).append(int(d.name))
    out, todo = set(), [pid]
    while todo:
        for child in parents.get(todo.pop(), []):
            out.add(child)
            todo.append(child)
    return out


def stop_checked(proc: subprocess.Popen, timeout: float = 10.0, sig: int = signal.SIGTERM) -> tuple[int | None, str]:
    """``sig`` (:func:`arbiter.tools.processes.stop`, SIGABRT after ``timeout`` s: PYTHONFAULTHANDLER
    prints the threads' stacks); return ``(exit status, stderr)``, status None if it had to be
    aborted. Asserts that no child process of it outlives it."""
    kids = descendants(proc.pid)
    rc, err = stop(proc, timeout, sig, then=signal.SIGABRT, read=True)
    orphans = [p for p in kids if Path(f"/proc/{p}").exists()]
    assert not orphans, f"left behind: {orphans}"
    return rc, err


def wait_for_router(endpoint: str, proc: subprocess.Popen | None = None, timeout: float = 60.0,
                    auth_file: str | None = None) -> float:
    """Seconds until a client session to ``endpoint`` (with ``auth_file``'s credentials) opens
    (and is closed again); AssertionError at once if ``proc`` exits first."""
    t0 = time.monotonic()
    while True:
        try:
            open_session(ZenohOptions(mode="client", connect=(endpoint,), auth_file=auth_file)).close()
            return time.monotonic() - t0
        except ZenohSetupError:
            if proc is not None and proc.poll() is not None:
                raise AssertionError(f"exited {proc.returncode}: {proc.communicate()[1]}") from None
            if time.monotonic() - t0 > timeout:
                raise
            time.sleep(0.05)


def start_router(args: list[str], endpoint: str, auth_file: str | None = None, timeout: float = 60.0):
    """``flipteam router ARGS`` listening on ``endpoint``, once it admits a session; stopped again
    (never left running) if it does not."""
    proc = start(["router", *args])
    try:
        wait_for_router(endpoint, proc, timeout, auth_file)
    except BaseException:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()
        raise
    return proc


def one_line_error(rc: int, err: str, prog: str) -> str:
    """The single stderr line of a usage error (exit 2, no traceback)."""
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, (rc, err)
    assert lines[0].startswith(f"{prog}: error: "), lines
    return lines[0]
