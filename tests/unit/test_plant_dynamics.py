"""Unit tests of plant_sim.dynamics: eq. (26) exactly, seeded noise, the hold controller."""

import math

import numpy as np
import pytest

from plant_sim.dynamics import (AltitudeDynamics, HoldController, check_acceleration,
                                process_noise_covariance, transition_matrices, validate_accel_limit)


def test_transition_matrices_are_eq_26_and_the_scenario():
    E, B = transition_matrices(0.1)
    np.testing.assert_array_equal(E, [[1.0, 0.1], [0.0, 1.0]])
    np.testing.assert_allclose(B, [[0.005], [0.1]], rtol=0, atol=1e-18)
    for bad in (0.0, -0.1, math.nan, math.inf):
        with pytest.raises(ValueError):
            transition_matrices(bad)


@pytest.mark.parametrize("dt", [0.1, 0.02, 0.37])
def test_noise_free_step_is_E_x_plus_B_u_bit_for_bit(dt):
    rng = np.random.default_rng(1)
    E, B = transition_matrices(dt)
    x_ref = np.array([11.0, 1.0])
    plant = AltitudeDynamics(dt, x_ref)
    for u in rng.normal(0.0, 5.0, 200):
        x_ref = E @ x_ref + B @ np.array([u])  # the reference the offline evaluation uses
        x = plant.step(u)
        assert np.array_equal(x, x_ref), (x, x_ref)
    assert np.array_equal(plant.measure(), plant.x)  # measurement noise off: exact


def test_variable_step_is_the_same_continuous_system():
    # eq. (26) is exact for any dt under a zero-order hold: 5 steps of 0.02 s == 1 step of 0.1 s
    a = AltitudeDynamics(0.1, (1.0, -2.0))
    b = AltitudeDynamics(0.1, (1.0, -2.0))
    a.step(3.0)
    for _ in range(5):
        b.step(3.0, dt=0.02)
    np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-14)


def test_disturbance_adds_to_the_input():
    a = AltitudeDynamics(0.1, (0.0, 0.0), disturbance=-0.5)
    b = AltitudeDynamics(0.1, (0.0, 0.0))
    for u in (1.0, 2.0, -3.0):
        a.step(u)
        b.step(u - 0.5)
    assert np.array_equal(a.x, b.x)


def test_noise_is_seeded_and_reproducible():
    def run(seed):
        p = AltitudeDynamics(0.1, (10.0, 0.0), process_noise=0.2, measurement_noise=(0.05, 0.1), seed=seed)
        out = []
        for _ in range(50):
            p.step(0.3)
            out.append(np.concatenate([p.x, p.measure()]))
        return np.array(out)

    np.testing.assert_array_equal(run(7), run(7))
    assert not np.array_equal(run(7), run(8))


def test_process_realisation_does_not_depend_on_measurement_rate():
    a = AltitudeDynamics(0.1, (0.0, 0.0), process_noise=1.0, measurement_noise=(1.0, 1.0), seed=3)
    b = AltitudeDynamics(0.1, (0.0, 0.0), process_noise=1.0, measurement_noise=(1.0, 1.0), seed=3)
    for _ in range(20):
        a.step(0.0)
        b.step(0.0)
        for _ in range(5):
            b.measure()
    assert np.array_equal(a.x, b.x)


def test_reset_reseeds_or_keeps_the_streams():
    p = AltitudeDynamics(0.1, (0.0, 0.0), process_noise=1.0, seed=5)
    first = [p.step(0.0) for _ in range(3)]
    p.reset((0.0, 0.0), seed=5)
    again = [p.step(0.0) for _ in range(3)]
    np.testing.assert_array_equal(first, again)
    p.reset((0.0, 0.0), reseed=False)
    assert not np.array_equal(p.step(0.0), first[0])


def test_process_noise_has_the_cwna_covariance():
    dt, q, n = 0.1, 2.0, 40000
    p = AltitudeDynamics(dt, (0.0, 0.0), process_noise=q, seed=11)
    w = np.empty((n, 2))
    for i in range(n):
        p.reset((0.0, 0.0), reseed=False)
        w[i] = p.step(0.0)
    Q = process_noise_covariance(dt, q)
    np.testing.assert_allclose(np.cov(w.T), Q, rtol=0.05, atol=1e-6)
    assert np.all(np.abs(w.mean(axis=0)) < 4 * np.sqrt(np.diag(Q) / n))


def test_measurement_noise_std():
    p = AltitudeDynamics(0.1, (10.0, 1.0), measurement_noise=(0.5, 0.2), seed=2)
    y = np.array([p.measure() for _ in range(20000)])
    np.testing.assert_allclose(y.mean(axis=0), [10.0, 1.0], atol=0.02)
    np.testing.assert_allclose(y.std(axis=0), [0.5, 0.2], rtol=0.03)


def test_invalid_parameters_are_refused():
    with pytest.raises(ValueError):
        AltitudeDynamics(0.1, (math.nan, 0.0))
    with pytest.raises(ValueError):
        AltitudeDynamics(0.1, process_noise=-1.0)
    with pytest.raises(ValueError):
        AltitudeDynamics(0.1, measurement_noise=(0.1, -0.1))
    with pytest.raises(ValueError):
        AltitudeDynamics(0.1, disturbance=math.inf)


@pytest.mark.parametrize("x0", [(12.0, 1.0), (3.0, -4.0), (10.0, 0.0), (-50.0, 30.0)])
@pytest.mark.parametrize("dt", [0.1, 0.02])
def test_hold_controller_converges_to_the_hold_altitude(x0, dt):
    hold = HoldController(limit=20.0)
    p = AltitudeDynamics(dt, x0)
    for _ in range(int(round(20.0 / dt))):
        u = hold(p.x, 10.0)
        assert abs(u) <= 20.0
        p.step(u)
    np.testing.assert_allclose(p.x, [10.0, 0.0], atol=1e-3)


def test_hold_controller_saturates_and_validates():
    hold = HoldController(limit=2.0)
    assert hold((1000.0, 0.0), 0.0) == -2.0
    assert hold((-1000.0, 0.0), 0.0) == 2.0
    assert HoldController()((10.0, 0.0), 10.0) == 0.0
    with pytest.raises(ValueError):
        HoldController(kp=-1.0)
    with pytest.raises(ValueError):
        HoldController(limit=0.0)


def test_acceleration_checks():
    assert check_acceleration(0.0, 20.0) is None
    assert check_acceleration(-20.0, 20.0) is None
    assert check_acceleration(20.0001, 20.0) == "over_limit"
    assert check_acceleration(math.nan, 20.0) == "non_finite"
    assert check_acceleration(-math.inf, 20.0) == "non_finite"
    assert validate_accel_limit(5) == 5.0
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError):
            validate_accel_limit(bad)
