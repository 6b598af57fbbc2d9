"""ArduPilot Copter as a companion computer sees it: a pure, sans-I/O state machine (issue 25 §1).

Same style and records as plant_sim/px4.py (``now`` is sim time; every call returns what to send);
plant_sim/emulated.py is its shell (``flipteam plant --autopilot ardupilot``). The rules, each from the source named (ArduPilot/ardupilot):

- custom_mode is the Copter mode number (ArduCopter/mode.h); DO_SET_MODE (param1 with
  MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 the number) and SET_MODE are ACKed ACCEPTED or FAILED,
  SET_MODE's ACK with command 11 (libraries/GCS_MAVLink/GCS_Common.cpp).
- Arming (400) only in modes that allow it from a ground station (mode.h allows_arming: not RTL,
  LAND, BRAKE, AUTO; GUIDED always from a GCS, ModeGuided::allows_arming); 21196 forces; FAILED and
  "Arm: Mode not armable" otherwise. Disarming in the air only when forced (or in a manual-throttle mode).
- Setpoints are dropped silently unless in GUIDED (ArduCopter/GCS_Mavlink.cpp); an unsupported mask
  stops the vehicle (Guided re-initialised: hold). Acceleration targets do nothing while disarmed or
  landed: MAV_CMD_NAV_TAKEOFF (22) first, in GUIDED (or LOITER, ALT_HOLD: Mode::do_user_takeoff).
- GUID_TIMEOUT: acceleration targets older than it are zeroed; the vehicle decelerates to a stop and
  holds, still in GUIDED (ArduCopter/mode_guided.cpp, Parameters.cpp).
- The pilot takes over with the mode switch (channel 5, acting only when its position changes,
  RC_Channel.cpp); RC_CHANNELS streams every channel's PWM. MANUAL_CONTROL is an RC override of
  channels 1-4: the throttle flies ALT_HOLD/LOITER's climb rate and STABILIZE's thrust.

- SYS_STATUS (libraries/GCS_MAVLink/GCS.cpp update_sensor_status_flags, ArduCopter/GCS_Copter.cpp
  update_vehicle_sensor_status_flags): gyro, accel, compass, baro, GPS, battery, AHRS, motor outputs,
  the pre-arm check and the RC receiver present, enabled and healthy; rate, attitude and yaw control
  always; z/altitude and x/y position control present, enabled and healthy only in the modes that fly
  them (GUIDED, LOITER, RTL, LAND, POSHOLD, BRAKE both; ALT_HOLD, GUIDED_NOGPS altitude only).

Emulation choices: RTL is flown as LAND; AUTO, CIRCLE and SMART_RTL are not emulated (FAILED); the
mode switch's six positions hold :data:`SWITCH_MODES`; touchdown in LAND disarms at once.
"""

from __future__ import annotations

import math

from arbiter.io import autopilots as ap
from arbiter.io.mavlink import TYPE_MASK_ACCELERATION, mavlink

from .parameters import ARDUPILOT_PARAMETERS, C_CAST, ParameterStore
from .px4 import (CLIMB_DOWN, FORCE_MAGIC, IN_AIR, LANDED, LANDING, MANUAL_THRUST, PERIOD, STICK_DEADZONE, TAKEOFF,
                  Airframe, Sample)

LAND_SPEED = 0.5  # m/s, LAND_SPEED's default (50 cm/s)
CLIMB_UP = 2.5  # m/s, PILOT_SPEED_UP's and WPNAV_SPEED_UP's default
ARMABLE = ("STABILIZE", "ACRO", "ALT_HOLD", "GUIDED", "LOITER", "POSHOLD", "GUIDED_NOGPS")
EMULATED = ARMABLE + ("RTL", "LAND", "BRAKE")
TAKEOFF_MODES = ("GUIDED", "LOITER", "ALT_HOLD", "POSHOLD")
MANUAL_THROTTLE = ("STABILIZE", "ACRO")
#: the emulated transmitter's flight-mode switch (FLTMODE1..6), by PWM slot (RC_Channel.cpp's bands)
SWITCH_MODES = ("STABILIZE", "ALT_HOLD", "LOITER", "GUIDED", "LAND", "RTL")
SWITCH_PWM = (1165, 1295, 1425, 1555, 1685, 1815)
RC_PERIOD = 0.5  # s between RC_CHANNELS (an emulation rate)
_S = mavlink
#: SYS_STATUS's bits in every mode (GCS.cpp, GCS_Copter.cpp; no optical flow, rangefinder, fence, logging)
SENSORS = (_S.MAV_SYS_STATUS_SENSOR_3D_GYRO | _S.MAV_SYS_STATUS_SENSOR_3D_ACCEL | _S.MAV_SYS_STATUS_SENSOR_3D_MAG
           | _S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | _S.MAV_SYS_STATUS_SENSOR_GPS | _S.MAV_SYS_STATUS_SENSOR_BATTERY
           | _S.MAV_SYS_STATUS_AHRS | _S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | _S.MAV_SYS_STATUS_PREARM_CHECK
           | _S.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | _S.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
           | _S.MAV_SYS_STATUS_SENSOR_YAW_POSITION | _S.MAV_SYS_STATUS_SENSOR_RC_RECEIVER)
Z_CONTROL, XY_CONTROL = _S.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL, _S.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
#: GCS_Copter.cpp: the modes whose controllers fly z and x/y, and those flying z only
XY_Z_MODES = ("GUIDED", "LOITER", "RTL", "LAND", "POSHOLD", "BRAKE")
Z_MODES = ("ALT_HOLD", "GUIDED_NOGPS")


class ArduCopter:
    """ArduPilot Copter's offboard-facing behaviour (module docstring)."""

    def __init__(self, params: ParameterStore | None = None, *, initial_altitude: float | None = None,
                 dt: float = 0.02, accel_limit: float = 20.0, **noise) -> None:
        self.params = params or ParameterStore(ARDUPILOT_PARAMETERS, C_CAST)
        h0 = 0.0 if initial_altitude is None else float(initial_altitude)
        self.air = Airframe((h0, 0.0), dt=dt, accel_limit=accel_limit, **noise)
        self.dt = dt
        self.armed = h0 > 0.0
        self.mode = "LOITER" if h0 > 0.0 else "STABILIZE"
        self.h_hold = h0
        self.accel = None  # (u, time) of the last acceleration target in GUIDED
        self.takeoff_alt = None
        self.stopping = False
        self.sticks = [1500, 1500, 1000 if h0 <= 0.0 else 1500, 1500]  # ch1..4 PWM
        self.switch = None  # slot of the mode switch, None until the pilot moves it
        self._t = self._next_msg = self._next_rc = 0.0

    # ------------------------------------------------------------------ state

    def heartbeat(self) -> ap.Heartbeat:
        base = (ap.CUSTOM_MODE_FLAG | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
                | (ap.ARMED_FLAG if self.armed else 0))
        status = mavlink.MAV_STATE_STANDBY if self.air.on_ground else mavlink.MAV_STATE_ACTIVE
        return ap.Heartbeat(ap.AUTOPILOT_IDS[ap.ARDUPILOT], ap.MAV_TYPE_QUADROTOR, base, ap.ARDUPILOT_MODES[self.mode], status)

    def landed_state(self) -> int:
        if self.air.on_ground:
            return LANDED
        if self.mode in ("LAND", "RTL"):
            return LANDING
        return TAKEOFF if self.takeoff_alt is not None else IN_AIR

    def rc_channels(self) -> ap.RcChannels:
        ch5 = SWITCH_PWM[self.switch] if self.switch is not None else SWITCH_PWM[0]
        return ap.RcChannels(8, tuple(self.sticks) + (ch5, 1500, 1500, 1500))

    # ------------------------------------------------------------------ inputs

    def start(self, now: float) -> list:
        self._t, self._next_msg, self._next_rc = now, now + PERIOD, now + RC_PERIOD
        return self._status() + [self.rc_channels(), self._sample()]

    def on_timer(self, now: float) -> list:
        out = []
        while self._t + self.dt <= now + 1e-12:
            self._t += self.dt
            self.air.step(self._command(self._t), self.dt, thrust=self.armed)
            if self.armed and self.air.on_ground and self.mode in ("LAND", "RTL"):
                self.armed = False
                out.append(ap.StatusText(mavlink.MAV_SEVERITY_INFO, "Disarming motors"))
            out.append(self._sample())
        if now >= self._next_msg:
            self._next_msg = max(self._next_msg + PERIOD, now)
            out += self._status()
        if now >= self._next_rc:
            self._next_rc = max(self._next_rc + RC_PERIOD, now)
            out.append(self.rc_channels())
        return out

    def on_setpoint(self, now: float, sp) -> list:
        """SET_POSITION_TARGET_LOCAL_NED: dropped unless GUIDED; 3135 sets the acceleration target."""
        if self.mode != "GUIDED":
            return []
        if sp.type_mask != TYPE_MASK_ACCELERATION or not math.isfinite(sp.afz):
            self._stop()  # an invalid target stops the vehicle
            return []
        if self.armed and not self.air.on_ground:
            self.accel, self.takeoff_alt, self.stopping = (-float(sp.afz), now), None, False
        return []

    def on_command(self, now: float, command: int, params, requester) -> list:
        p = [float(x) if math.isfinite(float(x)) else 0.0 for x in params] + [0.0] * 7  # MAVSDK sends NaN for unused
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            result, texts = self._arm(p[0], p[1])
        elif command == mavlink.MAV_CMD_DO_SET_MODE:
            result, texts = self._set_mode(int(p[0]), int(p[1]))
        elif command == mavlink.MAV_CMD_NAV_TAKEOFF:
            result, texts = self._takeoff(p[6])
        else:
            result, texts = mavlink.MAV_RESULT_UNSUPPORTED, []
        return [ap.CommandAck(command, result, *requester)] + texts

    def on_set_mode(self, now: float, base_mode: int, custom_mode: int, requester) -> list:
        result, texts = self._set_mode(base_mode, custom_mode)
        return [ap.CommandAck(11, result, *requester)] + texts  # SET_MODE's ACK carries the message id

    def on_mode_switch(self, now: float, name: str) -> list:
        """The pilot moves the flight-mode switch to the slot holding ``name``: the mode changes only
        when the switch position changes (a ground station's later change stands until it moves)."""
        slot = SWITCH_MODES.index(ap.mode_name(ap.ARDUPILOT, ap.custom_mode(ap.ARDUPILOT, name)))
        if slot == self.switch:
            return []
        self.switch = slot
        return self._set_mode(ap.CUSTOM_MODE_FLAG, ap.ARDUPILOT_MODES[name.upper()])[1]

    def on_manual_control(self, now: float, x: float, y: float, z: float, r: float) -> list:
        """MANUAL_CONTROL as an RC override of channels 1-4 (x pitch, y roll, z throttle 0..1000, r yaw)."""
        self.sticks = [int(1500 + y / 2), int(1500 + x / 2), int(1000 + z), int(1500 + r / 2)]
        return []

    # ------------------------------------------------------------------ rules

    def _stop(self) -> None:
        self.accel, self.stopping = None, True

    def _set_mode(self, base: int, number: int):
        name = ap.mode_name(ap.ARDUPILOT, number)
        if not base & ap.CUSTOM_MODE_FLAG or name not in EMULATED:
            return mavlink.MAV_RESULT_FAILED, [ap.StatusText(mavlink.MAV_SEVERITY_WARNING, "Flight mode change failed")]
        if name != self.mode:
            self.mode, self.h_hold, self.accel, self.takeoff_alt = name, float(self.air.x[0]), None, None
            self.stopping = name == "BRAKE"
        return mavlink.MAV_RESULT_ACCEPTED, []

    def _arm(self, action: float, force: float):
        forced = round(force) == FORCE_MAGIC
        if round(action) == 1:
            if self.armed:
                return mavlink.MAV_RESULT_ACCEPTED, []
            if not forced and self.mode not in ARMABLE:
                return mavlink.MAV_RESULT_FAILED, [ap.StatusText(mavlink.MAV_SEVERITY_CRITICAL, "Arm: Mode not armable")]
            self.armed, self.h_hold = True, float(self.air.x[0])
            return mavlink.MAV_RESULT_ACCEPTED, []
        if round(action) == 0:
            if self.armed and not self.air.on_ground and not forced and self.mode not in MANUAL_THROTTLE:
                return mavlink.MAV_RESULT_FAILED, []
            self.armed = False
            return mavlink.MAV_RESULT_ACCEPTED, []
        return mavlink.MAV_RESULT_UNSUPPORTED, []

    def _takeoff(self, altitude: float):
        if not (self.armed and self.air.on_ground and self.mode in TAKEOFF_MODES and math.isfinite(altitude)
                and altitude > 0.0):
            return mavlink.MAV_RESULT_FAILED, []
        self.takeoff_alt = altitude
        return mavlink.MAV_RESULT_ACCEPTED, []

    def _command(self, now: float) -> float:
        """The acceleration command of the current mode (m/s^2, up)."""
        h = float(self.air.x[0])
        if self.takeoff_alt is not None:
            if h >= self.takeoff_alt:
                self.h_hold, self.takeoff_alt = self.takeoff_alt, None
            else:
                return self.air.climb(CLIMB_UP)
        if self.mode in ("LAND", "RTL"):
            return self.air.climb(-LAND_SPEED)
        if self.mode in MANUAL_THROTTLE:
            return (self.sticks[2] - 1500) / 500.0 * MANUAL_THRUST if self.armed else 0.0
        if self.air.on_ground:
            return 0.0
        if self.mode == "GUIDED" and self.accel is not None:
            u, t = self.accel
            if now - t <= self.params["GUID_TIMEOUT"]:
                return u
            self._stop()  # GUID_TIMEOUT: targets zeroed, decelerate, hold, still GUIDED
        if self.stopping:
            if abs(float(self.air.x[1])) > 0.05:
                return self.air.climb(0.0)
            self.stopping, self.h_hold = False, h
        thr = (self.sticks[2] - 1500) / 500.0
        if self.mode in ("ALT_HOLD", "LOITER", "POSHOLD") and abs(thr) > STICK_DEADZONE:
            self.h_hold = h
            return self.air.climb(thr * (CLIMB_UP if thr > 0 else CLIMB_DOWN))
        return self.air.hold(self.air.x, self.h_hold)

    def _sample(self) -> Sample:
        y = self.air.dyn.measure()
        return Sample(int(round(self._t * 1000)) & 0xFFFFFFFF, float(y[0]), float(y[1]))

    def _status(self) -> list:
        return [self.heartbeat(), ap.ExtendedSysState(self.landed_state()), self.sys_status()]

    def sys_status(self) -> ap.SysStatus:
        """SYS_STATUS (module docstring): z and x/y control present always, enabled and healthy by mode."""
        flown = (Z_CONTROL | XY_CONTROL if self.mode in XY_Z_MODES else Z_CONTROL if self.mode in Z_MODES else 0)
        return ap.SysStatus(SENSORS | Z_CONTROL | XY_CONTROL, SENSORS | flown, SENSORS | flown)
