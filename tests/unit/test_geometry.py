"""Rotations and velocity maps (bridge/geometry.py) against independent constructions."""

from __future__ import annotations

import numpy as np
import pytest

from bridge import geometry as co

RNG = np.random.default_rng(1)
YPRS = [
    np.array([RNG.uniform(-3, 3), RNG.uniform(-1.4, 1.4), RNG.uniform(-3, 3)]) for _ in range(20)
]


@pytest.mark.parametrize("ypr", YPRS)
def test_eq1_is_zyx_product_and_roundtrips(ypr):
    R = co.rotation_from_ypr(ypr)
    np.testing.assert_allclose(
        R, co.rot_z(ypr[0]) @ co.rot_y(ypr[1]) @ co.rot_x(ypr[2]), atol=1e-15
    )
    np.testing.assert_allclose(co.ypr_from_rotation(R), ypr, atol=1e-12)
    q = co.quat_wxyz_from_ypr(ypr)
    np.testing.assert_allclose(co.rotation_from_quat_wxyz(q), R, atol=1e-14)
    np.testing.assert_allclose(co.quat_wxyz_from_rotation(R), q * np.sign(q[0]), atol=1e-14)


def test_hand_values():
    # A 90 deg yaw maps body x to world y; a 90 deg roll maps body y to world z.
    np.testing.assert_allclose(
        co.rotation_from_ypr([np.pi / 2, 0, 0]) @ [1, 0, 0], [0, 1, 0], atol=1e-15
    )
    np.testing.assert_allclose(
        co.rotation_from_ypr([0, 0, np.pi / 2]) @ [0, 1, 0], [0, 0, 1], atol=1e-15
    )
    # At zero attitude T maps [dpsi, dtheta, dphi] to [dphi, dtheta, dpsi] (world x, y, z).
    np.testing.assert_allclose(co.euler_rate_matrix([0, 0, 0]) @ [1, 2, 3], [3, 2, 1])


@pytest.mark.parametrize("ypr", YPRS[:8])
def test_eq9_T_matches_finite_difference_of_R(ypr):
    rate = RNG.normal(size=3)
    h = 1e-6
    Rp, Rm = co.rotation_from_ypr(ypr + h * rate), co.rotation_from_ypr(ypr - h * rate)
    W = (Rp - Rm) / (2 * h) @ co.rotation_from_ypr(ypr).T  # dR R^T = S(omega_W)
    omega_fd = np.array([W[2, 1], W[0, 2], W[1, 0]])
    np.testing.assert_allclose(co.euler_rate_matrix(ypr) @ rate, omega_fd, atol=1e-8)
    Td_fd = (co.euler_rate_matrix(ypr + h * rate) - co.euler_rate_matrix(ypr - h * rate)) / (2 * h)
    np.testing.assert_allclose(co.euler_rate_matrix_dot(ypr, rate), Td_fd, atol=1e-8)


def test_mujoco_velocity_roundtrip_and_acceleration():
    xi = np.concatenate(([1, 2, 3], YPRS[0], RNG.normal(size=6)))
    xi_dot = RNG.normal(size=12)
    qvel = co.mujoco_qvel_from_xi_dot(xi, xi_dot)
    np.testing.assert_allclose(co.xi_dot_from_mujoco(xi, qvel), xi_dot, atol=1e-12)
    np.testing.assert_allclose(co.mujoco_velocity_map(xi) @ xi_dot, qvel, atol=1e-12)
    np.testing.assert_allclose(co.xi_from_mujoco(co.mujoco_qpos_from_xi(xi)), xi, atol=1e-12)
    # Along xi(t) = xi + t dxi + t^2/2 ddxi, MuJoCo's qacc is d(qvel)/dt.
    xi_ddot = RNG.normal(size=12)
    h = 1e-6

    def qvel_at(t):
        return co.mujoco_qvel_from_xi_dot(
            xi + t * xi_dot + 0.5 * t * t * xi_ddot, xi_dot + t * xi_ddot
        )

    qacc = (qvel_at(h) - qvel_at(-h)) / (2 * h)
    np.testing.assert_allclose(co.xi_ddot_from_mujoco(xi, xi_dot, qacc), xi_ddot, atol=1e-7)


def test_pinocchio_map_and_its_derivative():
    xi = np.concatenate(([1, 2, 3], YPRS[3], RNG.normal(size=6)))
    xi_dot = RNG.normal(size=12)
    J = co.pinocchio_velocity_map(xi)
    R = co.rotation_from_ypr(xi[3:6])
    v = J @ xi_dot
    np.testing.assert_allclose(R @ v[0:3], xi_dot[0:3], atol=1e-14)  # body-axes linear velocity
    np.testing.assert_allclose(
        v[3:6], co.body_rate_from_euler_rates(xi[3:6], xi_dot[3:6]), atol=1e-14
    )
    h = 1e-6
    Jd_fd = (
        co.pinocchio_velocity_map(xi + h * xi_dot) - co.pinocchio_velocity_map(xi - h * xi_dot)
    ) / (2 * h)
    np.testing.assert_allclose(co.pinocchio_velocity_map_dot(xi, xi_dot), Jd_fd, atol=1e-8)


@pytest.mark.parametrize("ypr", YPRS[:5])
def test_closed_form_body_rate_matrix_its_inverse_and_derivative(ypr):
    E = co.body_rate_matrix(ypr)
    np.testing.assert_allclose(
        E, co.rotation_from_ypr(ypr).T @ co.euler_rate_matrix(ypr), atol=1e-15
    )
    np.testing.assert_allclose(co.body_rate_matrix_inverse(ypr) @ E, np.eye(3), atol=1e-12)
    rate = np.array([0.3, -0.7, 1.1])
    h = 1e-6
    Ep, Em = co.body_rate_matrix(ypr + h * rate), co.body_rate_matrix(ypr - h * rate)
    np.testing.assert_allclose(co.body_rate_matrix_dot(ypr, rate), (Ep - Em) / (2 * h), atol=1e-8)
