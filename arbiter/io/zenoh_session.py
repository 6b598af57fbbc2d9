"""Opening and closing Zenoh sessions from explicit options (eclipse-zenoh 1.x).

:func:`make_config` builds a ``zenoh.Config`` that uses only what it is told: the mode, the
``connect`` and ``listen`` endpoints (an empty ``listen`` list means: listen nowhere, not zenoh's
default of every address), multicast and gossip scouting off unless asked for,
``scouting/delay: 0`` (open takes ~3 ms instead of ~500 ms), an optional lease, optional
user/password authentication read from a file (never from the command line), and zenoh's
low-latency unicast transport (:data:`LOWLATENCY`).

:func:`open_session` turns zenoh's errors into one-line :class:`ZenohSetupError` messages that
name the endpoint. Measured with eclipse-zenoh 1.10.2 on loopback:

- a malformed endpoint (``nonsense``) is refused by ``Config.insert_json5``; some syntax errors
  (``tcp/127.0.0.1`` without a port, an unknown protocol) pass the config and only fail at connect
  time, so :func:`check_endpoint` validates the syntax up front;
- listen on a busy port: ``zenoh.open`` raises ``zenoh.ZError("Can not create a new TCP listener
  bound to tcp/...: Address already in use ...")`` at once, in every mode;
- client mode, nothing listening on the connect endpoint: ``zenoh.open`` raises
  ``ZError("Unable to connect to any of [...]")`` at once (~2 ms);
- peer mode, nothing listening on the connect endpoint: ``zenoh.open`` succeeds silently and keeps
  retrying in the background (the peer connects when the endpoint comes up). With
  ``connect/exit_on_failure: true`` and no ``connect/timeout_ms`` it blocks for ever; with a
  ``timeout_ms`` it raises ``ZError("Unable to connect to any of [...]. Timeout!")`` after it.
  :attr:`ZenohOptions.connect_timeout_ms` sets both, to make a peer fail fast when asked.
  A peer that starts before its connect endpoint listens connects ~0.5 s after it comes up;
- a client with a wrong password against a router with ``dictionary_file``: the same
  ``Unable to connect to any of [...]`` as an unreachable endpoint (zenoh does not tell them
  apart), so the message says "or the credentials were refused" when credentials were given.

Close sessions: a process whose session is still open with a callback subscriber hangs at exit.
:func:`session` is a context manager that always closes.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import re
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import zenoh

MODES = ("peer", "client", "router")
_HOSTPORT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_OTHER_PROTOCOLS = ("unixsock-stream", "unixpipe", "vsock", "serial")
_HOST = r"(?:\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.-]+)"
_ENDPOINT_RE = re.compile(rf"(?P<proto>{'|'.join(_HOSTPORT_PROTOCOLS)})/(?P<host>{_HOST}):(?P<port>\d{{1,5}})"
                          r"(?:\?[^#\s]*)?(?:#\S*)?")


# Zenoh's low-latency unicast transport: a put is written to the link on the publisher's thread,
# where the default transport queues it for a TX thread to batch (one more thread wake-up per
# sample, at both ends of a decision's round trip). It needs QoS off, so priorities are not kept
# (flipteam sets none) and messages are not fragmented (flipteam's are < 1 kB). It is negotiated
# per link: a peer or router with the default transport still connects, on the default transport.
# Measured: bench/throughput.py --transport-ab (docs/measurements.md).
LOWLATENCY = {"transport/unicast/lowlatency": True, "transport/unicast/qos/enabled": False}


class ZenohSetupError(RuntimeError):
    """A Zenoh session could not be configured or opened; the message is one line."""


def check_endpoint(endpoint: str, *, role: str = "connect") -> str:
    """Return ``endpoint`` if it is ``<proto>/<host>:<port>[?meta][#config]`` (tcp, udp, tls, quic,
    ws) or ``<proto>/<path>`` (unixsock-stream, ...); raise :class:`ZenohSetupError` otherwise."""
    if not isinstance(endpoint, str) or not endpoint or any(c.isspace() for c in endpoint):
        raise ZenohSetupError(f"bad {role} endpoint {endpoint!r}: expected e.g. tcp/127.0.0.1:7447")
    proto = endpoint.split("/", 1)[0]
    if proto in _OTHER_PROTOCOLS and len(endpoint) > len(proto) + 1:
        return endpoint
    m = _ENDPOINT_RE.fullmatch(endpoint)
    if m is None:
        raise ZenohSetupError(f"bad {role} endpoint {endpoint!r}: expected <protocol>/<host>:<port>, "
                              f"e.g. tcp/127.0.0.1:7447")
    port = int(m["port"])
    if port > 65535 or (role == "connect" and port == 0):
        raise ZenohSetupError(f"bad {role} endpoint {endpoint!r}: port {port} out of range")
    return endpoint


def split_endpoints(values: list[str] | None) -> list[str]:
    """Endpoints of repeatable, comma-separated command-line values."""
    out: list[str] = []
    for v in values or []:
        out.extend(e.strip() for e in v.split(",") if e.strip())
    return out


def read_auth_file(path: str | Path) -> tuple[str, str]:
    """``(user, password)`` from a file whose first non-blank, non-``#`` line is ``user:password``
    (the format of zenoh's ``dictionary_file``). The password is never put in an error message."""
    p = Path(path)
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ZenohSetupError(f"auth file {p}: cannot read ({exc.__class__.__name__})") from None
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        user, sep, password = line.partition(":")
        if not sep or not user or not password:
            raise ZenohSetupError(f"auth file {p}: expected a line 'user:password'")
        return user, password
    raise ZenohSetupError(f"auth file {p}: empty (expected a line 'user:password')")


@dataclass(frozen=True)
class ZenohOptions:
    """Everything :func:`make_config` uses.

    mode: ``peer`` | ``client`` | ``router``. connect / listen: endpoint lists. lease_ms: the
    transport lease (how soon a hung peer is declared gone; zenoh's default 10000). auth_file:
    ``user:password`` credentials this session presents. auth_dictionary_file: a zenoh
    dictionary file (``user:password`` lines) against which this session checks the others
    (a router that authenticates its clients). connect_timeout_ms: fail ``open`` if no connect
    endpoint is reachable within this time (peer mode; client mode always fails at once).
    lowlatency: zenoh's low-latency unicast transport (:data:`LOWLATENCY`), else the default.
    """

    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    lease_ms: int | None = None
    auth_file: str | None = None
    auth_dictionary_file: str | None = None
    connect_timeout_ms: int | None = None
    multicast_scouting: bool = False
    gossip_scouting: bool = False
    lowlatency: bool = True
    extra: dict = field(default_factory=dict)  # further raw json5 key -> value inserts

    def __post_init__(self) -> None:
        object.__setattr__(self, "connect", tuple(self.connect))
        object.__setattr__(self, "listen", tuple(self.listen))
        if self.mode not in MODES:
            raise ZenohSetupError(f"bad Zenoh mode {self.mode!r}: expected one of {', '.join(MODES)}")
        for ep in self.connect:
            check_endpoint(ep, role="connect")
        for ep in self.listen:
            check_endpoint(ep, role="listen")
        if self.mode == "client" and not self.connect:
            raise ZenohSetupError("client mode needs at least one connect endpoint")
        if self.mode == "peer" and not self.connect and not self.listen and not self.multicast_scouting:
            raise ZenohSetupError("peer mode needs a connect or a listen endpoint (scouting is off)")
        for name in ("lease_ms", "connect_timeout_ms"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v <= 0):
                raise ZenohSetupError(f"{name} must be a positive integer of milliseconds, got {v!r}")


def make_config(opts: ZenohOptions) -> zenoh.Config:
    """A ``zenoh.Config`` with exactly the given options (see the module docstring)."""
    conf = zenoh.Config()

    def put(key: str, value) -> None:
        try:
            conf.insert_json5(key, json.dumps(value))
        except zenoh.ZError as exc:
            raise ZenohSetupError(f"Zenoh config {key} = {value!r}: {_first_line(exc)}") from None

    put("mode", opts.mode)
    put("connect/endpoints", list(opts.connect))
    put("listen/endpoints", list(opts.listen))
    put("scouting/multicast/enabled", bool(opts.multicast_scouting))
    put("scouting/gossip/enabled", bool(opts.gossip_scouting))
    put("scouting/delay", 0)
    if opts.lease_ms is not None:
        put("transport/link/tx/lease", int(opts.lease_ms))
    if opts.connect_timeout_ms is not None:
        put("connect/timeout_ms", int(opts.connect_timeout_ms))
        put("connect/exit_on_failure", True)
    if opts.auth_file is not None:
        user, password = read_auth_file(opts.auth_file)
        put("transport/auth/usrpwd/user", user)
        try:
            conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
        except zenoh.ZError:
            raise ZenohSetupError(f"auth file {opts.auth_file}: password not accepted by Zenoh") from None
    if opts.auth_dictionary_file is not None:
        if not Path(opts.auth_dictionary_file).is_file():
            raise ZenohSetupError(f"auth dictionary file {opts.auth_dictionary_file}: no such file")
        put("transport/auth/usrpwd/dictionary_file", str(opts.auth_dictionary_file))
    if opts.lowlatency:
        for key, value in LOWLATENCY.items():
            put(key, value)
    for key, value in opts.extra.items():
        put(key, value)
    return conf


def _first_line(exc: BaseException) -> str:
    """zenoh's message without the Rust source location and nested detail."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    text = re.sub(r"\s+at /\S+\.rs:\d+\.?", "", text)
    return text.strip()


def open_session(opts: ZenohOptions) -> zenoh.Session:
    """Open a session, or raise :class:`ZenohSetupError` with one line naming the endpoint."""
    conf = make_config(opts)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        raise ZenohSetupError(_explain(str(exc), opts)) from None


def _explain(text: str, opts: ZenohOptions) -> str:
    m = re.search(r"listener bound to (\S+?):?\s*\[", text) or re.search(r"listener bound to (\S+)", text)
    if m or "listener" in text.lower():
        ep = m.group(1).rstrip(":") if m else ", ".join(opts.listen)
        why = "address already in use" if "in use" in text.lower() else _first_line(Exception(text))
        return f"cannot listen on {ep}: {why}"
    if "Unable to connect" in text:
        eps = ", ".join(opts.connect)
        why = "timed out" if "Timeout" in text else "nothing reachable there"
        if opts.auth_file is not None:
            why += ", or the credentials were refused"
        return f"cannot connect to {eps} ({opts.mode} mode): {why}"
    if "auth" in text.lower() or "password" in text.lower():
        return f"Zenoh authentication failed connecting to {', '.join(opts.connect)}"
    return f"cannot open Zenoh session ({opts.mode} mode): {_first_line(Exception(text))}"


@contextlib.contextmanager
def session(opts: ZenohOptions) -> Iterator[zenoh.Session]:
    """``with session(opts) as s:`` opens (see :func:`open_session`) and always closes."""
    s = open_session(opts)
    try:
        yield s
    finally:
        close_session(s)


def close_session(s: zenoh.Session) -> None:
    """Close a session, ignoring errors from an already closed one."""
    try:
        if not s.is_closed():
            s.close()
    except zenoh.ZError:
        pass


_KEPT: set[int] = set()  # the Zenoh threads whose Python thread state is kept
_ENSURE = ctypes.pythonapi.PyGILState_Ensure


def on_zenoh_thread(fn):
    """``fn`` as a subscriber callback run on the Zenoh thread that received the sample.

    zenoh-python's default (``indirect=True``) hands every sample to a Python thread of the
    subscriber's own: one more thread wake-up per sample, and one thread per subscriber (3N for
    a fleet of N vehicles). On Zenoh's own thread, though, each call paid for a Python thread
    state created and destroyed around it (a foreign thread: pyo3's ``with_gil`` ends with
    ``PyGILState_Release`` at count 0; strace showed an mmap, munmap and gettid per sample), and a
    round trip was slower than with the default. So the first call on each Zenoh thread takes one
    more ``PyGILState_Ensure`` that is never released: the thread state then lives as long as the
    thread, and later calls only take and drop the GIL (CPython's documented gilstate counting).
    ``indirect`` is marked unstable in zenoh 1.x: without it, the default stays."""
    def call(sample):
        ident = threading.get_ident()
        if ident not in _KEPT:
            _ENSURE()  # never released, on purpose: see above
            _KEPT.add(ident)
        fn(sample)

    try:
        return zenoh.handlers.Callback(call, indirect=False)
    except TypeError:
        return fn
