"""Unit tests of controller/filters.py and controller/reference_filters.py against hand values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.filters import (
    PAPER_VELOCITY_TAU_S,
    FilterConfigError,
    FirstOrderDifferentiator,
    LowPass,
)
from controller.reference_filters import (
    CommandFilter,
    TaylorDifferentiator,
    taylor_fit_coefficients,
)

DT_S = 0.005  # the paper's 200 Hz control rate (Sec. 6)


# ------------------------------------------------------------------ first order


def test_first_order_ramp_follows_the_analytic_transient() -> None:
    # Given a ramp x = x0 + v t started from rest (estimate 0 at t = 0)
    v = np.array([0.7, -1.3, 2.0])
    x0 = np.array([1.0, 2.0, -3.0])
    f = FirstOrderDifferentiator(n=3, tau_s=PAPER_VELOCITY_TAU_S)
    f.reset(x0)
    # When it is filtered for 1 s, Then y(t) = v (1 - exp(-t / tau)) to rounding:
    # the discretisation is exact for piecewise-linear inputs.
    worst = 0.0
    for k in range(1, 201):
        t = k * DT_S
        y = f.update(x0 + v * t, DT_S)
        expected = v * (1.0 - math.exp(-t / PAPER_VELOCITY_TAU_S))
        worst = max(worst, float(np.max(np.abs(y - expected))))
    assert worst < 1e-9
    np.testing.assert_allclose(y, v, atol=1e-9)


def test_first_order_ramp_exact_with_variable_dt() -> None:
    rng = np.random.default_rng(3)
    f = FirstOrderDifferentiator(n=1, tau_s=0.02)
    f.reset([0.0])
    t = 0.0
    for _ in range(100):
        dt = float(rng.uniform(0.001, 0.01))
        t += dt
        y = f.update(np.array([2.5 * t]), dt)
        assert y[0] == pytest.approx(2.5 * (1.0 - math.exp(-t / 0.02)), abs=1e-9)


def test_first_order_constant_input_gives_zero() -> None:
    f = FirstOrderDifferentiator(n=2)
    f.reset([0.3, 0.4])
    for _ in range(10):
        y = f.update(np.array([0.3, 0.4]), DT_S)
    assert np.all(y == 0.0)


def test_first_order_yaw_crossing_pi_gives_no_spike() -> None:
    # Given a yaw ramping through +pi at 2 rad/s, measured wrapped into (-pi, pi]
    rate = 2.0
    mask = np.array([False, True])
    f_wrap = FirstOrderDifferentiator(n=2, wrap_mask=mask)
    f_ref = FirstOrderDifferentiator(n=2)  # sees the unwrapped signal
    yaw0 = math.pi - 0.1
    f_wrap.reset([0.0, yaw0])
    f_ref.reset([0.0, yaw0])
    for k in range(1, 40):
        yaw = yaw0 + rate * k * DT_S
        wrapped = math.atan2(math.sin(yaw), math.cos(yaw))
        y_w = f_wrap.update(np.array([0.0, wrapped]), DT_S)
        y_r = f_ref.update(np.array([0.0, yaw]), DT_S)
        # Then the wrapped filter matches the unwrapped one, no 2 pi / dt spike
        assert y_w[1] == pytest.approx(y_r[1], abs=1e-9)
    assert y_w[1] == pytest.approx(rate * (1 - math.exp(-39 * DT_S / 0.03)), abs=1e-9)


def test_first_order_wrap_only_on_masked_components() -> None:
    # A genuine 4-unit jump of an unmasked component is kept; the same on the masked one wraps.
    f = FirstOrderDifferentiator(n=2, tau_s=0.03, wrap_mask=[False, True])
    f.reset([0.0, 0.0])
    y = f.update(np.array([4.0, 4.0]), DT_S)
    b = (1.0 - math.exp(-DT_S / 0.03)) / DT_S
    np.testing.assert_allclose(y, [4.0 * b, (4.0 - 2 * math.pi) * b], rtol=1e-12)


def test_first_order_increment_of_exactly_pi_maps_to_plus_pi() -> None:
    for step in (math.pi, -math.pi, 3 * math.pi):
        f = FirstOrderDifferentiator(n=1, wrap_mask=[True])
        f.reset([0.0])
        y = f.update(np.array([step]), DT_S)
        b = (1.0 - math.exp(-DT_S / PAPER_VELOCITY_TAU_S)) / DT_S
        assert y[0] == pytest.approx(math.pi * b, rel=1e-12)


def test_first_order_skips_non_finite_and_keeps_the_elapsed_time() -> None:
    f = FirstOrderDifferentiator(n=1, tau_s=0.03)
    f.reset([0.0])
    f.update(np.array([1.0 * DT_S]), DT_S)
    before = f.estimate.copy()
    y = f.update(np.array([math.nan]), DT_S)
    assert not f.last_ok
    assert y[0] == before[0]
    # The next slope is taken over 2 dt, so a unit ramp stays exact.
    y = f.update(np.array([3.0 * DT_S]), DT_S)
    assert f.last_ok
    a1 = math.exp(-DT_S / 0.03)
    a2 = math.exp(-2 * DT_S / 0.03)
    assert y[0] == pytest.approx(a2 * before[0] + (1 - a2), abs=1e-12)
    assert before[0] == pytest.approx(1 - a1, abs=1e-12)


@pytest.mark.parametrize("dt", [0.0, -1e-3, math.nan, math.inf])
def test_first_order_bad_dt_is_ignored(dt: float) -> None:
    f = FirstOrderDifferentiator(n=1)
    f.reset([0.0])
    y = f.update(np.array([1.0]), dt)
    assert not f.last_ok and y[0] == 0.0


def test_first_order_wrong_shape_does_not_raise() -> None:
    f = FirstOrderDifferentiator(n=3)
    f.reset(np.zeros(3))
    y = f.update(np.zeros(4), DT_S)
    assert not f.last_ok
    assert y.shape == (3,)


def test_first_order_seeds_itself_without_reset() -> None:
    f = FirstOrderDifferentiator(n=2)
    assert np.all(f.update(np.array([5.0, 6.0]), DT_S) == 0.0)
    assert np.all(f.update(np.array([5.0, 6.0]), DT_S) == 0.0)


def test_first_order_output_is_read_only() -> None:
    f = FirstOrderDifferentiator(n=2)
    y = f.update(np.zeros(2), DT_S)
    with pytest.raises(ValueError):
        y[0] = 1.0


def test_first_order_white_noise_gain() -> None:
    rng = np.random.default_rng(11)
    sigma = 1e-3
    f = FirstOrderDifferentiator(n=1)
    f.reset([0.0])
    out = np.array([f.update(rng.normal(0.0, sigma, 1), DT_S)[0] for _ in range(20000)])
    measured = out[200:].std() / sigma
    assert measured == pytest.approx(f.noise_gain(DT_S), rel=0.05)
    assert f.noise_gain(DT_S) == pytest.approx(31.95, abs=0.01)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n": 0}, "n must be"),
        ({"n": 2, "tau_s": 0.0}, "tau_s"),
        ({"n": 2, "tau_s": math.nan}, "tau_s"),
        ({"n": 2, "wrap_mask": [True]}, "wrap_mask"),
        ({"n": 2, "wrap_mask": [1, 0]}, "wrap_mask"),
    ],
)
def test_first_order_config_errors(kwargs: dict, match: str) -> None:
    with pytest.raises(FilterConfigError, match=match):
        FirstOrderDifferentiator(**kwargs)


def test_first_order_reset_errors() -> None:
    f = FirstOrderDifferentiator(n=2)
    with pytest.raises(FilterConfigError, match="x0"):
        f.reset([1.0])
    with pytest.raises(FilterConfigError, match="x0"):
        f.reset([1.0, math.nan])
    assert issubclass(FilterConfigError, ValueError)


# ---------------------------------------------------------------------- Taylor


def _quadratic(rng: np.random.Generator, n: int) -> tuple[np.ndarray, ...]:
    return rng.normal(size=n), rng.normal(size=n), rng.normal(size=n)


def test_taylor_coefficients_reproduce_monomials() -> None:
    # Row m applied to samples of t^k / k! at t = -j dt gives delta_{mk} for k <= order.
    C = taylor_fit_coefficients(window=15, order=3, dt_s=DT_S)
    t = -np.arange(15) * DT_S
    for k in range(4):
        samples = t**k / math.factorial(k)
        np.testing.assert_allclose(C @ samples, np.eye(4)[k], atol=1e-8)


@pytest.mark.parametrize("warmup", ["hold", "grow"])
def test_taylor_exact_on_random_quadratic_after_window_fills(warmup: str) -> None:
    # Given x(t) = a + b t + c t^2 / 2 (per component) with random coefficients
    rng = np.random.default_rng(7)
    a, b, c = _quadratic(rng, 3)
    f = TaylorDifferentiator(n=3, dt_s=DT_S, order=2, window=15, warmup=warmup)
    f.reset(a)
    for k in range(1, 60):
        t = k * DT_S
        est = f.update(a + b * t + 0.5 * c * t**2)
        # Then once the window is full the value and both derivatives are exact, now.
        if k >= 14:
            np.testing.assert_allclose(est[0], a + b * t + 0.5 * c * t**2, atol=1e-9)
            np.testing.assert_allclose(est[1], b + c * t, atol=1e-9)
            np.testing.assert_allclose(est[2], c, atol=1e-9)


def test_taylor_grow_is_exact_as_soon_as_order_plus_one_samples_exist() -> None:
    rng = np.random.default_rng(8)
    a, b, c = _quadratic(rng, 2)
    f = TaylorDifferentiator(n=2, dt_s=DT_S, warmup="grow")
    f.reset(a)
    est = f.estimate
    np.testing.assert_allclose(est[0], a)
    assert np.all(est[1:] == 0.0)
    for k in range(1, 15):
        t = k * DT_S
        est = f.update(a + b * t + 0.5 * c * t**2)
        if k == 1:  # two samples: a line through them, no curvature yet
            np.testing.assert_allclose(est[1], b + 0.5 * c * DT_S, atol=1e-9)
            assert np.all(est[2] == 0.0)
        if k >= 2:
            np.testing.assert_allclose(est[1], b + c * t, atol=1e-8)
            np.testing.assert_allclose(est[2], c, atol=1e-7)


def test_taylor_order_three_is_exact_on_a_cubic() -> None:
    rng = np.random.default_rng(9)
    a, b, c = _quadratic(rng, 2)
    d = rng.normal(size=2)
    f = TaylorDifferentiator(n=2, dt_s=DT_S, order=3, window=15)
    f.reset(a, dx0=b, ddx0=c)  # hold warm-up back-fills a quadratic; the cubic starts at t=0

    def x(t: float) -> np.ndarray:
        return a + b * t + c * t**2 / 2 + d * t**3 / 6

    for k in range(1, 40):
        t = k * DT_S
        est = f.update(x(t))
    np.testing.assert_allclose(est[1], b + c * t + d * t**2 / 2, atol=1e-9)
    np.testing.assert_allclose(est[2], c + d * t, atol=1e-9)
    np.testing.assert_allclose(est[3], d, atol=1e-9)


def test_taylor_hold_reset_gives_the_given_derivatives_immediately() -> None:
    f = TaylorDifferentiator(n=2, dt_s=DT_S)
    f.reset([0.1, 0.2], dx0=[1.0, -1.0], ddx0=[3.0, 4.0])
    np.testing.assert_allclose(f.estimate, [[0.1, 0.2], [1.0, -1.0], [3.0, 4.0]], atol=1e-9)
    # and a constant history (no derivatives given) is smooth from the start
    f.reset([0.1, 0.2])
    est = f.update(np.array([0.1, 0.2]))
    np.testing.assert_allclose(est[1:], 0.0, atol=1e-9)


def test_taylor_white_noise_attenuation_matches_coefficient_norms() -> None:
    # Given i.i.d. Gaussian noise of std sigma on a constant signal
    rng = np.random.default_rng(2024)
    sigma = 5e-3  # the paper's attitude measurement noise [rad] (Sec. 6)
    f = TaylorDifferentiator(n=1, dt_s=DT_S)
    f.reset([0.0])
    out = np.empty((20000, 3))
    for k in range(20000):
        out[k] = f.update(rng.normal(0.0, sigma, 1))[:, 0]
    # Then std(estimate m) / sigma = ||C[m, :]||_2 within 10 %
    measured = out[f.window :].std(axis=0) / sigma
    np.testing.assert_allclose(measured, f.noise_gains, rtol=0.10)
    # and the documented figures for the default window hold
    np.testing.assert_allclose(f.noise_gains, [0.682, 45.2, 1245.5], rtol=1e-3)


def test_taylor_low_frequency_sinusoid_within_truncation_bound() -> None:
    # Given a 0.5 Hz, 0.1 rad sinusoid (an attitude reference of the Sec. 6 scale)
    amp, w = 0.1, 2 * math.pi * 0.5
    f = TaylorDifferentiator(n=1, dt_s=DT_S)
    f.reset([0.0], dx0=[amp * w], ddx0=[0.0])  # hold warm-up matches x(t) at t = 0
    bound = f.truncation_error_bound(amp * w**3)
    worst = np.zeros(3)
    for k in range(1, 1000):
        t = k * DT_S
        est = f.update(np.array([amp * math.sin(w * t)]))[:, 0]
        if k >= f.window:
            truth = np.array([math.sin(w * t), w * math.cos(w * t), -(w**2) * math.sin(w * t)])
            worst = np.maximum(worst, np.abs(est - amp * truth))
    # Then every error is within the Taylor-remainder bound, which is itself small:
    assert np.all(worst <= bound)
    assert bound[1] < 0.025 * amp * w  # first derivative within 2.5 %
    assert bound[2] < 0.25 * amp * w**2  # second derivative within 25 % (worst case)
    assert worst[2] < 0.12 * amp * w**2  # and within 12 % in fact (a 35 ms lag)


def test_taylor_frequency_response_at_low_frequency() -> None:
    f = TaylorDifferentiator(n=1, dt_s=DT_S)
    w = 2 * math.pi * 0.01
    H = f.frequency_response(np.array([0.01]))[:, 0]
    # value and first derivative are delay-free to first order in w
    assert H[0] == pytest.approx(1.0, abs=1e-6)
    assert H[1] == pytest.approx(1j * w, rel=1e-4)
    # the order-2 second derivative lags like a delay of half the window span
    assert abs(H[2]) == pytest.approx(w**2, rel=1e-4)
    delay_s = np.angle(H[2] / -(w**2)) / -w
    assert delay_s == pytest.approx((f.window - 1) * DT_S / 2, rel=0.02)


def test_taylor_non_finite_component_is_replaced_by_the_prediction() -> None:
    # Given a ramp in both components, When one sample of component 0 is NaN
    f = TaylorDifferentiator(n=2, dt_s=DT_S)
    f.reset([0.0, 0.0], dx0=[1.0, 2.0])
    for k in range(1, 20):
        t = k * DT_S
        sample = np.array([math.nan if k == 10 else t, 2 * t])
        est = f.update(sample)
        assert f.last_ok == (k != 10)
        # Then the prediction of a ramp is exact, so the estimate stays exact
        np.testing.assert_allclose(est[1], [1.0, 2.0], atol=1e-9)


def test_taylor_never_returns_nan_and_does_not_raise() -> None:
    f = TaylorDifferentiator(n=2, dt_s=DT_S, warmup="grow")
    est = f.update(np.array([math.nan, 1.0]))  # nothing to predict from yet
    assert not f.last_ok and np.all(np.isfinite(est))
    est = f.update(np.zeros(5))
    assert not f.last_ok and est.shape == (3, 2)
    for _ in range(3):
        est = f.update(np.array([1.0, 1.0]))
    assert f.last_ok and np.all(np.isfinite(est))


def test_taylor_seeds_itself_without_reset() -> None:
    f = TaylorDifferentiator(n=1, dt_s=DT_S)
    est = f.update(np.array([3.0]))
    np.testing.assert_array_equal(est[:, 0], [3.0, 0.0, 0.0])
    est = f.update(np.array([3.0]))
    np.testing.assert_allclose(est[:, 0], [3.0, 0.0, 0.0], atol=1e-9)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n": 1, "dt_s": 0.0}, "dt_s"),
        ({"n": 1, "dt_s": DT_S, "order": 0}, "order"),
        ({"n": 1, "dt_s": DT_S, "order": 2, "window": 2}, "window"),
        ({"n": 1, "dt_s": DT_S, "warmup": "zero"}, "warmup"),
        ({"n": 0, "dt_s": DT_S}, "n must be"),
    ],
)
def test_taylor_config_errors(kwargs: dict, match: str) -> None:
    with pytest.raises(FilterConfigError, match=match):
        TaylorDifferentiator(**kwargs)


def test_taylor_grow_rejects_initial_derivatives() -> None:
    f = TaylorDifferentiator(n=1, dt_s=DT_S, warmup="grow")
    with pytest.raises(FilterConfigError, match="hold"):
        f.reset([0.0], dx0=[1.0])


# ------------------------------------------------------------------ command filter


def test_command_filter_step_response_is_the_analytic_critically_damped_one() -> None:
    """x'' = w^2 (u - x) - 2 w x' from rest: x = u (1 - (1 + w t) e^{-wt}), its rate and acceleration."""
    w, u = 30.0, np.array([0.2, -0.1])
    f = CommandFilter(n=2, dt_s=DT_S, omega_rad_s=w)
    f.reset(np.zeros(2))
    worst = 0.0
    for k in range(1, 101):
        x, v, a = f.update(u)
        t = k * DT_S
        e = math.exp(-w * t)
        expected = np.stack(
            (u * (1 - (1 + w * t) * e), u * w * w * t * e, u * w * w * (1 - w * t) * e)
        )
        worst = max(worst, float(np.abs((np.stack((x, v, a)) - expected) / (u * w * w)).max()))
    assert worst < 1e-12  # exact discretisation: the ODE's own solution at the samples


def test_command_filter_tracks_a_ramp_with_lag_2_over_omega() -> None:
    """Type-1 steady state for a ramp: rate = slope, value lags by 2/w."""
    w, slope = 20.0, 0.5
    f = CommandFilter(n=1, dt_s=DT_S, omega_rad_s=w)
    f.reset([0.0])
    for k in range(1, 601):
        x, v, _ = f.update([slope * k * DT_S])
    # Each input is the ramp's value at the end of the period it is held over: it leads by dt/2.
    assert v[0] == pytest.approx(slope, rel=1e-3)
    assert x[0] == pytest.approx(slope * (600 * DT_S - 2.0 / w + DT_S / 2), abs=1e-6)


def test_command_filter_matches_a_fine_integration_of_its_ode() -> None:
    """Against RK4 at h/200 with the same held inputs: value, rate and acceleration agree."""
    w, h = 30.0, DT_S
    f = CommandFilter(n=1, dt_s=h, omega_rad_s=w)
    f.reset([0.1])
    rng = np.random.default_rng(1)
    x, v = 0.1, 0.0
    sub = h / 200

    def deriv(x, v, u):
        return v, w * w * (u - x) - 2.0 * w * v

    for u in np.sin(1.5 * h * np.arange(200)) + 0.05 * rng.normal(size=200):
        for _ in range(200):
            k1 = deriv(x, v, u)
            k2 = deriv(x + sub / 2 * k1[0], v + sub / 2 * k1[1], u)
            k3 = deriv(x + sub / 2 * k2[0], v + sub / 2 * k2[1], u)
            k4 = deriv(x + sub * k3[0], v + sub * k3[1], u)
            x += sub / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            v += sub / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        est = f.update([u])[:, 0]
        np.testing.assert_allclose(est, [x, v, deriv(x, v, u)[1]], atol=1e-9)


def test_command_filter_white_noise_gain_is_below_the_taylor_differentiator() -> None:
    """Acceleration noise per unit input noise: w^2 / (s + w)^2 vs the 15-sample Taylor fit."""
    rng = np.random.default_rng(0)
    noise = rng.normal(size=20000)
    f = CommandFilter(n=1, dt_s=DT_S, omega_rad_s=30.0)
    f.reset([0.0])
    acc = np.array([f.update([n])[2, 0] for n in noise])[200:]
    gain = float(np.std(acc))
    taylor = TaylorDifferentiator(n=1, dt_s=DT_S, window=15, order=2)
    acc_t = np.array([taylor.update(np.array([n]))[2, 0] for n in noise])[200:]
    assert gain < 0.7 * float(np.std(acc_t))
    assert gain < 30.0**2  # bounded by the peak of w^2 / (s + w)^2 (attained at high frequency)


def test_command_filter_config_errors() -> None:
    with pytest.raises(FilterConfigError):
        CommandFilter(n=1, dt_s=0.0, omega_rad_s=30.0)
    with pytest.raises(FilterConfigError):
        CommandFilter(n=1, dt_s=DT_S, omega_rad_s=-1.0)


# ------------------------------------------------------------------ low-pass


def test_low_pass_step_response_is_the_exact_exponential() -> None:
    # A unit step held from rest: y_k = 1 - exp(-k dt / tau) at every sample, any dt.
    f = LowPass(n=2, tau_s=0.02)
    f.reset(np.zeros(2))
    for k in range(1, 41):
        y = f.update(np.array([1.0, -2.0]), DT_S)
        expected = 1.0 - math.exp(-k * DT_S / 0.02)
        np.testing.assert_allclose(y, [expected, -2.0 * expected], rtol=1e-13)


def test_low_pass_noise_gain_matches_a_simulation() -> None:
    # White noise: std(y) / std(x) = sqrt((1 - a) / (1 + a)), here 0.3466 for tau 20 ms.
    f = LowPass(n=1, tau_s=0.02)
    f.reset(np.zeros(1))
    x = np.random.default_rng(3).normal(size=200_000)
    y = np.array([f.update(x[i : i + 1], DT_S)[0] for i in range(x.size)])
    a = math.exp(-DT_S / 0.02)
    assert f.noise_gain(DT_S) == pytest.approx(math.sqrt((1 - a) / (1 + a)), rel=1e-15)
    assert np.std(y[100:]) == pytest.approx(f.noise_gain(DT_S), rel=0.01)


def test_low_pass_holds_on_bad_samples_and_rejects_bad_config() -> None:
    f = LowPass(n=2, tau_s=0.05)
    f.reset(np.array([1.0, 2.0]))
    np.testing.assert_array_equal(f.update(np.array([math.nan, 0.0]), DT_S), [1.0, 2.0])
    np.testing.assert_array_equal(f.update(np.array([0.0, 0.0]), 0.0), [1.0, 2.0])
    with pytest.raises(FilterConfigError):
        LowPass(n=2, tau_s=0.0)
    with pytest.raises(FilterConfigError):
        LowPass(n=0, tau_s=0.1)
