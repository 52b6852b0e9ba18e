"""The on-line payload estimate (controller/payload.py) against MuJoCo, hand values and its
own derivation; the observer that carries it (controller/observer.py)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from bridge import geometry as co
from controller.observer import ModelObserver
from controller.payload import (
    PayloadConfigError,
    PayloadEstimateGains,
    PayloadMassEstimator,
    payload_model,
    payload_regressor,
)
from plant.mjcf import Payload, load_model
from tests.support.states import random_state

STATES = [random_state(np.random.default_rng(300 + k)) for k in range(6)]
MASS_KG = 0.5
DT = 0.005


def _mujoco_at_rest(mj_model, xi):
    """M (12, 12) and the gravity force (12,) of MuJoCo in xi coordinates, at rest."""
    data = mujoco.MjData(mj_model)
    data.qpos[:] = co.mujoco_qpos_from_xi(xi)
    mujoco.mj_forward(mj_model, data)
    J = co.mujoco_velocity_map(xi)
    M = np.zeros((12, 12))
    mujoco.mj_fullM(mj_model, data, M)
    return J.T @ M @ J, J.T @ data.qfrc_bias


@pytest.fixture(scope="module")
def mj_pair(desc):
    return load_model(desc), load_model(desc, payload=Payload(MASS_KG))


@pytest.mark.parametrize(("xi", "xi_dot"), STATES)
def test_the_payload_model_is_mujoco_with_the_mass_minus_without(robot, mj_pair, xi, xi_dot):
    bare, loaded = mj_pair
    M0, g0 = _mujoco_at_rest(bare, xi)
    M1, g1 = _mujoco_at_rest(loaded, xi)
    dM, db = payload_model(robot.terms(xi, np.zeros(12)), MASS_KG)
    np.testing.assert_allclose(dM, M1 - M0, atol=1e-9)
    np.testing.assert_allclose(db, g1 - g0, atol=1e-9)  # at rest: its weight only
    assert np.abs(db[6:12]).max() > 0.1  # [N m] a load the joints feel


@pytest.mark.parametrize(("xi", "xi_dot"), STATES[:3])
def test_the_payload_drift_is_the_second_derivative_of_its_position(robot, xi, xi_dot):
    # Delta_b - weight = m J_p^T dJ_p dxi, and dJ_p dxi = d^2/ds^2 p_e(xi + s dxi) at s = 0.
    t = robot.terms(xi, xi_dot)
    _, db = payload_model(t, MASS_KG)
    _, weight = payload_model(robot.terms(xi, np.zeros(12)), MASS_KG)
    h = 1e-4
    p = [robot.end_effector_pose(xi + s * xi_dot)[0] for s in (-h, 0.0, h)]
    drift = (p[0] - 2 * p[1] + p[2]) / (h * h)
    np.testing.assert_allclose(db - weight, MASS_KG * t.J[0:3].T @ drift, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize(("xi", "xi_dot"), STATES[:3])
def test_the_model_error_is_the_mass_error_times_the_regressor(robot, xi, xi_dot):
    # (ii): a model carrying m_hat mispredicts the true robot carrying m by -(m - m_hat) y.
    t = robot.terms(xi, xi_dot)
    u = t.g + np.random.default_rng(1).normal(0.0, 2.0, 12)
    m, m_hat = 0.5, 0.2
    dM, db = payload_model(t, m)
    true_acc = np.linalg.solve(t.M + dM, u - t.g - db)
    dM_hat, db_hat = payload_model(t, m_hat)
    model_acc = np.linalg.solve(t.M + dM_hat, u - t.g - db_hat)
    y = payload_regressor(t, t.M + dM_hat, true_acc)
    np.testing.assert_allclose(true_acc - model_acc, -(m - m_hat) * y, rtol=1e-9, atol=1e-9)


def test_one_step_of_the_normalised_gradient_by_hand():
    est = PayloadMassEstimator(PayloadEstimateGains(rate_per_s=0.5, max_kg=2.0))
    est.mass_kg = 0.1
    y = np.array([0.0, 3.0, 0.0, 4.0, 0.0, 0.0])  # |y|^2 = 25
    w = -(0.3 - 0.1) * y  # the true mass 0.3 kg
    # dm = -k dt y.w / |y|^2 = 0.5 * 0.005 * 0.2 (epsilon 1e-6 against 25)
    assert est.update(y, w, DT) == pytest.approx(0.1 + 0.5 * DT * 0.2, rel=1e-6)
    est.mass_kg = 1.999
    assert est.update(y, -5.0 * y, DT) == 2.0  # clipped to the bound
    est.mass_kg = 0.0
    assert est.update(y, 5.0 * y, DT) == 0.0  # and to zero: no negative mass
    assert est.update(y, np.full(6, np.nan), DT) == 0.0  # a non-finite step is skipped
    assert est.update(np.zeros(6), np.ones(6), DT) == 0.0  # no excitation, no step
    est.reset()
    assert est.mass_kg == 0.0


@pytest.mark.parametrize(
    ("rate", "bound"), [(-0.1, 2.0), (float("nan"), 2.0), (0.5, 0.0), (0.5, float("inf"))]
)
def test_bad_estimate_gains_are_refused(rate, bound):
    with pytest.raises(PayloadConfigError, match="payload estimate"):
        PayloadEstimateGains(rate_per_s=rate, max_kg=bound)


def _fly_loaded_hover(robot, desc, observer, mass_kg, seconds):
    """The model itself carrying ``mass_kg``, held at its start by a PD on the true state;
    the observer gets its exact poses and the inputs applied. Returns m_hat over time."""
    xi0 = desc.initial_xi().copy()
    xi, xi_dot = xi0.copy(), np.zeros(12)
    kp, kd = 40.0, 12.0
    estimates = []
    for _ in range(round(seconds / DT)):
        t = robot.terms(xi, xi_dot, with_coriolis=True)
        dM, db = payload_model(t, mass_kg)
        M = t.M + dM
        u = t.g + db + M @ (kp * (xi0 - xi) - kd * xi_dot)
        observer.set_input(u)
        acc = np.linalg.solve(M, u - t.g - t.c - db)
        xi_dot = xi_dot + DT * acc
        xi = xi + DT * xi_dot
        observer.update(xi)
        estimates.append(observer.payload_kg)
    return np.array(estimates)


def test_the_observer_learns_the_mass_at_its_rate(robot, desc):
    # k = 0.5 1/s: m - m_hat decays as exp(-k t), on the slow time scale (the observer's
    # own poles are at 15-40 rad/s).
    mass = 0.4
    obs = ModelObserver(
        robot,
        dt_s=DT,
        bandwidth_rad_s=15.0,
        joint_bandwidth_rad_s=[15.0, 15.0, 15.0, 40.0, 40.0, 40.0],
        payload=PayloadEstimateGains(rate_per_s=0.5),
    )
    m_hat = _fly_loaded_hover(robot, desc, obs, mass, 12.0)
    at = {s: m_hat[round(s / DT) - 1] for s in (2.0, 6.0, 12.0)}
    assert at[2.0] == pytest.approx(mass * (1 - np.exp(-1.0)), abs=0.05)  # one time constant
    assert at[6.0] == pytest.approx(mass, rel=0.08)
    assert at[12.0] == pytest.approx(mass, rel=0.01)
    assert m_hat.max() < 1.005 * mass  # no overshoot (the first 0.15 s dip by 3e-4 kg
    # while the observer's own transient settles)


def test_without_the_estimate_the_observer_is_nominal(robot, desc):
    plain = ModelObserver(robot, dt_s=DT, bandwidth_rad_s=15.0)
    off = ModelObserver(
        robot, dt_s=DT, bandwidth_rad_s=15.0, payload=PayloadEstimateGains(rate_per_s=0.0)
    )
    a = _fly_loaded_hover(robot, desc, plain, 0.3, 0.5)
    b = _fly_loaded_hover(robot, desc, off, 0.3, 0.5)
    assert np.all(a == 0.0) and np.all(b == 0.0)
    np.testing.assert_array_equal(plain.xi_dot, off.xi_dot)
