"""The paper's kinematics and dynamics (controller/model.py) against MuJoCo and by hand.

MuJoCo and Pinocchio are built from the same description by different code
(plant/mjcf.py and controller/model.py); their agreement checks both. The
end-effector pose is also checked against a DH chain written here from Table I.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from bridge import geometry as co
from tests.support.states import random_state

STATES = [random_state(np.random.default_rng(100 + k)) for k in range(24)]


def rel_err(a, b) -> float:
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-300))


def mujoco_at(mj_model, xi, xi_dot):
    data = mujoco.MjData(mj_model)
    data.qpos[:] = co.mujoco_qpos_from_xi(xi)
    data.qvel[:] = co.mujoco_qvel_from_xi_dot(xi, xi_dot)
    mujoco.mj_forward(mj_model, data)
    return data


def test_total_mass_in_both_engines(robot, mj_model, desc):
    assert robot.total_mass_kg == pytest.approx(5.243, abs=1e-12)
    assert float(np.sum(mj_model.body_mass)) == pytest.approx(5.243, abs=1e-12)
    assert desc.total_mass_kg == pytest.approx(5.243, abs=1e-12)


@pytest.mark.parametrize(("xi", "xi_dot"), STATES)
def test_M_C_g_agree_with_mujoco(robot, mj_model, xi, xi_dot):
    data = mujoco_at(mj_model, xi, xi_dot)
    J = co.mujoco_velocity_map(xi)
    M_mj = np.zeros((12, 12))
    mujoco.mj_fullM(mj_model, data, M_mj)
    at_rest = mujoco_at(mj_model, xi, np.zeros(12))
    g_mj = J.T @ at_rest.qfrc_bias
    # qvel = J dxi, so d(qvel)/dt = J ddxi + dJ dxi; only the angular block of J moves.
    R, T = co.rotation_from_ypr(xi[3:6]), co.euler_rate_matrix(xi[3:6])
    Jd = np.zeros((12, 12))
    Jd[3:6, 3:6] = R.T @ co.euler_rate_matrix_dot(xi[3:6], xi_dot[3:6]) - co.skew(
        R.T @ T @ xi_dot[3:6]
    ) @ (R.T @ T)
    c_mj = J.T @ (M_mj @ (Jd @ xi_dot) + data.qfrc_bias - at_rest.qfrc_bias)

    t = robot.terms(xi, xi_dot)
    assert rel_err(t.M, J.T @ M_mj @ J) < 1e-8
    assert rel_err(t.g, g_mj) < 1e-8
    assert rel_err(t.c, c_mj) < 1e-8
    np.testing.assert_allclose(t.M, t.M.T, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(t.M) > 0)


def dh_forward_kinematics(desc, xi):
    """Independent eq. (2)/(4): p_b + R_b (X_B0 A_1 ... A_6), A_i from Table I written out."""
    table = [  # d [m], theta offset [rad], a [m], alpha [rad] (paper Table I)
        (0.0, 0.0, -0.007, np.pi / 2),
        (0.0, 0.0, 0.2468, 0.0),
        (0.0, np.pi / 2, 0.0, np.pi / 2),
        (0.1105, 0.0, 0.0, -np.pi / 2),
        (0.0, 0.0, 0.0, np.pi / 2),
        (0.1113, 0.0, 0.0, 0.0),
    ]
    T = desc.X_B0.copy()
    for (d, off, a, alpha), q in zip(table, xi[6:], strict=True):
        th = q + off
        ct, st, ca, sa = np.cos(th), np.sin(th), np.cos(alpha), np.sin(alpha)
        T = T @ np.array(
            [
                [ct, -st * ca, st * sa, a * ct],
                [st, ct * ca, -ct * sa, a * st],
                [0, sa, ca, d],
                [0, 0, 0, 1],
            ]
        )
    R_b = co.rotation_from_ypr(xi[3:6])
    return xi[0:3] + R_b @ T[:3, 3], R_b @ T[:3, :3], T


@pytest.mark.parametrize(("xi", "xi_dot"), STATES[:20])
def test_end_effector_pose_matches_dh_chain_and_mujoco(robot, mj_model, desc, xi, xi_dot):
    p_ref, R_ref, _ = dh_forward_kinematics(desc, xi)
    p, R = robot.end_effector_pose(xi)
    np.testing.assert_allclose(p, p_ref, atol=1e-13)
    np.testing.assert_allclose(R, R_ref, atol=1e-13)
    data = mujoco_at(mj_model, xi, xi_dot)
    np.testing.assert_allclose(data.site("ee").xpos, p_ref, atol=1e-12)
    np.testing.assert_allclose(data.site("ee").xmat.reshape(3, 3), R_ref, atol=1e-12)


def fd_jacobian(robot, xi, h=1e-6):
    J = np.zeros((6, 12))
    for i in range(12):
        e = np.zeros(12)
        e[i] = h
        (pp, Rp), (pm, Rm) = robot.end_effector_pose(xi + e), robot.end_effector_pose(xi - e)
        J[:3, i] = (pp - pm) / (2 * h)
        W = (Rp - Rm) / (2 * h) @ robot.end_effector_pose(xi)[1].T  # dR R^T = S(omega)
        J[3:, i] = [W[2, 1], W[0, 2], W[1, 0]]
    return J


@pytest.mark.parametrize(("xi", "xi_dot"), STATES[:8])
def test_jacobians_match_finite_differences_and_paper_formulas(robot, desc, xi, xi_dot):
    t = robot.terms(xi, xi_dot)
    np.testing.assert_allclose(t.J, fd_jacobian(robot, xi), atol=1e-8)
    # Paper eq. (7)-(9): J_b T_A with J_b = [[I, -S(R_b p_eb^b)], [0, I]], T_A = blkdiag(I, T).
    R_b, T = co.rotation_from_ypr(xi[3:6]), co.euler_rate_matrix(xi[3:6])
    p_eb_W = t.p_e - xi[0:3]
    J_b = np.block([[np.eye(3), -co.skew(p_eb_W)], [np.zeros((3, 3)), np.eye(3)]])
    T_A = np.block([[np.eye(3), np.zeros((3, 3))], [np.zeros((3, 3)), T]])
    np.testing.assert_allclose(t.J[:, :6], J_b @ T_A, atol=1e-12)
    # J_eb = blkdiag(R_b, R_b) J_eb^b: the body-frame arm Jacobian depends on q only.
    J_eb_B = np.kron(np.eye(2), R_b.T) @ t.J_eb
    xi_level = xi.copy()
    xi_level[0:6] = 0.0
    np.testing.assert_allclose(J_eb_B, robot.terms(xi_level, xi_dot).J_eb, atol=1e-12)
    # eq. (10): the column blocks.
    np.testing.assert_allclose(t.J_eta, t.J[:, [0, 1, 2, 3]])
    np.testing.assert_allclose(t.J_sigma, t.J[:, [4, 5]])
    np.testing.assert_allclose(t.J_zeta, np.hstack((t.J_eta, t.J_eb)))
    np.testing.assert_allclose(t.v_e, t.J @ xi_dot, atol=1e-12)


@pytest.mark.parametrize(("xi", "xi_dot"), STATES[:8])
def test_time_derivative_terms_match_finite_differences_along_a_trajectory(robot, xi, xi_dot):
    xi_ddot = np.random.default_rng(7).normal(size=12)
    h = 1e-6

    def J_at(t):
        return robot.terms(xi + t * xi_dot + 0.5 * t * t * xi_ddot, xi_dot + t * xi_ddot).J

    J_dot_fd = (J_at(h) - J_at(-h)) / (2 * h)
    t = robot.terms(xi, xi_dot)
    np.testing.assert_allclose(t.J_dot, J_dot_fd, atol=1e-7)
    # The split of eq. (16): dJ_zeta dzeta + dJ_sigma dsigma.
    z, s = co.ZETA_IDX, co.SIGMA_IDX
    np.testing.assert_allclose(
        t.J_dot[:, z] @ xi_dot[z] + t.J_dot[:, s] @ xi_dot[s], t.J_dot_xi_dot, atol=1e-12
    )

    # And the end-effector acceleration: d(v_e)/dt = J ddxi + dJ dxi.
    def v_e_at(tt):
        return robot.terms(xi + tt * xi_dot + 0.5 * tt * tt * xi_ddot, xi_dot + tt * xi_ddot).v_e

    np.testing.assert_allclose(
        (v_e_at(h) - v_e_at(-h)) / (2 * h), t.J @ xi_ddot + t.J_dot_xi_dot, atol=1e-7
    )


@pytest.fixture(scope="module")
def mj_unconstrained(mj_model):
    """The plant model without joint limits and floor contact, which eq. (11) does not have."""
    model = mj_model.__copy__()
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    return model


@pytest.mark.parametrize(("xi", "xi_dot"), STATES[:20])
def test_forward_dynamics_agree_with_mujoco_actuators(
    robot, mj_unconstrained, allocation, desc, xi, xi_dot
):
    rng = np.random.default_rng(int(abs(xi[0]) * 1e6))
    mj_model = mj_unconstrained
    data = mujoco_at(mj_model, xi, xi_dot)
    f = rng.uniform(0.0, desc.max_rotor_force_n, 8)
    tau = rng.uniform(-1.0, 1.0, 6)
    data.ctrl[:] = np.concatenate((f, tau))
    mujoco.mj_forward(mj_model, data)
    # eq. (12): u = [R_b f_b, T^T R_b mu_b, tau] with [f_z, mu_b] = Gamma f (eq. 13).
    R_b, T = co.rotation_from_ypr(xi[3:6]), co.euler_rate_matrix(xi[3:6])
    w = allocation.wrench_from_forces(f)
    u = np.concatenate((R_b @ [0, 0, w[0]], T.T @ R_b @ w[1:4], tau))
    np.testing.assert_allclose(co.mujoco_velocity_map(xi).T @ data.qfrc_actuator, u, atol=1e-12)
    xi_ddot_mj = co.xi_ddot_from_mujoco(xi, xi_dot, data.qacc)
    assert rel_err(robot.forward_dynamics(xi, xi_dot, u), xi_ddot_mj) < 1e-8


@pytest.mark.parametrize(("xi", "xi_dot"), STATES[:4])
def test_single_purpose_queries_equal_the_fused_terms(robot, xi, xi_dot):
    t = robot.terms(xi, xi_dot)
    np.testing.assert_allclose(robot.mass_matrix(xi), t.M, atol=1e-14)
    np.testing.assert_allclose(robot.coriolis(xi, xi_dot), t.c, atol=1e-12)
    np.testing.assert_allclose(robot.gravity(xi), t.g, atol=1e-12)
    np.testing.assert_allclose(robot.terms(xi, xi_dot, with_coriolis=False).c, 0.0)


def test_jacobian_dot_alone_equals_the_terms_one(robot):
    rng = np.random.default_rng(11)
    for _ in range(5):
        xi, xi_dot = random_state(rng)
        np.testing.assert_array_equal(robot.jacobian_dot(xi, xi_dot), robot.terms(xi, xi_dot).J_dot)


def test_mass_matrix_and_gravity_alone_equal_the_terms_ones(robot):
    rng = np.random.default_rng(12)
    for _ in range(5):
        xi, xi_dot = random_state(rng)
        M, g = robot.mass_matrix_and_gravity(xi)
        t = robot.terms(xi, xi_dot, with_coriolis=False)
        np.testing.assert_array_equal(M, t.M)
        np.testing.assert_array_equal(g, t.g)


@pytest.mark.parametrize("threshold", [0.0, 0.1])
@pytest.mark.parametrize(("xi", "xi_dot"), STATES[:3])
def test_joint_load_gradient_is_the_finite_difference_of_the_gravity_load(
    robot, desc, xi, xi_dot, threshold
):
    # With tau = g_q(xi), dH/dq is the exact gradient of
    # H(q) = 1/2 sum max(0, |g_j(q)| / tau_max,j - s)^2.
    tau_max = np.asarray(desc.max_torque_nm, dtype=float)

    def load(x):
        ratio = np.abs(robot.gravity(x)[6:12]) / tau_max
        return 0.5 * float(np.sum(np.maximum(ratio - threshold, 0.0) ** 2))

    h = 1e-6
    fd = np.zeros(6)
    for j in range(6):
        step = np.zeros(12)
        step[6 + j] = h
        fd[j] = (load(xi + step) - load(xi - step)) / (2 * h)
    tau = robot.gravity(xi)[6:12]
    grad = robot.joint_load_gradient(xi, tau, tau_max, threshold)
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-8)
    assert np.linalg.norm(grad) > 1e-3  # a non-trivial load
    # a threshold above every joint's load frees them all
    free = float(np.max(np.abs(tau) / tau_max)) + 0.01
    np.testing.assert_array_equal(robot.joint_load_gradient(xi, tau, tau_max, free), 0.0)
