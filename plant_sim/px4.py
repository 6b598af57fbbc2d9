"""PX4 v1.14 multicopter as a companion computer sees it: a pure, sans-I/O state machine (issue 25 §1).

In plant_sim/autopilot.py's style: every input is a method call carrying ``now`` (sim time, s; the
shell scales the wall clock when accelerated) and returns the records to send (arbiter/io/autopilots.py's
Heartbeat, CommandAck, StatusText, ExtendedSysState, SysStatus, and :class:`Sample`); plant_sim/emulated.py is its
shell (``flipteam plant --autopilot px4``).

The rules, each from the source named (PX4-Autopilot, src/modules/commander/ unless said):

- Modes: DO_SET_MODE takes main and sub mode as uint8 (Commander.cpp); a mode it does not know
  (e.g. the packed word, truncated to 0) changes nothing and is ACKed ACCEPTED; a mode that cannot
  run is TEMPORARILY_REJECTED. SET_MODE carries the packed custom_mode (mavlink_receiver.cpp).
- OFFBOARD needs the setpoint stream: > 2 Hz for > 1 s before switching or arming (docs v1.14
  "Offboard Mode"); it is lost when the last setpoint is older than COM_OF_LOSS_T
  (HealthAndArmingChecks/checks/offboardCheck.cpp). Loss is a mode fallback to COM_OBL_RC_ACT's mode
  while the user's intention stays OFFBOARD: the stream regained gives OFFBOARD back
  (failsafe/failsafe.cpp checkModeFallback, ActionOptions' default WhenConditionClears).
- Arming: refused (TEMPORARILY_REJECTED) in modes that prevent it (ModeUtil/mode_requirements.cpp:
  RTL, LAND) and in OFFBOARD without the stream; disarming in the air only when forced (21196).
- Sticks: with COM_RC_OVERRIDE bit 1 (offboard) or bit 0 (auto modes), a stick moving faster than
  COM_RC_STICK_OV % of full travel per second (the rate low-passed with a 0.1 s time constant,
  manual_control/ManualControl.cpp, MovingDiff) switches to POSCTL and sends "Pilot took over using
  sticks" (Commander.cpp). The RC mode switch always changes the mode (if it can run).
- Take-off: a fresh upward acceleration setpoint in OFFBOARD lifts the armed vehicle off. AUTO.TAKEOFF
  (MAV_CMD_NAV_TAKEOFF, or DO_SET_MODE to it) only changes the mode (Commander.cpp: ACCEPTED, or
  TEMPORARILY_REJECTED "Takeoff denied! Please disarm and retry"); armed in it, the vehicle climbs at
  MPC_TKO_SPEED (1.5 m/s) to param7 (AMSL; NaN: MIS_TAKEOFF_ALT, 2.5 m above home; navigator
  takeoff.cpp) and Commander then switches to AUTO.LOITER (Hold); EXTENDED_SYS_STATE says TAKEOFF while
  it climbs (mavlink streams/EXTENDED_SYS_STATE.hpp: an auto mode with a take-off setpoint).
- Landing: NAV_LAND or LAND (and RTL, flown as LAND) descend at MPC_LAND_SPEED; touchdown disarms.
- SYS_STATUS (mavlink streams/SYS_STATUS.hpp, v1.14: health_report): a component present is enabled;
  healthy unless it reports an error; PREARM_CHECK only in the health word, set when the flown mode
  allows arming.

Emulation choices: the safety pilot's RC is always present (sticks centred until MANUAL_CONTROL says
otherwise), so the vehicle boots into POSCTL, as Commander does with manual control and no mode change
yet; RTL is flown as LAND (no horizontal axes); MISSION is not emulated; touchdown
disarms at once (no COM_DISARM_LAND delay, no pre-flight auto-disarm); COM_FAIL_ACT_T's hold before
Return/Land is left out.
"""

from __future__ import annotations

import math
import random
from typing import NamedTuple

from arbiter.io import autopilots as ap
from arbiter.io.mavlink import TYPE_MASK_ACCELERATION, mavlink

from .config import VehicleConfig
from .dynamics import AltitudeDynamics, HoldController
from .parameters import BYTEWISE, PX4_PARAMETERS, ParameterStore

PX4_VERSION = "v1.14"
STREAM_MAX_GAP = 0.5  # s: a stream of > 2 Hz
STREAM_PROOF = 1.0  # s of stream before OFFBOARD
LAND_SPEED = 0.7  # m/s, MPC_LAND_SPEED's default
CLIMB_UP, CLIMB_DOWN = 3.0, 1.0  # m/s at full throttle stick, MPC_Z_VEL_MAX_UP / _DN defaults
MANUAL_THRUST = 5.0  # m/s^2 above hover at full throttle stick in STABILIZED/MANUAL/ACRO (emulation)
STICK_DEADZONE = 0.1  # of half travel
STICK_FILTER_TAU = 0.1  # s, MovingDiff's low-pass
GRAVITY = 9.80665
FORCE_MAGIC = 21196
PERIOD = 1.0  # s between HEARTBEAT / EXTENDED_SYS_STATE / SYS_STATUS
#: LOCAL_POSITION_NED (and ALTITUDE, GLOBAL_POSITION_INT) on a companion computer's link: PX4's Onboard
#: MAVLink mode streams it at 30 Hz (mavlink_main.cpp, MAVLINK_MODE_ONBOARD) on the mavlink thread's
#: schedule, not the companion's: emulated as the first physics step at or after each interval, the
#: interval drawn within +-POSITION_JITTER of 1/30 s (the thread's scheduling, seeded), so that the
#: samples fall at their own phase to the arbiter's 0.1 s grid (which it predicts to: docs/arbiter.md).
POSITION_RATE = 30.0  # Hz
POSITION_JITTER = 0.004  # s
#: COM_OBL_RC_ACT -> the fallback (failsafe.cpp fromOffboardLossActParam)
LOSS_ACTIONS = {0: "POSCTL", 1: "ALTCTL", 2: "STABILIZED", 3: "RTL", 4: "LAND", 5: "LOITER", 6: "TERMINATE", 7: "DISARM"}
NO_ARMING = ("RTL", "LAND")
NOT_EMULATED = ("MISSION",)
AUTO = ("LOITER", "RTL", "LAND", "TAKEOFF", "MISSION")
LANDED, IN_AIR, TAKEOFF, LANDING = 1, 2, 3, 4  # MAV_LANDED_STATE
TAKEOFF_SPEED = 1.5  # m/s, MPC_TKO_SPEED's default
TAKEOFF_ALT = 2.5  # m above home, MIS_TAKEOFF_ALT's default (navigator/mission_params.c)
HOME_AMSL = VehicleConfig.home_amsl  # m: the shell's default home (GLOBAL_POSITION_INT), NAV_TAKEOFF's param7's datum
_S = mavlink
#: SYS_STATUS: what a multicopter with GPS, compass, baro and an RC receiver reports present
#: (SYS_STATUS.hpp's fillOutComponent, one bit per health component; no airspeed, no parachute)
PX4_SENSORS = (_S.MAV_SYS_STATUS_SENSOR_3D_GYRO | _S.MAV_SYS_STATUS_SENSOR_3D_ACCEL | _S.MAV_SYS_STATUS_SENSOR_3D_MAG
               | _S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | _S.MAV_SYS_STATUS_SENSOR_GPS
               | _S.MAV_SYS_STATUS_SENSOR_RC_RECEIVER | _S.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
               | _S.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | _S.MAV_SYS_STATUS_AHRS | _S.MAV_SYS_STATUS_LOGGING
               | _S.MAV_SYS_STATUS_SENSOR_BATTERY | _S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)


class Sample(NamedTuple):
    """One measurement: the shell sends it as LOCAL_POSITION_NED (and ALTITUDE)."""
    time_boot_ms: int
    altitude: float  # m, up
    velocity: float  # m/s, up


class Airframe:
    """The vertical axis both emulations fly: AltitudeDynamics above the ground at h = 0, and the
    autopilot-side loops the modes command (hold an altitude, follow a climb rate, descend)."""

    def __init__(self, x0=(0.0, 0.0), *, dt=0.02, accel_limit=20.0, **noise) -> None:
        self.dyn = AltitudeDynamics(dt, x0, **noise)
        self.hold = HoldController(limit=accel_limit)
        self.limit = accel_limit
        self.on_ground = x0[0] <= 0.0

    @property
    def x(self):
        return self.dyn.x

    def step(self, u: float, dt: float, thrust: bool = True) -> None:
        """One step; without thrust (disarmed) the vehicle falls. The ground stops it (touchdown)."""
        u = u if thrust else -GRAVITY
        if self.on_ground and u <= 0.0:
            return
        x = self.dyn.step(u, dt)
        self.on_ground = x[0] <= 0.0
        if self.on_ground:
            self.dyn.reset((0.0, 0.0), reseed=False)

    def climb(self, v_ref: float) -> float:
        """Follow a climb rate (m/s, up): the velocity loop's acceleration, saturated."""
        return max(-self.limit, min(self.limit, 2.0 * (v_ref - float(self.x[1]))))


class Px4:
    """PX4's offboard-facing behaviour (module docstring). ``params`` is a PX4 ParameterStore."""

    def __init__(self, params: ParameterStore | None = None, *, initial_altitude: float | None = None,
                 dt: float = 0.02, accel_limit: float = 20.0, home_amsl: float = HOME_AMSL, **noise) -> None:
        self.params = params or ParameterStore(PX4_PARAMETERS, BYTEWISE)
        self.home_amsl = float(home_amsl)  # NAV_TAKEOFF's param7 is AMSL
        h0 = 0.0 if initial_altitude is None else float(initial_altitude)
        self.air = Airframe((h0, 0.0), dt=dt, accel_limit=accel_limit, **noise)
        self.dt = dt
        self.armed = h0 > 0.0  # an airborne start is armed and flying
        self.user_mode = "POSCTL"
        self.fallback = None  # the COM_OBL_RC_ACT mode while the stream is lost in OFFBOARD
        self.h_hold = h0
        self.takeoff_alt = TAKEOFF_ALT  # m above home, AUTO.TAKEOFF's target
        self.u_sp = 0.0
        self.sticks = (0.0, 0.0, 0.0, 0.0)  # x, y, throttle, r in [-1, 1]
        self._rates = [0.0] * 4
        self._last_stick_time = None
        self.last_sp = self.stream_since = None
        self._t = self._next_msg = self._next_sample = 0.0
        self._stream = random.Random(noise.get("seed"))  # the position stream's schedule (POSITION_RATE)

    # ------------------------------------------------------------------ state

    @property
    def mode(self) -> str:
        """The flown mode (PX4's nav_state): the fallback while one holds, else the user's mode."""
        return self.fallback or self.user_mode

    def heartbeat(self) -> ap.Heartbeat:
        base = ap.CUSTOM_MODE_FLAG | (ap.ARMED_FLAG if self.armed else 0)
        status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        return ap.Heartbeat(ap.AUTOPILOT_IDS[ap.PX4], ap.MAV_TYPE_QUADROTOR, base,
                            ap.PX4_MODES[self.mode if self.mode in ap.PX4_MODES else "LOITER"], status)

    def landed_state(self) -> int:
        h, v = self.air.x
        if self.air.on_ground:
            return LANDED
        if self.mode in ("LAND", "RTL"):
            return LANDING
        if self.mode == "TAKEOFF":
            return TAKEOFF
        return TAKEOFF if h < 1.0 and v > 0.0 else IN_AIR

    def signal_ok(self, now: float) -> bool:
        """offboardCheck.cpp: the last setpoint is younger than COM_OF_LOSS_T."""
        return self.last_sp is not None and now - self.last_sp < self.params["COM_OF_LOSS_T"]

    def stream_proven(self, now: float) -> bool:
        """The docs' proof of life: > 2 Hz (no gap over 0.5 s) for more than 1 s, and still fresh."""
        return (self.signal_ok(now) and now - self.last_sp <= STREAM_MAX_GAP
                and self.last_sp - self.stream_since > STREAM_PROOF)

    # ------------------------------------------------------------------ inputs

    def start(self, now: float) -> list:
        self._t, self._next_msg = now, now + PERIOD
        return self._status() + [self._sample()]

    def _stream_due(self) -> bool:
        """Whether this physics step sends the position stream (POSITION_RATE): the first step at or
        after each interval; a physics rate below it sends every step."""
        if self._t + 1e-9 < self._next_sample:
            return False
        gap = 1.0 / POSITION_RATE + self._stream.uniform(-POSITION_JITTER, POSITION_JITTER)
        self._next_sample = max(self._next_sample + gap, self._t)
        return True

    def on_timer(self, now: float) -> list:
        """Physics in steps of dt up to ``now``, the offboard-loss check, 1 Hz status; the position stream at POSITION_RATE."""
        out = []
        while self._t + self.dt <= now + 1e-12:
            self._t += self.dt
            out += self._check_stream(self._t)
            self.air.step(self._command(), self.dt, thrust=self.armed)
            if self.armed and self.air.on_ground and self.mode in ("LAND", "RTL"):
                self.armed = False
                out.append(ap.StatusText(mavlink.MAV_SEVERITY_INFO, "Landing detected"))
            if self.armed and self.mode == "TAKEOFF" and self.air.x[0] >= self.takeoff_alt:
                target = self.takeoff_alt
                self._enter("LOITER")  # Commander: take-off done -> Hold, at the take-off altitude
                self.h_hold = target
                out.append(ap.StatusText(mavlink.MAV_SEVERITY_INFO, "Takeoff complete: Hold"))
            if self._stream_due():
                out.append(self._sample())
        if now >= self._next_msg:
            self._next_msg = max(self._next_msg + PERIOD, now)
            out += self._status()
        return out

    def on_setpoint(self, now: float, sp) -> list:
        """SET_POSITION_TARGET_LOCAL_NED: every one is proof of life (in any mode); it is flown in
        OFFBOARD only. Only the acceleration-only mask 3135 is emulated; others keep the stream
        alive but are not flown."""
        if self.last_sp is None or now - self.last_sp > STREAM_MAX_GAP:
            self.stream_since = now
        self.last_sp = now
        if sp.type_mask == TYPE_MASK_ACCELERATION and math.isfinite(sp.afz):
            self.u_sp = max(-self.air.limit, min(self.air.limit, -float(sp.afz)))
        return []

    def on_command(self, now: float, command: int, params, requester) -> list:
        """COMMAND_LONG: ARM_DISARM (400), DO_SET_MODE (176), NAV_TAKEOFF (22), NAV_LAND (21); others UNSUPPORTED."""
        p = [float(x) if math.isfinite(float(x)) else 0.0 for x in params] + [0.0] * 7  # MAVSDK sends NaN for unused
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            result, texts = self._arm(now, p[0], p[1])
        elif command == mavlink.MAV_CMD_DO_SET_MODE:
            result, texts = self._set_mode(now, int(p[0]) & 0xFF, int(p[1]) & 0xFF, int(p[2]) & 0xFF)
        elif command == mavlink.MAV_CMD_NAV_LAND:
            result, texts = self._change(now, "LAND")
        elif command == mavlink.MAV_CMD_NAV_TAKEOFF:
            result, texts = self._takeoff(now, float(params[6]) if len(params) > 6 else math.nan)
        else:
            result, texts = mavlink.MAV_RESULT_UNSUPPORTED, []
        return [ap.CommandAck(command, result, *requester)] + texts

    def on_set_mode(self, now: float, base_mode: int, custom_mode: int, requester) -> list:
        """SET_MODE (11): mavlink_receiver turns it into DO_SET_MODE with the packed mode unpacked."""
        main, sub = ap.px4_main_sub(custom_mode)
        result, texts = self._set_mode(now, base_mode & 0xFF, main, sub)
        return [ap.CommandAck(mavlink.MAV_CMD_DO_SET_MODE, result, *requester)] + texts

    def on_mode_switch(self, now: float, name: str) -> list:
        """The safety pilot's RC mode switch: the mode changes if it can run (no ACK: not a command)."""
        return self._change(now, ap.mode_name(ap.PX4, ap.custom_mode(ap.PX4, name)))[1]

    def on_manual_control(self, now: float, x: float, y: float, z: float, r: float) -> list:
        """MANUAL_CONTROL: x, y, r in [-1000, 1000], z (throttle) in [0, 1000] (mapped to [-1, 1])."""
        sticks = (x / 1000.0, y / 1000.0, z / 500.0 - 1.0, r / 1000.0)
        if self._last_stick_time is not None and now > self._last_stick_time:
            dt = now - self._last_stick_time
            alpha = dt / (STICK_FILTER_TAU + dt)
            for i in range(4):
                rate = (sticks[i] - self.sticks[i]) / dt
                self._rates[i] = (1.0 - alpha) * self._rates[i] + alpha * rate
        self.sticks, self._last_stick_time = sticks, now
        moving = any(abs(rate) > 0.01 * self.params["COM_RC_STICK_OV"] for rate in self._rates)
        bits = self.params["COM_RC_OVERRIDE"]
        enabled = ((self.mode == "OFFBOARD" and bits & 2) or (self.mode in AUTO and bits & 1)
                   or self.fallback in ("LOITER", "RTL", "LAND"))  # failsafe.cpp: takeover always allowed
        if not (moving and enabled and self.armed and self.mode != "POSCTL"):
            return []
        self._enter("POSCTL")
        return [ap.StatusText(mavlink.MAV_SEVERITY_INFO, "Pilot took over using sticks")]

    # ------------------------------------------------------------------ rules

    def _can_run(self, now: float, name: str) -> bool:
        return name not in NOT_EMULATED and (name != "OFFBOARD" or self.stream_proven(now))

    def _enter(self, name: str) -> None:
        if name != self.mode:
            self.h_hold = float(self.air.x[0])
            self.takeoff_alt = TAKEOFF_ALT  # a mode switch to AUTO.TAKEOFF climbs to MIS_TAKEOFF_ALT
        self.user_mode, self.fallback = name, None

    def _change(self, now: float, name: str | None):
        if name is None:  # a mode PX4 does not know: nothing changes, and the ACK says ACCEPTED
            return mavlink.MAV_RESULT_ACCEPTED, []
        if not self._can_run(now, name) and name != "LAND":  # LAND is always allowed (forced)
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, [
                ap.StatusText(mavlink.MAV_SEVERITY_CRITICAL, f"Switching to {name} is currently not available")]
        self._enter(name)
        return mavlink.MAV_RESULT_ACCEPTED, []

    def _takeoff(self, now: float, amsl: float):
        """NAV_TAKEOFF: AUTO.TAKEOFF to param7 (AMSL; NaN: MIS_TAKEOFF_ALT above home)."""
        result, texts = self._change(now, "TAKEOFF")
        if result != mavlink.MAV_RESULT_ACCEPTED:
            return result, [ap.StatusText(mavlink.MAV_SEVERITY_CRITICAL, "Takeoff denied! Please disarm and retry")]
        self.takeoff_alt = amsl - self.home_amsl if math.isfinite(amsl) else TAKEOFF_ALT
        return result, texts

    def _set_mode(self, now: float, base: int, main: int, sub: int):
        if not base & ap.CUSTOM_MODE_FLAG:
            return mavlink.MAV_RESULT_ACCEPTED, []
        return self._change(now, ap.mode_name(ap.PX4, ap.px4_custom_mode(main, sub)))

    def _arm(self, now: float, action: float, force: float):
        forced = round(force) == FORCE_MAGIC
        if round(action) == 1:
            if self.armed:
                return mavlink.MAV_RESULT_ACCEPTED, []
            if not forced and (self.mode in NO_ARMING or not self._can_run(now, self.mode)):
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, [
                    ap.StatusText(mavlink.MAV_SEVERITY_CRITICAL, f"Arming denied: {self.mode} mode not available")]
            self.armed, self.h_hold = True, float(self.air.x[0])
            return mavlink.MAV_RESULT_ACCEPTED, [ap.StatusText(mavlink.MAV_SEVERITY_INFO, "Armed by external command")]
        if round(action) == 0:
            if self.armed and not self.air.on_ground and not forced:
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, [
                    ap.StatusText(mavlink.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")]
            self.armed = False
            return mavlink.MAV_RESULT_ACCEPTED, []
        return mavlink.MAV_RESULT_UNSUPPORTED, []

    def _check_stream(self, now: float) -> list:
        """The offboard-loss fallback: set when the stream is lost in OFFBOARD, cleared when it returns."""
        if self.user_mode != "OFFBOARD" or not self.armed:  # a disarmed vehicle has no failsafe to run
            return []
        lost = not self.signal_ok(now)
        if lost and self.fallback is None:
            action = LOSS_ACTIONS[self.params["COM_OBL_RC_ACT"]]
            self.h_hold = float(self.air.x[0])
            if action in ("TERMINATE", "DISARM"):
                self.armed, self.fallback = False, "LOITER"
            else:
                self.fallback = action
            return [ap.StatusText(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe activated: no offboard")]
        if not lost and self.fallback is not None:
            self.fallback = None
        return []

    def _command(self) -> float:
        """The acceleration command of the flown mode (m/s^2, up)."""
        mode, thr = self.mode, self.sticks[2]
        if mode == "OFFBOARD":
            return self.u_sp  # on the ground, an upward setpoint is the take-off
        if mode in ("LAND", "RTL"):
            return self.air.climb(-LAND_SPEED)
        if mode == "TAKEOFF" and self.armed:
            return self.air.climb(TAKEOFF_SPEED)
        if mode in ("POSCTL", "ALTCTL"):
            if abs(thr) > STICK_DEADZONE:
                self.h_hold = float(self.air.x[0])
                return self.air.climb(thr * (CLIMB_UP if thr > 0 else CLIMB_DOWN))
            return 0.0 if self.air.on_ground else self.air.hold(self.air.x, self.h_hold)
        if mode in ("STABILIZED", "MANUAL", "ACRO"):
            return thr * MANUAL_THRUST
        return 0.0 if self.air.on_ground else self.air.hold(self.air.x, self.h_hold)  # LOITER (Hold)

    def _sample(self) -> Sample:
        y = self.air.dyn.measure()
        return Sample(int(round(self._t * 1000)) & 0xFFFFFFFF, float(y[0]), float(y[1]))

    def _status(self) -> list:
        return [self.heartbeat(), ap.ExtendedSysState(self.landed_state()), self.sys_status()]

    def sys_status(self) -> ap.SysStatus:
        """SYS_STATUS.hpp: every emulated component present, enabled and healthy; PREARM_CHECK healthy
        (health word only) when the flown mode allows arming (health_report's can_arm_mode_flags)."""
        can_arm = self.mode not in NO_ARMING and self._can_run(self._t, self.mode)
        return ap.SysStatus(PX4_SENSORS, PX4_SENSORS, PX4_SENSORS | (_S.MAV_SYS_STATUS_PREARM_CHECK if can_arm else 0))
