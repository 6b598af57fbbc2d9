"""The MAVLink shell of the emulated autopilots (``flipteam plant --autopilot px4|ardupilot``, issue 25 §1).

The pure machines (:class:`plant_sim.px4.Px4`, :class:`plant_sim.ardupilot.ArduCopter`, their
:class:`~plant_sim.parameters.ParameterStore`) decide everything; this shell owns the sockets, the clock
and the packing, as :mod:`plant_sim.vehicle` does for the generic vehicle:

- **the clock**: the machines run on sim time, ``(wall - wall at start) * speed`` (1 in realtime);
  ``on_timer`` is called at every physics step (1/``--rate`` of sim time) and returns a sample per step
  and the 1 Hz HEARTBEAT, EXTENDED_SYS_STATE and SYS_STATUS (and RC_CHANNELS on ArduPilot);
- **the links** (:class:`plant_sim.link.Link`): each ``--mavlink`` (a companion computer: setpoints,
  commands, modes, parameters; given twice, a primary and a standby arbiter, as PX4's MAVLink instances)
  and ``--gcs`` (the ground station where the safety pilot acts: a mode command arriving there *is* the
  RC mode switch, MANUAL_CONTROL the sticks; its other commands and parameter requests are a ground
  station's). Everything the vehicle streams (HEARTBEAT, telemetry, STATUSTEXT) goes to all; an ACK or
  PARAM_VALUE answers the link that asked;
- **AUTOPILOT_VERSION** on MAV_CMD_REQUEST_MESSAGE(148) and MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, with
  each autopilot's parameter encoding (PX4 bytewise, ArduPilot C cast), as MAVSDK asks for it;
- **the echo**: a setpoint the vehicle flies (PX4 in OFFBOARD, ArduPilot in GUIDED, armed) is echoed as
  POSITION_TARGET_LOCAL_NED, so a tlog shows which setpoints were applied and which were not.

Frames are read by the arbiter's own :class:`~arbiter.io.mavlink_reader.FrameReader` (one per link), under
the same refusal names as the generic vehicle (stats ``refused``).
"""

from __future__ import annotations

import errno
import math
import select
import time

from arbiter.io import autopilots as ap
from arbiter.io.cli import ConfigError
from arbiter.io.mavlink import POSITION_TARGET_LOCAL_NED, SET_POSITION_TARGET_LOCAL_NED, TYPE_MASK_ACCELERATION, mavlink
from arbiter.io.mavlink_reader import Handler
from arbiter.io.signals import StopRequest

from .ardupilot import ArduCopter
from .autopilot import Telemetry
from .config import VehicleConfig
from .parameters import ARDUPILOT_PARAMETERS, BYTEWISE, C_CAST, PX4_PARAMETERS, ParameterStore, ParamValue
from .link import COMPONENT_ID, REFUSED, SYSTEM_ID, Link, Senders, open_tlog
from .px4 import Px4, Sample
from .vehicle import _pack_telemetry

__all__ = ["EmulatedVehicle", "build_profile", "CAPABILITIES", "FLIGHT_SW_VERSION"]

_m = mavlink
_COMMON_CAPS = (_m.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | _m.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | _m.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | _m.MAV_PROTOCOL_CAPABILITY_MISSION_INT)
#: AUTOPILOT_VERSION.capabilities: the parameter encoding is what a client decodes PARAM_VALUE by
CAPABILITIES = {"px4": _COMMON_CAPS | _m.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
                "ardupilot": _COMMON_CAPS | _m.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST}
#: major << 24 | minor << 16 | patch << 8 | FIRMWARE_VERSION_TYPE_OFFICIAL (255)
FLIGHT_SW_VERSION = {"px4": (1 << 24) | (14 << 16) | 255, "ardupilot": (4 << 24) | (5 << 16) | 255}
_FLYING_MODE = {"px4": "OFFBOARD", "ardupilot": "GUIDED"}
_MODE_COMMANDS = (_m.MAV_CMD_DO_SET_MODE,)
_VERSION_REQUESTS = (_m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,)


def build_profile(cfg: VehicleConfig):
    """The emulated autopilot of ``cfg`` (Px4 or ArduCopter) with its parameters set by ``--param``;
    ConfigError (one line) for an unknown parameter or a bad value."""
    specs, encoding, cls = ((PX4_PARAMETERS, BYTEWISE, Px4) if cfg.autopilot == "px4"
                            else (ARDUPILOT_PARAMETERS, C_CAST, ArduCopter))
    params = ParameterStore(specs, encoding)
    params.apply_cli(cfg.params)
    try:
        return cls(params, initial_altitude=cfg.initial_altitude if cfg.start == "airborne" else None,
                   dt=1.0 / cfg.rate, accel_limit=cfg.accel_limit, process_noise=cfg.process_noise,
                   measurement_noise=cfg.measurement_noise, disturbance=cfg.disturbance, seed=cfg.seed)
    except ValueError as e:
        raise ConfigError(str(e)) from None


class EmulatedVehicle:
    """PX4 or ArduPilot Copter on MAVLink (module docstring): ``open()``, ``run()`` until
    ``request_stop()``, ``close()``; ``stats()`` at any time."""

    def __init__(self, config: VehicleConfig, log=None) -> None:
        config.validate()
        self.cfg = config
        self.profile = build_profile(config)
        self.name = config.autopilot
        self.log = log if log is not None else (lambda line: None)
        self.counters = dict.fromkeys(("frames_sent", "unknown_messages", "ignored_messages", "not_for_us",
                                       "setpoints_received", "setpoints_applied", "commands_received",
                                       "mode_switches", "manual_control"), 0)
        self.refused = dict.fromkeys(REFUSED, 0)
        urls = [(url, "--mavlink", "companion") for url in config.mavlinks]
        urls += [(config.gcs, "--gcs", "ground station")] if config.gcs else []
        self.links = [Link(config, url, index=i, flag=flag, label=label, counters=self.counters,
                           refused=self.refused, log=self.log) for i, (url, flag, label) in enumerate(urls)]
        self.gcs = self.links[-1] if config.gcs else None  # the safety pilot's link
        self._senders = Senders(self.log)
        self._tlog = None
        self._stop = StopRequest()
        self._speed = float(config.speed) if config.clock == "accelerated" else 1.0
        self._wall0 = None

    # ------------------------------------------------------------------ lifecycle

    def open(self) -> None:
        if self.cfg.tlog is not None:
            self._tlog = open_tlog(self.cfg.tlog)
        try:
            for link in self.links:
                link.open(self._tlog, self._table(link), Handler(self.other))
        except ConfigError:
            self.close()
            raise

    def close(self) -> None:
        for link in self.links:
            link.close()
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None
        self._stop.close()

    def request_stop(self) -> None:
        self._stop.request()

    def stats(self) -> dict:
        p = self.profile
        out = dict(self.counters)
        out["frames_received"] = sum(link.reader.frames for link in self.links if link.reader is not None)
        out["refused"] = dict(self.refused)
        out["links"] = [link.stats() for link in self.links]
        out.update(autopilot=self.name, clock=self.cfg.clock, mode=p.mode, armed=p.armed,
                   altitude=round(float(p.air.x[0]), 3), sim_time_ms=int(round(self.sim_now() * 1000)))
        return out

    def sim_now(self) -> float:
        return 0.0 if self._wall0 is None else (time.monotonic() - self._wall0) * self._speed

    # ------------------------------------------------------------------ main loop

    def run(self) -> None:
        if any(link.conn is None for link in self.links):
            raise RuntimeError("open() first")
        now = time.monotonic()
        self._wall0 = now
        end = None if self.cfg.duration is None else now + self.cfg.duration
        self.broadcast(self.profile.start(0.0))
        dt = 1.0 / self.cfg.rate
        socks = {link.port: link for link in self.links}
        while not self._stop.requested:
            now = time.monotonic()
            if end is not None and now >= end:
                break
            sim = (now - self._wall0) * self._speed
            self.broadcast(self.profile.on_timer(sim))
            deadline = self._wall0 + (math.floor(sim / dt + 1e-9) + 1) * dt / self._speed
            if end is not None:
                deadline = min(deadline, end)
            try:
                ready, _, _ = select.select(list(socks) + [self._stop], [], [], max(0.0, deadline - time.monotonic()))
            except OSError as e:
                if e.errno == errno.EBADF:
                    break
                raise
            if self._stop in ready:
                self._stop.drain()
            for sock in ready:
                if sock in socks:
                    socks[sock].drain()

    # ------------------------------------------------------------------ outputs

    def broadcast(self, records) -> None:
        for link in self.links:
            self._send(link, records)

    def _send(self, link: Link, records) -> None:
        """Pack the records as one datagram (several if over MAX_DATAGRAM)."""
        if records:
            with link.batched():
                for r in records:
                    _pack(link.mav, self, r)

    def answer(self, link: Link, records) -> None:
        """ACKs and PARAM_VALUEs to the link that asked; STATUSTEXT (what the vehicle says) to every link."""
        self._send(link, [r for r in records if not isinstance(r, ap.StatusText)])
        texts = [r for r in records if isinstance(r, ap.StatusText)]
        if texts:
            self.broadcast(texts)

    # ------------------------------------------------------------------ the readers' handlers

    def refuse(self, reason: str, now: float, out) -> None:
        self.refused[reason] += 1

    def other(self, m, now: float, out) -> None:
        self.counters["unknown_messages" if m.get_type().startswith("UNKNOWN_") else "ignored_messages"] += 1

    def _table(self, link: Link) -> dict:
        """One link's reader's table: message id -> mavlink_reader.Handler; MANUAL_CONTROL on --gcs only."""
        on, m = self.handlers(link), mavlink
        table = {SET_POSITION_TARGET_LOCAL_NED.id: Handler(on["setpoint"], SET_POSITION_TARGET_LOCAL_NED, on["fields"]),
                 m.MAVLINK_MSG_ID_COMMAND_LONG: Handler(on["command"]), m.MAVLINK_MSG_ID_SET_MODE: Handler(on["set_mode"]),
                 m.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: Handler(on["param_list"]),
                 m.MAVLINK_MSG_ID_PARAM_REQUEST_READ: Handler(on["param_read"]),
                 m.MAVLINK_MSG_ID_PARAM_SET: Handler(on["param_set"])}
        if link is self.gcs:
            table[m.MAVLINK_MSG_ID_MANUAL_CONTROL] = Handler(on["manual_control"])
        return table

    def handlers(self, link: Link) -> dict:
        """The handlers of one link's reader (mavlink_reader.Handler), bound to it."""
        def setpoint(m, now, out):
            if self._for_us(link, m, target=True):
                self._senders.took(link, m.get_srcSystem(), m.get_srcComponent())
                self._setpoint(link, m)

        def fields(system, component, values, now, out):
            sp = SET_POSITION_TARGET_LOCAL_NED.named(values)
            if self._for_us(link, sp, target=True, checked=True):
                self._senders.took(link, system, component)
                self._setpoint(link, sp)

        def command(m, now, out):
            if self._for_us(link, m, target=True):
                self._command(link, m)

        def set_mode(m, now, out):
            if self._for_us(link, m, target=True, component=False):
                self._set_mode(link, m.get_srcSystem(), m.get_srcComponent(), m.base_mode, m.custom_mode)

        def param_list(m, now, out):
            if self._for_us(link, m, target=True):
                self.answer(link, self.profile.params.on_request_list())

        def param_read(m, now, out):
            if self._for_us(link, m, target=True):
                self.answer(link, self.profile.params.on_request_read(m.param_id, m.param_index))

        def param_set(m, now, out):
            if self._for_us(link, m, target=True):
                self.answer(link, self.profile.params.on_set(m.param_id, m.param_value, m.param_type))

        def manual_control(m, now, out):
            if self._for_us(link, m, target=True, component=False):
                self.counters["manual_control"] += 1
                self.broadcast(self.profile.on_manual_control(self.sim_now(), m.x, m.y, m.z, m.r))

        return {k: v for k, v in locals().items() if callable(v) and k not in ("link", "self")}

    def _for_us(self, link: Link, m, target: bool, component: bool = True, checked: bool = False) -> bool:
        """Addressed to system 1 (component 1 or all) and authentic on a signed link."""
        t_sys = getattr(m, "target_system" if hasattr(m, "target_system") else "target", SYSTEM_ID)
        if target and (t_sys != SYSTEM_ID or (component and m.target_component not in (0, COMPONENT_ID))):
            self.counters["not_for_us"] += 1
            return False
        reason = None if checked else link.reader.verdict(m)
        if reason is not None:
            self.refused[reason] += 1
            return False
        return True

    def _setpoint(self, link: Link, sp) -> None:
        p = self.profile
        self.counters["setpoints_received"] += 1
        now = self.sim_now()
        out = p.on_setpoint(now, sp)
        if p.armed and p.mode == _FLYING_MODE[self.name] and sp.type_mask == TYPE_MASK_ACCELERATION:
            self.counters["setpoints_applied"] += 1
            out = list(out) + [_Echo(int(round(now * 1000)) & 0xFFFFFFFF, sp)]
        self.broadcast(out)

    def _command(self, link: Link, m) -> None:
        self.counters["commands_received"] += 1
        params = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
        requester = (m.get_srcSystem(), m.get_srcComponent())
        now = self.sim_now()
        if m.command in _VERSION_REQUESTS or (m.command == _m.MAV_CMD_REQUEST_MESSAGE
                                              and m.param1 == _m.MAVLINK_MSG_ID_AUTOPILOT_VERSION):
            self.answer(link, [ap.CommandAck(m.command, _m.MAV_RESULT_ACCEPTED, *requester), _Version(self.name)])
        elif link is self.gcs and m.command in _MODE_COMMANDS and _flag(m.param1) & ap.CUSTOM_MODE_FLAG:
            custom = (ap.px4_custom_mode(_flag(m.param2), _flag(m.param3)) if self.name == "px4" else _flag(m.param2))
            self._switch(link, requester, m.command, custom, lambda: self.profile.on_command(now, m.command, params,
                                                                                            requester))
        else:
            self.answer(link, self.profile.on_command(now, m.command, params, requester))

    def _set_mode(self, link: Link, system: int, component: int, base_mode: int, custom: int) -> None:
        now = self.sim_now()
        if link is self.gcs and base_mode & ap.CUSTOM_MODE_FLAG:
            self._switch(link, (system, component), _m.MAVLINK_MSG_ID_SET_MODE if self.name == "ardupilot"
                         else _m.MAV_CMD_DO_SET_MODE, custom,
                         lambda: self.profile.on_set_mode(now, base_mode, custom, (system, component)))
        else:
            self.answer(link, self.profile.on_set_mode(now, base_mode, custom, (system, component)))

    def _switch(self, link: Link, requester, ack_command: int, custom: int, as_command) -> None:
        """A mode request on the --gcs link is the safety pilot's RC mode switch: the autopilot's
        on_mode_switch (ACKed ACCEPTED, as the GCS expects an answer); a mode the switch cannot hold
        (ArduPilot's six positions) is a ground station's ordinary command."""
        name = ap.mode_name(self.name, custom)
        if name is None or (self.name == "ardupilot" and name not in _switch_modes()):
            self.answer(link, as_command())
            return
        self.counters["mode_switches"] += 1
        out = self.profile.on_mode_switch(self.sim_now(), name)
        self.answer(link, [ap.CommandAck(ack_command, _m.MAV_RESULT_ACCEPTED, *requester)] + list(out))


def _switch_modes():
    from .ardupilot import SWITCH_MODES

    return SWITCH_MODES


class _Echo:
    __slots__ = ("time_boot_ms", "sp")

    def __init__(self, time_boot_ms: int, sp) -> None:
        self.time_boot_ms, self.sp = time_boot_ms, sp


class _Version:
    __slots__ = ("autopilot",)

    def __init__(self, autopilot: str) -> None:
        self.autopilot = autopilot


def _pack(mav, vehicle: EmulatedVehicle, r) -> None:
    """One record of the emulated autopilot (arbiter/io/autopilots.py, parameters.py, px4.Sample) as its frame."""
    if isinstance(r, Sample):
        _pack_telemetry(mav, vehicle.cfg, Telemetry(r.time_boot_ms * 1000, r.time_boot_ms, r.altitude, r.velocity))
    elif isinstance(r, ap.Heartbeat):
        mav.heartbeat_send(r.type, r.autopilot, r.base_mode, r.custom_mode, r.system_status)
    elif isinstance(r, ap.CommandAck):
        mav.command_ack_send(r.command, r.result, 0, 0, r.target_system, r.target_component)
    elif isinstance(r, ap.StatusText):
        mav.statustext_send(r.severity, r.text.encode("utf-8")[:50])
    elif isinstance(r, ap.ExtendedSysState):
        mav.extended_sys_state_send(mavlink.MAV_VTOL_STATE_UNDEFINED, r.landed_state)
    elif isinstance(r, ap.SysStatus):
        mav.sys_status_send(r.sensors_present, r.sensors_enabled, r.sensors_health, 0, 16800, -1, -1, 0, 0, 0, 0, 0, 0)
    elif isinstance(r, ap.RcChannels):
        pwm = list(r.pwm) + [65535] * (18 - len(r.pwm))
        mav.rc_channels_send(int(round(vehicle.sim_now() * 1000)) & 0xFFFFFFFF, r.chancount, *pwm[:18], 255)
    elif isinstance(r, ParamValue):
        mav.param_value_send(r.param_id.encode("ascii"), r.param_value, r.param_type, r.param_count, r.param_index)
    elif isinstance(r, _Echo):
        sp = r.sp
        POSITION_TARGET_LOCAL_NED.send(mav, r.time_boot_ms, sp.coordinate_frame, sp.type_mask, sp.x, sp.y, sp.z,
                                       sp.vx, sp.vy, sp.vz, sp.afx, sp.afy, sp.afz, sp.yaw, sp.yaw_rate)
    elif isinstance(r, _Version):
        mav.autopilot_version_send(CAPABILITIES[r.autopilot], FLIGHT_SW_VERSION[r.autopilot], 0, 0, 0,
                                   [0] * 8, [0] * 8, [0] * 8, 0, 0, SYSTEM_ID)
    else:
        raise TypeError(f"unknown autopilot output {r!r}")


def _flag(value: float) -> int:
    """A COMMAND_LONG parameter as the uint8 the autopilots cast it to (NaN, unused: 0)."""
    return int(value) & 0xFF if math.isfinite(value) else 0
