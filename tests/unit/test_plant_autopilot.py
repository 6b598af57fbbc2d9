"""Unit tests of plant_sim.autopilot, the vehicle's pure mode/failsafe machine: no process, no
socket, no clock. Time is whatever the test says it is (``now``, s of wall clock).

Each property of tests/system/test_plant_failsafe.py and test_plant_lockstep.py that is the
autopilot's (not the socket's) is asserted here too, at the pure level.
"""

import math

import numpy as np
import pytest

from arbiter.io.cli import ConfigError
from arbiter.io.mavlink import MAV_CMD_SIM_RESET, SET_POSITION_TARGET_LOCAL_NED, TYPE_MASK_ACCELERATION, mavlink
from tests.support.telemetry import assert_units_and_signs
from arbiter.io.autopilots import CommandAck, StatusText
from plant_sim.autopilot import (COPY_ANSWER_INTERVAL, MODE_FAILSAFE, MODE_HOLD, MODE_OFFBOARD, Autopilot, Echo,
                                 Heartbeat, Log, Telemetry, check_reset, check_setpoint)
from plant_sim.config import VehicleConfig
from plant_sim.dynamics import AltitudeDynamics

GROUND = (1, 191)  # who sends the commands (and gets the acks)
K = np.array([-1.63558709, -2.43850759])  # the paper's human LQR gain, u = K x


def autopilot(**kw) -> Autopilot:
    ap = Autopilot(VehicleConfig(**{"clock": "lockstep", **kw}))
    ap.start(0.0)
    return ap


def sp(time_boot_ms, afz, type_mask=TYPE_MASK_ACCELERATION, frame=mavlink.MAV_FRAME_LOCAL_NED, afx=0.0, afy=0.0):
    """SET_POSITION_TARGET_LOCAL_NED's fields, as the shell hands them over."""
    return SET_POSITION_TARGET_LOCAL_NED.fields(time_boot_ms, 1, 1, frame, type_mask, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                                                afx, afy, afz, 0.0, 0.0)


def reset(ap, now, h, v, seed=math.nan, hold=math.nan):
    return ap.on_command(now, MAV_CMD_SIM_RESET, (h, v, seed, hold), GROUND)


def of(out, kind):
    return [o for o in out if isinstance(o, kind)]


def texts(out):
    return [o.text for o in of(out, StatusText)]


# ---------------------------------------------------------------------- lockstep


def test_start_sends_a_heartbeat_and_the_first_sample_and_waits_in_hold():
    ap = Autopilot(VehicleConfig(clock="lockstep", initial_altitude=12.5, initial_velocity=-2.0))
    out = ap.start(5.0)
    assert out == [Heartbeat(MODE_HOLD, mavlink.MAV_STATE_ACTIVE), Telemetry(0, 0, 12.5, -2.0)]
    assert ap.next_deadline() == 6.0  # only the heartbeat: lockstep time stands still in hold
    assert of(ap.on_timer(5.9), Telemetry) == []


def test_paper_descent_matches_the_pure_dynamics_bit_for_bit():
    ap = autopilot()
    out = reset(ap, 0.0, 11.0, 1.0, hold=10.0)
    assert out[0] == CommandAck(MAV_CMD_SIM_RESET, mavlink.MAV_RESULT_ACCEPTED, *GROUND)
    s = of(out, Telemetry)[-1]
    assert s.time_boot_ms == 0
    ref = AltitudeDynamics(0.1, (11.0, 1.0))
    echoes, inputs = [], []
    for k in range(1, 31):
        assert s.time_boot_ms == (k - 1) * 100  # step k is at t = (k - 1) dt
        afz = -float(K @ np.array([s.altitude - 10.0, s.velocity]))
        ref.step(-afz)
        out = ap.on_setpoint(0.01 * k, sp(s.time_boot_ms, afz))
        assert [type(o) for o in out if not isinstance(o, (StatusText, Log))] == [Echo, Telemetry]  # echo first
        echoes += of(out, Echo)
        inputs.append(afz)
        s = of(out, Telemetry)[0]
        assert (s.altitude, s.velocity) == (ref.x[0], ref.x[1])
    assert s.time_boot_ms == 3000
    assert [e.afz for e in echoes] == inputs
    assert [e.time_boot_ms for e in echoes] == [k * 100 for k in range(30)]
    assert ap.counters["setpoints_accepted"] == 30 and ap.counters["steps"] == 30
    assert ap.mode == MODE_OFFBOARD


def test_stale_setpoints_do_not_advance_time():
    ap = autopilot()
    reset(ap, 0.0, 11.0, 0.0)
    assert ap.on_setpoint(0.0, sp(100, 0.0)) == []  # for a future step
    assert ap.time_boot_ms == 0 and ap.counters["steps"] == 0
    assert of(ap.on_setpoint(0.0, sp(0, 0.0)), Telemetry)[0].time_boot_ms == 100
    out = ap.on_setpoint(0.0, sp(0, -1.0))  # for a past step: not flown
    assert of(out, Echo) == [] and all(t.time_boot_ms == 100 for t in of(out, Telemetry))
    out = ap.on_setpoint(0.0, sp(100, 0.0))
    assert of(out, Telemetry)[0].time_boot_ms == 200 and of(out, Telemetry)[0].altitude == 11.0
    assert ap.counters["setpoints_stale"] == 2 and ap.counters["setpoints_accepted"] == 2


def test_a_copy_of_the_last_setpoint_is_answered_by_the_current_sample_rate_limited():
    ap = autopilot(measurement_noise=(0.1, 0.05), seed=3)
    reset(ap, 0.0, 11.0, 0.0)
    sample = of(ap.on_setpoint(0.0, sp(0, 0.0)), Telemetry)[0]  # step 1 -> t = 100
    assert ap.on_setpoint(1.0, sp(0, 0.0)) == [sample]  # its sample was lost: the same again
    assert ap.on_setpoint(1.0 + COPY_ANSWER_INTERVAL / 2, sp(0, 0.0)) == []  # no ping-pong
    assert ap.on_setpoint(1.0 + COPY_ANSWER_INTERVAL, sp(0, 0.0)) == [sample]
    assert ap.on_setpoint(2.0, sp(900, 0.0)) == []  # not the step just taken: nothing to answer
    assert ap.counters["setpoints_stale"] == 4 and ap.counters["steps"] == 1


def test_waiting_vehicle_repeats_its_current_step_with_the_heartbeat():
    ap = autopilot(measurement_noise=(0.1, 0.05), seed=3)
    first = of(reset(ap, 0.5, 11.0, 0.0), Telemetry)[0]
    out = ap.on_timer(1.0)
    assert out == [Heartbeat(MODE_HOLD, mavlink.MAV_STATE_ACTIVE), first]  # same time, same measurement
    assert ap.next_deadline() == 2.0
    assert ap.on_timer(1.5) == []
    assert ap.on_timer(60.0)[0] == Heartbeat(MODE_HOLD, mavlink.MAV_STATE_ACTIVE)  # suspended: one, no burst
    assert ap.next_deadline() == 61.0


def test_reset_restarts_time_and_noise_and_refuses_absurd_states():
    ap = autopilot(process_noise=0.5, measurement_noise=(0.1, 0.05), seed=1)

    def episode(seed):
        s = of(reset(ap, 0.0, 11.0, 1.0, seed=seed), Telemetry)[0]
        samples = [s]
        for _ in range(5):
            s = of(ap.on_setpoint(0.0, sp(s.time_boot_ms, 0.0)), Telemetry)[0]
            samples.append(s)
        return samples

    a, b, c = episode(42), episode(42), episode(43)
    assert a == b and a != c  # same seed, same episode, bit for bit
    for (h, v, seed), problem in (((math.nan, 0.0, math.nan), "altitude"), ((11.0, math.inf, math.nan), "velocity"),
                                  ((1e9, 0.0, math.nan), "altitude"), ((11.0, 0.0, 1.5), "seed")):
        out = reset(ap, 0.0, h, v, seed=seed)
        assert out == [CommandAck(MAV_CMD_SIM_RESET, mavlink.MAV_RESULT_DENIED, *GROUND),
                       StatusText(mavlink.MAV_SEVERITY_WARNING, f"Reset denied: bad {problem}")]
    assert ap.on_command(0.0, mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0), GROUND) == [
        CommandAck(mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_RESULT_UNSUPPORTED, *GROUND)]
    # a denied reset leaves the vehicle where it was: time continues from the last episode
    assert of(ap.on_setpoint(0.0, sp(500, 0.0)), Telemetry)[0].time_boot_ms == 600
    st = ap.stats()
    assert (st["resets_accepted"], st["resets_denied"], st["commands_unsupported"]) == (3, 4, 1)


def test_check_reset_names_the_bad_parameter():
    assert check_reset(11.0, 0.0, math.nan, math.nan) is None
    assert check_reset(11.0, 0.0, 7.0, 10.0) is None
    assert check_reset(1e5 + 1, 0.0, math.nan, math.nan) == "altitude"
    assert check_reset(0.0, -1e3 - 1, math.nan, math.nan) == "velocity"
    assert check_reset(0.0, 0.0, -1.0, math.nan) == "seed" and check_reset(0.0, 0.0, 2.0**32, math.nan) == "seed"
    assert check_reset(0.0, 0.0, math.nan, math.inf) == "hold altitude"


# ---------------------------------------------------------------------- refused setpoints


def test_invalid_setpoints_are_refused_counted_by_reason_and_do_not_act():
    ap = autopilot(accel_limit=20.0)
    reset(ap, 0.0, 11.0, 0.0)
    out = []
    for i, s in enumerate((sp(0, math.nan), sp(0, math.inf), sp(0, 25.0), sp(0, -20.5),
                           sp(0, 1.0, type_mask=0b110111111000),  # a position setpoint
                           sp(0, 1.0, frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT))):
        out += ap.on_setpoint(0.1 * i, s)
    assert of(out, Echo) == [] and of(out, Telemetry) == []  # refused: no echo, no step
    assert ap.time_boot_ms == 0 and ap.counters["steps"] == 0 and ap.mode == MODE_HOLD
    for fragment in ("afz nan", "|afz| 25>20", "type_mask 3576 != 3135", "frame 3"):
        assert any(fragment in t for t in texts(out)), (fragment, texts(out))
    # rate-limited: one text per reason and second, however many setpoints
    assert sum("Setpoint rejected" in t for t in texts(out)) == 4
    assert all(o.severity == mavlink.MAV_SEVERITY_WARNING for o in of(out, StatusText))
    assert ap.stats()["setpoints_rejected"] == {"non_finite": 2, "over_limit": 2, "type_mask": 1, "frame": 1}
    assert texts(ap.on_setpoint(1.0, sp(0, math.inf))) == ["Setpoint rejected: afz inf (n=3)"]  # a second later
    out = ap.on_setpoint(1.0, sp(0, -20.0))  # exactly at the limit: accepted
    assert of(out, Echo) == [Echo(0, mavlink.MAV_FRAME_LOCAL_NED, 0.0, 0.0, -20.0)]
    assert ap.counters["setpoints_accepted"] == 1 and ap.counters["steps"] == 1
    assert ap.counters["setpoints_received"] == 8


@pytest.mark.parametrize("setpoint, reason", [
    (sp(0, 0.0), None),
    (sp(0, 0.0, type_mask=0), "type_mask"),
    (sp(0, 0.0, frame=mavlink.MAV_FRAME_GLOBAL), "frame"),
    (sp(0, 0.0, frame=mavlink.MAV_FRAME_BODY_OFFSET_NED), None),
    (sp(0, 0.0, afx=math.nan), "non_finite"),
    (sp(0, 0.0, afy=-math.inf), "non_finite"),
    (sp(0, -math.inf), "non_finite"),
    (sp(0, 20.000001), "over_limit"),
])
def test_check_setpoint_reasons(setpoint, reason):
    got = check_setpoint(setpoint, 20.0)
    assert (None if got is None else got[0]) == reason


# ---------------------------------------------------------------------- failsafe


def test_lockstep_failsafe_free_runs_on_hold_and_returns_to_lockstep():
    ap = autopilot(setpoint_timeout=0.5)
    reset(ap, 0.0, 12.0, 0.0, hold=10.0)
    out = ap.on_setpoint(0.1, sp(0, 0.0))
    assert texts(out) == ["Offboard: following setpoints"] and ap.mode == MODE_OFFBOARD
    assert ap.next_deadline() == pytest.approx(0.6)  # the timeout, in wall time
    assert ap.on_timer(0.59) == [] and ap.mode == MODE_OFFBOARD
    out = ap.on_timer(0.6)
    assert ap.mode == MODE_FAILSAFE and ap.counters["failsafe_engagements"] == 1
    assert of(out, StatusText) == [StatusText(mavlink.MAV_SEVERITY_CRITICAL, "FAILSAFE: no setpoint 0.5s, hold 10.00m")]
    assert of(out, Telemetry) == []  # the first free step is one dt later
    # free-running in real time, one dt per dt of wall clock, descending to the hold altitude
    assert [t.time_boot_ms for t in of(ap.on_timer(0.75), Telemetry)] == [200]
    assert [t.time_boot_ms for t in of(ap.on_timer(0.95), Telemetry)] == [300, 400]
    hb = of(ap.on_timer(1.0), Heartbeat)
    assert hb == [Heartbeat(MODE_FAILSAFE, mavlink.MAV_STATE_CRITICAL)]
    now, samples = 1.0, []
    while now < 30.0:
        now += 0.1
        samples += of(ap.on_timer(now), Telemetry)
    assert len(samples) > 250 and samples[0].altitude < 12.0 and samples[0].velocity < 0.0
    assert all(a.time_boot_ms + 100 == b.time_boot_ms for a, b in zip(samples, samples[1:]))
    np.testing.assert_allclose(ap.state, [10.0, 0.0], atol=1e-3)
    # a setpoint for the current step ends the failsafe
    t = ap.time_boot_ms
    out = ap.on_setpoint(now, sp(t, 0.0))
    assert texts(out) == ["Failsafe cleared: setpoints resumed"] and ap.mode == MODE_OFFBOARD
    assert of(out, Telemetry)[0].time_boot_ms == t + 100
    assert ap.counters["failsafe_releases"] == 1
    # back in lockstep: time stands still until the next setpoint (or the next timeout)
    assert of(ap.on_timer(now + 0.4), Telemetry) == []
    assert ap.time_boot_ms == t + 100


def test_a_reset_clears_the_failsafe():
    ap = autopilot(setpoint_timeout=0.5)
    reset(ap, 0.0, 12.0, 0.0, hold=10.0)
    ap.on_setpoint(0.0, sp(0, 0.0))
    ap.on_timer(0.5)
    ap.on_timer(0.65)
    assert ap.mode == MODE_FAILSAFE and ap.time_boot_ms == 200
    out = reset(ap, 0.7, 11.0, 0.0)
    assert ap.mode == MODE_HOLD and ap.time_boot_ms == 0 and of(out, Telemetry)[0].time_boot_ms == 0
    assert ap.next_deadline() == 1.0  # no free-running any more: lockstep time stands still
    assert of(ap.on_timer(0.99), Telemetry) == []
    assert ap.on_timer(1.0)[0] == Heartbeat(MODE_HOLD, mavlink.MAV_STATE_ACTIVE)
    assert ap.stats()["mode"] == "hold" and ap.counters["failsafe_releases"] == 0


def test_realtime_failsafe_engages_after_the_timeout_in_sim_time_and_releases_on_fresh_setpoints():
    ap = Autopilot(VehicleConfig(clock="accelerated", speed=10.0, rate=50.0, setpoint_timeout=0.3))
    ap.start(0.0)
    reset(ap, 0.0, 11.0, 0.0, hold=10.0)
    out, now = [], 0.0
    for i in range(1, 101):  # 1 s of wall clock = 10 s of sim time, a setpoint every 0.02 s of sim time
        now = i * 0.002
        out += ap.on_timer(now) + ap.on_setpoint(now, sp(0, 0.0))
    assert texts(out).count("Offboard: following setpoints") == 1 and "FAILSAFE" not in " ".join(texts(out))
    t_last = of(out, Echo)[-1].time_boot_ms
    out = []
    while not any("FAILSAFE" in t for t in texts(out)):
        now += 0.002
        out += ap.on_timer(now)
        assert now < 2.0, "no failsafe"
    first_on_hold = of(out, Telemetry)[-1].time_boot_ms  # the step taken right after the text
    assert isinstance(out[-1], Telemetry) and texts(out)[-1].startswith("FAILSAFE")
    assert 300 < first_on_hold - t_last <= 360  # after the timeout of sim time (0.03 s of wall), not later
    assert ap.mode == MODE_FAILSAFE
    out = ap.on_setpoint(now, sp(0, 0.0))
    assert "Failsafe cleared: setpoints resumed" in texts(out) and ap.mode == MODE_OFFBOARD
    assert (ap.counters["failsafe_engagements"], ap.counters["failsafe_releases"]) == (1, 1)


def test_offboard_holds_the_last_setpoint_between_ticks():
    ap = Autopilot(VehicleConfig(clock="realtime", rate=50.0, setpoint_timeout=10.0, initial_velocity=0.0))
    ap.start(0.0)
    ap.on_setpoint(0.0, sp(0, -1.0))  # u = +1 m/s^2 up
    for i in range(1, 51):
        ap.on_timer(i * 0.02 + 0.001)  # just after each tick is due
    assert ap.time_boot_ms == 1000 and ap.state[1] == pytest.approx(1.0)  # 1 s at 1 m/s^2


def test_hold_brings_the_vehicle_to_the_hold_altitude_accelerated():
    ap = Autopilot(VehicleConfig(clock="accelerated", speed=25.0, initial_altitude=13.0, initial_velocity=1.0,
                                 hold_altitude=10.0))
    ap.start(0.0)
    now = 0.0
    while ap.time_boot_ms < 20000:
        now += 0.01
        ap.on_timer(now)
    assert ap.mode == MODE_HOLD and ap.counters["overruns"] == 0
    np.testing.assert_allclose(ap.state, [10.0, 0.0], atol=0.01)


def test_a_long_stall_resynchronises_and_counts_an_overrun():
    ap = Autopilot(VehicleConfig(clock="realtime", rate=50.0))
    ap.start(0.0)
    out = ap.on_timer(10.0)  # suspended for 10 s: at most 50 steps, then from now on
    assert len(of(out, Telemetry)) == 50 and ap.counters["overruns"] == 1
    assert ap.next_deadline() == pytest.approx(10.02)


def test_an_unusable_config_is_one_config_error():
    with pytest.raises(ConfigError, match="setpoint timeout"):
        Autopilot(VehicleConfig(setpoint_timeout=0.0))


# ---------------------------------------------------------------------- the shell's packing


def test_telemetry_units_and_signs_follow_the_spec():
    from plant_sim.vehicle import _pack_telemetry

    class Wire:
        def __init__(self):
            self.data = b""

        def write(self, buf):
            self.data += bytes(buf)

    wire = Wire()
    _pack_telemetry(mavlink.MAVLink(wire, srcSystem=1, srcComponent=1), VehicleConfig(home_amsl=400.0),
                    Telemetry(0, 0, 12.5, -2.0))
    alt, gpi, lpn = mavlink.MAVLink(None).parse_buffer(wire.data)
    assert [m.get_type() for m in (alt, gpi, lpn)] == ["ALTITUDE", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"]
    assert_units_and_signs(alt, gpi, lpn, altitude=12.5, velocity=-2.0, home_amsl=400.0)
