"""X8 allocation (generalised eq. 13 / 35) and the motor-command map."""

from __future__ import annotations

import numpy as np

from plant.description import GRAVITY_M_S2


def test_gamma_times_inverse_is_identity(allocation):
    np.testing.assert_allclose(allocation.gamma @ allocation.gamma_inv, np.eye(4), atol=1e-12)


def test_hand_derived_columns(allocation, desc):
    # Rotor 0: upper rotor of the arm at 45 deg, l = 0.35 m, so x = y = 0.35 / sqrt(2).
    xy = 0.35 / np.sqrt(2)
    c = desc.drag_to_thrust_m
    np.testing.assert_allclose(allocation.gamma[:, 0], [1, xy, -xy, c], atol=1e-15)
    np.testing.assert_allclose(allocation.gamma[:, 1], [1, xy, -xy, -c], atol=1e-15)
    assert np.isclose(c, 0.016, rtol=1e-4)


def test_level_hover_gives_each_rotor_an_eighth_of_the_weight(allocation, desc):
    weight = desc.total_mass_kg * GRAVITY_M_S2
    f = allocation.forces_from_wrench(weight, np.zeros(3))
    np.testing.assert_allclose(f, np.full(8, weight / 8), rtol=1e-14)
    assert np.isclose(weight, 5.243 * 9.81)


def test_pure_yaw_torque_splits_upper_and_lower_rotors(allocation):
    f = allocation.forces_from_wrench(0.0, np.array([0.0, 0.0, 0.16]))
    np.testing.assert_allclose(allocation.wrench_from_forces(f), [0, 0, 0, 0.16], atol=1e-14)
    assert np.all(np.sign(f[0::2]) == -np.sign(f[1::2]))  # each coaxial pair in opposition


def test_motor_command_roundtrip(allocation):
    u = np.linspace(0.0, 1.0, 101)
    np.testing.assert_allclose(
        allocation.command_from_force(allocation.force_from_command(u)), u, rtol=0, atol=1e-15
    )
    f = np.linspace(0.0, allocation.max_force_n, 101)
    np.testing.assert_allclose(
        allocation.force_from_command(allocation.command_from_force(f)), f, rtol=1e-15, atol=1e-14
    )
    # f_max = gamma_t omega_max^2 at u = 1; a quarter of it at u = 1/2.
    assert allocation.force_from_command(np.array([1.0]))[0] == allocation.max_force_n
    assert np.isclose(allocation.force_from_command(np.array([0.5]))[0], allocation.max_force_n / 4)
    assert np.isclose(allocation.max_force_n, 8.54858e-6 * 1200.0**2)
