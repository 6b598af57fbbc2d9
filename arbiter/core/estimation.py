"""State estimation for the live vehicle: a Kalman filter on the double integrator, held to filterpy's.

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
computed once and kept in a :class:`CovarianceChain` shared by every estimator of the same noise
model (a fleet's vehicles, every episode): :func:`covariance_chain`, a process-wide memo
(``functools.lru_cache``) of the noise model, the one cache of this module. A sample then costs
only the mean update x = F x + B u, x += K (z - x) in floats. The chain reaches a fixed point
(P' = P bit for bit, after ~830 samples at 50 Hz), so the cache stays small; it is bounded anyway
(cleared when full, which only costs recomputing).

The transition is filterpy's ``KalmanFilter.predict`` then ``update`` (Joseph form), written out
for the 2x2 case in Python floats, each product and sum in a fixed order: numpy's matrix products
go to BLAS, whose kernels differ between CPUs and builds in the last bits (FMA, SIMD order), and
a recording made on one machine then did not replay on another. filterpy is the reference: the
tests hold this chain to a filterpy ``KalmanFilter`` stepped in full on the same samples
(tests/unit/test_estimation.py).
"""

from __future__ import annotations

import functools
import math

import numpy as np

from ..flipteam.quadrotor import double_integrator

__all__ = ["AltitudeEstimator", "CovarianceChain", "covariance_chain", "double_integrator"]


def _mul(X, Y):
    """The 2x2 product X Y, each entry ``X_i0 Y_0j + X_i1 Y_1j`` (two products, one sum)."""
    return ((X[0][0] * Y[0][0] + X[0][1] * Y[1][0], X[0][0] * Y[0][1] + X[0][1] * Y[1][1]),
            (X[1][0] * Y[0][0] + X[1][1] * Y[1][0], X[1][0] * Y[0][1] + X[1][1] * Y[1][1]))


def _add(X, Y):
    return ((X[0][0] + Y[0][0], X[0][1] + Y[0][1]), (X[1][0] + Y[1][0], X[1][1] + Y[1][1]))


def _t(X):
    return ((X[0][0], X[1][0]), (X[0][1], X[1][1]))


def predict(P, tau: float, q: float):
    """The prior over tau (filterpy's ``predict``), in floats: ``(P-, F, B)`` with ``P- = F P F' + Q``,
    F, B of eq. 26 and Q the continuous white acceleration noise ``q [[tau^3/3, tau^2/2], [tau^2/2, tau]]``
    (filterpy's ``Q_continuous_white_noise``; powers as products: ``**`` is the C library's pow, not
    the same on every platform). tau = 0 leaves P as it is."""
    F = ((1.0, tau), (0.0, 1.0))
    B = (tau * tau / 2.0, tau)
    if tau > 0:
        t2 = tau * tau
        Q = ((q * (t2 * tau / 3.0), q * (t2 / 2.0)), (q * (t2 / 2.0), q * tau))
        P = _add(_mul(_mul(F, P), _t(F)), Q)
    return P, F, B


def transition(P, tau: float, R, q: float):
    """One predict-update of the covariance (:func:`predict`, then filterpy's ``update`` with H = I),
    in floats: ``(P', F, B, K)``; update: ``S = P- + R``, ``K = P- S^-1``, and the Joseph form
    ``P' = (I - K) P- (I - K)' + K R K'``."""
    P, F, B = predict(P, tau, q)
    S = _add(P, R)
    det = S[0][0] * S[1][1] - S[0][1] * S[1][0]
    SI = ((S[1][1] / det, -S[0][1] / det), (-S[1][0] / det, S[0][0] / det))
    K = _mul(P, SI)
    I_K = ((1.0 - K[0][0], -K[0][1]), (-K[1][0], 1.0 - K[1][1]))
    P = _add(_mul(_mul(I_K, P), _t(I_K)), _mul(_mul(K, R), _t(K)))
    return P, F, B, K


class CovarianceChain:
    """The transitions (P, tau) -> (P', F, B, K) of :func:`transition`, each computed once. A
    covariance is named by its bytes (``P.tobytes()``), so an estimator's name for its P stays
    valid when the cache is cleared. Deterministic: a memo of a pure function."""

    MAX_TRANSITIONS = 4096  # then cleared (irregular gaps), and filled again as they come

    def __init__(self, R: np.ndarray, q: float):
        self.R, self.q = R, q
        self._R = tuple(tuple(row) for row in R.tolist())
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
            P1, F, B, K = transition(self.matrix(P).tolist(), tau, self._R, self.q)
            step = self._next[(P, tau)] = (np.array(P1).tobytes(), F, B, K)
            self.computed += 1
        return step

    def prediction(self, P: bytes, tau: float) -> tuple:
        """``(P-, F, B)``: predict over tau > 0 from P, no update (a step's grid time between two samples)."""
        step = self._next.get((P, -tau))  # -tau: keys of their own beside the transitions' (tau >= 0)
        if step is None:
            if len(self._next) >= self.MAX_TRANSITIONS:
                self._next.clear()
            P1, F, B = predict(self.matrix(P).tolist(), tau, self.q)
            step = self._next[(P, -tau)] = (np.array(P1).tobytes(), F, B)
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
        # the entries unpacked once (every sample of a fleet comes here: indexing each entry twice
        # cost ~40 bytecodes a sample); the same products and sums in the same order
        (k00, k01), (k10, k11) = K
        x0, x1 = self._x
        if tau > 0:  # prior mean: F x + B u (eq. 26)
            (f00, f01), (f10, f11) = F
            b0, b1 = B
            x0, x1 = f00 * x0 + f01 * x1 + b0 * u, f10 * x0 + f11 * x1 + b1 * u
        y0, y1 = z0 - x0, z1 - x1  # innovation (H = I)
        self._x = (x0 + k00 * y0 + k01 * y1, x1 + k10 * y0 + k11 * y1)
        return np.array(self._x)  # x_hat

    def take(self, ms: int, u: float, altitude: float, velocity: float) -> np.ndarray:
        """:meth:`step` on a sample stamped ``ms`` (the vehicle's boot time): tau is the gap to the
        last sample taken (kept across :meth:`restart`, where the first sample ignores it)."""
        tau = 0.0 if self.last_ms is None else (ms - self.last_ms) / 1000.0
        self.last_ms = ms
        return self.step(tau, u, altitude, velocity)

    def predict_to(self, ms: int, u: float) -> np.ndarray:
        """The estimate at boot time ``ms`` (a step's grid time t_k, after the last sample taken and
        before the next): predicted over the gap under the input u the vehicle flies (eq. 26), no
        update; the next :meth:`take` goes on from ``ms``. x_hat."""
        tau = (ms - self.last_ms) / 1000.0
        if tau > 0:
            self._P, F, B = self.chain.prediction(self._P, tau)
            x0, x1 = self._x
            self._x = (F[0][0] * x0 + F[0][1] * x1 + B[0] * u, F[1][0] * x0 + F[1][1] * x1 + B[1] * u)
            self.last_ms = ms
        return self.x_hat

    @property
    def x_hat(self) -> np.ndarray:
        return np.array(self._x)

    @property
    def P(self) -> np.ndarray:
        return self.chain.matrix(self._P)
