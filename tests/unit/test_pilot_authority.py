"""The offboard manager wired into the core (issue 25 sections 2-4): a PX4 vehicle's HEARTBEATs, landed
state and telemetry fed to the Arbiter as events. It engages after arm + airborne + 1 s of stream; a
takeover mode change gives authority H, source ``pilot``, at the next step, and no ModeRequest while the
pilot holds; the pilot's switch back gives A at the next step; a recording of it replays identically."""

from __future__ import annotations

from arbiter.core.arbitration import Arbiter, ArbiterConfig, Forward, Publish, Telemetry, Tick
from arbiter.core.events import LandedState, ModeRequest, StatusText, VehicleHeartbeat
from arbiter.io.autopilots import custom_mode
from arbiter.io.scenario_file import load
from arbiter.wire import protocol as P
from tests.support.recorded import assert_replays_identically

T0 = 1.0e9


def heartbeat(now, mode, armed=True):
    return VehicleHeartbeat(now=now, mode=custom_mode("px4", mode), autopilot="px4", armed=armed, mode_name=mode)


def flight(takeover_at=4.0, handback_at=6.0, end=8.0, text=False):
    """The events of a PX4 flight: on the ground disarmed, armed and airborne at 1 s, the arbiter's OFFBOARD
    confirmed by the HEARTBEAT after its request, the pilot's POSCTL at ``takeover_at`` (its STATUSTEXT
    with ``text``), its switch back to OFFBOARD at ``handback_at``; telemetry at 10 Hz, HEARTBEAT at 1 Hz."""
    events = [heartbeat(T0, "POSCTL", armed=False), LandedState(now=T0 + 0.001, state=1)]
    for i in range(1, int(end * 10)):
        t = T0 + i * 0.1
        events.append(Telemetry(now=t, time_boot_ms=i * 100, altitude=10.0, velocity=0.0))
        if i % 10 == 5:
            s = i // 10 + 0.5
            mode = "POSCTL" if s < 2 or takeover_at <= s < handback_at else "OFFBOARD"
            events.append(heartbeat(t + 0.01, mode, armed=s >= 1))
            if s >= 1:
                events.append(LandedState(now=t + 0.02, state=2))
        if text and abs(i * 0.1 - takeover_at + 0.2) < 1e-9:
            events.append(StatusText(now=t + 0.03, text="Pilot took over using sticks"))
        events.append(Tick(now=t + 0.05))
    return events


def run(events, config=None, recorder=None):
    core = Arbiter(load("quadrotor-altitude"), config or ArbiterConfig(autopilot="auto", engage="auto"), "arbiter-test")
    timeline = []
    for ev in events:
        out = core.handle(ev)
        if recorder is not None:
            recorder.write(ev, out, core.compute.take())
        timeline.append((ev, out))
    return core, timeline


def states(timeline):
    return [(ev.now, P.decode(a.payload)) for ev, out in timeline for a in out
            if isinstance(a, Publish) and a.key.endswith("/state")]


def mode_requests(timeline):
    return [(ev.now, a) for ev, out in timeline for a in out if isinstance(a, ModeRequest)]


def test_engages_after_arm_airborne_and_a_second_of_stream():
    core, timeline = run(flight())
    requests = mode_requests(timeline)
    assert requests and requests[0][1] == ModeRequest(autopilot="px4", name="OFFBOARD")
    assert requests[0][0] >= T0 + 1.5  # armed and in air at 1.5 s; the stream ran since 0.1 s
    first_stream = min(ev.now for ev, out in timeline for a in out if isinstance(a, Forward))
    assert requests[0][0] - first_stream >= 1.0
    st = states(timeline)
    assert st and st[0][0] > T0 + 2.5  # no arbitrated step before the HEARTBEAT confirmed OFFBOARD (2.5 s)


def test_takeover_gives_pilot_authority_at_the_next_step_and_the_hand_back_autonomy():
    core, timeline = run(flight())
    st = states(timeline)
    takeover, handback = T0 + 4.51, T0 + 6.51  # the HEARTBEATs that show POSCTL, then OFFBOARD
    before = [s for t, s in st if t < takeover]
    held = [s for t, s in st if takeover < t < handback]
    after = [s for t, s in st if t > handback]
    assert before and all(s.authority == "A" and s.source is msgspec_unset() for s in before)
    assert held and all(s.authority == "H" and s.source == "pilot" for s in held)
    assert held[0].k == before[-1].k + 1  # the very next step
    assert after and after[0].authority == "A" and after[0].source is msgspec_unset()
    assert after[0].k == held[-1].k + 1
    # no mode request while the pilot holds
    assert not [t for t, _ in mode_requests(timeline) if takeover <= t < handback]
    # the bumpless stream: a setpoint forwarded at each of the pilot's steps
    assert [a for ev, out in timeline for a in out if isinstance(a, Forward) and takeover < ev.now < handback]
    assert core.cycle.takeovers == 1 and core.offboard.engagement.handbacks == 1
    assert sum(e.spontaneous for e in core.results) + core.cycle.account.spontaneous == 1


def test_a_statustext_takeover_is_seen_before_the_heartbeat():
    core, timeline = run(flight(text=True))
    held = [t for t, s in states(timeline) if s.source == "pilot"]
    assert held and held[0] < T0 + 4.51


def test_the_console_cannot_take_from_the_pilot():
    core, timeline = run(flight(end=5.0))
    assert core.offboard.pilot_holds and not core.offboard.operator_may_take()


def test_a_generic_heartbeat_changes_nothing():
    events = [VehicleHeartbeat(now=T0, mode=0)] + [Telemetry(now=T0 + i * 0.1, time_boot_ms=i * 100, altitude=10.0,
                                                             velocity=0.0) for i in range(1, 30)]
    _, a = run(events)  # auto: the generic vehicle, from its HEARTBEAT
    _, b = run([Tick(now=T0)] + events[1:], ArbiterConfig(autopilot="generic"))  # the same first event's time
    def steps(timeline):  # the diagnostics differ: they say vehicle_mode 0
        return [[x for x in out if not (isinstance(x, Publish) and x.key.endswith("/diagnostics"))] for _, out in timeline]

    assert steps(a) == steps(b)


def test_the_pilots_flight_replays_identically(tmp_path):
    core = Arbiter(load("quadrotor-altitude"), ArbiterConfig(autopilot="px4"), "arbiter-test")
    assert_replays_identically(tmp_path, core, flight())


def msgspec_unset():
    import msgspec

    return msgspec.UNSET


def test_the_io_links_events_and_mode_request():
    """HEARTBEAT decoded per autopilot (a generic one's event as before), STATUSTEXT/ACK/landed state only
    from a PX4/ArduPilot vehicle, ModeRequest packed as DO_SET_MODE in the autopilot's encoding."""
    from types import SimpleNamespace as NS

    from arbiter.core.events import CommandAck, ModeRequest as Mode
    from arbiter.io.autopilots import AUTOPILOT_IDS, set_mode_command
    from arbiter.io.mavlink_link import MavlinkLink
    from arbiter.io.vehicle_events import VehicleEvents

    vehicle = VehicleEvents()
    events = []
    vehicle._heartbeat(NS(autopilot=0, base_mode=128, custom_mode=1), 1.0, events)
    assert events == [VehicleHeartbeat(now=1.0, mode=1)]
    assert not vehicle._statustext(NS(severity=6, text="x"), 1.0, events)
    assert not vehicle._landed(NS(landed_state=2), 1.0, events) and len(events) == 1
    vehicle._heartbeat(NS(autopilot=AUTOPILOT_IDS["px4"], base_mode=129, custom_mode=custom_mode("px4", "POSCTL")),
                       2.0, events)
    assert events[-1] == heartbeat(2.0, "POSCTL")
    vehicle._landed(NS(landed_state=2), 2.1, events)
    vehicle._statustext(NS(severity=6, text="Pilot took over using sticks"), 2.2, events)
    vehicle._ack(NS(command=176, result=1), 2.3, events)
    assert events[-3:] == [LandedState(now=2.1, state=2), StatusText(now=2.2, text="Pilot took over using sticks"),
                           CommandAck(now=2.3, command=176, result=1)]
    sent = []
    link = NS(system_id=1, frames_out=0, conn=NS(mav=NS(command_long_send=lambda *a: sent.append(a))))
    MavlinkLink.execute(link, Mode(autopilot="px4", name="OFFBOARD"))
    assert sent == [(1, 1, 176, 0, *set_mode_command("px4", "OFFBOARD"))] and sent[0][5] == 6.0


def test_the_pilots_takeover_after_an_opportunity_is_its_exercised_outcome():
    """The safety pilot is the human of eq. 24: an override opportunity that no console answered
    (the optimal policy's (pi_H, pi_A) = (1, 0) under A at step 15 of each episode here) has the
    pilot's answer as its outcome: exercised when the pilot took over by the next step (episode 1,
    STATUSTEXT right after step 15), not exercised when the vehicle stayed in OFFBOARD (episode 2)."""
    events = [Telemetry(now=e.now, time_boot_ms=e.time_boot_ms, altitude=11.0, velocity=1.0)
              if isinstance(e, Telemetry) else e for e in flight(takeover_at=4.2, text=True, end=8.0)]
    core, timeline = run(events, ArbiterConfig(autopilot="auto", engage="auto", policy="optimal"))
    decisions = [P.decode(a.payload) for _, out in timeline for a in out
                 if isinstance(a, Publish) and a.key.endswith("/decision")]
    override = [(d.episode, d.k) for d in decisions if d.regime == "override" and d.authority == "A"]
    assert override == [(1, 15), (2, 15)], override
    first = core.results[0]
    assert (first.opportunity_steps, first.override_steps, first.spontaneous) == ([15], [15], 0)
    assert core.cycle.account.opportunity_steps == [15] and core.cycle.account.override_steps == []
    assert core.propensity.counts.N[14] == 2 and core.propensity.counts.M[14] == 1


def test_with_autopilot_auto_no_step_is_made_before_the_first_heartbeat():
    """``--autopilot auto`` (the command's default): telemetry before the first HEARTBEAT makes no step,
    no setpoint and no reset (a PX4 heard first by its telemetry is not flown as the generic vehicle);
    the first HEARTBEAT says which vehicle it is, and the generic one is then flown as always."""
    from arbiter.core.events import ResetVehicle

    core = Arbiter(load("quadrotor-altitude"), ArbiterConfig(autopilot="auto", reset_vehicle=True), "arbiter-test")
    before = []
    for i in range(20):
        before += core.handle(Telemetry(now=T0 + i * 0.1, time_boot_ms=i * 100, altitude=10.0, velocity=0.0))
        before += core.handle(Tick(now=T0 + i * 0.1 + 0.05))
    assert not [a for a in before if isinstance(a, (Forward, ResetVehicle))], before
    assert not [a for a in before if isinstance(a, Publish) and a.key.endswith(("/state", "/decision"))]
    after = core.handle(VehicleHeartbeat(now=T0 + 2.0, mode=0))
    after += core.handle(Telemetry(now=T0 + 2.01, time_boot_ms=2000, altitude=10.0, velocity=0.0))
    assert [a for a in after if isinstance(a, ResetVehicle)]
