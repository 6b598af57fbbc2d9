"""Unit tests of plant_sim/px4.py, the PX4 v1.14 emulation: pure, with invented (sim) times."""

import functools

import pytest

from arbiter.io import autopilots as ap
from arbiter.io.mavlink import mavlink
from plant_sim.px4 import LANDED, Px4
from tests.support import emulated
from tests.support.emulated import of, sp, texts

GCS = (1, 191)
ACK = mavlink.MAV_RESULT_ACCEPTED
REJ = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
set_mode = functools.partial(emulated.set_mode, requester=GCS)
arm = functools.partial(emulated.arm, requester=GCS)


def acks(out):
    return [a.result for a in of(out, ap.CommandAck)]


def stream(v, t0, t1, afz=0.0, rate=10.0):
    """Setpoints at ``rate`` from t0 to t1, the clock ticking between them; returns everything sent."""
    out, k = [], 0
    while t0 + k / rate <= t1 + 1e-9:
        t = t0 + k / rate
        out += v.on_timer(t) + v.on_setpoint(t, sp(afz))
        k += 1
    return out


def flying(**kw):
    """Armed in OFFBOARD at 10 m, the stream running until t = 2 s."""
    v = Px4(initial_altitude=10.0, **kw)
    v.start(0.0)
    stream(v, 0.0, 2.0)
    assert acks(set_mode(v, 2.0, "OFFBOARD")) == [ACK] and v.mode == "OFFBOARD"
    return v


def test_starts_landed_disarmed_at_zero_in_posctl():
    v = Px4()
    out = v.start(0.0)
    hb = of(out, ap.Heartbeat)[0]
    assert (hb.autopilot, hb.type) == (12, ap.MAV_TYPE_QUADROTOR)
    assert not ap.is_armed(hb.base_mode) and ap.mode_name(ap.PX4, hb.custom_mode) == "POSCTL"
    assert of(out, ap.ExtendedSysState) == [ap.ExtendedSysState(LANDED)] and v.air.x[0] == 0.0


def test_arming_sets_the_armed_bit():
    v = Px4()
    v.start(0.0)
    out = arm(v, 0.1)
    assert acks(out) == [ACK] and texts(out) == ["Armed by external command"]
    assert ap.is_armed(v.heartbeat().base_mode)


def test_offboard_needs_more_than_one_second_of_stream_above_2_hz():
    v = Px4()
    v.start(0.0)
    assert acks(set_mode(v, 0.0, "OFFBOARD")) == [REJ]
    stream(v, 0.0, 0.9)
    assert acks(set_mode(v, 0.9, "OFFBOARD")) == [REJ]
    stream(v, 1.0, 1.2)
    assert acks(set_mode(v, 1.2, "OFFBOARD")) == [ACK] and v.mode == "OFFBOARD"


def test_a_stream_below_2_hz_is_no_proof_of_life():
    v = Px4()
    v.start(0.0)
    stream(v, 0.0, 3.0, rate=1.9)
    assert acks(set_mode(v, 3.0 - 3.0 % (1 / 1.9), "OFFBOARD")) == [REJ]


def test_arming_in_offboard_needs_the_stream_and_land_prevents_arming():
    v = Px4()
    v.start(0.0)
    stream(v, 0.0, 1.5)
    set_mode(v, 1.5, "OFFBOARD")
    v.on_timer(3.0)  # stream gone
    assert acks(arm(v, 3.0)) == [REJ]
    w = Px4()
    w.start(0.0)
    set_mode(w, 0.0, "LAND")
    assert acks(arm(w, 0.1)) == [REJ] and not w.armed


def test_accepted_for_a_mode_it_did_not_enter():
    v = Px4()
    v.start(0.0)
    packed = (1.0, float(ap.PX4_MODES["OFFBOARD"]), 0.0)  # the packed word: uint8 cast gives main mode 0
    assert acks(v.on_command(0.0, mavlink.MAV_CMD_DO_SET_MODE, packed, GCS)) == [ACK]
    assert v.mode == "POSCTL"


def test_set_mode_message_takes_the_packed_mode():
    v = Px4()
    v.start(0.0)
    out = v.on_set_mode(0.0, *ap.set_mode_message(ap.PX4, "HOLD"), GCS)
    assert acks(out) == [ACK] and v.mode == "LOITER"


def test_an_upward_acceleration_setpoint_takes_off_in_offboard():
    v = Px4()
    v.start(0.0)
    stream(v, 0.0, 1.5)
    set_mode(v, 1.5, "OFFBOARD")
    assert acks(arm(v, 1.5)) == [ACK]
    stream(v, 1.6, 2.0, afz=0.0)
    assert v.air.x[0] == 0.0 and v.landed_state() == LANDED
    stream(v, 2.1, 3.0, afz=-2.0)
    assert v.air.x[0] > 0.3 and v.landed_state() != LANDED


@pytest.mark.parametrize("action, mode", [(0, "POSCTL"), (1, "ALTCTL"), (5, "LOITER"), (4, "LAND")])
def test_stream_lost_for_com_of_loss_t_gives_com_obl_rc_act_and_regained_gives_offboard(action, mode):
    v = flying()
    v.params.set("COM_OBL_RC_ACT", action)
    v.on_timer(2.9)
    assert v.mode == "OFFBOARD"  # 0.9 s < COM_OF_LOSS_T = 1 s
    out = v.on_timer(3.2)
    assert v.mode == mode and "Failsafe activated: no offboard" in texts(out)
    stream(v, 3.3, 3.5)
    assert v.mode == "OFFBOARD"


def test_com_of_loss_t_sets_the_timeout():
    v = flying()
    v.params.set("COM_OF_LOSS_T", 2.5)
    v.on_timer(4.3)
    assert v.mode == "OFFBOARD"
    v.on_timer(4.6)
    assert v.mode == "POSCTL"


def sticks(v, t0, throttle_from, throttle_to):
    out = v.on_manual_control(t0, 0, 0, throttle_from, 0)
    for k in range(1, 6):
        out += v.on_manual_control(t0 + 0.02 * k, 0, 0, throttle_from + (throttle_to - throttle_from) * k / 5, 0)
    return out


def test_sticks_do_not_take_over_from_offboard_by_default():
    v = flying()
    out = sticks(v, 2.0, 500, 900)
    assert v.mode == "OFFBOARD" and texts(out) == []


def test_sticks_take_over_with_the_offboard_bit_of_com_rc_override():
    v = flying()
    v.params.set("COM_RC_OVERRIDE", 3)
    out = sticks(v, 2.0, 500, 900)
    assert v.mode == "POSCTL" and texts(out) == ["Pilot took over using sticks"]
    assert ap.mode_name(ap.PX4, v.heartbeat().custom_mode) == "POSCTL"


def test_a_slow_stick_move_is_not_a_takeover():
    v = flying()
    v.params.set("COM_RC_OVERRIDE", 3)
    for k in range(50):  # 10 % of travel per second, below COM_RC_STICK_OV = 30 %/s
        v.on_manual_control(2.0 + 0.02 * k, 0, 0, 500 + k, 0)
    assert v.mode == "OFFBOARD"


def test_the_mode_switch_always_changes_the_mode():
    v = flying()
    v.on_mode_switch(2.1, "ALTCTL")
    assert v.mode == "ALTCTL"


def test_disarming_in_the_air_is_refused_unless_forced():
    v = flying()
    assert acks(arm(v, 2.1, 0.0)) == [REJ] and v.armed
    assert acks(arm(v, 2.1, 0.0, 21196)) == [ACK] and not v.armed


def test_offboard_flies_the_setpoint_and_hold_holds():
    v = flying()
    stream(v, 2.1, 3.0, afz=-1.0)
    assert v.air.x[1] > 0.5
    v.on_set_mode(3.0, *ap.set_mode_message(ap.PX4, "HOLD"), GCS)
    v.on_timer(20.0)
    assert abs(v.air.x[1]) < 0.05


def test_land_descends_and_disarms_at_touchdown():
    v = Px4(initial_altitude=2.0)
    v.start(0.0)
    assert acks(v.on_command(0.0, mavlink.MAV_CMD_NAV_LAND, (), GCS)) == [ACK]
    out = v.on_timer(1.0)
    assert v.landed_state() == 4 and -0.8 < v.air.x[1] < 0.0
    out = v.on_timer(10.0)
    assert v.air.on_ground and not v.armed and "Landing detected" in texts(out)


# --- AUTO.TAKEOFF and SYS_STATUS (the demo's flight, issue 25 §5); self-contained: own helpers


def _flight_cmd(v, now, command, *params):
    out = v.on_command(now, command, params + (float("nan"),) * (7 - len(params)), (255, 190))
    return [o.result for o in out if isinstance(o, ap.CommandAck)], out


def test_nav_takeoff_climbs_to_param7_amsl_reports_takeoff_and_holds_after():
    from plant_sim.px4 import HOME_AMSL, IN_AIR, TAKEOFF, TAKEOFF_SPEED

    v = Px4()
    v.start(0.0)
    assert _flight_cmd(v, 0.0, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)[0] == [mavlink.MAV_RESULT_ACCEPTED]
    assert _flight_cmd(v, 0.0, mavlink.MAV_CMD_NAV_TAKEOFF, *(float("nan"),) * 6, HOME_AMSL + 10.0)[0] == [
        mavlink.MAV_RESULT_ACCEPTED]
    assert v.heartbeat().custom_mode == ap.PX4_MODES["TAKEOFF"]
    v.on_timer(2.0)
    assert v.landed_state() == TAKEOFF and abs(v.air.x[1] - TAKEOFF_SPEED) < 0.1  # MPC_TKO_SPEED
    out = v.on_timer(10.0)
    assert v.mode == "LOITER" and "Takeoff complete: Hold" in [t.text for t in out if isinstance(t, ap.StatusText)]
    v.on_timer(25.0)
    assert v.landed_state() == IN_AIR and abs(v.air.x[0] - 10.0) < 0.1 and abs(v.air.x[1]) < 0.05


def test_nav_takeoff_without_param7_climbs_to_mis_takeoff_alt_and_only_once_armed():
    from plant_sim.px4 import TAKEOFF_ALT

    v = Px4()
    v.start(0.0)
    assert _flight_cmd(v, 0.0, mavlink.MAV_CMD_NAV_TAKEOFF)[0] == [mavlink.MAV_RESULT_ACCEPTED]
    v.on_timer(3.0)
    assert v.mode == "TAKEOFF" and v.air.on_ground and v.landed_state() == LANDED  # disarmed: only the mode
    _flight_cmd(v, 3.0, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)  # arming in AUTO.TAKEOFF takes off
    v.on_timer(15.0)
    assert v.mode == "LOITER" and abs(v.air.x[0] - TAKEOFF_ALT) < 0.1


def test_sys_status_sensor_bits_and_the_prearm_check_by_mode():
    m = mavlink
    v = Px4()
    s = [o for o in v.start(0.0) if isinstance(o, ap.SysStatus)][0]
    for bit in (m.MAV_SYS_STATUS_SENSOR_3D_GYRO, m.MAV_SYS_STATUS_SENSOR_3D_ACCEL, m.MAV_SYS_STATUS_SENSOR_GPS,
                m.MAV_SYS_STATUS_SENSOR_RC_RECEIVER, m.MAV_SYS_STATUS_SENSOR_BATTERY, m.MAV_SYS_STATUS_AHRS):
        assert s.sensors_present & bit and s.sensors_enabled & bit and s.sensors_health & bit
    assert not s.sensors_present & m.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE  # no airspeed on a multicopter
    assert s.sensors_health & m.MAV_SYS_STATUS_PREARM_CHECK and not s.sensors_present & m.MAV_SYS_STATUS_PREARM_CHECK
    _flight_cmd(v, 0.0, mavlink.MAV_CMD_NAV_LAND)  # LAND prevents arming: the pre-arm check fails
    assert not v.sys_status().sensors_health & m.MAV_SYS_STATUS_PREARM_CHECK


def test_nav_takeoff_param7_is_amsl_over_the_given_home():
    v = Px4(home_amsl=100.0)
    v.start(0.0)
    _flight_cmd(v, 0.0, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    _flight_cmd(v, 0.0, mavlink.MAV_CMD_NAV_TAKEOFF, *(float("nan"),) * 6, 104.0)
    v.on_timer(20.0)
    assert v.mode == "LOITER" and abs(v.air.x[0] - 4.0) < 0.1


def test_the_position_stream_is_30_hz_at_its_own_phase_to_a_companions_grid():
    """LOCAL_POSITION_NED at PX4's Onboard 30 Hz on a 50 Hz physics: the first step at or after each
    jittered 1/30 s, so gaps of one or two physics steps, 30 a second, and not on every 0.1 s grid
    time from the first sample: the arbiter predicts to those (docs/arbiter.md, "One control step")."""
    from plant_sim.px4 import Sample

    v = Px4(seed=3)
    out = v.start(0.0)
    for i in range(1, 501):
        out += v.on_timer(i * 0.02)
    ms = [r.time_boot_ms for r in out if isinstance(r, Sample)]
    gaps = {b - a for a, b in zip(ms, ms[1:])}
    assert gaps <= {20, 40} and 295 <= len(ms) <= 306, (gaps, len(ms))
    off_grid = [j for j in range(1, 90) if ms[0] + 100 * j not in set(ms)]
    assert 10 <= len(off_grid) <= 80, off_grid  # some grid times have a sample, others fall between two
