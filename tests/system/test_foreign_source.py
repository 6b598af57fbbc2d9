"""Issue 14: the arbiter's MAVLink link answers its vehicle only (arbiter.io.mavlink.Peer).

Real processes (plant, arbiter, operator via tests.support.stack), real loopback sockets. A
stranger sends garbage, well-formed frames of the vehicle's system (unsigned, or signed with a
wrong key), and the vehicle's own frames captured from its .tlog, from its own port while the
vehicle keeps talking: the stranger's socket receives nothing, the vehicle every setpoint, and
each stranger's datagram is one ``mavlink/foreign-source`` refusal in the diagnostics and the
recording. A vehicle restarted on a new port is found again after the telemetry timeout. In a
fleet, a vehicle sending to another vehicle's link receives nothing from it.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import select
import signal
import socket
import time
from pathlib import Path

import pytest

from arbiter.core.arbitration import MavlinkRefused
from arbiter.io.mavlink import mavlink, split_frames
from arbiter.tools.processes import Child, free_port, free_ports
from tests.support.harness import drain as _drain
from tests.support.stack import RecordTail, Stack, forwards, stats_line, wait_until

SLOW = ("--response-delay", "0.02")  # ~50 steps/s in lockstep: the run lasts seconds, not one


def _stranger() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


def _captured(tlog) -> list[bytes]:
    """The plant's own frames (system 1, component 1) from its .tlog: 8-byte stamp, then a frame."""
    data, i, out = tlog.read_bytes(), 0, []
    while i + 8 + 10 <= len(data):
        j = i + 8
        length = 12 + data[j + 1] + (13 if data[j + 2] & 0x01 else 0)
        frames = split_frames(data[j:j + length])
        if not frames:
            break
        if data[j + 5] == 1 and data[j + 6] == 1:
            out.append(frames[0][1])
        i = j + length
    return out


def _encoder(key: bytes | None):
    """Someone else's encoder, as the vehicle (system 1, component 1), signing with ``key``."""
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    if key is not None:
        enc.signing.secret_key = key
        enc.signing.sign_outgoing = True
        enc.signing.timestamp = int((time.time() - 1420070400) * 1e5)
    return enc


def _foreign_refusals(records) -> int:
    """Strangers' datagrams refused in a recording: one event each, or one per 1 Hz drain of the
    kernel's filter carrying their number (MavlinkRefused.count)."""
    return sum(r.event.count for r in records if isinstance(r.event, MavlinkRefused) and r.event.reason == "foreign-source")


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_a_stranger_receives_nothing_and_takes_nothing_over(tmp_path, signed):
    key_args = []
    if signed:
        key_file = tmp_path / "mavlink.key"
        key_file.write_text(secrets.token_hex(32) + "\n")
        os.chmod(key_file, 0o600)
        key_args = ["--signing-key", str(key_file)]
    tlog = tmp_path / "plant.tlog"
    st = Stack(tmp_path, "--policy", "state", "--episodes", "6", *key_args, operator_args=SLOW,
               plant_args=["--tlog", str(tlog), *key_args])
    stranger = _stranger()
    sent = received = 0
    try:
        st.wait_line(st.arbiter, "vehicle at 127.0.0.1:", 60)
        captured = wait_until(lambda: len(f := _captured(tlog)) >= 20 and f, 30, "20 frames of the vehicle")
        enc = _encoder(secrets.token_bytes(32) if signed else None)
        well_formed = [enc.local_position_ned_encode(0, 0, 0, -10.0, 0, 0, 0).pack(enc),
                       enc.heartbeat_encode(2, 0, 0, 0, 4).pack(enc)]
        t0, n0 = time.time(), len(forwards(st.records()))
        # While the vehicle keeps talking: garbage, frames as the vehicle, its own frames again.
        for i in range(300):
            datagram = (b"\x00garbage", *well_formed, captured[i % len(captured)])[i % 4]
            stranger.sendto(datagram, ("127.0.0.1", st.udp))
            sent += 1
            received += _drain(stranger, 0.005)
        # ... and listen on long after: the arbiter sends many setpoints meanwhile.
        wait_until(lambda: len(forwards(st.records())) >= n0 + 100, 60, "100 more setpoints")
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            received += _drain(stranger, 0.1)
        assert st.wait_arbiter(120) == 0, st.arbiter.tail()
        received += _drain(stranger, 0.5)
    finally:
        stranger.close()
        st.stop()
    records = st.records()
    assert len([f for t, f in forwards(records) if t > t0]) >= 100
    assert received == 0  # not one frame of the arbiter's reached the stranger
    arbiter, plant = st.stats(), stats_line(st.plant, "plant")
    assert plant["setpoints_accepted"] == arbiter["counters"]["steps"], (plant, arbiter)  # no step lost
    mavlink_refused = {k: v for k, v in arbiter["refused"].items() if k.startswith("mavlink/")}
    assert mavlink_refused == {"mavlink/foreign-source": sent}, mavlink_refused  # each counted, unparsed
    assert _foreign_refusals(records) == sent  # in the recording too


def test_a_vehicle_restarted_on_a_new_port_is_found_again(tmp_path):
    st = Stack(tmp_path, "--policy", "optimal", "--episodes", "6", operator_args=SLOW)
    try:
        i = st.wait_line(st.arbiter, "vehicle at 127.0.0.1:", 60)
        old = st.arbiter.lines[i].rsplit(":", 1)[1].strip()
        wait_until(lambda: len(forwards(st.records())) >= 10, 30, "10 setpoints")
        st.plant.proc.send_signal(signal.SIGKILL)
        st.plant.proc.wait(10)
        t_kill = time.time()
        st.start_plant()
        j = st.wait_line(st.arbiter, "(was 127.0.0.1:", 60, after=i + 1)
        assert f"(was 127.0.0.1:{old}, silent)" in st.arbiter.lines[j]
        assert st.wait_arbiter(timeout=90) == 0, st.arbiter.tail()
    finally:
        st.stop()
    new_port = st.arbiter.lines[j].split("vehicle at 127.0.0.1:", 1)[1].split()[0]
    assert new_port != old
    new = stats_line(st.plants[-1], "plant")
    assert st.stats()["episodes"] == 6 and new["steps"] >= 30 and new["resets_accepted"] >= 1, new
    assert any(t > t_kill for t, _ in forwards(st.records()))


def test_a_fleet_keeps_each_vehicles_address_apart(tmp_path):
    """Three vehicles of system 1: v1 and v2 on their own links, a third one (misconfigured)
    sending to v1's link once v1 is known. It receives nothing; v1 and v2 receive exactly their
    own cores' setpoints. The run waits on the stray: the arbiter holds its first episodes for
    the operators (``--await-operator``), which start only once v1's recording holds the stray's
    refusal, so the refusal never races the stray's start-up against the end of the run; the
    telemetry timeout is long enough that v1's 1 Hz heartbeats keep its address meanwhile on a
    loaded host (a silent v1 would let the stray take its place)."""
    n, episodes = 2, 8
    base = free_ports(n)
    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    rec = tmp_path / "fleet"
    arbiter = Child("arbiter", ["arbiter", "--fleet", str(n), "--mavlink", f"udpin:127.0.0.1:{base}",
                                "--listen", endpoint, "--reset-vehicle", "--await-operator", "600",
                                "--telemetry-timeout", "30", "--episodes", str(episodes),
                                "--operator-timeout", "2", "--record", str(rec)])
    procs = [arbiter]
    try:
        plants = [Child(f"plant{i}", ["plant", "--mavlink", f"udpout:127.0.0.1:{base + i - 1}",
                                      "--clock", "lockstep", "--setpoint-timeout", "5"]) for i in range(1, n + 1)]
        procs += plants
        wait_until(lambda: sum("vehicle at" in ln for ln in arbiter.lines) == n, 60, "both vehicles found")
        stray = Child("plant3", ["plant", "--mavlink", f"udpout:127.0.0.1:{base}", "--clock", "lockstep"])
        procs.append(stray)
        v1 = RecordTail(rec / "v1")
        wait_until(lambda: _foreign_refusals(v1.records()) >= 1, 120, "the stray's refusal in v1's recording")
        for i in range(1, n + 1):
            procs.append(Child(f"operator{i}", ["operator", "--vehicle", f"v{i}", "--connect", endpoint,
                                                 "--seed", str(i), "--quiet", *SLOW]))
        assert arbiter.proc.wait(300) == 0, arbiter.tail(5)
    finally:
        for c in reversed(procs):
            c.stop()
    stats = {s["vehicle"]: s for s in (stats_line_all(arbiter))}
    assert stats_line(stray, "plant")["frames_received"] == 0  # nothing of v1's (nor v2's) reached it
    refused = stats["v1"]["refused"].get("mavlink/foreign-source", 0)
    assert refused >= 1 and refused == _foreign_refusals(v1.records()), stats["v1"]  # heard, refused, recorded
    assert "mavlink/foreign-source" not in stats["v2"]["refused"], stats["v2"]
    for i, plant in enumerate(plants, start=1):
        p = stats_line(plant, "plant")
        assert p["setpoints_accepted"] == stats[f"v{i}"]["counters"]["steps"], (i, p, stats[f"v{i}"])
    assert all(s["episodes"] == episodes for s in stats.values()), stats


def stats_line_all(child: Child) -> list[dict]:
    import json

    head = "flipteam arbiter: stats "
    return [json.loads(ln[len(head):]) for ln in child.lines if ln.startswith(head)]


# ---------------------------------------------------------------------------------------------
# the other UDP endpoints: the simulated vehicle (udpin) and the fault proxy


@contextlib.contextmanager
def _one_cpu():
    """The calling thread on one CPU meanwhile: loopback queues a datagram on the sending CPU's
    backlog, so datagrams sent from one CPU reach their receivers in the order sent, whatever
    the host's load (from two CPUs, one backlog may be served before the other)."""
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {max(before)})
    try:
        yield
    finally:
        os.sched_setaffinity(0, before)


class _Listener:
    """The arbiter's side of a udpin vehicle: what reached its socket, counted (datagrams), and
    whether the vehicle acknowledged ``command``."""

    def __init__(self, sock, command: int):
        self.sock, self.command, self.datagrams, self.acked = sock, command, 0, False
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True

    def __call__(self, timeout: float) -> int:
        """Read what arrives within ``timeout`` s (waits for the first datagram only); the count so far."""
        if select.select([self.sock], [], [], timeout)[0]:
            while True:
                try:
                    data = self.sock.recv(65536)
                except BlockingIOError:
                    break
                self.datagrams += 1
                for m in self._parser.parse_buffer(data) or ():
                    self.acked |= m.get_type() == "COMMAND_ACK" and m.command == self.command
        return self.datagrams


def test_the_vehicle_in_udpin_answers_its_arbiter_only():
    """The vehicle's peer is its arbiter (here the test's socket): a stranger's garbage and
    heartbeats as the arbiter, 100 datagrams, get nothing and are each counted. The peer never
    falls silent (PEER_SILENCE, 3 s) whatever the host's load: each of the stranger's datagrams
    follows one of the arbiter's heartbeats, sent before it from the same CPU, so the vehicle
    reads them in that order. At the end the arbiter's unsupported command is acknowledged to the
    arbiter (so it is still the peer) once the vehicle has read every datagram sent before it."""
    from tests.support.harness import PlantProcess

    port = free_port()
    plant = PlantProcess(None, "--clock", "realtime", url=f"udpin:127.0.0.1:{port}").start()
    arbiter = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the vehicle's arbiter: it sends first
    arbiter.bind(("127.0.0.1", 0))
    arbiter.setblocking(False)
    stranger = _stranger()
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    hb = enc.heartbeat_encode(18, 8, 0, 0, 4).pack(enc)
    fence = 31999  # no command of the vehicle's: acknowledged MAV_RESULT_UNSUPPORTED
    ask = enc.command_long_encode(1, 1, fence, 0, 0, 0, 0, 0, 0, 0, 0).pack(enc)
    vehicle = ("127.0.0.1", port)
    heard = _Listener(arbiter, fence)
    try:
        wait_until(lambda: arbiter.sendto(hb, vehicle) and heard(0.2), 30, "the vehicle")
        sent = received = 0
        with _one_cpu():
            for i in range(100):  # garbage and heartbeats as the arbiter, from the stranger
                arbiter.sendto(hb, vehicle)  # the vehicle reads its peer's heartbeat first
                stranger.sendto((b"\x00garbage", hb)[i % 2], vehicle)
                sent += 1
                received += _drain(stranger, 0.02)
                heard(0)
            # the fence: sent after every stranger's datagram (and again until acknowledged)
            wait_until(lambda: arbiter.sendto(ask, vehicle) and (heard(0.5), heard.acked)[1], 60,
                       "the arbiter's command acknowledged to the arbiter")
        wait_until(lambda: arbiter.sendto(hb, vehicle) and heard(0.5) > 10, 60, "the vehicle's telemetry")
        received += _drain(stranger, 0.5)
    finally:
        plant.stop()
        arbiter.close()
        stranger.close()
    assert received == 0 and heard.datagrams > 10  # the vehicle's telemetry went to its arbiter only
    assert plant.stats["refused"]["foreign-source"] == sent and plant.stats["refused"]["bad-frame"] == 0, plant.stats


def test_the_fault_proxy_answers_the_vehicle_and_the_ground_only():
    from tests.support.harness import GroundLink, PlantProcess
    from tests.support.udp_proxy import UdpProxy

    ground_port = free_port()
    stranger = _stranger()
    with GroundLink(ground_port) as link, UdpProxy(0, ground_port) as proxy, \
            PlantProcess(proxy.vehicle_port, "--clock", "lockstep") as plant:
        assert link.wait_heartbeat(15) is not None
        ground_side = proxy._gsock.getsockname()  # the proxy's socket facing the ground
        state = link.reset(11.0, 1.0)
        received = 0
        for i in range(20):
            stranger.sendto(b"\x00garbage", ("127.0.0.1", proxy.vehicle_port))  # as a vehicle
            stranger.sendto(b"\x00garbage", ground_side)  # as the ground
            state = link.step(state.time_boot_ms, 0.0)
            assert state is not None
            received += _drain(stranger, 0.01)
        received += _drain(stranger, 1.0)
        stats = proxy.stats()
    assert received == 0
    assert stats["to_ground"]["foreign"] == 20 and stats["to_vehicle"]["foreign"] == 20, stats
    assert plant.stats["refused"]["bad-frame"] == 0 and plant.stats["setpoints_accepted"] == 20, plant.stats


# ---------------------------------------------------------------------------------------------
# the kernel's filter (arbiter.io.mavlink.StrangerFilter): a real link on loopback, its clock ours


def _link_with_vehicle():
    from arbiter.io.mavlink_link import MavlinkLink

    port, t = free_port(), [1000.0]
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", 1, clock=lambda: t[0], silence=1.5)
    vehicle = _stranger()
    enc = _encoder(None)
    lpn = enc.local_position_ned_encode(0, 0, 0, -10.0, 0, 0, 0).pack(enc)
    vehicle.sendto(lpn, ("127.0.0.1", port))
    wait_until(lambda: select.select([link.sock], [], [], 0.1)[0] and link.receive(), 10, "the vehicle's frame")
    assert link.peer.address == vehicle.getsockname() and link.filter.attached
    return link, vehicle, lpn, port, t


def _foreign(events) -> int:
    return sum(ev.count for ev in events if isinstance(ev, MavlinkRefused) and ev.reason == "foreign-source")


def test_a_burst_larger_than_the_strangers_buffer_is_counted_exactly():
    """5,000 datagrams from a stranger at once: the strangers' socket holds two or so, the kernel
    drops the rest, and the drops are counted too (SO_MEMINFO): the 1 Hz drain's refusals sum to
    exactly 5,000, and none of them reaches the link's own socket."""
    link, vehicle, lpn, port, t = _link_with_vehicle()
    stranger = _stranger()
    n = 5000
    try:
        for i in range(n):
            stranger.sendto((b"\x00garbage", lpn)[i % 2], ("127.0.0.1", port))
        vehicle.sendto(lpn, ("127.0.0.1", port))  # the vehicle still talks: its socket hears it alone
        events = wait_until(lambda: select.select([link.sock], [], [], 0.1)[0] and link.receive(), 10, "the vehicle")
        assert _foreign(events) == 0 and any(type(ev).__name__ == "Telemetry" for ev in events)
        counted, drains = 0, []
        end = time.monotonic() + 30
        while counted < n and time.monotonic() < end:  # one drain should do; poll generously
            t[0] += 1.0
            link.peer.heard = t[0]  # the vehicle keeps talking: no release
            drains.append(_foreign(link.strangers()))
            counted += drains[-1]
        t[0] += 1.0
        link.peer.heard = t[0]
        counted += _foreign(link.strangers())
        assert link.filter.attached and link.frames_foreign == n
    finally:
        stranger.close()
        vehicle.close()
        link.close()
    assert counted == n, drains


def test_after_the_vehicles_silence_the_filter_is_lifted_and_a_new_port_is_heard():
    link, vehicle, lpn, port, t = _link_with_vehicle()
    restarted, stranger = _stranger(), _stranger()
    try:
        stranger.sendto(b"\x00garbage", ("127.0.0.1", port))
        t[0] += 1.0  # 1 s of silence: still the vehicle's, the stranger's datagram counted
        assert _foreign(link.strangers()) == 1 and link.filter.attached
        t[0] += 1.0  # 2 s: lifted
        assert _foreign(link.strangers()) == 0 and not link.filter.attached
        restarted.sendto(lpn, ("127.0.0.1", port))
        wait_until(lambda: select.select([link.sock], [], [], 0.1)[0] and link.receive(), 10, "the new port")
        assert link.peer.address == restarted.getsockname() and link.filter.attached
        stranger.sendto(b"\x00garbage", ("127.0.0.1", port))
        vehicle.sendto(lpn, ("127.0.0.1", port))  # the old port is a stranger now
        t[0] += 1.0
        link.peer.heard = t[0]
        assert wait_until(lambda: _foreign(link.strangers()), 10, "the strangers counted") == 2
    finally:
        for s in (vehicle, restarted, stranger):
            s.close()
        link.close()


# ---------------------------------------------------------------------------------------------
# the tests' own reader of a recording being written (tests.support.stack.RecordTail): the tests
# above poll the arbiter's events.jsonl every 20 ms while it grows


def test_a_recording_being_written_is_read_incrementally(tmp_path, monkeypatch):
    """A committed recording's events.jsonl written again in pieces that end mid-line: after each
    piece, the records are those of ``recording.read`` for the complete lines, the line being
    written is left for the next call, and each line is decoded once in all (not the whole file
    at every poll)."""
    from arbiter.io import recording

    source = Path(__file__).resolve().parents[1] / "fixtures" / "recording-0.2.0"
    data, want = (source / recording.EVENTS).read_bytes(), recording.read(source)[1]
    decoded = []
    real = recording._record_decoder

    class Counting:
        def decode(self, line):
            decoded.append(line)
            return real.decode(line)

    monkeypatch.setattr(recording, "_record_decoder", Counting())
    tail = RecordTail(tmp_path)
    with pytest.raises(recording.RecordingError, match="no recording here"):
        tail.records()
    piece = 997  # no divisor of a line's length: most pieces end mid-line
    with open(tmp_path / recording.EVENTS, "wb") as f:
        for start in range(0, len(data), piece):
            f.write(data[start:start + piece])
            f.flush()
            complete = max(0, data[:start + piece].count(b"\n") - 1)  # the header's line is not a record
            assert tail.records() == want[:complete]
    assert tail.records() == want and len(want) > 100
    assert len(decoded) == len(want)  # each line once
