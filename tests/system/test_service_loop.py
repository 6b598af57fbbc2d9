"""The service loop's own parts, without the processes: its deadline heap, the lanes' turns for
their once-a-second work, and the wake-up byte the Zenoh callbacks write to its pipe."""

from __future__ import annotations

import os

from arbiter.core.arbitration import Sample
from arbiter.io.zenoh_link import ZenohLink
from arbiter.io.zenoh_session import ZenohOptions
from arbiter.service.loop import Deadlines, Rounds


def test_the_services_deadline_heap_gives_each_lanes_latest_deadline_in_order():
    d = Deadlines()
    d.set(0, 5.0)
    d.set(1, 3.0)
    d.set(2, None)
    d.set(1, 7.0)  # superseded: 3.0 is no longer lane 1's deadline
    d.set(0, 5.0)  # unchanged
    assert d.first() == 5.0
    assert d.pop_due(4.0) == []
    d.set(2, 1.0)
    assert d.pop_due(6.0) == [2, 0]
    assert d.first() == 7.0 and d.at[0] is None
    d.set(1, 2.0)
    d.set(1, 7.0)  # back to an earlier value: one lane, one due
    assert d.pop_due(10.0) == [1]
    assert d.first() is None


def test_each_lanes_heartbeat_turn_comes_once_a_period_spread_over_it():
    """Four lanes, a 1 s period from t = 10: lane i's turn at 10 + i/4 + m, each lane once per
    period, never two in the same quarter; a loop late by two periods does each lane once, not
    eight turns, and goes on from then."""
    r = Rounds(4, 1.0, 10.0)
    assert r.due(9.99) == []
    assert r.due(10.0) == [0]
    assert r.due(10.2) == []
    assert r.next_at == 10.25
    assert r.due(10.5) == [1, 2]
    assert r.due(11.0) == [3, 0]
    turns = [lane for k in range(1, 41) for lane in r.due(11.0 + k * 0.025)]  # the next second, finely
    assert turns == [1, 2, 3, 0]
    assert r.due(14.0) == [1, 2, 3, 0]  # two periods late: each once
    assert r.next_at == 14.25 and r.due(14.2) == []
    one = Rounds(1, 1.0, 0.0)  # one vehicle: once a second, as before
    assert [one.due(t) for t in (0.0, 0.5, 1.0, 1.7, 2.0)] == [[0], [], [0], [], [0]]


def test_zenoh_callbacks_write_one_wake_up_byte_per_drain():
    """A burst of samples queued while the service loop is busy writes one byte to its wake pipe,
    not one per sample; once the loop has drained the queue, the next sample writes again. Nothing
    queued is missed: every sample comes out of receive(), in order."""
    r, w = os.pipe()
    os.set_blocking(r, False)
    try:
        link = ZenohLink(ZenohOptions(mode="peer", listen=("tcp/127.0.0.1:7447",)), "v1", wake_fd=w)

        def deliver(i):
            link._deliver("v1", Sample(now=float(i), key="flipteam/v1/operator/intent", payload=b"{}"))

        def pending_bytes():
            try:
                return len(os.read(r, 4096))
            except BlockingIOError:
                return 0

        for i in range(5):
            deliver(i)
        assert pending_bytes() == 1
        assert [ev.now for _, ev in link.receive()] == [0.0, 1.0, 2.0, 3.0, 4.0]
        deliver(5)
        assert pending_bytes() == 1
        deliver(6)  # before the loop drains: no second byte
        assert pending_bytes() == 0
        assert [ev.now for _, ev in link.receive()] == [5.0, 6.0]
        assert link.receive() == [] and pending_bytes() == 0
    finally:
        os.close(r)
        os.close(w)


def test_the_setpoint_goes_to_the_vehicle_before_the_steps_decision_is_published():
    """Internal autonomy, no operator: no answer is awaited, so the step's setpoint is sent to the
    vehicle (a real plant, lockstep) before the step's decision and state go on Zenoh. Seen from the
    service's real links: when its Zenoh link is asked to publish the decision or the state of step
    (episode, k), its MAVLink link has already sent the setpoint of (episode, k) (with the
    publications first, the last one sent was the step before's)."""
    from arbiter.wire import protocol as P
    from arbiter.core.events import Forward
    from arbiter.io.mavlink_link import MavlinkLink
    from arbiter.service.command import _configure
    from arbiter.service.loop import Lane, Service
    from arbiter.tools.processes import free_endpoint, free_port

    udp, endpoint = free_port(), free_endpoint()
    _, cores, zopts, _, _ = _configure(["--mavlink", f"udpin:127.0.0.1:{udp}", "--listen", endpoint, "--quiet"])
    sent = []  # the (episode, k) of each setpoint sent, resends apart
    seen = []  # (channel, (episode, k) of the message, the last setpoint sent by then)

    class WatchedMavlink(MavlinkLink):
        def execute(self, action):
            super().execute(action)
            if isinstance(action, Forward) and not action.resend:
                sent.append((action.episode, action.k))

    class WatchedZenoh(ZenohLink):
        def publish(self, key_expr, payload):
            channel = key_expr.rsplit("/", 1)[-1]
            if channel in ("decision", "state"):
                msg = P.decode(payload)
                seen.append((channel, (msg.episode, msg.k), sent[-1] if sent else None))
            super().publish(key_expr, payload)

    service = Service([Lane(cores[0], WatchedMavlink(f"udpin:127.0.0.1:{udp}"))], WatchedZenoh(zopts, ["v1"]),
                      progress=False)
    _fly_lockstep(service, udp, lambda: len(seen) >= 80, "40 steps published")
    assert len(seen) >= 80 and {channel for channel, _, _ in seen} == {"decision", "state"}
    late = [(channel, step, last) for channel, step, last in seen if last != step]
    assert not late, late[:5]


def test_an_episodes_log_line_waits_for_the_next_episodes_first_decision():
    """With no reset, the sample that closes episode E is x_1 of episode E + 1 and decides its step
    1 in the same call: the decision of (E + 1, 1) goes on Zenoh before the line that reports
    episode E is decoded and written (the line came first before, in the decision's way). Seen from
    the service's real links and its log, with a real plant in lockstep."""
    import re

    from arbiter.wire import protocol as P
    from arbiter.io.mavlink_link import MavlinkLink
    from arbiter.service.command import _configure
    from arbiter.service.loop import Lane, Service
    from arbiter.tools.processes import free_endpoint, free_port

    udp, endpoint = free_port(), free_endpoint()
    _, cores, zopts, _, _ = _configure(["--mavlink", f"udpin:127.0.0.1:{udp}", "--listen", endpoint, "--quiet"])
    decided = set()  # the (episode, k) of every decision published
    lines = []  # (episode reported, whether (episode + 1, 1) had been decided by then)

    class WatchedZenoh(ZenohLink):
        def publish(self, key_expr, payload):
            super().publish(key_expr, payload)
            if key_expr.endswith("/decision"):
                msg = P.decode(payload)
                decided.add((msg.episode, msg.k))

    def log(text):
        m = re.match(r"episode (\d+):", text)
        if m:
            e = int(m.group(1))
            lines.append((e, (e + 1, 1) in decided))

    service = Service([Lane(cores[0], MavlinkLink(f"udpin:127.0.0.1:{udp}"))], WatchedZenoh(zopts, ["v1"]),
                      log=log, progress=True)
    _fly_lockstep(service, udp, lambda: len(lines) >= 2, "two episodes reported")
    assert len(lines) >= 2
    assert all(first for _, first in lines), lines


def _fly_lockstep(service, udp: int, done, what: str) -> None:
    """Run ``service``'s loop on a thread against a real plant in lockstep on UDP port ``udp``
    until ``done()`` (or the loop ends), within 60 s; then stop both."""
    import threading

    from arbiter.tools.processes import Child

    from tests.support.stack import wait_until

    stop = threading.Event()
    loop = threading.Thread(target=service.run, args=(stop,), daemon=True)
    loop.start()
    plant = Child("plant", ["plant", "--mavlink", f"udpout:127.0.0.1:{udp}", "--clock", "lockstep", "--quiet"])
    try:
        wait_until(lambda: done() or not loop.is_alive(), 60.0, what)
    finally:
        stop.set()
        plant.stop()
        loop.join(10.0)


def test_a_sample_queued_while_the_loop_drains_always_gets_its_wake_up():
    """The ``_wake_pending`` race (arbiter/io/zenoh_link.py), on the real service loop.

    A Zenoh callback queues its sample, then writes a byte to the loop's wake pipe unless
    ``_wake_pending`` says a byte is already on its way; the loop (``Service._loop``) reads the
    pipe and only then drains the queue with ``ZenohLink.receive``, which clears the flag before
    it drains. The hazard is a sample queued in the instant after the drain found the queue
    empty: were the flag cleared after draining (or the pipe read after the drain), that
    callback would see the flag still set, write no byte, and its sample would stay queued with
    no byte in the pipe -- the loop drains only when a byte wakes it, so the sample waits for
    the next one (an operator's answer missing its step), or forever if none comes.

    Here producer threads deliver as the callbacks do (``_deliver``: queue, then wake), many at
    once, against the real loop, its real pipe and epoll and a real Zenoh session, in rounds: a
    round ends when the loop has taken every sample delivered so far. A stranded sample never
    comes out, and its round never ends. Threads switch often (a short switch interval), so the
    instants the hazard needs come up many times."""
    import sys
    import threading

    from arbiter.service.command import _configure
    from arbiter.service.loop import Lane, Service
    from arbiter.io.mavlink_link import MavlinkLink
    from arbiter.tools.processes import free_endpoint, free_port

    from tests.support.stack import wait_until

    class Counted(ZenohLink):
        taken = 0

        def receive(self):
            events = super().receive()
            self.taken += len(events)
            return events

    udp, endpoint = free_port(), free_endpoint()
    _, cores, zopts, _, _ = _configure(["--mavlink", f"udpin:127.0.0.1:{udp}", "--listen", endpoint, "--quiet"])
    link = Counted(zopts, ["v1"])
    service = Service([Lane(cores[0], MavlinkLink(f"udpin:127.0.0.1:{udp}"))], link, progress=False)
    producers, per_round, rounds = 4, 3, 400
    start = threading.Barrier(producers + 1)
    stop = threading.Event()

    def produce():
        for _ in range(rounds):
            start.wait()
            for _ in range(per_round):
                link._deliver("v1", Sample(now=link.clock(), key="flipteam/v1/operator/intent", payload=b"{}"))

    switch = sys.getswitchinterval()
    loop = threading.Thread(target=service.run, args=(stop,), daemon=True)
    loop.start()
    threads = [threading.Thread(target=produce, daemon=True) for _ in range(producers)]
    try:
        wait_until(lambda: link.session is not None or not loop.is_alive(), 60, "the loop's Zenoh session")
        sys.setswitchinterval(1e-6)
        for t in threads:
            t.start()
        for r in range(1, rounds + 1):
            start.wait(timeout=60)
            wait_until(lambda: link.taken == r * producers * per_round or not loop.is_alive(), 30,
                       f"round {r}: every sample delivered taken by the loop (taken {link.taken}, "
                       f"{link.queue.qsize()} left queued)")
            assert loop.is_alive()
    finally:
        sys.setswitchinterval(switch)
        stop.set()
        start.abort()
        loop.join(10.0)
    assert link.taken == rounds * producers * per_round and link.queue.empty()


def test_the_deadline_heap_gives_what_a_scan_of_every_lane_gives():
    """Random changes of 12 lanes' deadlines (earlier, later, none, unchanged) and looks at random
    times: first() is the earliest deadline of all lanes, pop_due() the lanes due in (deadline, lane)
    order, each cleared; as a scan of every lane gives them, whatever reminders the heap holds."""
    import random

    rng = random.Random(7)
    d, truth = Deadlines(), {}
    now = 0.0
    for _ in range(20000):
        i = rng.randrange(12)
        r = rng.random()
        if r < 0.1:
            value = None
        elif r < 0.2:
            value = truth.get(i)  # unchanged
        else:
            value = now + rng.choice((0.01, 0.2, 1.5, 1.0)) * rng.random()
        d.set(i, value)
        truth[i] = value
        pending = sorted((t, lane) for lane, t in truth.items() if t is not None)
        if rng.random() < 0.3:
            assert d.first() == (pending[0][0] if pending else None)
        if rng.random() < 0.2:
            now += rng.random() * 0.3
            due = [lane for t, lane in pending if t <= now]
            assert d.pop_due(now) == due
            for lane in due:
                truth[lane] = None
    assert len(d._heap) < 200  # reminders and superseded entries do not pile up
