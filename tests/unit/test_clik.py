"""Top layer, eq. (16)-(19), against hand-derived values and the error dynamics of eq. (59)."""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest

from bridge import geometry as co
from bridge.geometry import orientation_error, right_pseudo_inverse
from controller.clik import (
    Clik,
    ClikGains,
    null_space_projector,
    null_space_projector_dot,
    null_space_projector_dot_times,
)
from tests.support.states import random_state


def test_orientation_error_is_the_half_angle_towards_the_target():
    R_e = co.rotation_from_ypr([0.3, -0.2, 0.1])
    angle = 0.2
    R_d = co.rot_z(angle) @ R_e  # the target is a further +0.2 rad about world z
    np.testing.assert_allclose(orientation_error(R_e, R_d), [0, 0, math.sin(angle / 2)], atol=1e-15)
    # Scalar part >= 0: a rotation by more than pi the short way round flips the sign.
    R_far = co.rot_z(math.pi + 0.5) @ R_e
    assert orientation_error(R_e, R_far)[2] < 0


def test_pseudo_inverse_and_null_space_projector(robot):
    xi, xi_dot = random_state(np.random.default_rng(5))
    t = robot.terms(xi, xi_dot)
    J = t.J_zeta
    J_pinv = right_pseudo_inverse(J)
    np.testing.assert_allclose(J @ J_pinv, np.eye(6), atol=1e-12)
    N = null_space_projector(J, J_pinv)
    np.testing.assert_allclose(J @ N, 0.0, atol=1e-12)
    np.testing.assert_allclose(N @ N, N, atol=1e-12)
    np.testing.assert_allclose(N, N.T, atol=1e-12)
    # dN/dt against a central difference along xi(t) = xi + t dxi.
    h = 1e-6

    def N_at(s):
        J_s = robot.terms(xi + s * xi_dot, xi_dot).J_zeta
        return null_space_projector(J_s, right_pseudo_inverse(J_s))

    N_dot = null_space_projector_dot(J=J, J_dot=t.J_dot[:, co.ZETA_IDX], J_pinv=J_pinv)
    np.testing.assert_allclose(N_dot, (N_at(h) - N_at(-h)) / (2 * h), atol=1e-7)
    # Damped least squares tends to the right inverse as the damping vanishes.
    np.testing.assert_allclose(right_pseudo_inverse(J, 1e-8), J_pinv, atol=1e-10)


@pytest.mark.parametrize("damping", [0.0, 0.05])
def test_null_space_projector_dot_times_is_the_matrix_applied(robot, damping):
    """The matrix-free dN/dt x of the control step equals `null_space_projector_dot` @ x."""
    rng = np.random.default_rng(6)
    xi, xi_dot = random_state(rng)
    t = robot.terms(xi, xi_dot)
    J, J_dot = t.J_zeta, t.J_dot[:, co.ZETA_IDX]
    J_pinv = right_pseudo_inverse(J, damping)
    x = rng.normal(size=10)
    np.testing.assert_allclose(
        null_space_projector_dot_times(J=J, J_dot=J_dot, J_pinv=J_pinv, x=x, damping=damping),
        null_space_projector_dot(J=J, J_dot=J_dot, J_pinv=J_pinv) @ x,
        rtol=1e-10,
        atol=1e-12,
    )


@pytest.mark.parametrize("feedthrough", [True, False])
def test_perfect_tracking_gives_the_error_dynamics_of_eq59(robot, desc, feedthrough):
    """zeta'' = zeta_r'' on the kinematic model: each position-error axis obeys e'' + k_v e' + k_p e = 0."""
    gains = ClikGains(
        K_p=np.array([9, 9, 9, 8, 8, 8.0]),
        K_v=np.array([8, 8, 8, 7, 7, 7.0]),
        k_N=0.6,
        attitude_feedthrough=feedthrough,
    )
    clik = Clik(gains)
    xi = desc.initial_xi().copy()
    xi_dot = np.zeros(12)
    p_d, R_d = robot.end_effector_pose(xi)
    e0 = np.array([0.02, -0.01, 0.015])
    ref = SimpleNamespace(
        p_W_m=p_d + e0,
        R_WE=R_d,
        v_W_m_s=np.zeros(3),
        omega_W_rad_s=np.zeros(3),
        a_W_m_s2=np.zeros(3),
        alpha_W_rad_s2=np.zeros(3),
    )
    dt, T = 1e-3, 2.0
    z = co.ZETA_IDX
    for _ in range(round(T / dt)):
        a = clik.acceleration(
            terms=robot.terms(xi, xi_dot), xi_dot=xi_dot, sigma_ddot=np.zeros(2), ref=ref
        )
        xi[z] += dt * xi_dot[z] + 0.5 * dt * dt * a
        xi_dot[z] += dt * a
    # Analytic solution of e'' + 8 e' + 9 e = 0 from (e0, 0).
    l1, l2 = -4 + math.sqrt(7), -4 - math.sqrt(7)
    expected = e0 * (l2 * math.exp(l1 * T) - l1 * math.exp(l2 * T)) / (l2 - l1)
    p_e, R_e = robot.end_effector_pose(xi)
    np.testing.assert_allclose(ref.p_W_m - p_e, expected, rtol=2e-3, atol=2e-6)
    np.testing.assert_allclose(orientation_error(R_e, R_d), 0.0, atol=2e-5)


def _hover_reference(robot, xi, e0):
    p_d, R_d = robot.end_effector_pose(xi)
    return SimpleNamespace(
        p_W_m=p_d + e0,
        R_WE=R_d,
        v_W_m_s=np.zeros(3),
        omega_W_rad_s=np.zeros(3),
        a_W_m_s2=np.zeros(3),
        alpha_W_rad_s2=np.zeros(3),
    )


def test_rates_from_reference_gives_eq59_when_the_plant_follows_the_reference(robot, desc):
    """With zeta = zeta_r exactly, the reference-rate variant is eq. (19) itself: eq. (59) decay."""
    gains = ClikGains(
        K_p=np.array([9, 9, 9, 8, 8, 8.0]),
        K_v=np.array([8, 8, 8, 7, 7, 7.0]),
        k_N=0.6,
        attitude_feedthrough=False,
        rates_from_reference=True,
    )
    clik = Clik(gains)
    xi = desc.initial_xi().copy()
    e0 = np.array([0.02, -0.01, 0.015])
    ref = _hover_reference(robot, xi, e0)
    z = co.ZETA_IDX
    clik.reset(xi[z])
    dt, T = 1e-3, 2.0
    for _ in range(round(T / dt)):
        xi_dot = np.zeros(12)
        xi[z], xi_dot[z] = clik.zeta_r, clik.zeta_r_dot  # the plant is the reference
        clik.update(
            terms=robot.terms(xi, xi_dot), xi_dot=xi_dot, sigma_ddot=np.zeros(2), ref=ref, dt_s=dt
        )
    xi[z] = clik.zeta_r
    l1, l2 = -4 + math.sqrt(7), -4 - math.sqrt(7)
    expected = e0 * (l2 * math.exp(l1 * T) - l1 * math.exp(l2 * T)) / (l2 - l1)
    p_e, _ = robot.end_effector_pose(xi)
    np.testing.assert_allclose(ref.p_W_m - p_e, expected, rtol=2e-3, atol=2e-6)


def _reference_rate_clik(rates_from_reference: bool) -> Clik:
    return Clik(
        ClikGains(
            K_p=np.full(6, 9.0),
            K_v=np.full(6, 8.0),
            k_N=0.6,
            attitude_feedthrough=False,
            rates_from_reference=rates_from_reference,
        )
    )


def test_rates_from_reference_ignores_the_measured_zeta_rates(robot, desc):
    """No measured zeta rate reaches ddzeta_r; the measured pose still does."""
    rng = np.random.default_rng(3)
    z = co.ZETA_IDX
    xi = desc.initial_xi().copy()
    ref = _hover_reference(robot, xi, np.array([0.01, 0.02, -0.01]))
    out = {}
    for variant in (True, False):
        clik = _reference_rate_clik(variant)
        clik.reset(xi[z])
        clik.zeta_r_dot = rng.normal(scale=0.3, size=10)
        rates = np.zeros(12)
        rates[z] = clik.zeta_r_dot
        terms = robot.terms(xi, rates)  # J_dot along [dzeta_r, dsigma], as the law evaluates it
        noisy = rates.copy()
        noisy[z] += rng.normal(scale=0.5, size=10)
        a_exact = clik.acceleration(terms=terms, xi_dot=rates, sigma_ddot=np.zeros(2), ref=ref)
        a_noisy = clik.acceleration(terms=terms, xi_dot=noisy, sigma_ddot=np.zeros(2), ref=ref)
        out[variant] = np.abs(a_noisy - a_exact).max()
    assert out[True] == 0.0
    assert out[False] > 0.1  # the measured-rate variant feels the perturbation
    # The pose error is still closed on the measured pose.
    clik = _reference_rate_clik(True)
    clik.reset(xi[z])
    a0 = clik.acceleration(
        terms=robot.terms(xi, np.zeros(12)), xi_dot=np.zeros(12), sigma_ddot=np.zeros(2), ref=ref
    )
    xi_moved = xi.copy()
    xi_moved[0] += 0.01
    a1 = clik.acceleration(
        terms=robot.terms(xi_moved, np.zeros(12)),
        xi_dot=np.zeros(12),
        sigma_ddot=np.zeros(2),
        ref=ref,
    )
    assert np.abs(a1 - a0).max() > 0.01


def test_tilt_compensation_cancels_the_end_effector_motion_of_a_tilt(robot):
    """J_q A = -J_sigma where J_q is invertible; first-order check on the kinematics too."""
    from controller.clik import arm_inverse

    def tilt_compensation(J, damping):  # the law's A = -P J_sigma
        return -arm_inverse(J, damping) @ J[:, co.SIGMA_IDX]

    rng = np.random.default_rng(2)
    while True:  # a configuration clear of the arm's singularities
        xi, _ = random_state(rng)
        J = robot.terms(xi, np.zeros(12)).J
        if np.linalg.svd(J[:, 6:12], compute_uv=False).min() > 0.05:
            break
    A = tilt_compensation(J, 1e-7)
    np.testing.assert_allclose(J[:, 6:12] @ A, -J[:, co.SIGMA_IDX], atol=1e-9)
    # Tilt by 1 mrad and move the joints by A dsigma: the end-effector pose stays put.
    d_sigma = np.array([1e-3, -1e-3])
    moved = xi.copy()
    moved[co.SIGMA_IDX] += d_sigma
    moved[6:12] += A @ d_sigma
    p0, R0 = robot.end_effector_pose(xi)
    p1, R1 = robot.end_effector_pose(moved)
    assert np.linalg.norm(p1 - p0) < 1e-5  # second order in the 1e-3 rad step
    assert np.linalg.norm(orientation_error(R1, R0)) < 1e-5
    # The same inverse moves the end-effector by what the vehicle's lag displaced it:
    # J_q P J_v e_v = J_v e_v (vehicle_error_compensation).
    e_v = np.array([0.01, -0.02, 0.005, 0.01])
    P = arm_inverse(J, 1e-7)
    np.testing.assert_allclose(J[:, 6:12] @ P @ J[:, 0:4] @ e_v, J[:, 0:4] @ e_v, atol=1e-9)
    # Damping trades exactness for bounded joint motion: |A| shrinks as the damping grows.
    assert np.linalg.norm(tilt_compensation(J, 0.3)) < np.linalg.norm(A)


def _posture_clik(posture_gain: float, deadband_rad: float = 0.0) -> Clik:
    return Clik(
        ClikGains(
            K_p=np.array([9, 9, 9, 8, 8, 8.0]),
            K_v=np.array([1.5, 1.5, 1.5, 2, 2, 2.0]),
            k_N=0.6,
            attitude_feedthrough=False,
            rates_from_reference=True,
            posture_gain=posture_gain,
            posture_deadband_rad=deadband_rad,
        )
    )


@pytest.mark.parametrize("deadband", [0.0, 0.025])
def test_posture_term_is_the_projected_spring_towards_the_reset_configuration(
    robot, desc, deadband
):
    # At rest on the task (e = 0), the posture term alone is N(J_zeta) [0; k_P,N (q_0 - q_r)],
    # which J_zeta does not see; with a dead band d, on the offset beyond d only.
    xi = desc.initial_xi().copy()
    z = co.ZETA_IDX
    ref = _hover_reference(robot, xi, np.zeros(3))
    on, off = _posture_clik(0.25, deadband), _posture_clik(0.0)
    for c in (on, off):
        c.reset(xi[z])
        c.zeta_r[4:10] += np.array([0.05, -0.04, 0.03, 0.02, -0.03, 0.01])  # away from q_0
    xi[z] = on.zeta_r
    t = robot.terms(xi, np.zeros(12))
    args = dict(terms=t, xi_dot=np.zeros(12), sigma_ddot=np.zeros(2), ref=ref)
    d = on.acceleration(**args) - off.acceleration(**args)
    J = t.J_zeta
    N = null_space_projector(J, right_pseudo_inverse(J))
    spring = np.zeros(10)
    # offsets -0.05, 0.04, -0.03, -0.02, 0.03, -0.01: with d = 0.025 the excess is
    # -0.025, 0.015, -0.005, 0, 0.005, 0
    offset = on.zeta_posture[4:10] - on.zeta_r[4:10]
    if deadband:
        offset = np.array([-0.025, 0.015, -0.005, 0.0, 0.005, 0.0])
    spring[4:10] = 0.25 * offset
    np.testing.assert_allclose(d, N @ spring, atol=1e-12)
    np.testing.assert_allclose(J @ d, 0.0, atol=1e-12)
    assert np.linalg.norm(d) > 1e-3  # a non-trivial null-space component


def _follow_the_reference(robot, clik, xi, ref, seconds, load_gradient=None):
    """A plant that follows the CLIK's references exactly for ``seconds`` (xi updated in place)."""
    z = co.ZETA_IDX
    dt = 5e-3
    for _ in range(round(seconds / dt)):
        xi_dot = np.zeros(12)
        xi[z], xi_dot[z] = clik.zeta_r, clik.zeta_r_dot
        clik.update(
            terms=robot.terms(xi, xi_dot),
            xi_dot=xi_dot,
            sigma_ddot=np.zeros(2),
            ref=ref,
            dt_s=dt,
            load_gradient=None if load_gradient is None else load_gradient(xi),
        )


def test_posture_term_removes_a_null_space_drift_and_keeps_the_task(robot, desc):
    # The plant follows the reference; the references start displaced along the null space
    # (the end-effector on target). With k_P,N = 0.25 the drift decays; without, it stays.
    xi0 = desc.initial_xi().copy()
    z = co.ZETA_IDX
    ref = _hover_reference(robot, xi0, np.zeros(3))
    J = robot.terms(xi0, np.zeros(12)).J_zeta
    N = null_space_projector(J, right_pseudo_inverse(J))
    step = np.zeros(10)
    step[4:10] = [0.1, -0.1, 0.1, 0.1, -0.1, 0.1]
    drift = N @ step
    finals = {}
    for gain in (0.25, 0.0):
        clik = _posture_clik(gain)
        xi = xi0.copy()
        clik.reset(xi[z])
        clik.zeta_r = clik.zeta_r + drift
        _follow_the_reference(robot, clik, xi, ref, 12.0)
        p_e, _ = robot.end_effector_pose(xi)
        assert np.linalg.norm(ref.p_W_m - p_e) < 1e-3  # the task holds either way
        finals[gain] = np.linalg.norm(clik.zeta_r[4:10] - xi0[6:12])
    start = np.linalg.norm(drift[4:10])
    assert finals[0.0] > 0.5 * start  # damping alone keeps the drift
    assert finals[0.25] < 0.2 * finals[0.0]


def _load_clik(load_gain: float) -> Clik:
    gains = _posture_clik(0.0).gains
    return Clik(dataclasses.replace(gains, joint_load_gain=load_gain))


def test_joint_load_term_is_the_projected_descent_of_the_load(robot, desc):
    # At rest on the task, the load term alone is -N(J_zeta) [0; k_G dH/dq]: J_zeta does
    # not see it, and along the joints it points down H's gradient.
    xi = desc.initial_xi().copy()
    z = co.ZETA_IDX
    ref = _hover_reference(robot, xi, np.zeros(3))
    tau_max = np.asarray(desc.max_torque_nm, dtype=float)
    grad = robot.joint_load_gradient(xi, robot.gravity(xi)[6:12], tau_max)
    on, off = _load_clik(2.0), _load_clik(0.0)
    for c in (on, off):
        c.reset(xi[z])
    t = robot.terms(xi, np.zeros(12))
    args = dict(terms=t, xi_dot=np.zeros(12), sigma_ddot=np.zeros(2), ref=ref)
    d = on.acceleration(**args, load_gradient=grad) - off.acceleration(**args, load_gradient=grad)
    J = t.J_zeta
    N = null_space_projector(J, right_pseudo_inverse(J))
    push = np.zeros(10)
    push[4:10] = 2.0 * grad
    np.testing.assert_allclose(d, -N @ push, atol=1e-12)
    np.testing.assert_allclose(J @ d, 0.0, atol=1e-12)
    assert d[4:10].dot(grad) < 0.0  # downhill
    # None (the law's default when the gain is 0) and a zero gain leave eq. (19) as it was
    np.testing.assert_array_equal(on.acceleration(**args), off.acceleration(**args))


def test_joint_load_term_lowers_the_gravity_load_and_keeps_the_task(robot, desc):
    # The plant follows the reference; the torques are the gravity torques of the joint
    # references. With k_G = 1 the servos' load H falls while the end effector holds.
    xi0 = desc.initial_xi().copy()
    z = co.ZETA_IDX
    ref = _hover_reference(robot, xi0, np.zeros(3))
    tau_max = np.asarray(desc.max_torque_nm, dtype=float)

    def load(xi):
        return 0.5 * float(np.sum((robot.gravity(xi)[6:12] / tau_max) ** 2))

    finals = {}
    for gain in (1.0, 0.0):
        clik = _load_clik(gain)
        xi = xi0.copy()
        clik.reset(xi[z])
        _follow_the_reference(
            robot,
            clik,
            xi,
            ref,
            8.0,
            load_gradient=lambda x: robot.joint_load_gradient(x, robot.gravity(x)[6:12], tau_max),
        )
        p_e, _ = robot.end_effector_pose(xi)
        assert np.linalg.norm(ref.p_W_m - p_e) < 1e-3  # the task holds either way
        finals[gain] = load(xi)
    assert finals[0.0] == pytest.approx(load(xi0), rel=1e-6)  # nothing moves it without
    assert finals[1.0] < 0.9 * finals[0.0]
