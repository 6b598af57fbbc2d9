"""Pure vertical dynamics of the simulated quadrotor: no I/O, no clock, no globals.

The vehicle is the paper's 1-D quadrotor (Sec. V), a double integrator with state

    x = (altitude h [m, up], vertical velocity v [m/s, up])

and input u, the vertical acceleration relative to hover [m/s^2, up]. With the input held
constant over a step of length dt (zero-order hold) the exact discretisation is eq. (26):

    x_{k+1} = E x_k + B u_k,    E = [[1, dt], [0, 1]],    B = [[dt^2/2], [dt]].

Because the continuous double integrator under a zero-order-held input is integrated *exactly*
by eq. (26) for every dt, the I/O shell may step this model with any step length (the scenario's
dt in lockstep, the telemetry period in real time) and it is the same physical system.

Optional effects, all off by default so that the noise-free model reproduces ``E @ x + B * u``
bit for bit (the offline evaluation compares against exactly that expression):

* a constant disturbance acceleration d [m/s^2, up], added to the input:  u -> u + d;
* process noise: continuous white acceleration noise of spectral density q [m^2/s^3], exactly
  discretised (Bar-Shalom's CWNA model): w_k ~ N(0, q [[dt^3/3, dt^2/2], [dt^2/2, dt]]). Its
  statistics do not depend on the step length, unlike a per-step acceleration sigma; the same
  Q is ``filterpy.common.Q_continuous_white_noise(2, dt, q)``, so an estimator can match it;
* measurement noise: independent Gaussian errors on the reported altitude [m] and velocity [m/s].

Process and measurement noise come from two independent streams spawned from one seed
(``numpy.random.SeedSequence``), so the process realisation does not depend on how often the
vehicle is measured (the telemetry rate).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from arbiter.flipteam.quadrotor import HOLD_KD, HOLD_KP, double_integrator, hold_acceleration, process_noise

__all__ = [
    "transition_matrices",
    "process_noise_covariance",
    "AltitudeDynamics",
    "HoldController",
    "check_acceleration",
    "validate_accel_limit",
]


def transition_matrices(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """E (2x2) and B (2x1) of the exact zero-order-hold discretisation, the paper's eq. (26)
    (``arbiter.flipteam.quadrotor.double_integrator``, checked: dt must be positive)."""
    if not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")
    return double_integrator(dt)


def process_noise_covariance(dt: float, q: float) -> np.ndarray:
    """Covariance of the exactly discretised continuous white acceleration noise (CWNA).

    Q(dt) = q [[dt^3/3, dt^2/2], [dt^2/2, dt]], q the spectral density [m^2/s^3].
    """
    if not (math.isfinite(q) and q >= 0.0):
        raise ValueError(f"process noise spectral density must be >= 0, got {q!r}")
    return process_noise(dt, q)


def check_acceleration(u: float, limit: float) -> str | None:
    """Validate an acceleration setpoint: None if acceptable, else the reason for refusing it.

    Reasons: ``"non_finite"`` (NaN or +-Inf) and ``"over_limit"`` (|u| > limit).
    """
    if not math.isfinite(u):
        return "non_finite"
    if abs(u) > limit:
        return "over_limit"
    return None


def validate_accel_limit(limit: float) -> float:
    """The acceleration limit [m/s^2] as a float, or ValueError if it is not positive and finite."""
    limit = float(limit)
    if not (math.isfinite(limit) and limit > 0.0):
        raise ValueError(f"acceleration limit must be a positive finite number, got {limit!r}")
    return limit


class AltitudeDynamics:
    """The double integrator of eq. (26) with seeded noise and a constant disturbance.

    Attributes use the paper's symbols: ``dt``, ``E``, ``B`` (for the nominal step ``dt``),
    ``x`` (the true state, a copy is returned), ``q`` (process noise spectral density),
    ``sigma`` (measurement noise standard deviations, altitude and velocity), ``d`` (disturbance).
    """

    def __init__(
        self,
        dt: float,
        x0=(0.0, 0.0),
        *,
        process_noise: float = 0.0,
        measurement_noise=(0.0, 0.0),
        disturbance: float = 0.0,
        seed: int | None = None,
    ) -> None:
        self.E, self.B = transition_matrices(dt)
        self.dt = float(dt)
        self.q = float(process_noise)
        process_noise_covariance(self.dt, self.q)  # validates q
        sigma = np.asarray(measurement_noise, dtype=float).reshape(2)
        if not (np.all(np.isfinite(sigma)) and np.all(sigma >= 0.0)):
            raise ValueError(f"measurement noise must be two numbers >= 0, got {measurement_noise!r}")
        self.sigma = sigma
        self._measurement_noisy = bool(np.any(sigma > 0.0))
        # Cholesky factor of the nominal step's process-noise covariance, once (every step's but
        # an irregular one's)
        self._L = np.linalg.cholesky(process_noise_covariance(self.dt, self.q)) if self.q > 0.0 else None
        if not math.isfinite(disturbance):
            raise ValueError(f"disturbance must be finite, got {disturbance!r}")
        self.d = float(disturbance)
        self._x = self._as_state(x0)
        self.reseed(seed)

    @staticmethod
    def _as_state(x) -> np.ndarray:
        x = np.array(x, dtype=float).reshape(2)
        if not np.all(np.isfinite(x)):
            raise ValueError(f"state must be finite, got {x!r}")
        return x

    @property
    def x(self) -> np.ndarray:
        """The true state (altitude [m, up], vertical velocity [m/s, up]), a copy."""
        return self._x.copy()

    def reseed(self, seed: int | None) -> None:
        """Restart both noise streams from ``seed`` (None: fresh OS entropy)."""
        process_seq, measurement_seq = np.random.SeedSequence(seed).spawn(2)
        self._process_rng = np.random.default_rng(process_seq)
        self._measurement_rng = np.random.default_rng(measurement_seq)

    def reset(self, x0, seed: int | None = None, *, reseed: bool = True) -> None:
        """Set the state to ``x0``; restart the noise streams from ``seed`` unless reseed=False."""
        self._x = self._as_state(x0)
        if reseed:
            self.reseed(seed)

    def step(self, u: float, dt: float | None = None) -> np.ndarray:
        """Advance one zero-order-hold step of length dt (default the nominal dt); return x.

        Noise-free and undisturbed this is exactly ``E @ x + B[:, 0] * u`` (eq. (26)).
        """
        if dt is None or dt == self.dt:
            E, B = self.E, self.B
            step = self.dt
        else:
            E, B = transition_matrices(dt)
            step = float(dt)
        a = float(u) + self.d if self.d != 0.0 else float(u)
        x = E @ self._x + B[:, 0] * a
        if self.q > 0.0:
            # Cholesky of the 2x2 CWNA covariance; PD for dt > 0 and q > 0.
            L = self._L if step == self.dt else np.linalg.cholesky(process_noise_covariance(step, self.q))
            x = x + L @ self._process_rng.standard_normal(2)
        self._x = x
        return x.copy()

    def measure(self) -> np.ndarray:
        """A measurement of the state: (altitude, velocity) plus the measurement noise."""
        y = self._x.copy()
        if self._measurement_noisy:
            y = y + self.sigma * self._measurement_rng.standard_normal(2)
        return y


@dataclass(frozen=True)
class HoldController:
    """The vehicle's own altitude hold, used by the failsafe: PD to (h_ref, 0), saturated.

    u = -kp (h - h_ref) - kd v, clipped to [-limit, limit]. The default gains are the project's
    one hold (``arbiter.flipteam.quadrotor.HOLD_KP``, ``HOLD_KD``: kp = 1 s^-2, kd = 2 s^-1, both
    continuous-time poles at -1 rad/s, critically damped, no overshoot from rest); the discrete
    closed loop E + B K is stable for every dt < 1 s with these gains (checked numerically).
    """

    kp: float = HOLD_KP
    kd: float = HOLD_KD
    limit: float = 20.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.kp) and self.kp > 0 and math.isfinite(self.kd) and self.kd > 0):
            raise ValueError(f"hold gains must be positive and finite, got kp={self.kp!r}, kd={self.kd!r}")
        validate_accel_limit(self.limit)

    def __call__(self, x, h_ref: float) -> float:
        """Acceleration command [m/s^2, up] holding altitude h_ref [m] at zero velocity."""
        h, v = float(x[0]), float(x[1])
        u = hold_acceleration(h - h_ref, v, self.kp, self.kd)
        return min(self.limit, max(-self.limit, u))
