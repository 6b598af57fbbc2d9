"""``flipteam router``: a Zenoh router as a Python process (eclipse-zenoh, ``mode: "router"``).

No zenohd binary is on PyPI or Debian, so the deployment's router is this: one session in router
mode that listens on the given endpoints, optionally connects to routers on other machines, and
routes between every client and peer attached to it (``flipteam/<vehicle>/**`` for each vehicle).
Optionally it authenticates sessions against a dictionary file (``--users``, ``user:password``
lines) and applies zenoh's ``access_control`` from a JSON file (``--acl``).

ACL denials are counted (:class:`AclDenials`). eclipse-zenoh 1.10 has no counter for them (no ACL
statistics, nothing in the admin space): it only *logs* each message its access control drops, at
TRACE level, as ``<zid> on <subject> is unauthorized to Put (ingress) on <key>`` (or ``Using cached
result: <zid> is unauthorized to ...`` for a declared key expression) followed by ``Msg
intercepted!``. With ``--acl``, the router turns that log on for the interceptor modules only,
reads it from a pipe, and counts one denial per ``Msg intercepted!``, attributed to the user,
action and key of the preceding ``unauthorized`` line of the same thread. The first denial of each
(user, action, key) is reported on stderr at once; the totals are in the exit stats line
(``flipteam router: stats {"acl_denied": N, "acl_denied_by": {...}}``). Other zenoh log lines
(``RUST_LOG``, default warn) go to stdout as before. See docs/security.md.

Exit status: 0 after SIGINT/SIGTERM or ``--duration``; 2 for a bad flag, a bad endpoint, an
unreadable users/ACL file or a busy listen port, reported as one line on stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import threading
import time

from ..io.cli import ConfigError, OneLineParser, add_zenoh_flags, non_negative, run_command, zenoh_options

PROG = "flipteam router"
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def build_parser() -> argparse.ArgumentParser:
    ap = OneLineParser(prog=PROG, description="A Zenoh router: the meeting point of arbiters, operators and "
                                        "other routers.")
    # No --mode (always a router) and no --auth-file: it checks credentials (--users), it presents none.
    add_zenoh_flags(ap, modes=None, auth_file=False,
                    listen=f"endpoint to listen on (default {DEFAULT_LISTEN}; tcp/0.0.0.0:7447 in a container)",
                    connect="router on another machine to connect to, retried in the background until it "
                            "comes up")
    ap.add_argument("--users", metavar="FILE",
                    help="zenoh dictionary file (user:password lines): only sessions presenting one of "
                         "these credentials are admitted")
    ap.add_argument("--acl", metavar="FILE",
                    help="JSON file holding zenoh's access_control object (enabled, default_permission, "
                         "rules, subjects, policies)")
    ap.add_argument("--no-acl-count", action="store_true",
                    help="do not count ACL denials (counting turns on zenoh's TRACE log of its interceptors, "
                         "which costs router CPU on every message; docs/security.md)")
    ap.add_argument("--duration", type=non_negative, metavar="S", help="exit 0 after S seconds (default: run until signalled)")
    ap.add_argument("--quiet", action="store_true", help="print nothing but errors")
    return ap


def _read_acl(path: str) -> dict:
    """The ``access_control`` object from a JSON file; a one-line error for anything else."""
    try:
        with open(path, encoding="utf-8") as f:
            acl = json.load(f)
    except OSError as exc:
        raise ConfigError(f"--acl {path}: cannot read ({exc.strerror or exc.__class__.__name__})") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise ConfigError(f"--acl {path}: not JSON ({str(exc).splitlines()[0]})") from None
    if not isinstance(acl, dict):
        raise ConfigError(f"--acl {path}: expected a JSON object (zenoh's access_control)")
    return acl


def _options(argv):
    """Parse and validate; return ``(ZenohOptions, duration, quiet, count ACL denials)`` or raise
    ConfigError."""
    args = build_parser().parse_args(argv)
    extra = {"access_control": _read_acl(args.acl)} if args.acl is not None else {}
    if not args.listen:  # a router listens: --connect alone still listens on the default
        args.listen = [DEFAULT_LISTEN]
    opts = zenoh_options(args, mode="router", auth_dictionary_file=args.users, extra=extra)
    return opts, args.duration, args.quiet, args.acl is not None and not args.no_acl_count


class AclDenials:
    """Counts the messages zenoh's access control drops, from zenoh's own log (module docstring).

    ``start()`` before the first session: it points fd 1 at a pipe and initialises zenoh's log with
    the interceptor modules at TRACE. ``stop()`` after the last session is closed: it puts fd 1
    back and drains the pipe. ``total`` and ``by`` (``"user action (flow) key" -> n``) hold the
    counts."""

    _ANSI = re.compile(r"\x1b\[[0-9;]*m")
    _THREAD = re.compile(r"ThreadId\((\d+)\)")
    _DENIED = re.compile(r"(?:Using cached result: )?([0-9a-f]+)(?: on (\S+))? is unauthorized to (.+?) on (\S+)\s*$")
    _USER = re.compile(r"^([0-9a-f]+) on \S*Username\(([^)]*)\)")
    LOG_FILTER = "zenoh::net::routing::interceptor=trace"

    def __init__(self, report=None):
        self.total = 0
        self.by: dict[str, int] = {}
        self.report = report  # called with one line for the first denial of each (user, action, key)
        self._users: dict[str, str] = {}  # zid -> username, from zenoh's lines that name both
        self._last: dict[str, str] = {}  # thread -> what its last "unauthorized" line denied
        self._lock = threading.Lock()
        self._thread = None

    def start(self) -> None:
        import zenoh

        self._stdout = os.dup(1)
        r, self._w = os.pipe()
        sys.stdout.flush()
        os.dup2(self._w, 1)
        self._thread = threading.Thread(target=self._read, args=(r,), name="acl-denials", daemon=True)
        self._thread.start()
        os.environ["RUST_LOG"] = _log_filter()
        zenoh.try_init_log_from_env()

    def stop(self) -> None:
        if self._thread is None:
            return
        sys.stdout.flush()
        os.dup2(self._stdout, 1)
        os.close(self._w)
        self._thread.join(5.0)
        os.close(self._stdout)
        self._thread = None

    def _read(self, fd: int) -> None:
        with os.fdopen(fd, "r", encoding="utf-8", errors="replace") as f:
            for raw in f:
                self.feed(raw)

    def feed(self, raw: str) -> None:
        """One line of zenoh's log."""
        line = self._ANSI.sub("", raw).rstrip("\n")
        if "zenoh::net::routing::interceptor" not in line:
            os.write(self._stdout, (line + "\n").encode())  # not ours: zenoh's log as it was
            return
        m = self._THREAD.search(line)
        thread = m.group(1) if m else ""
        text = line.split(": ", 1)[1] if ": " in line else line
        u = self._USER.match(text)
        if u:
            self._users[u.group(1)] = u.group(2)
        if text.strip() == "Msg intercepted!":
            what = self._last.pop(thread, "unattributed")
            with self._lock:
                self.total += 1
                n = self.by[what] = self.by.get(what, 0) + 1
            if n == 1 and self.report is not None:
                self.report(f"ACL denied {what}")
            return
        d = self._DENIED.search(text)
        if d and "caching permissions" not in text:
            zid, _, action, key = d.groups()
            self._last[thread] = f"{self._users.get(zid, zid)} {action.lower()} {key}"

    def stats(self) -> dict:
        with self._lock:
            return {"acl_denied": self.total, "acl_denied_by": dict(sorted(self.by.items()))}


def _log_filter() -> str:
    """zenoh's log filter for the router: the user's ``RUST_LOG`` (default warn) plus the
    interceptor modules at TRACE (what :class:`AclDenials` reads)."""
    return ",".join(p for p in (os.environ.get("RUST_LOG") or "warn", AclDenials.LOG_FILTER) if p)


def _wait(stop: threading.Event, duration: float | None) -> None:
    """Until ``stop`` or ``duration`` s, in short waits: when numpy's BLAS threads predate the
    signal mask (``flipteam`` imports numpy first), a signal can land on one of them, and only
    the Python-level handler, which runs between two waits of the main thread, sees it."""
    t_end = None if duration is None else time.monotonic() + duration
    while not stop.is_set():
        left = 0.1 if t_end is None else min(0.1, t_end - time.monotonic())
        if left <= 0:
            return
        stop.wait(left)


def main(argv: list[str] | None = None) -> int:
    """``flipteam router [options]``; returns the exit status."""
    from ..io.zenoh_session import ZenohSetupError

    return run_command(PROG, build_parser, _main, argv, errors=(ZenohSetupError,))


def _main(argv: list[str], stop: threading.Event) -> int:
    from ..io.zenoh_session import close_session, open_session

    opts, duration, quiet, count = _options(argv)
    denials = None
    if count:
        denials = AclDenials(report=None if quiet else lambda text: print(
            f"{PROG}: {text}", file=sys.stderr, flush=True))
        denials.start()
    try:
        s = open_session(opts)
    except BaseException:
        if denials is not None:
            denials.stop()
        raise
    t0 = time.monotonic()
    try:
        if not quiet:
            print(f"{PROG}: {s.zid()} listening on {', '.join(opts.listen)}"
                  + (f", connecting to {', '.join(opts.connect)}" if opts.connect else "")
                  + (" (authenticated)" if opts.auth_dictionary_file else ""), file=sys.stderr, flush=True)
        _wait(stop, duration)
    finally:
        close_session(s)
        if denials is not None:
            denials.stop()
    if not quiet:
        print(f"{PROG}: stopped after {time.monotonic() - t0:.1f} s", file=sys.stderr, flush=True)
        if denials is not None:
            print(f"{PROG}: stats {json.dumps(denials.stats())}", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
