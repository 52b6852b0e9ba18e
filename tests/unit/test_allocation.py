"""X8 allocation (generalised eq. 13 / 35) and the motor-command map."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.robot_description import GRAVITY_M_S2
from controller.allocation import Allocation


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


@pytest.fixture
def own(desc) -> Allocation:
    """An allocation of this test alone (the session's must stay with all eight rotors)."""
    return Allocation(desc)


def _in_range(f, allocation):
    return bool(np.all(f >= -1e-12) and np.all(f <= allocation.max_force_n + 1e-12))


def test_yaw_last_is_the_exact_inverse_bit_for_bit_when_nothing_saturates(allocation, desc):
    f_z = desc.total_mass_kg * 9.81
    mu = np.array([0.3, -0.2, 0.1])
    f = allocation.forces_yaw_last(f_z, mu)
    np.testing.assert_allclose(f, allocation.forces_from_wrench(f_z, mu), atol=1e-12)
    g = allocation.gamma_inv  # eq. (35) term by term, in the order the allocation sums it
    np.testing.assert_array_equal(
        f, g[:, 0] * f_z + (g[:, 1] * mu[0] + g[:, 2] * mu[1]) + g[:, 3] * mu[2]
    )


def test_yaw_last_gives_up_yaw_first_and_keeps_thrust_and_tilt_torque(allocation, desc):
    f_z = desc.total_mass_kg * 9.81
    mu = np.array([0.5, -0.4, 5.0])  # 5 N m of yaw is far beyond the drag authority
    assert not _in_range(allocation.forces_from_wrench(f_z, mu), allocation)
    f = allocation.forces_yaw_last(f_z, mu)
    assert _in_range(f, allocation)
    w = allocation.wrench_from_forces(f)
    np.testing.assert_allclose(w[:3], [f_z, 0.5, -0.4], atol=1e-6)  # thrust, roll, pitch kept
    assert 0.0 < w[3] < 5.0  # as much yaw as fits, same sign
    # It is the most yaw that fits: the four rotors of yaw sign +1 at f_max.
    plus = np.array([r.yaw_sign > 0 for r in desc.rotors])
    np.testing.assert_allclose(f[plus], allocation.max_force_n, atol=1e-9)


def test_yaw_last_pure_yaw_saturated_by_hand(allocation, desc):
    # The four rotors turning the yaw's way (0, 3, 4, 7) at f_max, the other four share what
    # is left of the weight equally (no roll or pitch torque): yaw c (4 f_max - (W - 4 f_max)).
    weight, f_max, c = (
        desc.total_mass_kg * GRAVITY_M_S2,
        allocation.max_force_n,
        desc.drag_to_thrust_m,
    )
    f = allocation.forces_yaw_last(weight, np.array([0.0, 0.0, 5.0]))
    rest = (weight - 4 * f_max) / 4  # 0.55 N
    np.testing.assert_allclose(f, [f_max, rest, rest, f_max, f_max, rest, rest, f_max], atol=1e-6)
    w = allocation.wrench_from_forces(f)
    np.testing.assert_allclose(w, [weight, 0, 0, c * (8 * f_max - weight)], atol=1e-6)


def test_yaw_last_uses_the_null_space_of_the_seven_rotors(own, desc):
    # Rotor 0 out, hover, all the yaw that fits. By hand: rotors 1, 3, 4, 7 (at (+-x, +-y),
    # no net roll/pitch torque) at f_max; 2, 5, 6 carry the rest, W - 4 f_max, with zero roll
    # (f2 - f5 - f6 = 0) and pitch (f2 + f5 - f6 = 0): f5 = 0, f2 = f6. The yaw,
    # c (3 f_max - f_max - 2 f2) = 0.359 N m, is 1.6 times what scaling the eq. (35) yaw
    # direction gets (0.228 N m: the partner rotor 1 saturates first).
    weight, f_max, c = desc.total_mass_kg * GRAVITY_M_S2, own.max_force_n, desc.drag_to_thrust_m
    own.set_failed_rotors({0})
    f = own.forces_yaw_last(weight, np.array([0.0, 0.0, 5.0]))
    f2 = (weight - 4 * f_max) / 2
    np.testing.assert_allclose(f, [0, f_max, f2, f_max, f_max, 0, f2, f_max], atol=1e-6)
    assert own.wrench_from_forces(f)[3] == pytest.approx(c * (2 * f_max - 2 * f2), abs=1e-6)
    assert c * (2 * f_max - 2 * f2) == pytest.approx(0.359, abs=1e-3)


def test_yaw_last_keeps_thrust_over_an_excessive_tilt_torque(allocation, desc):
    f_z = desc.total_mass_kg * 9.81
    mu = np.array([20.0, 10.0, 0.2])
    f = allocation.forces_yaw_last(f_z, mu)
    assert _in_range(f, allocation)
    w = allocation.wrench_from_forces(f)
    assert w[0] == pytest.approx(f_z, abs=1e-3)  # thrust first
    assert 0.0 < w[1] < 20.0 and 0.0 < w[2] < 10.0  # as much tilt torque as fits, same signs
    # The tilt torque is the closest that fits: no rotor force in range does better.
    best = np.linalg.norm(w[1:3] - mu[:2])
    rng = np.random.default_rng(0)
    for _ in range(200):
        trial = (f + rng.normal(scale=0.3, size=8)).clip(0.0, allocation.max_force_n)
        trial += (f_z - trial.sum()) / 8  # same thrust
        if _in_range(trial, allocation):
            assert np.linalg.norm(allocation.wrench_from_forces(trial)[1:3] - mu[:2]) >= best - 1e-9


@given(
    f_z=st.floats(-50.0, 200.0),
    mu=st.tuples(*[st.floats(-30.0, 30.0)] * 3),
)
@settings(max_examples=300, deadline=None)
def test_yaw_last_always_stays_in_range_and_keeps_feasible_thrust(allocation, f_z, mu):
    f = allocation.forces_yaw_last(f_z, np.array(mu))
    assert _in_range(f, allocation)
    n = allocation.gamma.shape[1]
    # Thrust weighs 1e4 times roll/pitch: 25 N m of torque out of reach costs it 0.01 N.
    assert f.sum() == pytest.approx(min(max(f_z, 0.0), n * allocation.max_force_n), abs=0.05)


@pytest.mark.parametrize("failed", [(), (0,)])
def test_yaw_last_priority_order_beats_scaling_the_eq_35_directions(own, failed):
    # Thrust is always kept; the roll/pitch torque whenever the eq. (35) roll/pitch direction
    # alone fits on top of the thrust; and then at least as much yaw as scaling the eq. (35)
    # yaw direction gives (the allocation this one replaced).
    own.set_failed_rotors(failed)
    g = own.gamma_inv
    rng = np.random.default_rng(7)
    tilt_kept = 0
    for _ in range(300):
        f_z = rng.uniform(30.0, 60.0)
        mu = rng.normal(size=3) * [1.5, 1.5, 0.4]
        f = own.forces_yaw_last(f_z, mu)
        assert _in_range(f, own)
        err = own.wrench_from_forces(f) - [f_z, *mu]
        assert abs(err[0]) < 1e-3
        base = g[:, 0] * f_z + g[:, 1] * mu[0] + g[:, 2] * mu[1]
        if _in_range(base, own):
            tilt_kept += 1
            np.testing.assert_allclose(err[1:3], 0.0, atol=1e-3)
            s = max(
                [0.0]
                + [
                    t
                    for t in np.linspace(0.0, 1.0, 1001)
                    if _in_range(base + t * g[:, 3] * mu[2], own)
                ]
            )
            assert abs(err[3]) <= (1.0 - s) * abs(mu[2]) + 1e-4
    assert tilt_kept > 100  # the case is exercised


# ------------------------------------------------ a failed rotor (CA_FAILURE_MODE 1)


def test_hover_without_rotor_0_is_the_hand_derived_split(own, desc):
    # By hand: W/8 [0, 3/2, 1, 3/2, 1, 1/2, 1, 3/2] sums to W; the y > 0 rotors (0-3) and
    # the y < 0 ones (4-7) carry 4 W/8 each, so do x > 0 (0, 1, 6, 7) and x < 0 (2-5):
    # no roll or pitch torque; the yaw signs (+ - - + + - - +) cancel the drag torques.
    weight = desc.total_mass_kg * GRAVITY_M_S2
    own.set_failed_rotors({0})
    f = own.forces_from_wrench(weight, np.zeros(3))
    np.testing.assert_allclose(
        f, weight / 8 * np.array([0, 1.5, 1, 1.5, 1, 0.5, 1, 1.5]), atol=1e-12
    )
    assert f.max() < own.max_force_n  # 9.6 N of 12.3 N: a hover is possible


@pytest.mark.parametrize("failed", [{0}, {3}, {6}, {0, 1}, {2, 5}])
def test_around_failed_rotors_every_wrench_is_realised_exactly(own, failed):
    rng = np.random.default_rng(len(failed))
    own.set_failed_rotors(failed)
    assert own.failed_rotors == frozenset(failed)
    every_rotor = own.gamma_all
    for _ in range(20):
        w = rng.normal(size=4) * [20.0, 1.0, 1.0, 0.1]
        f = own.forces_from_wrench(w[0], w[1:])
        np.testing.assert_allclose(every_rotor @ f, w, atol=1e-12)  # the real rotors' wrench
        assert np.all(f[sorted(failed)] == 0.0)
        f_prio = own.forces_yaw_last(w[0] + 50.0, w[1:] * 5.0)  # saturated more often than not
        assert np.all(f_prio[sorted(failed)] == 0.0)
        assert np.all((f_prio >= -1e-12) & (f_prio <= own.max_force_n + 1e-12))


def test_hover_with_rotor_0_stuck_at_its_share_is_the_uniform_split(own, desc):
    # By hand: with rotor 0 held at W/8 the others owe 7 W/8 and the torque of rotor 0's
    # absence; f = W/8 for all seven does it, and it is the minimum-norm answer (the
    # all-ones vector is Gamma's first row, so it lies in the row space).
    weight = desc.total_mass_kg * GRAVITY_M_S2
    own.set_failed_rotors({0: weight / 8})
    np.testing.assert_allclose(own.forces_from_wrench(weight, np.zeros(3)), weight / 8, atol=1e-12)
    np.testing.assert_allclose(own.forces_yaw_last(weight, np.zeros(3)), weight / 8, atol=1e-12)
    assert own.failed_rotors == {0} and own.held_thrusts_n == {0: weight / 8}


@pytest.mark.parametrize("stuck_n", [0.5, 6.0, 12.0])
def test_around_a_stuck_rotor_every_wrench_is_realised_and_its_thrust_kept(own, stuck_n):
    rng = np.random.default_rng(7)
    own.set_failed_rotors({3: stuck_n})
    for _ in range(20):
        w = rng.normal(size=4) * [20.0, 1.0, 1.0, 0.1] + [50.0, 0.0, 0.0, 0.0]
        f = own.forces_from_wrench(w[0], w[1:])
        np.testing.assert_allclose(own.gamma_all @ f, w, atol=1e-12)
        assert f[3] == stuck_n
        f_prio = own.forces_yaw_last(w[0] + 50.0, w[1:] * 5.0)  # saturated more often than not
        assert f_prio[3] == stuck_n
        assert np.all((f_prio >= -1e-12) & (f_prio <= own.max_force_n + 1e-12))
        if np.all((f >= 0.0) & (f <= own.max_force_n)):  # in range: eq. (35) itself
            np.testing.assert_allclose(own.forces_yaw_last(w[0], w[1:]), f, atol=1e-12)


def test_an_impossible_set_is_refused_and_the_previous_kept(own):
    own.set_failed_rotors({2})
    with pytest.raises(ValueError, match="cannot be allocated"):
        own.set_failed_rotors(range(8))
    with pytest.raises(ValueError, match="0-7"):
        own.set_failed_rotors({8})
    with pytest.raises(ValueError, match="held thrusts"):
        own.set_failed_rotors({1: own.max_force_n + 0.1})
    with pytest.raises(ValueError, match="held thrusts"):
        own.set_failed_rotors({1: float("nan")})
    assert own.failed_rotors == {2}
    own.set_failed_rotors(())
    np.testing.assert_array_equal(own.gamma, own.gamma_all)
