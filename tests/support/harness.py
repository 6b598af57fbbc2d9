"""A ground-side harness for the simulated vehicle: start it as a process, talk to it over UDP.

Used by the tests and handy for experiments; it speaks the wire contract of plant_sim/README.md
with plain pymavlink (no mocks)::

    port = free_port()
    with PlantProcess(port, "--clock", "lockstep") as plant, GroundLink(port) as link:
        link.wait_heartbeat()
        state = link.reset(11.0, 1.0)              # -> LOCAL_POSITION_NED of step k = 1 (t = 0)
        state = link.step(state.time_boot_ms, -u)  # afz = -u (NED); -> telemetry of the next step
"""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# MAVLink 2 pymavlink (``mavlink``, ``mavutil``: the tests import them from here) and the wire's facts
from arbiter.io.mavlink import MAV_CMD_SIM_RESET, TYPE_MASK_ACCELERATION, mavlink, mavutil  # noqa: F401

from arbiter.tools.processes import free_port, stop  # noqa: F401  (the plant tests take free_port from here)

_REPO_ROOT = Path(__file__).resolve().parents[2]


class PlantProcess:
    """``python -m plant_sim`` sending to udpin 127.0.0.1:``port``; terminated on exit.

    stderr goes to a temporary file (a pipe could fill and block the vehicle); after
    ``stop()``, ``returncode``, ``stderr`` and ``stats`` (the parsed exit summary) are set.
    """

    def __init__(self, port: int | None, *args: str, url: str | None = None) -> None:
        self.argv = [sys.executable, "-m", "plant_sim"]
        if url is not None:
            self.argv += ["--mavlink", url]
        elif port is not None:
            self.argv += ["--mavlink", f"udpout:127.0.0.1:{port}"]
        self.argv += list(args)
        self.proc: subprocess.Popen | None = None
        self.returncode: int | None = None
        self.stderr = ""
        self.stats: dict | None = None

    def start(self) -> "PlantProcess":
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(_REPO_ROOT), env.get("PYTHONPATH")) if p)
        self._err = tempfile.TemporaryFile(mode="w+")
        self.proc = subprocess.Popen(self.argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=self._err, env=env)
        return self

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
        """Signal the vehicle, wait for it (kill if it does not stop), collect stderr and stats."""
        if self.proc is None:
            return self.returncode
        stop(self.proc, timeout, sig)  # the one way to stop a child (arbiter/tools/processes.py)
        self.returncode = self.proc.returncode
        self._err.seek(0)
        self.stderr = self._err.read()
        self._err.close()
        self.proc = None
        import json

        for line in self.stderr.splitlines():
            if line.startswith("flipteam plant: stats "):
                self.stats = json.loads(line[len("flipteam plant: stats "):])
        return self.returncode

    def __enter__(self) -> "PlantProcess":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


class GroundLink:
    """A pymavlink udpin endpoint (the arbiter's side) that keeps every message it received."""

    def __init__(self, port: int, key: bytes | None = None, source_system: int = 1,
                 source_component: int = 191, dt_ms: int = 100) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=source_system,
                                               source_component=source_component)
        self.dt_ms = dt_ms
        self.received: list = []
        if key is not None:
            self.sign_with(key)

    def sign_with(self, key: bytes | None, initial_timestamp: int | None = None, link_id: int = 0) -> None:
        """Sign what is sent with ``key`` (None: send unsigned).

        Received frames are decoded whether or not their signature verifies; ``msg.get_signed()``
        tells which did.
        """
        if key is None:
            self.conn.disable_signing()
        else:
            self.conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=lambda mav, i: True,
                                    initial_timestamp=initial_timestamp, link_id=link_id)

    def close(self) -> None:
        self.conn.close()

    def __enter__(self) -> "GroundLink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def vehicle_address(self):
        return next(iter(self.conn.clients), None)

    def wait(self, predicate, timeout: float = 5.0):
        """The first message received from now on for which predicate(msg) holds, or None."""
        end = time.monotonic() + timeout
        while True:
            remaining = end - time.monotonic()
            if remaining <= 0:
                return None
            m = self.conn.recv_msg()
            if m is None:
                self.conn.select(min(remaining, 0.05))
                continue
            if m.get_type() == "BAD_DATA":
                continue
            self.received.append(m)
            if predicate(m):
                return m

    def wait_type(self, mtype: str, timeout: float = 5.0, **fields):
        return self.wait(lambda m: m.get_type() == mtype
                         and all(getattr(m, k) == v for k, v in fields.items()), timeout)

    def wait_heartbeat(self, timeout: float = 10.0):
        return self.wait_type("HEARTBEAT", timeout)

    def texts(self) -> list[str]:
        """Every STATUSTEXT received so far."""
        return [m.text for m in self.received if m.get_type() == "STATUSTEXT"]

    def wait_text(self, fragment: str, timeout: float = 5.0):
        for t in self.texts():
            if fragment in t:
                return t
        m = self.wait(lambda m: m.get_type() == "STATUSTEXT" and fragment in m.text, timeout)
        return None if m is None else m.text

    def send_setpoint(self, time_boot_ms: int, afz: float, type_mask: int = TYPE_MASK_ACCELERATION,
                      target_system: int = 1, target_component: int = 1,
                      frame: int = mavlink.MAV_FRAME_LOCAL_NED) -> None:
        self.conn.mav.set_position_target_local_ned_send(
            time_boot_ms, target_system, target_component, frame, type_mask,
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, afz, 0.0, 0.0)

    def reset(self, altitude: float, velocity: float, seed: float = math.nan, hold: float = math.nan,
              timeout: float = 5.0):
        """MAV_CMD_SIM_RESET; returns the LOCAL_POSITION_NED at t = 0 (None if denied or lost)."""
        self.conn.mav.command_long_send(1, 1, MAV_CMD_SIM_RESET, 0, altitude, velocity, seed, hold,
                                        0, 0, 0)
        ack = self.wait_type("COMMAND_ACK", timeout, command=MAV_CMD_SIM_RESET)
        if ack is None or ack.result != mavlink.MAV_RESULT_ACCEPTED:
            return None
        return self.wait_type("LOCAL_POSITION_NED", timeout, time_boot_ms=0)

    def step(self, time_boot_ms: int, afz: float, timeout: float = 5.0):
        """Lockstep: the setpoint for step ``time_boot_ms``; returns the next step's LOCAL_POSITION_NED."""
        self.send_setpoint(time_boot_ms, afz)
        return self.wait_type("LOCAL_POSITION_NED", timeout, time_boot_ms=time_boot_ms + self.dt_ms)


# ---------------------------------------------------------------------------------------------
# a datagram on its receiver's queue: loopback delivers in a softirq, which a loaded host may
# defer to ksoftirqd, so a datagram is not always queued when ``sendto`` returns


def receive_queue(sock) -> tuple[int, int]:
    """A UDP socket's receive queue as the kernel counts it (SO_MEMINFO): the bytes it holds
    (sk_rmem_alloc, every datagram's truesize) and the datagrams dropped for it (sk_drops),
    cumulative."""
    import struct

    from arbiter.io.mavlink import SK_MEMINFO_DROPS, SO_MEMINFO

    meminfo = struct.Struct("9I")
    values = meminfo.unpack(sock.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, meminfo.size))
    return values[0], values[SK_MEMINFO_DROPS]  # SK_MEMINFO_RMEM_ALLOC is 0


def sendto_queued(sender, data: bytes, addr, receiver, may_drop: bool = False, timeout: float = 30.0) -> bool:
    """Send ``data`` from ``sender`` to ``addr`` and return once the kernel has put it on
    ``receiver``'s queue (True) or, with ``may_drop``, dropped it there for a full buffer (False).
    Nobody may read ``receiver`` meanwhile (its queue only grows); AssertionError after
    ``timeout`` s, as when the datagram went to another socket."""
    held, drops = receive_queue(receiver)
    sender.sendto(data, addr)
    end = time.monotonic() + timeout
    while True:
        now_held, now_drops = receive_queue(receiver)
        if now_held > held:
            return True
        if now_drops > drops:
            assert may_drop, f"a datagram to {addr} was dropped: {receiver}'s buffer is full"
            return False
        if time.monotonic() > end:
            raise AssertionError(f"a datagram to {addr} never reached {receiver}")
        time.sleep(0.001)


def drain(sock, timeout: float) -> int:
    """Datagrams that arrived on the non-blocking ``sock`` within ``timeout`` s (waits for the
    first one only), read and discarded."""
    import select

    n = 0
    if select.select([sock], [], [], timeout)[0]:
        while True:
            try:
                sock.recv(65536)
            except BlockingIOError:
                return n
            n += 1
    return n
