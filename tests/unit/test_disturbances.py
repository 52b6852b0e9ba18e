"""Unit tests of plant/disturbances.py against hand-computed values of eqs. (73)-(74)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant.disturbances import (
    DisturbanceConfig,
    DisturbanceConfigError,
    aerodynamic_force_peaks_n,
    aerodynamic_gain_matrix,
    aerodynamic_wrench,
    joint_friction_torque,
)

ZERO3 = np.zeros(3)


# ----------------------------------------------------------------------- eq. (73)


def test_aero_gust_peak_for_unit_x_velocity() -> None:
    # Given v_b = (1, 0, 0, 0, 0, 0) at t = 22.5 s: sin(2 pi 2.5 / 10) = 1, ||v_b|| = 1,
    # then d = K_w v_b = (10, 0, 0, 0, 0, 0) N.
    d = aerodynamic_wrench(22.5, np.array([1.0, 0.0, 0.0]), ZERO3)
    np.testing.assert_allclose(d, [10.0, 0, 0, 0, 0, 0], atol=1e-12)


def test_aero_hand_example_with_translation_and_rotation() -> None:
    # v = (0.3, -0.4, 0), omega = (0, 0, 1.2): ||v_b|| = sqrt(0.09 + 0.16 + 1.44) = 1.3.
    # At t = 20 + 10/12 s the gust factor is sin(pi/6) = 1/2, so d = K_w * 0.65 * v_b:
    # force 6.5 * (0.3, -0.4, 0) = (1.95, -2.6, 0) N, torque 0.65 * (0, 0, 1.2) = (0, 0, 0.78) N m.
    d = aerodynamic_wrench(20.0 + 10.0 / 12.0, np.array([0.3, -0.4, 0.0]), np.array([0, 0, 1.2]))
    np.testing.assert_allclose(d, [1.95, -2.6, 0.0, 0.0, 0.0, 0.78], atol=1e-12)


def test_aero_changes_sign_over_the_gust_period() -> None:
    v = np.array([0.0, 0.5, 0.0])
    up = aerodynamic_wrench(22.5, v, ZERO3)
    down = aerodynamic_wrench(27.5, v, ZERO3)  # sin(3 pi / 2) = -1
    np.testing.assert_allclose(up[1], 10.0 * 0.5 * 0.5, atol=1e-12)
    np.testing.assert_allclose(down, -up, atol=1e-12)
    np.testing.assert_allclose(aerodynamic_wrench(25.0, v, ZERO3), np.zeros(6), atol=1e-12)


@pytest.mark.parametrize("t_s", [0.0, 10.0, 19.999])
def test_aero_is_zero_before_onset(t_s: float) -> None:
    d = aerodynamic_wrench(t_s, np.array([3.0, -2.0, 1.0]), np.array([0.5, 0.1, 0.2]))
    np.testing.assert_array_equal(d, np.zeros(6))


def test_aero_honours_custom_gains_and_timing() -> None:
    K_w = aerodynamic_gain_matrix(force_gain=2.0, torque_gain=0.5)
    np.testing.assert_array_equal(np.diag(K_w), [2, 2, 2, 0.5, 0.5, 0.5])
    # t_w = 0, T_w = 4: at t = 1 s the gust factor is 1; v_b = (0, 0, 2, 0, 0, 0), ||v_b|| = 2.
    d = aerodynamic_wrench(1.0, np.array([0, 0, 2.0]), ZERO3, K_w=K_w, t_w_s=0.0, T_w_s=4.0)
    np.testing.assert_allclose(d, [0, 0, 8.0, 0, 0, 0], atol=1e-12)


# ----------------------------------------------------------------------- eq. (74)


def test_friction_hand_example() -> None:
    # dq = (3, 4, 0, 0, 0, 0) rad/s: ||dq|| = 5, tau_f = -0.02 * 5 * dq = (-0.3, -0.4, 0, ...).
    tau = joint_friction_torque(np.array([3.0, 4.0, 0, 0, 0, 0]))
    np.testing.assert_allclose(tau, [-0.3, -0.4, 0, 0, 0, 0], atol=1e-12)


def test_friction_opposes_motion_and_is_quadratic() -> None:
    rng = np.random.default_rng(74)
    for _ in range(20):
        dq = rng.normal(size=6)
        tau = joint_friction_torque(dq)
        np.testing.assert_allclose(tau, -0.02 * np.linalg.norm(dq) * dq, atol=1e-15)
        assert tau @ dq < 0.0  # dissipative
        np.testing.assert_allclose(joint_friction_torque(2.0 * dq), 4.0 * tau, atol=1e-12)
    np.testing.assert_array_equal(joint_friction_torque(np.zeros(6)), np.zeros(6))


def test_friction_accepts_a_matrix_coefficient() -> None:
    F = np.diag([0.02, 0.04, 0, 0, 0, 0])
    tau = joint_friction_torque(np.array([3.0, 4.0, 0, 0, 0, 0]), F=F)
    np.testing.assert_allclose(tau, [-0.3, -0.8, 0, 0, 0, 0], atol=1e-12)


# ----------------------------------------------------------------- configuration


def test_config_defaults_are_the_papers() -> None:
    cfg = DisturbanceConfig()
    np.testing.assert_array_equal(cfg.K_w, np.diag([10.0, 10, 10, 1, 1, 1]))
    assert (cfg.t_w_s, cfg.T_w_s, cfg.joint_friction_gain) == (20.0, 10.0, 0.02)
    v, w = np.array([0.3, -0.2, 0.1]), np.array([0.05, 0.0, -0.1])
    np.testing.assert_array_equal(
        cfg.aerodynamic_wrench(23.0, v, w), aerodynamic_wrench(23.0, v, w)
    )
    dq = np.array([0.1, -0.2, 0.3, 0.0, 0.5, -0.6])
    np.testing.assert_array_equal(cfg.joint_friction_torque(dq), joint_friction_torque(dq))


def test_config_disabled_gives_zeros() -> None:
    cfg = DisturbanceConfig(aerodynamic_enabled=False, joint_friction_enabled=False)
    d = cfg.aerodynamic_wrench(22.5, np.array([1.0, 0, 0]), ZERO3)
    np.testing.assert_array_equal(d, np.zeros(6))
    np.testing.assert_array_equal(cfg.joint_friction_torque(np.ones(6)), np.zeros(6))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"force_gain": -1.0}, "force_gain must be >= 0"),
        ({"joint_friction_gain": -0.1}, "joint_friction_gain must be >= 0"),
        ({"T_w_s": 0.0}, "T_w_s must be > 0"),
        ({"t_w_s": math.nan}, "t_w_s must be a finite number"),
        ({"torque_gain": "1"}, "torque_gain must be a finite number"),
    ],
)
def test_config_rejects_bad_values(kwargs: dict, match: str) -> None:
    with pytest.raises(DisturbanceConfigError, match=match):
        DisturbanceConfig(**kwargs)


def test_force_peaks_over_samples() -> None:
    # Constant v = (1, -0.5, 0.2) from t = 20 s: peaks at |sin| = 1, ||v|| = sqrt(1.29).
    t = np.linspace(0.0, 40.0, 16001)
    v = np.tile([1.0, -0.5, 0.2], (t.size, 1))
    peaks = aerodynamic_force_peaks_n(t, v, np.zeros_like(v))
    np.testing.assert_allclose(peaks, 10.0 * math.sqrt(1.29) * np.array([1.0, 0.5, 0.2]))
