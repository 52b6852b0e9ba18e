"""The model-based observer (controller/observer.py) against hand values and MuJoCo."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from controller.gains_file import load_gains
from controller.hierarchical_law import body_torque_from_u_mu, force_from_thrust_and_attitude
from controller.observer import (
    FilteredDifferentiatorEstimator,
    ModelObserver,
    generalized_input,
    make_estimator,
    observer_gains,
)
from plant.disturbances import DisturbanceConfig
from plant.physics import MeasurementNoise, Plant
from tests.support.states import random_state

DT = 0.005


@pytest.mark.parametrize("omega", [5.0, 20.0, 60.0])
def test_gains_place_a_triple_pole_at_exp_minus_omega_dt(omega):
    L = observer_gains(omega, DT)
    A = np.array([[1.0, DT, 0.5 * DT * DT], [0.0, 1.0, DT], [0.0, 0.0, 1.0]])
    E = (np.eye(3) - np.outer(L, [1.0, 0.0, 0.0])) @ A
    z = math.exp(-omega * DT)
    # the characteristic polynomial is (s - z)^3 (a triple root is ill-conditioned as eigenvalues)
    np.testing.assert_allclose(np.poly(E), np.poly([z, z, z]), atol=1e-12)
    # hand check: the error of a constant offset decays as z^k (the first column of E^k)
    steps = round(15.0 / (omega * DT))  # 15 time constants
    e = np.linalg.matrix_power(E, steps) @ np.array([1.0, 0.0, 0.0])
    assert np.all(np.abs(e) < 1e-2 * np.array([1.0, omega, omega * omega]))


def test_generalized_input_inverts_eq_34_and_eq_27():
    rng = np.random.default_rng(3)
    for _ in range(10):
        xi, _ = random_state(rng)
        f_z, mu_B, tau = rng.uniform(20, 80), rng.normal(size=3), rng.normal(size=6)
        u = generalized_input(xi, np.concatenate(([f_z], mu_B)), tau)
        np.testing.assert_allclose(
            u[0:3], force_from_thrust_and_attitude(f_z, *xi[3:6]), atol=1e-12
        )
        np.testing.assert_allclose(body_torque_from_u_mu(xi[3:6], u[3:6]), mu_B, atol=1e-12)
        np.testing.assert_array_equal(u[6:12], tau)


def _fly_open_loop(desc, robot, allocation, estimator, *, seconds, noise=None, seed=0):
    """Hover controls plus a joint-torque step, open loop; returns true and estimated rates."""
    plant = Plant(
        desc,
        disturbances=DisturbanceConfig(aerodynamic_enabled=False, joint_friction_enabled=False),
    )
    rng = np.random.default_rng(seed)
    std = noise.std_vector() if noise else np.zeros(12)
    hold = plant.applied_controls()
    forces, tau = hold[:8].copy(), hold[8:].copy()
    tau[1] += 0.05  # a shoulder torque step: the arm swings and the vehicle reacts
    xi0 = plant.xi()
    estimator.reset(xi0, generalized_input(xi0, allocation.wrench_from_forces(hold[:8]), hold[8:]))
    true, est = [], []
    for _ in range(round(seconds / DT)):
        xi_hat, xi_dot_hat = estimator.update(plant.xi() + rng.normal(size=12) * std)
        true.append(plant.xi_dot())
        est.append(np.array(xi_dot_hat))
        plant.set_controls(forces, tau)
        estimator.set_input(
            generalized_input(np.array(xi_hat), allocation.wrench_from_forces(forces), tau)
        )
        plant.step(5)
    return np.array(true), np.array(est)


def test_observer_rates_follow_mujoco_without_lag(desc, robot, allocation):
    obs = ModelObserver(robot, dt_s=DT, bandwidth_rad_s=20.0)
    filt = FilteredDifferentiatorEstimator(tau_s=0.03, dt_s=DT)
    true, est_obs = _fly_open_loop(desc, robot, allocation, obs, seconds=0.6)
    _, est_filt = _fly_open_loop(desc, robot, allocation, filt, seconds=0.6)
    err_obs = np.max(np.abs(est_obs - true)[20:])
    err_filt = np.max(np.abs(est_filt - true)[20:])
    # the prediction carries the known accelerations; what remains is mostly the
    # Coriolis term the model leaves out (measured 0.060 vs 0.65 rad/s on joint 5)
    assert err_obs < 0.2 * err_filt
    vehicle = slice(0, 6)
    assert np.max(np.abs(est_obs - true)[20:, vehicle]) < 1e-3


def test_observer_noise_is_far_below_the_paper_filter(desc, robot, allocation):
    noise = MeasurementNoise()
    obs = ModelObserver(robot, dt_s=DT, bandwidth_rad_s=20.0)
    filt = FilteredDifferentiatorEstimator(tau_s=0.03, dt_s=DT)
    true, est_obs = _fly_open_loop(desc, robot, allocation, obs, seconds=0.5, noise=noise)
    _, est_filt = _fly_open_loop(desc, robot, allocation, filt, seconds=0.5, noise=noise)
    n_obs = np.std((est_obs - true)[40:, 0:3])
    n_filt = np.std((est_filt - true)[40:, 0:3])
    assert n_filt > 0.02  # the paper's filter: about 3.2 cm/s from 1 mm (filters.py noise gain)
    assert n_obs < 0.35 * n_filt


def test_unmodelled_constant_acceleration_is_absorbed(robot):
    """A constant force the model does not know: the rate estimate converges to the truth."""
    obs = ModelObserver(robot, dt_s=DT, bandwidth_rad_s=20.0)
    xi0 = np.zeros(12)
    xi0[7], xi0[10] = 0.8, 0.8
    g = robot.gravity(xi0)
    obs.reset(xi0, g)  # the model believes it hovers: zero acceleration
    a_true = 0.5  # m/s^2 along x that the model does not know
    for k in range(1, 400):
        t = k * DT
        xi = xi0.copy()
        xi[0] = 0.5 * a_true * t * t
        _, xi_dot = obs.update(xi)
        obs.set_input(g)
    assert xi_dot[0] == pytest.approx(a_true * t, abs=1e-6)
    assert obs.unmodelled[0] == pytest.approx(a_true, abs=1e-6)


def test_non_finite_sample_is_skipped(robot):
    obs = ModelObserver(robot, dt_s=DT, bandwidth_rad_s=20.0)
    xi0 = np.zeros(12)
    obs.reset(xi0, robot.gravity(xi0))
    bad = np.full(12, np.nan)
    xi_hat, xi_dot_hat = obs.update(bad)
    assert np.all(np.isfinite(xi_hat)) and np.all(np.isfinite(xi_dot_hat))


def test_make_estimator_follows_the_config(robot):
    config = load_gains()
    paper = dataclasses.replace(config, estimator="first_order")
    assert isinstance(make_estimator(paper, robot), FilteredDifferentiatorEstimator)
    obs = make_estimator(dataclasses.replace(config, estimator="observer"), robot)
    assert isinstance(obs, ModelObserver)
    with pytest.raises(ValueError):
        ModelObserver(robot, dt_s=0.0, bandwidth_rad_s=1.0)


def test_reanchor_takes_the_pose_and_keeps_the_predicted_rates(robot):
    obs = ModelObserver(robot, dt_s=DT, bandwidth_rad_s=20.0)
    xi0 = robot.desc.initial_xi()
    obs.reset(xi0, robot.gravity(xi0) + np.r_[1.0, np.zeros(11)])  # 1 N along x: accelerating
    blind = np.full(12, math.nan)
    for _ in range(20):
        obs.update(blind)  # prediction only
    rates, unmodelled = obs.xi_dot.copy(), obs.unmodelled.copy()
    assert rates[0] > 0.0
    back = xi0 + 0.01
    obs.reanchor(back)
    assert np.array_equal(obs.xi, back)
    assert np.array_equal(obs.xi_dot, rates) and np.array_equal(obs.unmodelled, unmodelled)


def test_the_filter_reanchors_at_rest(robot):
    est = FilteredDifferentiatorEstimator(tau_s=0.03, dt_s=DT)
    xi0 = robot.desc.initial_xi()
    est.reset(xi0, np.zeros(12))
    est.update(xi0 + 0.01)
    est.reanchor(xi0 + 0.5)
    xi, xi_dot = est.update(xi0 + 0.5)
    assert np.array_equal(xi, xi0 + 0.5) and np.array_equal(xi_dot, np.zeros(12))


def test_what_each_estimator_reports(robot):
    # The observer reports its estimate, as the last update left it
    xi0 = robot.desc.initial_xi()
    obs = ModelObserver(robot, dt_s=DT, bandwidth_rad_s=20.0)
    obs.reset(xi0, robot.gravity(xi0) + np.r_[1.0, np.zeros(11)])  # accelerating along x
    xi_hat, xi_dot_hat = obs.update(xi0 + 1e-3)
    xi_rep, xi_dot_rep = obs.reported_state()
    assert np.array_equal(xi_rep, xi_hat) and np.array_equal(xi_dot_rep, xi_dot_hat)
    assert xi_dot_rep[0] > 0.0
    # The paper's filter reports the sample as is (NaN where missing) and no rates,
    # although its filtered rates (the law's input) are not zero
    filt = FilteredDifferentiatorEstimator(tau_s=0.03, dt_s=DT)
    filt.reset(xi0, np.zeros(12))
    _, rates = filt.update(xi0 + 0.01)
    assert np.all(rates[[0, 1, 2]] > 0.0)
    xi_rep, xi_dot_rep = filt.reported_state()
    assert np.array_equal(xi_rep, xi0 + 0.01) and np.array_equal(xi_dot_rep, np.zeros(12))
    blind = xi0.copy()
    blind[0:6] = math.nan
    filt.update(blind)
    assert np.array_equal(filt.reported_state()[0], blind, equal_nan=True)


def test_joint_bandwidth_sets_the_joint_columns_only(robot):
    """Issue 14: each joint's poles at exp(-omega_j dt), the vehicle's unchanged."""
    joint_bw = [40.0, 15.0, 15.0, 60.0, 60.0, 60.0]
    obs = ModelObserver(robot, dt_s=DT, bandwidth_rad_s=15.0, joint_bandwidth_rad_s=joint_bw)
    assert obs.gains.shape == (3, 12)
    for i in range(6):
        np.testing.assert_array_equal(obs.gains[:, i], observer_gains(15.0, DT))
        np.testing.assert_array_equal(obs.gains[:, 6 + i], observer_gains(joint_bw[i], DT))
    # One sample 1 mrad off on joint 1 and on x, from rest at the model's hover:
    xi0 = robot.desc.initial_xi()
    obs.reset(xi0, robot.gravity(xi0))
    xi = xi0.copy()
    xi[0] += 1e-3
    xi[6] += 1e-3
    _, xi_dot = obs.update(xi)
    # the rate corrections are L_1 times the innovation (the prediction from rest is xi0)
    assert xi_dot[0] == pytest.approx(observer_gains(15.0, DT)[1] * 1e-3, rel=1e-9)
    assert xi_dot[6] == pytest.approx(observer_gains(40.0, DT)[1] * 1e-3, rel=1e-9)
    default = ModelObserver(robot, dt_s=DT, bandwidth_rad_s=15.0)
    np.testing.assert_array_equal(
        default.gains, np.repeat(observer_gains(15.0, DT)[:, None], 12, 1)
    )
    with pytest.raises(ValueError):
        ModelObserver(robot, dt_s=DT, bandwidth_rad_s=15.0, joint_bandwidth_rad_s=[1.0] * 5 + [0.0])
