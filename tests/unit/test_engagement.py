"""arbiter/core/engagement.py: the offboard manager's rules R1-R12 (its docstring), one test per rule.

Pure: invented times, no clock, no I/O. Each test can fail: every rule was broken once on purpose and its
test seen red. Hypothesis drives the properties over any sequence of inputs.
"""

from __future__ import annotations

from hypothesis import given, settings, strategies as st

from arbiter.core.engagement import (ARDUPILOT, CMD_ARM, CMD_DO_SET_MODE, CMD_NAV_TAKEOFF, CMD_SET_MODE,
                                     GENERIC, IN_AIR, ON_GROUND, PILOT_TEXT, PX4, TAKEOFF, ArmRequest,
                                     Engagement, EngagementConfig, ModeRequest, Notice, Status, TakeoffRequest)

ACCEPTED, TEMPORARILY_REJECTED, DENIED = 0, 1, 2
OB = {PX4: "OFFBOARD", ARDUPILOT: "GUIDED"}
OTHER = {PX4: "POSCTL", ARDUPILOT: "LOITER"}


def requests(out):
    return [o for o in out if not isinstance(o, Notice)]


def alerts(out):
    return [o.alert for o in out if isinstance(o, Notice) and o.alert]


def stream(e, t0, t1, rate=20.0):
    """Setpoints sent at ``rate`` from t0 up to t1 (both included when on the grid): every output."""
    out, n = [], 0
    while t0 + n / rate <= t1 + 1e-9:
        out += e.on_setpoint_sent(t0 + n / rate)
        n += 1
    return out


def airborne(kind=PX4, **config):
    """A fresh flight seen from the ground (R9 b): disarmed at 0, armed at 1, in air at 2, in its other mode."""
    e = Engagement(EngagementConfig(**config))
    e.on_heartbeat(0.0, kind, False, OTHER[kind])
    e.on_landed_state(0.1, ON_GROUND)
    e.on_heartbeat(1.0, kind, True, OTHER[kind])
    e.on_landed_state(2.0, IN_AIR)
    return e


def engaged(kind=PX4, **config):
    """Engaged by the auto rule: stream from 2.0, request at 3.0, confirmed by the HEARTBEAT at 3.5."""
    e = airborne(kind, **config)
    assert ModeRequest(OB[kind]) in requests(stream(e, 2.0, 3.0))
    e.on_heartbeat(3.5, kind, True, OB[kind])
    assert e.engaged and e.status is Status.ENGAGED
    return e


# R1 --------------------------------------------------------------------------------------------------

def test_r1_no_mode_request_before_one_second_of_unbroken_stream():
    e = airborne()
    assert requests(stream(e, 2.0, 2.95)) == []  # 0.95 s of stream: not yet
    assert requests(stream(e, 3.0, 3.0)) == [ModeRequest("OFFBOARD")]  # 1 s
    e = airborne()
    stream(e, 2.0, 2.6)
    assert requests(stream(e, 3.2, 4.15)) == []  # a 0.6 s gap (> 0.5 s: under 2 Hz) restarts the count
    assert requests(stream(e, 4.2, 4.2)) == [ModeRequest("OFFBOARD")]


# R2 --------------------------------------------------------------------------------------------------

def test_r2_auto_requests_only_armed_and_airborne_manual_never():
    e = Engagement()
    e.on_heartbeat(0.0, PX4, False, "POSCTL")
    e.on_landed_state(0.1, ON_GROUND)
    assert requests(stream(e, 1.0, 3.0)) == []  # disarmed on the ground
    e.on_heartbeat(3.0, PX4, True, "POSCTL")
    assert requests(stream(e, 3.05, 5.0)) == []  # armed, still on the ground
    assert requests(e.on_landed_state(5.0, TAKEOFF) + stream(e, 5.05, 6.0)) == []  # taking off
    assert requests(e.on_landed_state(6.0, IN_AIR)) == [ModeRequest("OFFBOARD")]
    m = airborne(engage="manual")
    out = stream(m, 2.0, 20.0) + m.on_timer(20.0) + m.on_heartbeat(20.5, PX4, True, "POSCTL")
    assert requests(out) == [] and not m.engaged
    assert m.on_heartbeat(21.0, PX4, True, "OFFBOARD") and m.engaged  # the pilot's switch engages


def test_r2_a_landed_state_never_heard_is_not_airborne():
    e = Engagement()
    e.on_heartbeat(0.0, ARDUPILOT, False, "LOITER")
    e.on_heartbeat(1.0, ARDUPILOT, True, "LOITER")
    assert requests(stream(e, 1.0, 5.0) + e.on_timer(5.0)) == []


# R3 --------------------------------------------------------------------------------------------------

def test_r3_the_mode_is_confirmed_by_heartbeat_not_by_the_ack():
    e = airborne()
    stream(e, 2.0, 3.0)
    e.on_ack(3.05, CMD_DO_SET_MODE, ACCEPTED)
    assert not e.engaged and e.status is Status.REQUESTING
    e.on_heartbeat(3.5, PX4, True, "POSCTL")  # stale, or PX4's ACCEPTED for nothing: still waiting
    assert not e.engaged and e.status is Status.REQUESTING and e.takeovers == 0
    out = stream(e, 3.05, 6.0)  # no HEARTBEAT confirmation within 3 s: that attempt failed
    assert any("attempt 1/3 failed" in o.text and "still shows POSCTL" in o.text for o in out
               if isinstance(o, Notice))
    assert ModeRequest("OFFBOARD") in requests(stream(e, 6.05, 7.0))  # the second attempt, 1 s later
    e.on_heartbeat(7.5, PX4, True, "OFFBOARD")
    assert e.engaged


# R4 --------------------------------------------------------------------------------------------------

def test_r4_three_attempts_one_second_apart_then_one_alert():
    e = airborne(ARDUPILOT)
    sent, out, t = [], [], 2.0
    while t < 20.0:
        o = e.on_setpoint_sent(t)
        if ModeRequest("GUIDED") in o:
            sent.append(t)
            o += e.on_ack(t + 0.02, CMD_SET_MODE, DENIED)
        out += o
        t = round(t + 0.05, 2)
    assert sent == [3.0, 4.05, 5.1]  # the ACK's refusal at +0.02, the next >= 1 s later, on the stream
    assert alerts(out) == ["engage-refused"] and e.status is Status.REFUSED and not e.engaged
    assert [o.text for o in out if isinstance(o, Notice) and o.alert][0].startswith(
        "GUIDED REFUSED: 3 attempts failed, the last: ACK DENIED")
    assert requests(e.request_engage(20.0)) == [ModeRequest("GUIDED")]  # asked again: three more


# R5 --------------------------------------------------------------------------------------------------

def test_r5_the_takeover_is_seen_on_the_first_heartbeat_in_another_mode():
    e = engaged()
    stream(e, 3.55, 5.0)
    out = e.on_heartbeat(5.0, PX4, True, "ALTCTL")
    assert e.pilot_holds and not e.engaged and alerts(out) == ["pilot-takeover"] and e.takeovers == 1


def test_r5_the_statustext_comes_first():
    e = engaged()
    stream(e, 3.55, 4.4)
    out = e.on_statustext(4.4, PILOT_TEXT)
    assert e.pilot_holds and not e.engaged and alerts(out) == ["pilot-takeover"]
    e.on_heartbeat(4.5, PX4, True, "POSCTL")  # the HEARTBEAT that follows: the same takeover
    assert e.pilot_holds and e.takeovers == 1


def test_r5_a_mode_change_while_requesting_is_the_pilots():
    e = airborne()
    stream(e, 2.0, 3.0)
    e.on_heartbeat(3.5, PX4, True, "ALTCTL")
    assert e.pilot_holds and e.mode_tries.t_sent is None


# R6 --------------------------------------------------------------------------------------------------

def test_r6_no_request_while_the_pilot_holds_whatever_comes():
    e = engaged()
    stream(e, 3.55, 5.0)
    e.on_heartbeat(5.0, PX4, True, "POSCTL")
    assert e.pilot_holds
    out = stream(e, 5.05, 30.0) + e.on_timer(30.0) + e.request_engage(30.0)
    out += e.on_ack(30.1, CMD_DO_SET_MODE, TEMPORARILY_REJECTED) + e.on_heartbeat(31.0, PX4, True, "ALTCTL")
    assert requests(out) == [] and e.pilot_holds and e.next_deadline() is None


MODES = st.sampled_from(["OFFBOARD", "POSCTL", "ALTCTL", "AUTO.LOITER", "GUIDED", "LOITER", "ALT_HOLD"])
INPUTS = st.one_of(
    st.tuples(st.just("hb"), st.booleans(), MODES),
    st.tuples(st.just("landed"), st.sampled_from([0, 1, 2, 3, 4])),
    st.tuples(st.just("text"), st.sampled_from([PILOT_TEXT, "Takeoff detected", "Failsafe activated"])),
    st.tuples(st.just("ack"), st.sampled_from([CMD_SET_MODE, CMD_DO_SET_MODE, CMD_ARM, CMD_NAV_TAKEOFF]),
              st.sampled_from([0, 1, 2, 3, 4, 5, 6])),
    st.tuples(st.just("sp")), st.tuples(st.just("timer")), st.tuples(st.just("engage")))
SEQUENCES = st.lists(st.tuples(st.sampled_from([0.0, 0.01, 0.05, 0.3, 0.6, 1.0, 1.5, 3.5]), INPUTS), max_size=80)
CONFIGS = st.builds(EngagementConfig, autopilot=st.sampled_from(["auto", PX4, ARDUPILOT]),
                    engage=st.sampled_from(["auto", "manual"]),
                    launch_altitude=st.sampled_from([None, 5.0]))


def feed(e, kind, now, item):
    what = item[0]
    if what == "hb":
        return e.on_heartbeat(now, kind, item[1], item[2])
    if what == "landed":
        return e.on_landed_state(now, item[1])
    if what == "text":
        return e.on_statustext(now, item[1])
    if what == "ack":
        return e.on_ack(now, item[1], item[2])
    if what == "sp":
        return e.on_setpoint_sent(now)
    return e.on_timer(now) if what == "timer" else e.request_engage(now)


@settings(max_examples=400, deadline=None)
@given(CONFIGS, st.sampled_from([PX4, ARDUPILOT]), SEQUENCES)
def test_r6_never_a_mode_request_while_the_pilot_holds_for_any_sequence(config, kind, seq):
    """For any inputs: a ModeRequest never while the pilot holds (before or after the input), and never
    after a takeover unless an explicit request_engage came since, outside the pilot's hold."""
    e, now, latched = Engagement(config), 0.0, False
    for dt, item in seq:
        now += dt
        before, takeovers = e.pilot_holds, e.takeovers
        out = feed(e, kind, now, item)
        latched = latched or e.takeovers > takeovers
        if item[0] == "engage" and not before:
            latched = False
        if any(isinstance(o, ModeRequest) for o in out):
            assert not before and not e.pilot_holds and not latched, (item, out)


# R7 --------------------------------------------------------------------------------------------------

def test_r7_only_the_pilots_switch_back_hands_back():
    e = engaged()
    e.on_statustext(4.0, PILOT_TEXT)
    e.on_heartbeat(4.2, PX4, True, "OFFBOARD")  # sent before the takeover, read after the text: stale
    assert e.pilot_holds and e.handbacks == 0
    e.on_heartbeat(5.0, PX4, True, "POSCTL")
    stream(e, 5.0, 9.0)  # the bumpless stream goes on
    assert e.pilot_holds
    out = e.on_heartbeat(9.0, PX4, True, "OFFBOARD")
    assert not e.pilot_holds and e.engaged and e.handbacks == 1 and alerts(out) == ["pilot-handback"]


def test_r7_a_stick_takeover_and_a_switch_back_within_one_heartbeat_is_a_hand_back():
    # PX4 took over on the sticks and the pilot switched back to OFFBOARD before the next HEARTBEAT, so
    # none showed POSCTL: before this rule the arbiter held H for good while the vehicle flew its stream
    e = engaged()
    stream(e, 3.55, 4.4)
    e.on_statustext(4.4, PILOT_TEXT)
    e.on_heartbeat(4.5, PX4, True, "OFFBOARD")  # within 0.5 s of the text: sent before it, stale
    assert e.pilot_holds and e.handbacks == 0
    stream(e, 4.5, 5.5)
    out = e.on_heartbeat(5.5, PX4, True, "OFFBOARD")  # sent after the takeover: the pilot switched back
    assert not e.pilot_holds and e.engaged and e.handbacks == 1 and alerts(out) == ["pilot-handback"]


# R8 --------------------------------------------------------------------------------------------------

def test_r8_px4_a_mode_change_after_the_stream_was_lost_is_the_autopilots():
    e = engaged()
    stream(e, 3.55, 4.0)  # then nothing for 1.2 s: COM_OF_LOSS_T (1 s) passed
    stream(e, 5.2, 5.5)
    out = e.on_heartbeat(5.5, PX4, True, "POSCTL")
    assert e.status is Status.FAILSAFE and not e.pilot_holds and not e.engaged and e.takeovers == 0
    assert alerts(out) == ["autopilot-failsafe"]
    assert requests(stream(e, 5.55, 20.0) + e.on_timer(20.0)) == []  # not re-engaged by itself
    e.on_heartbeat(21.0, PX4, True, "OFFBOARD")  # someone switched back
    assert e.engaged


def test_r8_px4_with_an_unbroken_stream_the_same_mode_is_the_pilots():
    e = engaged()
    stream(e, 3.55, 5.5)  # gaps of 0.05 s only
    e.on_heartbeat(5.5, PX4, True, "POSCTL")
    assert e.pilot_holds and e.failsafes == 0


def test_r8_px4_the_pilots_text_outranks_the_gap():
    e = engaged()
    stream(e, 3.55, 4.0)
    e.on_heartbeat(5.5, PX4, True, "POSCTL")
    assert e.status is Status.FAILSAFE
    e.on_statustext(5.6, PILOT_TEXT)
    assert e.pilot_holds


def test_r8_ardupilot_guid_timeout_holds_in_guided_and_the_mode_change_is_the_pilots():
    e = engaged(ARDUPILOT)
    stream(e, 3.55, 4.0)
    out = stream(e, 7.5, 8.0)  # 3.5 s without setpoints: >= GUID_TIMEOUT (3 s)
    assert alerts(out) == ["guided-timeout"] and e.engaged
    e.on_heartbeat(8.0, ARDUPILOT, True, "GUIDED")
    stream(e, 8.05, 8.5)
    e.on_heartbeat(11.0, ARDUPILOT, True, "RTL")  # 2.5 s gap: ArduPilot's loss changes no mode
    assert e.pilot_holds
    f = engaged(ARDUPILOT, failsafe_modes=frozenset({"RTL", "LAND"}))
    stream(f, 3.55, 4.0)
    f.on_heartbeat(6.0, ARDUPILOT, True, "RTL")  # a named failsafe mode after a 2 s gap
    assert f.status is Status.FAILSAFE


# R9 --------------------------------------------------------------------------------------------------

def test_r9a_found_in_offboard_at_start_is_engaged_with_either_engage():
    for engage in ("auto", "manual"):
        e = Engagement(EngagementConfig(engage=engage))
        e.on_heartbeat(0.0, PX4, True, "OFFBOARD")
        assert e.engaged


def test_r9b_a_vehicle_seen_from_the_ground_is_a_fresh_flight():
    e = airborne(ARDUPILOT)  # disarmed at start: R2's request comes
    assert requests(stream(e, 2.0, 3.0)) == [ModeRequest("GUIDED")]
    g = Engagement()
    g.on_heartbeat(0.0, PX4, True, "POSCTL")  # armed: decided on the landed state
    assert g.status is Status.UNKNOWN
    g.on_landed_state(0.2, ON_GROUND)
    assert g.status is Status.STANDBY and g.fresh


def test_r9c_found_airborne_in_another_mode_is_never_requested():
    e = Engagement()
    e.on_heartbeat(0.0, PX4, True, "POSCTL")
    out = e.on_landed_state(0.2, IN_AIR)
    assert e.status is Status.HELD and alerts(out) == ["held-at-start"]
    out = stream(e, 0.5, 30.0) + e.on_timer(30.0) + e.on_heartbeat(30.0, PX4, True, "POSCTL")
    assert requests(out) == [] and not e.engaged and not e.pilot_holds and not e.operator_may_take()
    e.on_heartbeat(31.0, PX4, True, "OFFBOARD")  # the pilot's switch
    assert e.engaged


# R10 -------------------------------------------------------------------------------------------------

@settings(max_examples=200, deadline=None)
@given(st.sampled_from(["auto", GENERIC]), SEQUENCES)
def test_r10_generic_is_always_engaged_never_a_pilot_never_a_request(autopilot, seq):
    e, now = Engagement(EngagementConfig(autopilot=autopilot)), 0.0
    e.on_heartbeat(0.0, GENERIC, True, "0")
    for dt, item in seq:
        now += dt
        assert requests(feed(e, GENERIC, now, item)) == []
        assert e.engaged and not e.pilot_holds and e.operator_may_take()


# R11 -------------------------------------------------------------------------------------------------

def test_r11_the_console_may_take_only_while_engaged():
    e = engaged()
    assert e.operator_may_take()
    e.on_statustext(4.0, PILOT_TEXT)
    assert not e.operator_may_take()
    f = engaged()
    stream(f, 3.55, 4.0)
    f.on_heartbeat(5.5, PX4, True, "AUTO.LOITER")
    assert f.status is Status.FAILSAFE and not f.operator_may_take()


# R12 -------------------------------------------------------------------------------------------------

def test_r12_a_configured_autopilot_the_heartbeat_contradicts_is_inert():
    e = Engagement(EngagementConfig(autopilot=ARDUPILOT))
    out = e.on_heartbeat(0.0, PX4, True, "OFFBOARD")
    assert alerts(out) == ["autopilot-mismatch"] and not e.engaged and e.status is Status.INERT
    assert requests(e.on_landed_state(0.1, IN_AIR) + stream(e, 0.2, 5.0)) == []
    assert alerts(e.on_heartbeat(1.0, PX4, True, "OFFBOARD")) == []  # one alert


# Launch, deadlines, replay, the grid -----------------------------------------------------------------

def test_launch_ardupilot_guided_arm_takeoff_then_engaged():
    e = Engagement(EngagementConfig(launch_altitude=5.0))
    e.on_heartbeat(0.0, ARDUPILOT, False, "LOITER")
    e.on_landed_state(0.1, ON_GROUND)
    assert requests(stream(e, 0.2, 1.2)) == [ModeRequest("GUIDED")]
    assert requests(e.on_heartbeat(1.5, ARDUPILOT, False, "GUIDED")) == [ArmRequest()]
    assert requests(e.on_ack(1.6, CMD_ARM, ACCEPTED)) == [] and not e.engaged
    assert requests(e.on_heartbeat(2.0, ARDUPILOT, True, "GUIDED")) == [TakeoffRequest(5.0)]
    assert e.launch.taking_off and not e.engaged  # the step sends nothing during the take-off
    e.on_landed_state(2.5, TAKEOFF)
    assert not e.engaged
    e.on_landed_state(4.0, IN_AIR)
    assert e.engaged and requests(e.on_timer(4.1) + stream(e, 4.1, 6.0)) == []


def test_launch_px4_offboard_then_arm():
    e = Engagement(EngagementConfig(launch_altitude=5.0))
    e.on_heartbeat(0.0, PX4, False, "AUTO.LOITER")
    assert requests(stream(e, 0.2, 1.2)) == [ModeRequest("OFFBOARD")]
    assert requests(e.on_heartbeat(1.5, PX4, False, "OFFBOARD")) == [ArmRequest()]
    e.on_heartbeat(2.0, PX4, True, "OFFBOARD")
    assert e.engaged and not e.launch.active


def test_launch_a_refused_arm_is_one_alert_after_three_attempts():
    e = Engagement(EngagementConfig(launch_altitude=5.0))
    e.on_heartbeat(0.0, PX4, False, "AUTO.LOITER")
    stream(e, 0.2, 1.2)
    out = e.on_heartbeat(1.5, PX4, False, "OFFBOARD")
    t = 1.5
    while e.next_deadline() is not None:
        t = e.next_deadline()
        out += e.on_timer(t)
        out += [a for a in e.on_ack(t, CMD_ARM, DENIED)] if any(isinstance(o, ArmRequest) for o in out[-2:]) else []
    assert sum(isinstance(o, ArmRequest) for o in out) == 3 and alerts(out) == ["arm-refused"]


def test_the_deadline_brings_the_timeout_and_is_never_past():
    e = airborne()
    stream(e, 2.0, 3.0)  # the request at 3.0
    assert e.next_deadline() == 6.0  # its confirmation's timeout
    out = e.on_timer(6.0)
    assert "failed" in out[0].text and e.next_deadline() == 7.0  # the retry
    e.on_timer(8.0)  # the stream stopped: nothing due, nothing past
    assert e.next_deadline() is None or e.next_deadline() > 8.0


@settings(max_examples=100, deadline=None)
@given(CONFIGS, st.sampled_from([PX4, ARDUPILOT]), SEQUENCES)
def test_the_same_inputs_give_the_same_outputs(config, kind, seq):
    """Replay: the manager is a function of its inputs (no clock, no randomness); its deadline is ahead."""
    runs = []
    for _ in range(2):
        e, now, outs = Engagement(config), 0.0, []
        for dt, item in seq:
            now += dt
            outs.append((feed(e, kind, now, item), e.engaged, e.pilot_holds, e.next_deadline()))
            assert outs[-1][3] is None or outs[-1][3] > now  # never a deadline past: the loop would spin
        runs.append(outs)
    assert runs[0] == runs[1]
