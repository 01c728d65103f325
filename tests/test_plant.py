"""The compiled true plant (kmpc.plant, native/rk45.c) against scipy's solve_ivp RK45, its reference."""
from dataclasses import replace

import numpy as np
import pytest

from kmpc import simulation
from kmpc.cases.pendulum import PENDULUM
from kmpc.plant import plant_hold, plant_hold_scipy, plant_step
from kmpc.systems import make_system

ATOL = 1e-9  # agreement asserted; on the CPU it was written for it is bitwise (python -m kmpc bench --part plant)


def pendulum_draws(system, rng, n):
    """States over a full turn and fast rates, torques over the whole range."""
    for _ in range(n):
        yield rng.uniform(-np.pi, np.pi, 2) * [1, 4], rng.uniform(system.u_min, system.u_max)


def quadrotor_draws(system, rng, n, moment_share):
    """Anywhere, moving and turning at any attitude; any thrust, moments up to ``moment_share`` of
    their bounds (the whole range spins the airframe up by hundreds of rad/s^2)."""
    for _ in range(n):
        x = system.hover_state(rng.uniform(-2, 2, 3))
        x[3:6], x[10:13] = rng.uniform(-2, 2, 3), rng.uniform(-3, 3, 3)
        q = rng.normal(size=4)
        x[6:10] = q / np.linalg.norm(q)
        u = rng.uniform(system.u_min, system.u_max) * np.r_[1.0, np.full(3, moment_share)]
        yield x, u


def assert_agrees(system, draws, samples):
    for x, u in draws:
        ours, ref = plant_hold(system, x, u, samples), plant_hold_scipy(system, x, u, samples)
        assert ours.shape == ref.shape == (samples, system.nx)
        assert np.max(np.abs(ours - ref)) <= ATOL, (x, u)


def test_pendulum_agrees_with_scipy():
    s = make_system("pendulum")
    assert_agrees(s, pendulum_draws(s, np.random.default_rng(0), 60), 1)


@pytest.mark.parametrize("samples, n, moment_share", [(10, 30, 1.0), (10, 30, 0.1), (200, 4, 0.1)])
def test_quadrotor_agrees_with_scipy(samples, n, moment_share):
    s = make_system("quadrotor")
    assert_agrees(s, quadrotor_draws(s, np.random.default_rng(samples + n), n, moment_share), samples)


def test_the_plant_follows_the_configured_true_parameters():
    """A sensitivity variant with another true mass gets its own compiled plant."""
    base = make_system("pendulum")
    heavy = make_system("pendulum", replace(PENDULUM, plant={**PENDULUM.plant, "m_true": 0.8}))
    x, u = np.array([0.3, -1.0]), np.array([2.0])
    assert np.max(np.abs(plant_hold(heavy, x, u, 5) - plant_hold_scipy(heavy, x, u, 5))) <= ATOL
    assert np.max(np.abs(plant_hold(heavy, x, u, 5) - plant_hold(base, x, u, 5))) > 1e-3


def test_step_hold_and_the_simulation_names():
    s = make_system("quadrotor")
    x, u = s.hover_state(), np.array([0.3, 1e-4, 0.0, -1e-4])
    assert np.array_equal(plant_step(s, x, u), plant_hold(s, x, u, 1)[-1])
    assert np.allclose(np.linalg.norm(plant_hold(s, x, u, 4)[:, 6:10], axis=1), 1, atol=1e-15)  # projected
    assert simulation.plant_step is plant_step and simulation.plant_hold is plant_hold


def test_bad_inputs_raise_clear_errors():
    s = make_system("pendulum")
    with pytest.raises(ValueError, match=r"expected x of shape \(2,\) and u of shape \(1,\)"):
        plant_hold(s, np.zeros(3), np.zeros(1), 1)
    with pytest.raises(ValueError, match="expected x of shape"):
        plant_step(s, np.zeros(2), np.zeros((1, 1)))
    with pytest.raises(ValueError, match="whole number of samples"):
        plant_hold(s, np.zeros(2), np.zeros(1), 0)
    with pytest.raises(ValueError, match="dt > 0"):
        plant_hold(s, np.zeros(2), np.zeros(1), 1, dt=-0.01)


def test_a_failing_integration_raises():
    """NaN and infinite inputs. Where scipy's step size turns NaN (its solve_ivp would loop for ever)
    the compiled plant stops; where scipy's steps shrink to nothing it fails as scipy does."""
    s = make_system("pendulum")
    with pytest.raises(RuntimeError, match=r"plant integration failed at x=\[0.1 0.2\], u=\[nan\]: a non-finite"):
        plant_step(s, np.array([0.1, 0.2]), np.array([np.nan]))
    with pytest.raises(RuntimeError, match="non-finite"):
        plant_step(s, np.array([np.nan, 0.0]), np.zeros(1))
    for u in (np.nan, np.inf):  # from rest the first step is finite and then shrinks
        with pytest.raises(RuntimeError, match="Required step size is less than spacing between numbers"):
            plant_step(s, np.zeros(2), np.array([u]))
