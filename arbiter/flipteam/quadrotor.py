"""The paper's 1-D quadrotor (Sec. V), written once for the vehicle simulator, the arbiter's
estimator and its hold: eq. 26 for any step length, its process noise, and the altitude hold.

State x = (altitude [m, up], vertical velocity [m/s, up]) (the team model's x is the altitude
*error*), input u the vertical acceleration [m/s^2, up], held constant over a step (zero-order
hold). The scenario file (quadrotor-altitude.toml) holds E and B of eq. 26 at its dt; the
functions here give them for any tau, since telemetry gaps are not always dt.
"""

from __future__ import annotations

import numpy as np

#: Gains of the hold setpoint u = -(kp e + kd v) on altitude error e and velocity v: kp = 1 s^-2,
#: kd = 2 s^-1 place both continuous-time poles at -1 rad/s (critically damped, no overshoot from
#: rest). The vehicle's failsafe hold (plant_sim.dynamics.HoldController) and the arbiter's hold
#: when no controller is usable both use them.
HOLD_KP, HOLD_KD = 1.0, 2.0


def double_integrator(tau: float) -> tuple[np.ndarray, np.ndarray]:
    """E (2x2) and B (2x1) of eq. 26 for a step of tau seconds: the exact zero-order-hold
    discretisation of the double integrator, ``E = [[1, tau], [0, 1]]``, ``B = [[tau^2/2], [tau]]``."""
    return np.array([[1.0, tau], [0.0, 1.0]]), np.array([[tau * tau / 2.0], [tau]])


def process_noise(tau: float, q: float) -> np.ndarray:
    """Covariance over tau seconds of continuous white acceleration noise of spectral density q
    [m^2/s^3], exactly discretised (Bar-Shalom's CWNA): ``q [[tau^3/3, tau^2/2], [tau^2/2, tau]]``
    (= ``filterpy.common.Q_continuous_white_noise(2, tau, q)``)."""
    return q * np.array([[tau**3 / 3.0, tau**2 / 2.0], [tau**2 / 2.0, tau]])


def hold_acceleration(error: float, velocity: float, kp: float = HOLD_KP, kd: float = HOLD_KD) -> float:
    """The hold setpoint ``-(kp e + kd v)`` [m/s^2, up] toward zero altitude error at rest."""
    return -(kp * error + kd * velocity)
