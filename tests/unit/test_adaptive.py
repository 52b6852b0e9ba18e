"""Unit tests of controller/adaptive.py and adaptive_regressor.py (paper eq. 44-47 and 56)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.adaptive import (
    PAPER_BETA,
    PAPER_Q_DIAG,
    AdaptiveTerm,
    UpdateStatus,
    lyapunov_q,
    project,
)
from controller.adaptive_regressor import (
    AdaptiveConfigError,
    RbfRegressor,
    grid_centres,
    random_centres,
)

DT_S = 0.005
# Table III inner-loop gains, in xi order [p (3), psi, theta, phi, q (6)].
KP = np.array([12.0] * 3 + [6.4, 5.0, 5.0] + [150.0] * 6)
KV = np.array([8.0] * 3 + [3.0, 5.0, 5.0] + [50.0] * 6)


def _regressor(*, n_c: int = 8, bias: bool = True, seed: int = 0) -> RbfRegressor:
    C = random_centres(ranges=[[-1.0, 1.0]] * 12, count=n_c, seed=seed)
    return RbfRegressor(centres=C, width=0.8, include_bias=bias)


def _bias_only() -> RbfRegressor:
    return RbfRegressor(centres=np.zeros((0, 12)), width=1.0, include_bias=True)


# ------------------------------------------------------------------ regressor


def test_features_match_the_rbf_formula() -> None:
    rng = np.random.default_rng(1)
    reg = _regressor(n_c=10, bias=True)
    z = rng.normal(size=24)
    phi = reg.features(z)
    c = np.asarray(reg.centres)
    expected = np.exp(-np.sum((z[12:] - c) ** 2, axis=1) / (2 * 0.8**2))
    np.testing.assert_allclose(phi[:10], expected, rtol=1e-12, atol=1e-15)
    assert phi[10] == 1.0
    assert reg.n_basis == 11 and reg.n_params == 132


def test_features_with_non_contiguous_inputs() -> None:
    rng = np.random.default_rng(2)
    idx = [0, 5, 13, 23]
    C = rng.normal(size=(6, 4))
    reg = RbfRegressor(centres=C, width=1.3, input_indices=idx)
    z = rng.normal(size=24)
    expected = np.exp(-np.sum((z[idx] - C) ** 2, axis=1) / (2 * 1.3**2))
    np.testing.assert_allclose(reg.features(z), expected, rtol=1e-12)


def test_lambda_chi_equals_w_phi() -> None:
    # Lambda @ chi == W @ phi with W = chi.reshape(12, n_b) (row-major)
    rng = np.random.default_rng(3)
    reg = _regressor(n_c=5)
    z = rng.normal(size=24)
    chi = rng.normal(size=reg.n_params)
    Lam = reg.matrix(z)
    assert Lam.shape == (12, 12 * reg.n_basis)
    W = reg.weights_from_params(chi)
    np.testing.assert_allclose(Lam @ chi, W @ reg.features(z), rtol=1e-13, atol=1e-14)
    # and the transpose: Lambda^T g == outer(g, phi).ravel()
    g = rng.normal(size=12)
    np.testing.assert_allclose(Lam.T @ g, np.outer(g, reg.features(z)).ravel(), rtol=1e-13)


def test_bias_only_regressor_is_the_identity() -> None:
    reg = _bias_only()
    np.testing.assert_array_equal(reg.matrix(np.zeros(24)), np.eye(12))


def test_grid_centres_are_deterministic_and_ordered() -> None:
    C = grid_centres(ranges=[[-1.0, 1.0], [0.0, 2.0]], counts=[3, 2])
    np.testing.assert_array_equal(C, [[-1, 0], [-1, 2], [0, 0], [0, 2], [1, 0], [1, 2]])
    np.testing.assert_array_equal(grid_centres(ranges=[[1.0, 3.0]], counts=[1]), [[2.0]])


def test_random_centres_are_seeded() -> None:
    a = random_centres(ranges=[[-1, 1], [2, 3]], count=5, seed=42)
    b = random_centres(ranges=[[-1, 1], [2, 3]], count=5, seed=42)
    np.testing.assert_array_equal(a, b)
    assert np.all((a[:, 0] >= -1) & (a[:, 0] <= 1) & (a[:, 1] >= 2) & (a[:, 1] <= 3))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"centres": np.zeros((3, 11)), "width": 1.0}, "centres must have shape"),
        ({"centres": np.zeros((3, 12)), "width": 0.0}, "width"),
        ({"centres": np.zeros((0, 12)), "width": 1.0}, "no basis functions"),
        ({"centres": np.zeros((3, 2)), "width": 1.0, "input_indices": [1, 1]}, "distinct"),
        ({"centres": np.zeros((3, 1)), "width": 1.0, "input_indices": [24]}, "distinct"),
        ({"centres": np.full((1, 12), np.nan), "width": 1.0}, "finite"),
    ],
)
def test_regressor_config_errors(kwargs: dict, match: str) -> None:
    with pytest.raises(AdaptiveConfigError, match=match):
        RbfRegressor(**kwargs)


def test_grid_centres_refuses_a_huge_grid() -> None:
    with pytest.raises(AdaptiveConfigError, match="exceeds"):
        grid_centres(ranges=[[-1.0, 1.0]] * 12, counts=[3] * 12)
    with pytest.raises(AdaptiveConfigError, match="counts"):
        grid_centres(ranges=[[-1.0, 1.0]], counts=[0])
    assert issubclass(AdaptiveConfigError, ValueError)


# ----------------------------------------------------------------- projection


def test_projection_is_identity_inside_the_ball() -> None:
    rng = np.random.default_rng(4)
    chi = rng.normal(size=20)
    chi *= 0.5 / np.linalg.norm(chi)
    y = rng.normal(size=20)
    np.testing.assert_array_equal(project(chi, y, 1.0), y)
    # even pointing straight outwards
    np.testing.assert_array_equal(project(chi, chi, 1.0), chi)


def test_projection_on_the_boundary_outward_is_tangent() -> None:
    rng = np.random.default_rng(5)
    chi = rng.normal(size=20)
    chi *= 2.0 / np.linalg.norm(chi)
    y = rng.normal(size=20) + chi  # has an outward component
    assert chi @ y > 0
    p = project(chi, y, 2.0)
    assert abs(chi @ p) < 1e-12
    # the tangential part is untouched
    np.testing.assert_allclose(p, y - (chi @ y) / (chi @ chi) * chi, rtol=1e-15)


def test_projection_on_the_boundary_inward_is_unchanged() -> None:
    rng = np.random.default_rng(6)
    chi = rng.normal(size=20)
    chi *= 2.0 / np.linalg.norm(chi)
    y = rng.normal(size=20) - chi
    assert chi @ y <= 0
    np.testing.assert_array_equal(project(chi, y, 2.0), y)
    # outside the ball (an overshoot), inward is also unchanged: '=' read as '>='
    np.testing.assert_array_equal(project(1.01 * chi, y, 2.0), y)


def test_norm_stays_within_rho_after_many_projected_euler_steps() -> None:
    # Given an estimate on the sphere and errors that keep pushing it outwards
    rng = np.random.default_rng(7)
    reg = _regressor(n_c=6)
    rho = 0.5
    term = AdaptiveTerm(regressor=reg, beta=PAPER_BETA, q=PAPER_Q_DIAG, rho=rho)
    chi0 = rng.normal(size=reg.n_params)
    term.reset(chi0 * (rho / np.linalg.norm(chi0)))
    z = rng.normal(size=24) * 0.3
    de = rng.normal(size=12)
    statuses = set()
    for _ in range(2000):
        term.update(z=z, xi_err=np.zeros(12), xi_dot_err=de, dt_s=DT_S)
        statuses.add(term.last_status)
        # Then the norm never exceeds rho
        assert term.chi_norm <= rho * (1 + 1e-12)
        assert np.linalg.norm(term.chi_hat) <= rho * (1 + 1e-12)
    assert UpdateStatus.PROJECTED in statuses
    # and it ends where the ball meets the push: chi parallel to Lambda^T Q22 de
    direction = np.outer(PAPER_Q_DIAG[12:] * de, reg.features(z)).ravel()
    cos = term.chi_hat @ direction / (term.chi_norm * np.linalg.norm(direction))
    assert cos == pytest.approx(1.0, abs=1e-6)


def test_adaptive_step_equals_euler_of_the_projected_law() -> None:
    # One update == clip(chi + dt Pr[chi, (1/beta) Lambda^T B^T Q z]) computed with matrices
    rng = np.random.default_rng(8)
    reg = _regressor(n_c=4)
    Q = np.diag(np.asarray(PAPER_Q_DIAG)).copy()
    Q[12:, :12] = Q[:12, 12:] = np.diag(rng.uniform(0.1, 1.0, 12))  # a general Q with Q21 != 0
    Q[:12, :12] = np.eye(12) * 50.0
    rho = 1.0
    for scale in (0.2, 1.0):  # inside, then on the boundary
        term = AdaptiveTerm(regressor=reg, beta=PAPER_BETA, q=Q, rho=rho)
        chi0 = rng.normal(size=reg.n_params)
        chi0 *= scale * rho / np.linalg.norm(chi0)
        term.reset(chi0)
        z, e, de = rng.normal(size=24), rng.normal(size=12), rng.normal(size=12)
        # make sure the push is outward
        Lam = reg.matrix(z)
        y = Lam.T @ (Q[12:, :] @ np.concatenate((e, de))) / PAPER_BETA
        if chi0 @ y < 0:
            e, de = -e, -de
            y = -y
        expected = chi0 + DT_S * project(chi0, y, rho)
        n = np.linalg.norm(expected)
        if n > rho:
            expected *= rho / n
        delta = term.update(z=z, xi_err=e, xi_dot_err=de, dt_s=DT_S)
        np.testing.assert_allclose(term.chi_hat, expected, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(delta, Lam @ expected, rtol=1e-12, atol=1e-15)


# ---------------------------------------------------------------- update law


def test_update_vanishes_when_the_errors_are_zero() -> None:
    rng = np.random.default_rng(9)
    reg = _regressor()
    term = AdaptiveTerm(regressor=reg, beta=PAPER_BETA, q=PAPER_Q_DIAG, rho=10.0)
    chi0 = rng.normal(size=reg.n_params) * 0.1
    term.reset(chi0)
    z = rng.normal(size=24)
    for _ in range(5):
        delta = term.update(z=z, xi_err=np.zeros(12), xi_dot_err=np.zeros(12), dt_s=DT_S)
    np.testing.assert_array_equal(term.chi_hat, chi0)
    np.testing.assert_allclose(delta, reg.matrix(z) @ chi0, rtol=1e-13)


def test_paper_q_ignores_position_errors() -> None:
    # With Table III's Q (zero position block), only velocity errors adapt.
    term = AdaptiveTerm(regressor=_regressor(), beta=PAPER_BETA, q=PAPER_Q_DIAG, rho=10.0)
    term.update(z=np.zeros(24), xi_err=np.ones(12), xi_dot_err=np.zeros(12), dt_s=DT_S)
    assert term.chi_norm == 0.0


def test_update_direction_hand_computed_small_example() -> None:
    # Given n_state = 2, one RBF over dxi (z[2:4]) centred at (0, 0), sigma = 1, plus a bias
    reg = RbfRegressor(centres=[[0.0, 0.0]], width=1.0, include_bias=True, n_state=2)
    q = np.array([0.0, 0.0, 25.0, 100.0])  # Q = diag(O_2, 25, 100)
    term = AdaptiveTerm(regressor=reg, beta=5.0, q=q, rho=math.inf)
    z = np.array([0.3, -0.2, 1.0, 1.0])  # ||dxi - c||^2 = 2 -> lambda = exp(-1)
    de = np.array([0.1, -0.2])
    delta = term.update(z=z, xi_err=np.array([5.0, 5.0]), xi_dot_err=de, dt_s=0.01)
    # Then chi_dot = (1/beta) Lambda^T Q22 de with Lambda = [[l, 1, 0, 0], [0, 0, l, 1]]
    lam = math.exp(-1.0)
    g = np.array([25.0 * 0.1, 100.0 * -0.2]) / 5.0  # [0.5, -4.0]
    chi_dot = np.array([lam * g[0], g[0], lam * g[1], g[1]])
    np.testing.assert_allclose(term.chi_hat, 0.01 * chi_dot, rtol=1e-14)
    # and delta_hat = Lambda chi_hat at the new estimate
    expected_delta = 0.01 * g * (lam**2 + 1.0)
    np.testing.assert_allclose(delta, expected_delta, rtol=1e-14)
    np.testing.assert_allclose(term.delta_hat(z), expected_delta, rtol=1e-14)
    assert term.last_status == UpdateStatus.UPDATED


def _simulate_double_integrator(
    term: AdaptiveTerm, delta: np.ndarray, *, t_end_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """ddxi = alpha - delta + delta_hat (eq. 42) with alpha from eq. (23)-(25), xi_r = 0.

    Semi-implicit Euler at the control rate; returns the final (xi_err, delta_hat).
    """
    xi = np.zeros(12)
    dxi = np.zeros(12)
    delta_hat = np.zeros(12)
    for _ in range(round(t_end_s / DT_S)):
        e, de = -xi, -dxi  # errors = reference (0) - measured
        delta_hat = np.array(
            term.update(z=np.concatenate((xi, dxi)), xi_err=e, xi_dot_err=de, dt_s=DT_S)
        )
        alpha = KV * de + KP * e
        dxi = dxi + DT_S * (alpha - delta + delta_hat)
        xi = xi + DT_S * dxi
    return -xi, delta_hat


def test_paper_q_gives_stiffness_not_integral_action_on_a_constant_disturbance() -> None:
    # Given a constant disturbance, the bias regressor and Table III's Q (velocity errors only)
    delta = np.linspace(-1.0, 1.0, 12)
    term = AdaptiveTerm(regressor=_bias_only(), beta=PAPER_BETA, q=PAPER_Q_DIAG, rho=math.inf)
    e_ss, delta_hat = _simulate_double_integrator(term, delta, t_end_s=30.0)
    # Then chi_hat = (Q22/beta) xi_err: the error settles at delta / (K_P + Q22/beta), not 0
    q_over_beta = PAPER_Q_DIAG[12:] / PAPER_BETA
    np.testing.assert_allclose(e_ss, delta / (KP + q_over_beta), rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(delta_hat, q_over_beta * e_ss, rtol=1e-6, atol=1e-12)


def _lyapunov_q(p_z: np.ndarray) -> np.ndarray:
    """Q (24, 24) solving Omega^T Q + Q Omega = -p_z[i] I (eq. 52) per component pair i."""
    Q = np.zeros((24, 24))
    for i in range(12):
        Om = np.array([[0.0, 1.0], [-KP[i], -KV[i]]])
        A = np.kron(np.eye(2), Om.T) + np.kron(Om.T, np.eye(2))
        Qi = np.linalg.solve(A, -p_z[i] * np.eye(2).ravel()).reshape(2, 2)
        assert np.all(np.linalg.eigvalsh(Qi) > 0)
        Q[np.ix_([i, 12 + i], [i, 12 + i])] = Qi
    return Q


def test_lyapunov_q_estimate_converges_to_a_constant_disturbance() -> None:
    # Given the same disturbance and a positive definite Q solving eq. (52) (Theorem 1's Q),
    # scaled so that Q22/beta ~ 150 (fast enough, yet stable under Euler at 200 Hz)
    delta = np.linspace(-1.0, 1.0, 12)
    Q = _lyapunov_q(p_z=2.0 * KV * PAPER_BETA * 150.0)
    assert np.all(np.linalg.eigvalsh(Q) > 0) and np.any(Q[12:, :12])
    term = AdaptiveTerm(regressor=_bias_only(), beta=PAPER_BETA, q=Q, rho=math.inf)
    e_ss, delta_hat = _simulate_double_integrator(term, delta, t_end_s=60.0)
    # Then (Corollary 1: the constant regressor is persistently exciting) delta_hat -> delta
    np.testing.assert_allclose(delta_hat, delta, atol=1e-4)
    np.testing.assert_allclose(e_ss, 0.0, atol=1e-4)


def test_lyapunov_q_meets_theorem_1_and_reduces_to_table_iii() -> None:
    # Given Table III's velocity block and a cross block Q12 = Lambda Q22 (Lambda = 1 rad/s)
    q22 = np.asarray(PAPER_Q_DIAG[12:])
    Q = lyapunov_q(q22=q22, q12=1.0 * q22, K_P=KP, K_V=KV)
    # Then Q > 0 and P_z = -(Q Omega + Omega^T Q) of eq. (52) is diagonal and > 0
    Om = np.block([[np.zeros((12, 12)), np.eye(12)], [-np.diag(KP), -np.diag(KV)]])
    P_z = -(Q @ Om + Om.T @ Q)
    assert np.all(np.linalg.eigvalsh(Q) > 0)
    np.testing.assert_allclose(P_z, np.diag(np.concatenate((2 * q22 * KP, 2 * q22 * (KV - 1.0)))))
    # And Q12 = 0 gives Table III's Q exactly; Q12 >= Q22 K_V (P_z not > 0) is refused
    np.testing.assert_array_equal(
        lyapunov_q(q22=q22, q12=np.zeros(12), K_P=KP, K_V=KV), np.diag(PAPER_Q_DIAG)
    )
    with pytest.raises(AdaptiveConfigError):
        lyapunov_q(q22=q22, q12=q22 * KV, K_P=KP, K_V=KV)


def test_lyapunov_q_update_is_driven_by_the_sliding_error() -> None:
    # Given Q from lyapunov_q with Q12 = Lambda Q22 and a bias-only regressor
    q22, lam = np.asarray(PAPER_Q_DIAG[12:]), 0.7
    Q = lyapunov_q(q22=q22, q12=lam * q22, K_P=KP, K_V=KV)
    term = AdaptiveTerm(regressor=_bias_only(), beta=PAPER_BETA, q=Q, rho=math.inf)
    rng = np.random.default_rng(3)
    e, de = rng.normal(size=12), rng.normal(size=12)
    # Then one step adds dt / beta Q22 (de + Lambda e) to the bias weights
    delta = term.update(z=np.zeros(24), xi_err=e, xi_dot_err=de, dt_s=DT_S)
    np.testing.assert_allclose(delta, DT_S / PAPER_BETA * q22 * (de + lam * e), rtol=1e-12)


# ----------------------------------------------------------- status and errors


def test_non_finite_inputs_skip_the_update() -> None:
    rng = np.random.default_rng(10)
    reg = _regressor()
    term = AdaptiveTerm(regressor=reg, beta=PAPER_BETA, q=PAPER_Q_DIAG, rho=10.0)
    z, de = rng.normal(size=24), rng.normal(size=12)
    before = np.array(term.update(z=z, xi_err=np.zeros(12), xi_dot_err=de, dt_s=DT_S))
    chi_before = np.array(term.chi_hat)
    bad_z = z.copy()
    bad_z[3] = math.nan  # even a component the RBFs do not read
    for kwargs in (
        {"z": bad_z, "xi_err": np.zeros(12), "xi_dot_err": de, "dt_s": DT_S},
        {"z": z, "xi_err": np.full(12, math.inf), "xi_dot_err": de, "dt_s": DT_S},
        {"z": z, "xi_err": np.zeros(12), "xi_dot_err": de, "dt_s": math.nan},
        {"z": z, "xi_err": np.zeros(12), "xi_dot_err": de, "dt_s": 0.0},
        {"z": z, "xi_err": np.zeros(12), "xi_dot_err": np.zeros(3), "dt_s": DT_S},
        {"z": z, "xi_err": [0.0] * 12, "xi_dot_err": de, "dt_s": DT_S},
    ):
        out = term.update(**kwargs)
        assert term.last_status == UpdateStatus.INVALID_INPUT
        np.testing.assert_array_equal(out, before)
        np.testing.assert_array_equal(term.chi_hat, chi_before)


def test_disabled_term_returns_zero_and_does_not_adapt() -> None:
    term = AdaptiveTerm(
        regressor=_regressor(), beta=PAPER_BETA, q=PAPER_Q_DIAG, rho=1.0, enabled=False
    )
    out = term.update(z=np.zeros(24), xi_err=np.zeros(12), xi_dot_err=np.ones(12), dt_s=DT_S)
    assert term.last_status == UpdateStatus.DISABLED
    assert np.all(out == 0.0) and term.chi_norm == 0.0
    assert np.all(term.delta_hat(np.zeros(24)) == 0.0)
    term.enabled = True
    term.update(z=np.zeros(24), xi_err=np.zeros(12), xi_dot_err=np.ones(12), dt_s=DT_S)
    assert term.last_status == UpdateStatus.UPDATED and term.chi_norm > 0.0


def test_outputs_are_read_only() -> None:
    term = AdaptiveTerm(regressor=_regressor(), beta=PAPER_BETA, q=PAPER_Q_DIAG, rho=1.0)
    out = term.update(z=np.zeros(24), xi_err=np.zeros(12), xi_dot_err=np.ones(12), dt_s=DT_S)
    for a in (out, term.chi_hat, term.weights, term.regressor.features(np.zeros(24))):
        with pytest.raises(ValueError):
            a[0] = 1.0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"beta": 0.0}, "beta"),
        ({"rho": 0.0}, "rho"),
        ({"rho": math.nan}, "rho"),
        ({"q": np.ones(23)}, "q must have shape"),
        ({"q": -np.ones(24)}, "semi-definite"),
        ({"q": np.triu(np.ones((24, 24)))}, "symmetric"),
    ],
)
def test_adaptive_config_errors(kwargs: dict, match: str) -> None:
    args = {"regressor": _regressor(), "beta": PAPER_BETA, "q": PAPER_Q_DIAG, "rho": 1.0}
    args.update(kwargs)
    with pytest.raises(AdaptiveConfigError, match=match):
        AdaptiveTerm(**args)


def test_reset_rejects_an_estimate_outside_the_ball() -> None:
    reg = _regressor()
    term = AdaptiveTerm(regressor=reg, beta=PAPER_BETA, q=PAPER_Q_DIAG, rho=1.0)
    with pytest.raises(AdaptiveConfigError, match="exceeds rho"):
        term.reset(np.full(reg.n_params, 1.0))
    with pytest.raises(AdaptiveConfigError, match="shape"):
        term.reset(np.zeros(3))


# ------------------------------------------------------- composite (prediction) term


def test_prediction_term_one_step_hand_computed() -> None:
    # Given a bias-only regressor, Q = 0 (no tracking term) and Gamma_p = 10 on row 0
    gp = np.zeros(12)
    gp[0] = 10.0
    term = AdaptiveTerm(
        regressor=_bias_only(), beta=5.0, q=np.zeros(24), rho=math.inf, prediction_gain=gp
    )
    delta_meas = np.zeros(12)
    delta_meas[0] = 2.0
    zeros = np.zeros(12)
    # When one step of dt = 0.005 s is taken from chi_hat = 0
    dh = term.update(
        z=np.zeros(24), xi_err=zeros, xi_dot_err=zeros, dt_s=0.005, delta_meas=delta_meas
    )
    # Then chi_0 = (dt / beta) Gamma_p (delta_meas - 0) = 0.005 / 5 * 10 * 2 = 0.02
    assert dh[0] == pytest.approx(0.02, rel=1e-12)
    np.testing.assert_array_equal(dh[1:], 0.0)
    # And the second step uses the prediction error 2 - 0.02: 0.02 + 0.01 * 1.98
    dh = term.update(
        z=np.zeros(24), xi_err=zeros, xi_dot_err=zeros, dt_s=0.005, delta_meas=delta_meas
    )
    assert dh[0] == pytest.approx(0.02 + 0.01 * 1.98, rel=1e-12)


def test_prediction_term_converges_geometrically_to_the_measurement() -> None:
    # Given Q = 0 and a constant measured delta: chi_k = delta (1 - (1 - dt Gamma_p / beta)^k)
    gp = np.full(12, 40.0)
    term = AdaptiveTerm(
        regressor=_bias_only(), beta=5.0, q=np.zeros(24), rho=math.inf, prediction_gain=gp
    )
    delta = np.linspace(-3.0, 3.0, 12)
    zeros = np.zeros(12)
    for _ in range(100):
        dh = term.update(
            z=np.zeros(24), xi_err=zeros, xi_dot_err=zeros, dt_s=0.005, delta_meas=delta
        )
    np.testing.assert_allclose(dh, delta * (1.0 - (1.0 - 0.005 * 40.0 / 5.0) ** 100), rtol=1e-10)


def test_prediction_term_without_a_measurement_is_eq_47() -> None:
    # Given two terms alike but for Gamma_p, and no (or a non-finite) measurement
    rng = np.random.default_rng(7)
    Q = lyapunov_q(q22=np.asarray(PAPER_Q_DIAG[12:]), q12=np.full(12, 3.0), K_P=KP, K_V=KV)
    plain = AdaptiveTerm(regressor=_regressor(), beta=5.0, q=Q, rho=math.inf)
    comp = AdaptiveTerm(
        regressor=_regressor(), beta=5.0, q=Q, rho=math.inf, prediction_gain=np.full(12, 9.0)
    )
    nan = np.full(12, np.nan)
    for k in range(5):
        z, e, de = rng.normal(size=24), rng.normal(size=12), rng.normal(size=12)
        a = np.array(plain.update(z=z, xi_err=e, xi_dot_err=de, dt_s=DT_S))
        meas = None if k % 2 else nan
        b = np.array(comp.update(z=z, xi_err=e, xi_dot_err=de, dt_s=DT_S, delta_meas=meas))
        np.testing.assert_array_equal(a, b)


def test_composite_law_keeps_theorem_1_lyapunov_function_non_increasing() -> None:
    # Given the error system (49) per coordinate, e'' = -K_V e' - K_P e + Lambda chi_tilde,
    # Q from lyapunov_q (Q > 0, P_z > 0), a bias regressor and delta_meas = Lambda chi exact
    kp, kv = np.array([12.0]), np.array([8.0])
    q22, q12, beta, gp = np.array([25.0]), np.array([25.0]), 5.0, np.array([50.0])
    Q = lyapunov_q(q22=q22, q12=q12, K_P=kp, K_V=kv)
    reg = RbfRegressor(centres=np.zeros((0, 1)), width=1.0, include_bias=True, n_state=1)
    term = AdaptiveTerm(regressor=reg, beta=beta, q=Q, rho=math.inf, prediction_gain=gp)
    chi, dt = 1.5, 5e-4
    xi, dxi = 0.0, 0.0  # xi_r = 0: xi_err = -xi
    V_prev = math.inf
    for _ in range(16000):  # 8 s
        chi_hat = float(term.chi_hat[0])
        z = np.array([-xi, -dxi])
        # V of eq. (50), z = [xi_err, xi_dot_err]
        V = 0.5 * z @ Q @ z + 0.5 * beta * (chi - chi_hat) ** 2
        assert V <= V_prev + 1e-9
        V_prev = V
        term.update(
            z=np.array([xi, dxi]),
            xi_err=np.array([-xi]),
            xi_dot_err=np.array([-dxi]),
            dt_s=dt,
            delta_meas=np.array([chi]),
        )
        # plant: ddxi = alpha - delta + delta_hat with alpha = -K_P xi - K_V dxi
        ddxi = -kp[0] * xi - kv[0] * dxi - chi + chi_hat
        dxi += dt * ddxi
        xi += dt * dxi
    # Then the estimate converges (the prediction term gives it directly) and the error too
    assert float(term.chi_hat[0]) == pytest.approx(chi, abs=1e-6)
    assert abs(xi) < 1e-6


@pytest.mark.parametrize("gp", [np.full(12, -1.0), np.full(11, 1.0), np.full(12, np.nan)])
def test_prediction_gain_config_errors(gp: np.ndarray) -> None:
    with pytest.raises(AdaptiveConfigError, match="prediction_gain"):
        AdaptiveTerm(regressor=_bias_only(), beta=5.0, q=PAPER_Q_DIAG, rho=1.0, prediction_gain=gp)
