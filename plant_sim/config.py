"""The simulated vehicle's configuration, :class:`VehicleConfig`, and its checks.

Checked once, before anything is opened, so that a bad configuration is one line on stderr
(:class:`ConfigError`) and never a traceback from deep inside the loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from arbiter.io.cli import ConfigError
from arbiter.io.mavlink import MAX_ABS_ALTITUDE, MAX_ABS_VELOCITY

from .dynamics import validate_accel_limit

__all__ = ["AUTOPILOTS", "CLOCKS", "STARTS", "VehicleConfig"]

#: realtime: sim time follows the wall clock; accelerated: ``speed`` times faster; lockstep: one
#: step of dt per accepted setpoint (the controller sets the pace)
CLOCKS = ("realtime", "accelerated", "lockstep")
#: generic: the paper's vehicle (its own dialect, docs/wire.md); px4, ardupilot: their autopilot,
#: emulated (plant_sim/px4.py, plant_sim/ardupilot.py, shell plant_sim/emulated.py)
AUTOPILOTS = ("generic", "px4", "ardupilot")
#: px4/ardupilot: landed and disarmed at h = 0, or airborne (armed, flying) at initial_altitude
STARTS = ("landed", "airborne")


@dataclass
class VehicleConfig:
    """Everything the vehicle needs; the CLI fills it from options and the scenario."""

    mavlink: str = "udpout:127.0.0.1:14540"
    #: the further ``--mavlink`` links (a PX4's several MAVLink instances: a standby arbiter's own)
    extra_mavlink: tuple[str, ...] = ()
    dt: float = 0.1  # s; the lockstep step (the scenario's dt)
    clock: str = "realtime"
    speed: float = 1.0  # sim seconds per wall second (accelerated)
    rate: float = 50.0  # Hz of sim time; telemetry rate and physics step in realtime/accelerated
    accel_limit: float = 20.0  # m/s^2
    setpoint_timeout: float = 1.0  # s (sim time in realtime/accelerated, wall time in lockstep)
    initial_altitude: float = 10.0  # m, up, above home
    initial_velocity: float = 0.0  # m/s, up
    hold_altitude: float | None = None  # m; None: hold the altitude where the hold begins
    process_noise: float = 0.0  # m^2/s^3, spectral density of white acceleration noise
    measurement_noise: tuple[float, float] = (0.0, 0.0)  # std of altitude [m], velocity [m/s]
    disturbance: float = 0.0  # m/s^2, up
    seed: int | None = None
    home_amsl: float = 488.0  # m
    home_lat: float = 47.397742  # deg
    home_lon: float = 8.545594  # deg
    signing_key: bytes | None = field(default=None, repr=False)
    tlog: str | None = None
    duration: float | None = None  # s of wall clock; None: forever
    quiet: bool = False
    autopilot: str = "generic"
    start: str | None = None  # px4/ardupilot: "landed" (default) or "airborne" at initial_altitude
    params: tuple[str, ...] = ()  # px4/ardupilot: NAME=VALUE, in order (--param)
    gcs: str | None = None  # px4/ardupilot: the ground station's (safety pilot's) MAVLink URL

    @property
    def mavlinks(self) -> tuple[str, ...]:
        """Every ``--mavlink`` URL, in order: link 0 is ``mavlink``."""
        return (self.mavlink,) + tuple(self.extra_mavlink)

    @property
    def emulated(self) -> bool:
        """px4 or ardupilot: the autopilot emulations, not the generic vehicle."""
        return self.autopilot != "generic"

    def validate(self) -> None:
        """Raise :class:`ConfigError` (one line naming the field) unless every field is usable."""
        def positive(name, value):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a positive number, got {value!r}")

        if self.clock not in CLOCKS:
            raise ConfigError(f"clock must be one of {', '.join(CLOCKS)}, got {self.clock!r}")
        if self.autopilot not in AUTOPILOTS:
            raise ConfigError(f"autopilot must be one of {', '.join(AUTOPILOTS)}, got {self.autopilot!r}")
        self._validate_profile()
        urls = self.mavlinks + ((self.gcs,) if self.gcs is not None else ())
        if len(set(urls)) != len(urls):
            again = next(u for u in urls if urls.count(u) > 1)
            raise ConfigError(f"--mavlink/--gcs {again!r} given twice; give each link its own")
        positive("dt", self.dt)
        if abs(self.dt * 1000.0 - round(self.dt * 1000.0)) > 1e-9 or round(self.dt * 1000.0) < 1:
            # time_boot_ms = k * dt * 1000 must be an exact integer for every step k
            raise ConfigError(f"dt must be a whole number of milliseconds, got {self.dt!r} s")
        positive("speed", self.speed)
        positive("rate", self.rate)
        if self.rate > 1000.0:
            raise ConfigError(f"rate must be at most 1000 Hz, got {self.rate!r}")
        try:
            validate_accel_limit(self.accel_limit)
        except ValueError as e:
            raise ConfigError(str(e)) from None
        positive("setpoint timeout", self.setpoint_timeout)
        for name, v, bound in (("initial altitude", self.initial_altitude, MAX_ABS_ALTITUDE),
                               ("initial velocity", self.initial_velocity, MAX_ABS_VELOCITY),
                               ("hold altitude", self.hold_altitude, MAX_ABS_ALTITUDE)):
            if v is not None and not (math.isfinite(v) and abs(v) <= bound):
                raise ConfigError(f"{name} must be a finite number of magnitude <= {bound:g}, got {v!r}")
        if not (math.isfinite(self.process_noise) and self.process_noise >= 0):
            raise ConfigError(f"process noise must be >= 0, got {self.process_noise!r}")
        if len(self.measurement_noise) != 2 or not all(math.isfinite(s) and s >= 0 for s in self.measurement_noise):
            raise ConfigError(f"measurement noise must be one or two numbers >= 0, got {self.measurement_noise!r}")
        if not math.isfinite(self.disturbance):
            raise ConfigError(f"disturbance must be finite, got {self.disturbance!r}")
        if self.seed is not None and not (0 <= self.seed < 2**63):
            raise ConfigError(f"seed must be a non-negative integer, got {self.seed!r}")
        for name, v in (("home AMSL", self.home_amsl), ("home latitude", self.home_lat),
                        ("home longitude", self.home_lon)):
            if not math.isfinite(v):
                raise ConfigError(f"{name} must be finite, got {v!r}")
        if not -90 <= self.home_lat <= 90 or not -180 <= self.home_lon <= 180:
            raise ConfigError("home latitude must be in [-90, 90] and longitude in [-180, 180]")
        if self.duration is not None:
            positive("duration", self.duration)
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise ConfigError("signing key must be 32 bytes")

    def _validate_profile(self) -> None:
        if not self.emulated:
            for flag, value in (("--start", self.start), ("--param", self.params), ("--gcs", self.gcs)):
                if value:
                    raise ConfigError(f"{flag} needs --autopilot px4 or ardupilot")
            return
        if self.clock == "lockstep":
            raise ConfigError(f"--autopilot {self.autopilot} runs on --clock realtime or accelerated, "
                              "not lockstep (a real autopilot does not wait for its setpoints)")
        if self.start not in (None,) + STARTS:
            raise ConfigError(f"start must be one of {', '.join(STARTS)}, got {self.start!r}")
        if self.start == "airborne" and not (math.isfinite(self.initial_altitude) and self.initial_altitude > 0):
            raise ConfigError(f"--start airborne needs an altitude > 0, got {self.initial_altitude!r}")
        if self.gcs is not None and self.gcs in self.mavlinks:
            raise ConfigError(f"--gcs {self.gcs!r} is a --mavlink link; give the ground station its own")
