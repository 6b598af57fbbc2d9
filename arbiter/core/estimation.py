"""State estimation for the live vehicle: a filterpy Kalman filter on the double integrator.

The vehicle is the paper's 1-D quadrotor (eq. 26): state (altitude h [m, up], vertical velocity
v [m/s, up]), input u the vertical acceleration [m/s^2, up], held constant between samples. The
filter runs in the task's coordinates, x = (h - h_target, v), the x of the team model, so its
estimate is the x_hat the policy decides on.

Each telemetry sample is one ``step(tau, u, altitude, velocity)``: predict over the sample gap
tau with the exactly discretised model F(tau), B(tau) and the input the vehicle flew (the last
forwarded setpoint), then update with the measured (h, v). Process noise is continuous white
acceleration noise of spectral density q, so the filter is right for any sample rate. F, B and Q
are :mod:`arbiter.flipteam.quadrotor`'s, the same definitions plant_sim's vehicle flies. Pure: no
I/O, no clock.

The covariance of a linear filter does not depend on the measurements: from P = R after a
restart, the gaps tau alone fix every later P and gain K. So each (covariance, tau) transition is
computed once, by filterpy's ``predict``/``update`` (Joseph form), and kept in a
:class:`CovarianceChain` shared by every estimator of the same noise model (a fleet's vehicles,
every episode): :func:`covariance_chain`, a process-wide memo (``functools.lru_cache``) of the
noise model, the one cache of this module. A sample then costs only the mean update
x = F x + B u, x += K (z - x) in floats. The chain reaches filterpy's own fixed point bit for bit
(after ~830 samples at 50 Hz), so the cache stays small; it is bounded anyway (cleared when full,
which only costs recomputing). Same numbers as a KalmanFilter stepped in full, to rounding
(tests/unit/test_estimation.py).
"""

from __future__ import annotations

import functools
import math

import numpy as np
from filterpy.kalman import KalmanFilter

from ..flipteam.quadrotor import double_integrator, process_noise

__all__ = ["AltitudeEstimator", "CovarianceChain", "covariance_chain", "double_integrator"]


def _inv2(S: np.ndarray) -> np.ndarray:
    """The inverse of a 2x2 matrix in closed form (S = H P H' + R is symmetric positive definite)."""
    a, b, c, d = S[0, 0], S[0, 1], S[1, 0], S[1, 1]
    det = a * d - b * c
    return np.array([[d, -b], [-c, a]]) / det


class CovarianceChain:
    """The transitions (P, tau) -> (P', F, B, K), each computed once with a filterpy KalmanFilter.
    A covariance is named by its bytes (``P.tobytes()``), so an estimator's name for its P stays
    valid when the cache is cleared. Deterministic: a memo of a pure function."""

    MAX_TRANSITIONS = 4096  # then cleared (irregular gaps), and filled again as they come

    def __init__(self, R: np.ndarray, q: float):
        self.R, self.q = R, q
        self.kf = KalmanFilter(dim_x=2, dim_z=2, dim_u=1)
        self.kf.H = np.eye(2)
        self.kf.R = R
        self.kf.inv = _inv2  # filterpy's documented hook; numpy's general inverse was a third of update()
        self.start = R.tobytes()  # P after a restart
        self._next: dict[tuple[bytes, float], tuple] = {}
        self.computed = 0  # transitions computed (misses), for the tests

    @staticmethod
    def matrix(P: bytes) -> np.ndarray:
        return np.frombuffer(P).reshape(2, 2).copy()

    def transition(self, P: bytes, tau: float) -> tuple:
        """``(P', F, B, K)``: predict over tau from P, then update; P' is the new covariance."""
        step = self._next.get((P, tau))
        if step is None:
            if len(self._next) >= self.MAX_TRANSITIONS:
                self._next.clear()
            kf = self.kf
            kf.x, kf.P = np.zeros((2, 1)), self.matrix(P)
            F, B = double_integrator(tau)
            if tau > 0:
                Q = process_noise(tau, self.q) if self.q > 0 else np.zeros((2, 2))
                kf.predict(u=np.zeros((1, 1)), B=B, F=F, Q=Q)
            kf.update(np.zeros(2))
            step = self._next[(P, tau)] = (kf.P.tobytes(), F.tolist(), B[:, 0].tolist(), kf.K.tolist())
            self.computed += 1
        return step

    def __len__(self) -> int:
        return len(self._next)


@functools.lru_cache(maxsize=None)
def _chain_of(sigma: tuple[float, ...], q: float) -> CovarianceChain:
    return CovarianceChain(np.diag(np.square(np.asarray(sigma))), q)


def covariance_chain(sigma, q: float) -> CovarianceChain:
    """The chain of the noise model (measurement sigmas, q), one per model for the process."""
    return _chain_of(tuple(float(s) for s in sigma), float(q))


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
        self.chain = covariance_chain(sigma, q)
        self.initialised = False
        self.last_ms: int | None = None  # time_boot_ms of the last sample taken (see take)
        self._x = (0.0, 0.0)
        self._P = self.chain.start  # the covariance, named by its bytes

    def restart(self, target_altitude: float | None = None) -> None:
        """Forget the estimate (a new episode after a reset, or a restarted vehicle)."""
        if target_altitude is not None:
            self.target = float(target_altitude)
        self.initialised = False

    def step(self, tau: float, u: float, altitude: float, velocity: float) -> np.ndarray:
        """Predict over tau seconds under input u, update with (altitude, velocity); x_hat."""
        z0, z1 = altitude - self.target, float(velocity)
        if not self.initialised:
            self._x, self._P = (z0, z1), self.chain.start
            self.initialised = True
            return self.x_hat
        self._P, F, B, K = self.chain.transition(self._P, tau)
        x0, x1 = self._x
        if tau > 0:  # prior mean: F x + B u (eq. 26)
            x0, x1 = F[0][0] * x0 + F[0][1] * x1 + B[0] * u, F[1][0] * x0 + F[1][1] * x1 + B[1] * u
        y0, y1 = z0 - x0, z1 - x1  # innovation (H = I)
        self._x = (x0 + K[0][0] * y0 + K[0][1] * y1, x1 + K[1][0] * y0 + K[1][1] * y1)
        return self.x_hat

    def take(self, ms: int, u: float, altitude: float, velocity: float) -> np.ndarray:
        """:meth:`step` on a sample stamped ``ms`` (the vehicle's boot time): tau is the gap to the
        last sample taken (kept across :meth:`restart`, where the first sample ignores it)."""
        tau = 0.0 if self.last_ms is None else (ms - self.last_ms) / 1000.0
        self.last_ms = ms
        return self.step(tau, u, altitude, velocity)

    @property
    def x_hat(self) -> np.ndarray:
        return np.array(self._x)

    @property
    def P(self) -> np.ndarray:
        return self.chain.matrix(self._P)
