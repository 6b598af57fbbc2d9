"""The fault-injecting UDP proxy between plant_sim and a ground link, on real loopback sockets.

The lockstep vehicle makes the effects checkable exactly: a setpoint advances it one step, and
while it waits it repeats its current step (same time_boot_ms) with each 1 Hz HEARTBEAT, so a
ground link that resends on a repeat loses nothing to a lossy link. The accelerated vehicle gives
a steady stream (about 750 datagrams/s) for the counting tests.
"""

import contextlib
import json
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from scipy.stats import binom

from tests.support.udp_proxy import DIRECTIONS, Faults, UdpProxy
from plant_sim.dynamics import AltitudeDynamics
from tests.support.harness import _REPO_ROOT, GroundLink, PlantProcess, free_port

K = np.array([-1.63558709, -2.43850759])  # the paper's human LQR gain, u = K x
TARGET = 10.0
DT_MS = 100


def f32(x):
    return float(np.float32(x))


@contextlib.contextmanager
def proxied(*plant_args, to_ground=Faults(), to_vehicle=Faults(), seed=0):
    """GroundLink <- UdpProxy <- PlantProcess, started in that order so nothing sent is lost."""
    ground_port = free_port()
    with GroundLink(ground_port) as link, \
            UdpProxy(0, ground_port, to_ground=to_ground, to_vehicle=to_vehicle, seed=seed) as proxy:
        link.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)  # no loss of our own
        with PlantProcess(proxy.vehicle_port, *plant_args) as plant:
            yield plant, link, proxy


@contextlib.contextmanager
def direct(*plant_args):
    port = free_port()
    with GroundLink(port) as link, PlantProcess(port, *plant_args) as plant:
        yield plant, link, None


def first_step(link):
    """The vehicle's step-1 telemetry (time_boot_ms 0), sent at start and repeated at 1 Hz."""
    return link.wait_type("LOCAL_POSITION_NED", 15, time_boot_ms=0)


def step_resending(link, s, afz, timeout=5.0):
    """One lockstep step over a lossy link: a repeat of the current step means the setpoint (or
    the reply) was lost, so send it again; the next step's telemetry (first or repeated) ends it."""
    link.send_setpoint(s.time_boot_ms, afz)
    end = time.monotonic() + timeout
    while (m := link.wait_type("LOCAL_POSITION_NED", end - time.monotonic())) is not None:
        if m.time_boot_ms == s.time_boot_ms + DT_MS:
            return m
        if m.time_boot_ms == s.time_boot_ms:
            link.send_setpoint(s.time_boot_ms, afz)
    return None


def descent(link, steps):
    """The paper's descent from x_1 = (1, 1) under u = K x; returns the wire states."""
    s = first_step(link)
    assert s is not None, "no telemetry from the vehicle"
    out = [(s.time_boot_ms, s.z, s.vz)]
    for _ in range(steps):
        afz = f32(-float(K @ np.array([-s.z - TARGET, -s.vz])))
        s = link.step(s.time_boot_ms, afz)
        assert s is not None, f"no telemetry after step {len(out)}"
        out.append((s.time_boot_ms, s.z, s.vz))
    return out


def assert_conserved(stats):
    for name in DIRECTIONS:
        c = stats[name]
        assert c["received"] + c["duplicated"] == (c["forwarded"] + c["dropped"] + c["unroutable"]
                                                   + c["send_errors"] + c["pending"]), (name, c)


def datagrams(link) -> int:
    """Datagrams the ground received: the vehicle packs each telemetry sample (ALTITUDE,
    GLOBAL_POSITION_INT, LOCAL_POSITION_NED) into one datagram and sends the rest one per frame."""
    return sum(1 for m in link.received if m.get_type() not in ("ALTITUDE", "GLOBAL_POSITION_INT"))


def stream(plant, link, seconds, tail):
    """Everything the ground link gets from the vehicle's first frame on for ``seconds``, and
    for ``tail`` seconds after the vehicle stopped (what the proxy still delays or holds)."""
    assert link.wait_heartbeat(15) is not None, "no HEARTBEAT from the vehicle"
    link.wait(lambda m: False, seconds)
    plant.stop()
    link.wait(lambda m: False, tail)


PLANT = ("--clock", "lockstep", "--initial-altitude", str(TARGET + 1.0), "--initial-velocity", "1")


def test_without_faults_the_lockstep_descent_is_exactly_the_direct_one():
    delay = Faults(delay=2.0)  # a fixed delay keeps order: lockstep must not notice it
    # The three plants wait while the others descend, and a loaded host can pause this process
    # for over a second: their failsafe (1 s of wall time by default) is not what is tested here.
    plant = (*PLANT, "--setpoint-timeout", "60")
    with direct(*plant) as (p0, l0, _), proxied(*plant) as (p1, l1, x1), \
            proxied(*plant, to_ground=delay, to_vehicle=delay) as (p2, l2, x2):
        ref = descent(l0, 30)
        assert descent(l1, 30) == ref
        assert descent(l2, 30) == ref
        stats = [x1.stats(), x2.stats()]
    assert ref[-1][0] == 3000
    for p in (p0, p1, p2):
        assert (p.stats["setpoints_accepted"], p.stats["steps"], p.stats["setpoints_stale"]) == (30, 30, 0)
    for st, delayed in zip(stats, (False, True)):
        for name in DIRECTIONS:
            c = st[name]
            assert c["received"] == c["forwarded"] > 0 and c["pending"] == 0
            assert (c["dropped"], c["duplicated"], c["reordered"]) == (0, 0, 0)
            assert c["delayed"] == (c["forwarded"] if delayed else 0)
    assert stats[0]["to_vehicle"]["received"] == 30  # one setpoint per step, nothing else


def test_dropped_setpoints_are_recovered_through_the_vehicles_repeat():
    # Seed 6 drops the 3rd and 4th datagram to the vehicle: step 3's setpoint and its first resend.
    # A resend waits for the 1 Hz repeat, longer than the default 1 s failsafe: give it 5 s.
    with proxied(*PLANT, "--setpoint-timeout", "5", to_vehicle=Faults(drop=0.2), seed=6) as (
            plant, link, proxy):
        s = first_step(link)
        ref = AltitudeDynamics(0.1, (TARGET + 1.0, 1.0))
        steps = 0
        while steps < 6 or proxy.stats()["to_vehicle"]["dropped"] < 2:
            assert steps < 20, proxy.stats()
            afz = f32(0.05 * steps - 0.2)
            s = step_resending(link, s, afz)
            assert s is not None, (steps, proxy.stats())
            ref.step(-afz)
            steps += 1
            assert (s.time_boot_ms, s.z, s.vz) == (steps * DT_MS, f32(-ref.x[0]), f32(-ref.x[1]))
        st = proxy.stats()
    c = st["to_vehicle"]
    # every datagram to the vehicle was a setpoint: dropped, or taken, or stale (a resend that
    # crossed the step's reply: possible, if rare, when a repeat falls just then)
    ps = plant.stats
    assert c["received"] == c["dropped"] + ps["setpoints_accepted"] + ps["setpoints_stale"]
    lo, hi = binom.interval(1 - 1e-6, c["received"], 0.2)
    assert lo <= c["dropped"] <= hi
    assert st["to_ground"]["dropped"] == 0
    assert ps["setpoints_accepted"] == ps["steps"] == steps and ps["failsafe_engagements"] == 0
    assert_conserved(st)


def test_drop_count_is_binomial_and_the_rest_arrives():
    p = 0.2
    with proxied("--clock", "accelerated", "--speed", "5", to_ground=Faults(drop=p), seed=1) as (
            plant, link, proxy):
        stream(plant, link, 0.8, 0.2)
        st = proxy.stats()
    c = st["to_ground"]
    assert c["received"] > 200
    lo, hi = binom.interval(1 - 1e-6, c["received"], p)
    assert lo <= c["dropped"] <= hi, c
    assert datagrams(link) == c["forwarded"] == c["received"] - c["dropped"]
    assert_conserved(st)


def test_duplicates_and_reordering_are_visible_by_time_boot_ms():
    # depth 3: a held sample comes out after the next three datagrams
    faults = Faults(duplicate=0.1, reorder=0.1, depth=3)
    with proxied("--clock", "accelerated", "--speed", "5", to_ground=faults, seed=2) as (
            plant, link, proxy):
        stream(plant, link, 0.8, 0.4)  # past the 200 ms hold of a datagram that nothing overtook
        st = proxy.stats()
    c = st["to_ground"]
    assert c["duplicated"] > 0 and c["reordered"] > 0 and c["pending"] == 0
    assert datagrams(link) == c["forwarded"] == c["received"] + c["duplicated"]
    t = [m.time_boot_ms for m in link.received if m.get_type() == "LOCAL_POSITION_NED"]
    assert len(t) > len(set(t))  # the same sample twice
    assert any(b < a for a, b in zip(t, t[1:]))  # an older sample after a newer one
    assert sorted(set(t)) == list(range(min(t), max(t) + 1, 20))  # yet none lost (50 Hz: 20 ms)
    assert_conserved(st)


def test_the_same_seed_gives_the_same_faults():
    def fates(seed):
        """Which of 200 numbered datagrams arrive, and how often, in arrival order."""
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as ground, \
                socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as vehicle:
            ground.bind(("127.0.0.1", 0))
            ground.settimeout(0.3)
            with UdpProxy(0, ground.getsockname()[1], to_ground=Faults(drop=0.3, duplicate=0.3),
                          seed=seed) as proxy:
                for i in range(200):
                    vehicle.sendto(i.to_bytes(2, "big"), ("127.0.0.1", proxy.vehicle_port))
                    time.sleep(0.0002)
                got = []
                with contextlib.suppress(TimeoutError):
                    while True:
                        got.append(int.from_bytes(ground.recv(16), "big"))
        return got

    a = fates(5)
    assert a == fates(5) and a != fates(6)
    assert len(a) != len(set(a)) and len(set(a)) < 200


# ---------------------------------------------------------------------- the command line


def run_cli(*args, timeout=10):
    return subprocess.run([sys.executable, "-m", "tests.support.udp_proxy", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=_REPO_ROOT)


def test_help():
    r = run_cli("--help")
    assert r.returncode == 0 and "--to-vehicle" in r.stdout and "udp_proxy" in r.stdout


@pytest.mark.parametrize("args, fragment", [
    (("--vehicle-port", "1", "--ground-port", "2", "--to-ground", "drop=1.5"), "drop must be a probability"),
    (("--vehicle-port", "1", "--ground-port", "2", "--to-vehicle", "lose=0.1"), "expected KEY=VALUE"),
    (("--vehicle-port", "1", "--ground-port", "2", "--bogus"), "unrecognized arguments: --bogus"),
    (("--ground-port", "2",), "--vehicle-port"),
])
def test_bad_flags_give_one_line_and_exit_2(args, fragment):
    r = run_cli(*args)
    assert r.returncode == 2 and r.stdout == ""
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("udp_proxy: error: ") and fragment in lines[0], r.stderr


def test_a_busy_port_gives_one_line_and_exit_2():
    with GroundLink(port := free_port()):  # pymavlink binds with SO_REUSEADDR
        r = run_cli("--vehicle-port", str(port), "--ground-port", "2")
    assert r.returncode == 2
    assert r.stderr.startswith(f"udp_proxy: error: cannot listen on 127.0.0.1:{port}") and r.stderr.count("\n") == 1


def test_as_a_process_it_relays_and_prints_its_counters_at_exit():
    ground, vport = free_port(), free_port()
    proc = subprocess.Popen([sys.executable, "-m", "tests.support.udp_proxy", "--vehicle-port", str(vport),
                             "--ground-port", str(ground), "--to-vehicle", "delay=1,jitter=1"],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, cwd=_REPO_ROOT)
    try:
        assert proc.stderr.readline().startswith(f"udp_proxy: vehicle side 127.0.0.1:{vport}")
        with GroundLink(ground) as link, PlantProcess(vport, *PLANT):
            assert len(descent(link, 5)) == 6
        proc.terminate()
        assert proc.wait(10) == 0
        line = proc.stderr.read().strip()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
    assert line.startswith("udp_proxy: stats ")
    st = json.loads(line[len("udp_proxy: stats "):])
    assert st["to_vehicle"]["received"] == st["to_vehicle"]["forwarded"] == st["to_vehicle"]["delayed"] == 5
    assert st["to_ground"]["received"] == st["to_ground"]["forwarded"] > 5  # a datagram per step at least
    assert_conserved(st)
