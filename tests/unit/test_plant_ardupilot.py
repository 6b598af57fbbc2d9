"""Unit tests of plant_sim/ardupilot.py, the ArduPilot Copter emulation: pure, with invented (sim) times."""

import functools

from arbiter.io import autopilots as ap
from arbiter.io.mavlink import mavlink
from plant_sim.ardupilot import SWITCH_PWM, ArduCopter
from plant_sim.px4 import LANDED
from tests.support import emulated
from tests.support.emulated import of, sp

GCS = (255, 190)
ACK, FAILED = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_FAILED
set_mode = functools.partial(emulated.set_mode, requester=GCS)
arm = functools.partial(emulated.arm, requester=GCS)


def acks(out):
    return [(a.command, a.result) for a in of(out, ap.CommandAck)]


def takeoff(v, now, alt):
    return v.on_command(now, mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, alt), GCS)


def airborne_in_guided(**kw):
    v = ArduCopter(**kw)
    v.start(0.0)
    set_mode(v, 0.0, "GUIDED")
    assert acks(arm(v, 0.0)) == [(400, ACK)]
    assert acks(takeoff(v, 0.0, 5.0)) == [(22, ACK)]
    v.on_timer(6.0)
    assert v.air.x[0] >= 5.0 - 0.2
    return v


def test_starts_landed_disarmed_at_zero_and_heartbeat_in_ardupilot_encoding():
    v = ArduCopter()
    out = v.start(0.0)
    hb = of(out, ap.Heartbeat)[0]
    assert (hb.autopilot, hb.type, hb.custom_mode) == (3, 2, 0) and not ap.is_armed(hb.base_mode)
    assert of(out, ap.ExtendedSysState) == [ap.ExtendedSysState(LANDED)] and v.air.x[0] == 0.0


def test_mode_changes_by_command_and_by_set_mode():
    v = ArduCopter()
    v.start(0.0)
    assert acks(set_mode(v, 0.0, "GUIDED")) == [(176, ACK)] and v.heartbeat().custom_mode == 4
    assert acks(v.on_set_mode(0.1, *ap.set_mode_message(ap.ARDUPILOT, "LOITER"), GCS)) == [(11, ACK)]
    assert v.mode == "LOITER"
    assert acks(v.on_command(0.2, mavlink.MAV_CMD_DO_SET_MODE, (1, 99), GCS)) == [(176, FAILED)]


def test_arming_only_in_modes_that_allow_it():
    v = ArduCopter()
    v.start(0.0)
    set_mode(v, 0.0, "LAND")
    out = arm(v, 0.0)
    assert acks(out) == [(400, FAILED)] and not v.armed
    assert [t.text for t in of(out, ap.StatusText)] == ["Arm: Mode not armable"]
    assert acks(arm(v, 0.0, 1.0, 21196)) == [(400, ACK)]
    w = ArduCopter()
    w.start(0.0)
    set_mode(w, 0.0, "GUIDED")
    assert acks(arm(w, 0.0)) == [(400, ACK)] and ap.is_armed(w.heartbeat().base_mode)


def test_takeoff_needs_armed_and_a_takeoff_mode():
    v = ArduCopter()
    v.start(0.0)
    set_mode(v, 0.0, "GUIDED")
    assert acks(takeoff(v, 0.0, 5.0)) == [(22, FAILED)]  # disarmed
    airborne_in_guided()


def test_acceleration_setpoints_do_nothing_on_the_ground():
    v = ArduCopter()
    v.start(0.0)
    set_mode(v, 0.0, "GUIDED")
    arm(v, 0.0)
    for k in range(20):
        v.on_setpoint(0.1 * k, sp(-3.0))
        v.on_timer(0.1 * k)
    assert v.air.x[0] == 0.0


def test_setpoints_are_dropped_unless_guided():
    v = airborne_in_guided()
    v.on_manual_control(6.0, 0, 0, 500, 0)  # throttle centred: LOITER holds (a low stick would descend)
    set_mode(v, 6.0, "LOITER")
    h = v.air.x[0]
    for k in range(20):
        v.on_setpoint(6.0 + 0.1 * k, sp(-3.0))
        v.on_timer(6.0 + 0.1 * k)
    assert abs(v.air.x[0] - h) < 0.5 and v.air.x[1] < 0.5  # 3 m/s^2 for 2 s flown would be 6 m/s


def test_guided_flies_the_acceleration_target():
    v = airborne_in_guided()
    for k in range(10):
        v.on_setpoint(6.0 + 0.1 * k, sp(-1.0))
        v.on_timer(6.0 + 0.1 * k)
    assert v.air.x[1] > 0.7


def test_guid_timeout_decelerates_and_holds_still_in_guided():
    v = airborne_in_guided()
    v.on_setpoint(6.0, sp(-1.0))
    v.on_timer(8.9)
    assert v.air.x[1] > 2.0  # still flying the target before GUID_TIMEOUT = 3 s
    v.on_timer(20.0)
    assert abs(v.air.x[1]) < 0.05 and v.mode == "GUIDED"


def test_guid_timeout_is_the_parameter():
    v = airborne_in_guided()
    v.params.set("GUID_TIMEOUT", 1.0)
    v.on_setpoint(6.0, sp(-1.0))
    v.on_timer(7.5)
    assert v.air.x[1] < 1.2


def test_an_unsupported_mask_stops_the_vehicle():
    v = airborne_in_guided()
    v.on_setpoint(6.0, sp(-1.0))
    v.on_timer(7.0)
    v.on_setpoint(7.0, sp(-1.0, mask=0))
    v.on_timer(12.0)
    assert abs(v.air.x[1]) < 0.05


def test_the_mode_switch_takes_over_and_rc_channels_show_it():
    v = airborne_in_guided()
    v.on_mode_switch(6.0, "LOITER")
    assert v.mode == "LOITER" and v.rc_channels().pwm[4] == SWITCH_PWM[2]
    set_mode(v, 6.1, "GUIDED")  # a ground station's change stands until the switch moves
    assert v.on_mode_switch(6.2, "LOITER") == [] and v.mode == "GUIDED"
    out = v.on_timer(7.0)
    assert of(out, ap.RcChannels)


def test_land_descends_and_disarms():
    v = airborne_in_guided()
    set_mode(v, 6.0, "LAND")
    v.on_timer(8.0)
    assert v.landed_state() == 4 and -0.6 < v.air.x[1] < 0.0
    v.on_timer(30.0)
    assert v.air.on_ground and not v.armed


def test_disarm_in_the_air_refused_unless_forced():
    v = airborne_in_guided()
    assert acks(arm(v, 6.0, 0.0)) == [(400, FAILED)]
    assert acks(arm(v, 6.0, 0.0, 21196)) == [(400, ACK)]


# --- SYS_STATUS (issue 25 §5's flight); self-contained


def test_sys_status_sensor_bits_and_the_controllers_of_the_mode():
    m = mavlink
    v = ArduCopter()
    s = [o for o in v.start(0.0) if isinstance(o, ap.SysStatus)][0]
    always = (m.MAV_SYS_STATUS_SENSOR_3D_GYRO, m.MAV_SYS_STATUS_SENSOR_3D_ACCEL, m.MAV_SYS_STATUS_SENSOR_3D_MAG,
              m.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE, m.MAV_SYS_STATUS_SENSOR_GPS, m.MAV_SYS_STATUS_AHRS,
              m.MAV_SYS_STATUS_SENSOR_RC_RECEIVER, m.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL,
              m.MAV_SYS_STATUS_PREARM_CHECK)
    for bit in always:
        assert s.sensors_present & bit and s.sensors_enabled & bit and s.sensors_health & bit
    z, xy = m.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL, m.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    assert s.sensors_present & z and s.sensors_present & xy and not s.sensors_enabled & (z | xy)  # STABILIZE
    v.on_command(0.0, m.MAV_CMD_DO_SET_MODE, ap.set_mode_command(ap.ARDUPILOT, "ALT_HOLD"), (255, 190))
    assert v.sys_status().sensors_enabled & (z | xy) == z
    v.on_command(0.0, m.MAV_CMD_DO_SET_MODE, ap.set_mode_command(ap.ARDUPILOT, "GUIDED"), (255, 190))
    assert v.sys_status().sensors_enabled & (z | xy) == z | xy and v.sys_status().sensors_health & (z | xy) == z | xy
