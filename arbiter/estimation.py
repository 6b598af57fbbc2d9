"""State estimation for the live vehicle: a filterpy Kalman filter on the double integrator.

The vehicle is the paper's 1-D quadrotor (eq. 26): state (altitude h [m, up], vertical velocity
v [m/s, up]), input u the vertical acceleration [m/s^2, up], held constant between samples. The
filter runs in the task's coordinates, x = (h - h_target, v), the x of the team model, so its
estimate is the x_hat the policy decides on.

Each telemetry sample is one ``step(tau, u, altitude, velocity)``: predict over the sample gap
tau with the exactly discretised model F(tau), B(tau) and the input the vehicle flew (the last
forwarded setpoint), then update with the measured (h, v). Process noise is continuous white
acceleration noise of spectral density q (filterpy's ``Q_continuous_white_noise``, the model of
plant_sim's process noise), so the filter is right for any sample rate. Pure: no I/O, no clock.
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter


def double_integrator(tau: float) -> tuple[np.ndarray, np.ndarray]:
    """F and B of eq. 26 for a step of tau seconds (zero-order hold)."""
    return np.array([[1.0, tau], [0.0, 1.0]]), np.array([[tau * tau / 2.0], [tau]])


def _inv2(S: np.ndarray) -> np.ndarray:
    """The inverse of a 2x2 matrix in closed form (S = H P H' + R is symmetric positive definite)."""
    a, b, c, d = S[0, 0], S[0, 1], S[1, 0], S[1, 1]
    det = a * d - b * c
    return np.array([[d, -b], [-c, a]]) / det


class AltitudeEstimator:
    """x_hat = (altitude error, vertical velocity) from altitude and velocity telemetry.

    ``sigma``: measurement standard deviations (altitude [m], velocity [m/s]); ``q``: process
    noise spectral density [m^2/s^3]. The first sample after :meth:`restart` initialises the
    estimate to the measurement with covariance R (no prior belief about a new episode)."""

    def __init__(self, target_altitude: float, sigma=(0.01, 0.01), q: float = 1e-3):
        if not all(math.isfinite(s) and s > 0 for s in sigma):
            raise ValueError(f"measurement sigma must be positive, got {sigma!r}")
        if not (math.isfinite(q) and q >= 0):
            raise ValueError(f"process noise q must be >= 0, got {q!r}")
        self.target = float(target_altitude)
        self.q = float(q)
        self.kf = KalmanFilter(dim_x=2, dim_z=2, dim_u=1)
        self.kf.H = np.eye(2)
        self.kf.inv = _inv2  # filterpy's documented hook; numpy's general inverse was a third of update()
        self.kf.R = np.diag(np.square(np.asarray(sigma, dtype=float)))
        self.initialised = False
        self._cache: dict[float, tuple] = {}

    def restart(self, target_altitude: float | None = None) -> None:
        """Forget the estimate (a new episode after a reset, or a restarted vehicle)."""
        if target_altitude is not None:
            self.target = float(target_altitude)
        self.initialised = False

    def step(self, tau: float, u: float, altitude: float, velocity: float) -> np.ndarray:
        """Predict over tau seconds under input u, update with (altitude, velocity); x_hat."""
        z = np.array([altitude - self.target, velocity])
        kf = self.kf
        if not self.initialised:
            kf.x = z.reshape(2, 1)
            kf.P = kf.R.copy()
            self.initialised = True
            return self.x_hat
        if tau > 0:
            F, B, Q = self._discretised(tau)
            kf.predict(u=np.array([[u]]), B=B, F=F, Q=Q)
        kf.update(z)
        return self.x_hat

    def _discretised(self, tau: float):
        """F, B, Q for a gap of tau s; cached, as the gaps repeat (dt, or the telemetry period)."""
        cached = self._cache.get(tau)
        if cached is None:
            F, B = double_integrator(tau)
            Q = Q_continuous_white_noise(2, tau, self.q) if self.q > 0 else np.zeros((2, 2))
            cached = self._cache[tau] = (F, B, Q)
            if len(self._cache) > 64:  # irregular gaps (realtime jitter): keep the cache small
                self._cache.pop(next(iter(self._cache)))
        return cached

    @property
    def x_hat(self) -> np.ndarray:
        return self.kf.x[:, 0].copy()

    @property
    def P(self) -> np.ndarray:
        return self.kf.P.copy()
