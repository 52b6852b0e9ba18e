"""Numerical differentiators for the inner loop (paper Sec. 3.3.2 and Sec. 6).

Two filters, both pure (no clock: the caller passes the sample time) and both
allocation-free per step:

* :class:`FirstOrderDifferentiator` -- the "suitable first-order filter with a
  time constant of 0.03 s" that the paper (Sec. 6) uses to obtain dxi from the
  measured positions, the dirty derivative ``s / (tau s + 1)``.
* :class:`TaylorDifferentiator` -- the noise-robust differentiator of the
  paper's ref. [36], used for the first and second time derivatives of the
  roll/pitch references theta_r, phi_r that eq. (31)-(32) need: a causal
  sliding-window least-squares fit of a truncated Taylor polynomial about the
  newest sample (an FIR filter, see the class docstring for its properties).

Conventions shared by both (house style: the hot loop never raises):

* ``update`` returns a **read-only view of an internal buffer** that is
  overwritten by the next ``update``/``reset``; copy it to keep it.
* A non-finite sample (or, for the first-order filter, a non-positive or
  non-finite ``dt_s``) is not used; ``last_ok`` turns ``False`` for that call
  and the filter coasts (see each class).  Configuration errors raise
  :class:`FilterConfigError` at construction or on ``reset``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import numpy as np

Array = np.ndarray

_TWO_PI = 2.0 * math.pi

#: Time constant of the paper's velocity filter (Sec. 6) [s].
PAPER_VELOCITY_TAU_S = 0.03


class FilterConfigError(ValueError):
    """A differentiator was configured or reset with inconsistent values."""


def _readonly_view(a: Array) -> Array:
    v = a.view()
    v.flags.writeable = False
    return v


def _as_finite_vector(x: object, n: int, what: str) -> Array:
    a = np.array(x, dtype=float)
    if a.shape != (n,):
        raise FilterConfigError(f"{what} must have shape ({n},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise FilterConfigError(f"{what} must be finite, got {a}")
    return a


# --------------------------------------------------------------------- first order


class FirstOrderDifferentiator:
    """Dirty derivative ``H(s) = s / (tau s + 1)`` of a vector signal (paper Sec. 6).

    Discretisation (exact for piecewise-linear inputs, "triangle hold")
    -----------------------------------------------------------------
    ``H(s) = (1 / (tau s + 1)) s``: the filter is a first-order lag driven by
    the input's slope.  If the input is linear between samples, its slope on
    ``(t_{k-1}, t_k]`` is the constant ``(x_k - x_{k-1}) / dt``, and the lag
    integrates exactly over the step:

    .. math::  y_k = a\\, y_{k-1} + (1 - a)\\, \\frac{x_k - x_{k-1}}{dt},
               \\qquad a = e^{-dt/\\tau}.

    This is the first-order-hold equivalent of ``H(s)``.  It is chosen over
    Tustin because (i) it is exact, not just second-order accurate, for the
    ramps that dominate position signals, so a ramp of slope ``v`` from rest
    gives ``y(t_k) = v (1 - exp(-t_k / tau))`` to rounding; (ii) its pole
    ``a`` is the exact image of the pole ``-1/tau`` for any ``dt`` (Tustin's
    ``(2 tau - dt) / (2 tau + dt)`` is warped and turns negative, i.e.
    oscillatory, for ``dt > 2 tau``); (iii) a variable ``dt`` costs nothing
    extra.
    A constant input gives exactly zero.

    White measurement noise of std ``sigma`` on ``x`` gives an estimate with std
    ``sigma * (1 - a) / dt * sqrt(2 / (1 + a))`` (:meth:`noise_gain`): with
    the paper's ``tau = 0.03 s`` at ``dt = 5 ms`` that is 31.95 1/s, so 1 mm of
    position noise becomes 3.2 cm/s of velocity noise.

    Angles: components flagged in ``wrap_mask`` have their increment
    ``x_k - x_{k-1}`` wrapped into ``(-pi, pi]``, so a yaw crossing +-pi gives
    no spike (the true change per sample must stay below pi).

    Parameters
    ----------
    n : int
        Signal dimension.
    tau_s : float
        Time constant tau [s], > 0.  Default: the paper's 0.03 s.
    wrap_mask : sequence of bool, shape (n,), optional
        ``True`` for angle components [rad] whose increments are wrapped.

    Notes
    -----
    Before the first :meth:`reset`, the first :meth:`update` seeds the filter
    with its sample and returns zeros.  If a sample is skipped (non-finite),
    its ``dt_s`` is added to the next valid interval, so the next slope is
    taken over the true elapsed time.
    """

    def __init__(
        self,
        *,
        n: int,
        tau_s: float = PAPER_VELOCITY_TAU_S,
        wrap_mask: Sequence[bool] | Array | None = None,
    ) -> None:
        if int(n) != n or n < 1:
            raise FilterConfigError(f"n must be a positive integer, got {n}")
        if not (math.isfinite(tau_s) and tau_s > 0.0):
            raise FilterConfigError(f"tau_s must be finite and > 0, got {tau_s}")
        self._n = int(n)
        self._tau_s = float(tau_s)
        if wrap_mask is None:
            mask = np.zeros(self._n, dtype=bool)
        else:
            mask = np.asarray(wrap_mask)
            if mask.shape != (self._n,) or mask.dtype != bool:
                raise FilterConfigError(
                    f"wrap_mask must be a boolean array of shape ({self._n},), "
                    f"got dtype {mask.dtype} shape {mask.shape}"
                )
        # A Python tuple: the loop over the (usually one or two) wrapped components
        # is cheaper than masked numpy arithmetic over the whole vector.
        self._wrap_idx: tuple[int, ...] = tuple(int(i) for i in np.flatnonzero(mask))
        self._x_prev = np.zeros(self._n)
        self._y = np.zeros(self._n)
        self._dx = np.zeros(self._n)  # scratch: the increment
        self._y_out = _readonly_view(self._y)
        self._initialised = False
        self._skipped_s = 0.0
        self._cached_dt_s = math.nan
        # Coefficients as (n,) arrays: ufuncs with a Python-float operand cost ~3x more.
        self._a_vec = np.zeros(self._n)
        self._b_vec_per_s = np.zeros(self._n)
        self.last_ok = True

    @property
    def n(self) -> int:
        """Signal dimension."""
        return self._n

    @property
    def tau_s(self) -> float:
        """Time constant [s]."""
        return self._tau_s

    @property
    def estimate(self) -> Array:
        """Current derivative estimate, shape (n,), read-only view [unit of x / s]."""
        return self._y_out

    def noise_gain(self, dt_s: float) -> float:
        """White-noise gain std(y) / std(noise on x) at a constant sample time [1/s].

        ``y = (1-a)/dt (1 - z^-1)/(1 - a z^-1) x``; the impulse response is
        ``h_0 = 1, h_k = -(1-a) a^(k-1)``, so ``sum h^2 = 2 / (1 + a)``.
        """
        a = math.exp(-dt_s / self._tau_s)
        return (1.0 - a) / dt_s * math.sqrt(2.0 / (1.0 + a))

    def reset(
        self, x0: Sequence[float] | Array, *, dx0: Sequence[float] | Array | None = None
    ) -> None:
        """Restart from the sample ``x0`` (n,) with derivative estimate ``dx0`` (default 0)."""
        self._x_prev[:] = _as_finite_vector(x0, self._n, "x0")
        self._y[:] = 0.0 if dx0 is None else _as_finite_vector(dx0, self._n, "dx0")
        self._skipped_s = 0.0
        self._initialised = True
        self.last_ok = True

    def update(self, x: Array, dt_s: float) -> Array:
        """Filter one sample and return the derivative estimate.

        Parameters
        ----------
        x : (n,) float ndarray, the new sample [any unit].
        dt_s : float
            Time since the previous sample [s], > 0.

        Returns
        -------
        (n,) read-only view of the estimate dx/dt [unit of x / s], overwritten by
        the next call.  On invalid input the previous estimate is returned and
        ``last_ok`` is ``False``.
        """
        try:
            if not (dt_s > 0.0 and math.isfinite(dt_s)):
                self.last_ok = False
                return self._y_out
            # x.x is finite iff every component is (or overflows above ~1e154: garbage anyway).
            if not math.isfinite(x.dot(x)):
                self._skipped_s += dt_s
                self.last_ok = False
                return self._y_out
            if not self._initialised:
                self._x_prev[:] = x
                self._initialised = True
                self._skipped_s = 0.0
                self.last_ok = True
                return self._y_out
            if self._skipped_s:
                dt_s += self._skipped_s
                self._skipped_s = 0.0
            if dt_s != self._cached_dt_s:
                a = math.exp(-dt_s / self._tau_s)
                self._a_vec.fill(a)
                self._b_vec_per_s.fill((1.0 - a) / dt_s)
                self._cached_dt_s = dt_s
            d = self._dx
            np.subtract(x, self._x_prev, out=d)
            for i in self._wrap_idx:
                di = float(d[i])
                if di > math.pi or di <= -math.pi:
                    r = math.remainder(di, _TWO_PI)  # in [-pi, pi]
                    d[i] = r + _TWO_PI if r <= -math.pi else r
            self._x_prev[:] = x
            # y = a y + (1 - a) d / dt
            np.multiply(self._y, self._a_vec, out=self._y)
            np.multiply(d, self._b_vec_per_s, out=d)
            np.add(self._y, d, out=self._y)
            self.last_ok = True
        except (ValueError, TypeError, IndexError, AttributeError):
            self.last_ok = False
        return self._y_out


# ------------------------------------------------------------------------- Taylor


def taylor_fit_coefficients(*, window: int, order: int, dt_s: float) -> Array:
    """FIR matrix of the causal least-squares Taylor fit about the newest sample.

    The window holds samples at ``t_j = -j dt`` (``j = 0`` newest) and the model
    is ``x(t) = sum_m a_m t^m / m!`` for ``m = 0..order``, so ``a_m`` is the
    m-th derivative at the newest sample.  The least-squares solution is
    ``a = C x_win`` with ``C = pinv(V)``, ``V[j, m] = t_j^m / m!``.

    Parameters
    ----------
    window : int
        Number of samples N >= order + 1.
    order : int
        Polynomial order >= 0.
    dt_s : float
        Sample time [s].

    Returns
    -------
    (order + 1, window) array ``C``; column ``j`` weights the sample of age
    ``j`` (column 0 is the newest).  Row ``m`` has unit 1/s^m.
    """
    # Fit in sample units (t = -j) for conditioning, then scale row m by dt^-m.
    j = np.arange(window, dtype=float)
    V = np.stack([(-j) ** m / math.factorial(m) for m in range(order + 1)], axis=1)
    C_unit = np.linalg.pinv(V)
    scale = np.array([dt_s ** (-m) for m in range(order + 1)])
    return C_unit * scale[:, None]


class TaylorDifferentiator:
    """Sliding-window Taylor-series differentiator (paper Sec. 3.3.2, ref. [36]).

    At each sample the last ``window`` samples (ages ``j = 0..N-1``, times
    ``t_j = -j dt``) are fitted in the least-squares sense by the truncated
    Taylor polynomial ``x(t) = sum_{m=0}^{order} a_m t^m / m!`` about the newest
    sample; ``a_m`` estimates the m-th derivative *now*.  This is the
    delay-free member of the algebraic (Jacobi) differentiators of Mboup,
    Join and Fliess, equivalently a Savitzky-Golay filter evaluated at the
    window's end.  The fit is a fixed FIR filter ``a = C x_win`` with ``C``
    precomputed once for ``dt_s`` (:func:`taylor_fit_coefficients`); per step
    the filter writes one row of a ring buffer and does one (order+1, N) x
    (N, n) product against a column-rotated copy of ``C``.

    Properties
    ----------
    * **Exact, no delay, for polynomials**: any polynomial of degree <= order
      is reproduced exactly by the fit, so its value and derivatives up to
      ``order`` are returned exactly at the current time (no lag).
    * **Truncation error** otherwise: with ``|x^(order+1)| <= M`` on the
      window, the error of derivative ``m`` is at most
      ``M / (order+1)! * sum_j |C[m, j]| |t_j|^(order+1)``
      (:meth:`truncation_error_bound`).  For order 2 the second-derivative
      estimate behaves, for signals with a third derivative, roughly like the
      second derivative delayed by about half the window.
    * **White-noise attenuation**: i.i.d. noise of std ``sigma`` on the input
      gives estimates with std ``sigma * ||C[m, :]||_2`` (:attr:`noise_gains`).

    Default window: 15 samples (70 ms span at ``dt = 5 ms``), order 2.  Its
    figures at 200 Hz (``noise_gains``, and the frequency below which the
    complex error ``|H_m(f) - (j 2 pi f)^m| / (2 pi f)^m`` stays under 10%):

    ======  ==========  ================  ================  ==========  ==========
    window  gain x [-]  gain dx [1/s]     gain d2x [1/s^2]  dx: 10% at  d2x: 10% at
    ======  ==========  ================  ================  ==========  ==========
    9       0.81        94.8              4558              4.1 Hz      0.80 Hz
    15      0.68        45.2              1246              2.3 Hz      0.46 Hz
    21      0.60        27.7              534               1.6 Hz      0.32 Hz
    31      0.51        15.6              201               1.1 Hz      0.21 Hz
    ======  ==========  ================  ================  ==========  ==========

    The attitude loop of Table III (``k_P = k_V = 5``) has a natural frequency
    of 0.36 Hz, and theta_r, phi_r follow the position loop (about 0.55 Hz)
    and the 10 s disturbance period, so N = 15 keeps the second-derivative
    error under 10% at those frequencies while cutting the noise of a
    3-point second difference (gain ``sqrt(6)/dt^2 = 98000``) by ~80x.  A
    classical -3 dB bandwidth is not a useful figure here: the delay-free
    endpoint fit *peaks* (up to x1.56 for dx at N = 15, near 10 Hz) before
    rolling off; :meth:`frequency_response` gives the full response.

    Parameters
    ----------
    n : int
        Signal dimension.
    dt_s : float
        Fixed sample time [s], > 0; ``update`` must be called once per period.
    order : int
        Taylor order >= 1 (default 2: value, first and second derivative).
    window : int
        Samples in the fit, >= order + 1 (default 15).
    warmup : {"hold", "grow"}
        What the filter assumes before ``window`` samples exist.  ``"hold"``
        (default): ``reset(x0, dx0, ddx0)`` back-fills the history with the
        Taylor polynomial through ``x0`` (constant if no derivatives are given),
        so the output is smooth from the first step -- right for a controller
        starting from rest.  ``"grow"``: the fit uses the samples available,
        of order ``min(order, count - 1)`` (so it is exact for polynomials as
        soon as ``order + 1`` samples exist, but very noisy at first).

    Notes
    -----
    Without a prior :meth:`reset`, the first valid sample seeds the filter
    (``"hold"``: as a constant history).  A non-finite component is replaced
    by the one-step prediction of the current fit, which keeps the sample
    grid regular; ``last_ok`` is then ``False``.
    """

    def __init__(
        self,
        *,
        n: int,
        dt_s: float,
        order: int = 2,
        window: int = 15,
        warmup: Literal["hold", "grow"] = "hold",
    ) -> None:
        if int(n) != n or n < 1:
            raise FilterConfigError(f"n must be a positive integer, got {n}")
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise FilterConfigError(f"dt_s must be finite and > 0, got {dt_s}")
        if int(order) != order or order < 1:
            raise FilterConfigError(f"order must be an integer >= 1, got {order}")
        if int(window) != window or window < order + 1:
            raise FilterConfigError(
                f"window must be an integer >= order + 1 = {order + 1}, got {window}"
            )
        if warmup not in ("hold", "grow"):
            raise FilterConfigError(f"warmup must be 'hold' or 'grow', got {warmup!r}")
        self._n, self._dt_s, self._order, self._N = int(n), float(dt_s), int(order), int(window)
        self._warmup = warmup
        N, k = self._N, self._order + 1
        self._C = taylor_fit_coefficients(window=N, order=self._order, dt_s=self._dt_s)
        # _rolled[h][:, p]: weight of ring row p when the next write goes to row h,
        # i.e. the newest sample is in row h-1 and row p holds age (h - 1 - p) mod N.
        self._rolled = np.empty((N, k, N))
        p = np.arange(N)
        for h in range(N):
            self._rolled[h] = self._C[:, (h - 1 - p) % N]
        # _grow[c]: fit over c samples in rows 0..c-1 (newest in row c-1), order min(order, c-1).
        self._grow = np.zeros((N, k, N))
        for c in range(1, N):
            kc = min(self._order, c - 1)
            Cc = taylor_fit_coefficients(window=c, order=kc, dt_s=self._dt_s)
            self._grow[c, : kc + 1, :c] = Cc[:, (c - 1 - np.arange(c))]
        # One-step prediction x(t + dt) = sum_m a_m dt^m / m!.
        self._predict = np.array([self._dt_s**m / math.factorial(m) for m in range(k)])
        self._ring = np.zeros((N, self._n))
        self._est = np.zeros((k, self._n))
        self._est_out = _readonly_view(self._est)
        self._head = 0
        self._count = 0
        self.last_ok = True

    # ---------------------------------------------------------------- properties

    @property
    def n(self) -> int:
        """Signal dimension."""
        return self._n

    @property
    def dt_s(self) -> float:
        """Sample time the coefficients were computed for [s]."""
        return self._dt_s

    @property
    def order(self) -> int:
        """Taylor order: the highest derivative estimated."""
        return self._order

    @property
    def window(self) -> int:
        """Number of samples in the fit."""
        return self._N

    @property
    def coefficients(self) -> Array:
        """FIR matrix ``C`` (order+1, window), column ``j`` = sample of age ``j``."""
        return _readonly_view(self._C)

    @property
    def noise_gains(self) -> Array:
        """(order+1,) std of estimate m / std of white input noise, ``||C[m, :]||_2`` [1/s^m]."""
        return np.linalg.norm(self._C, axis=1)

    @property
    def estimate(self) -> Array:
        """Current estimate (order+1, n): row m is d^m x / dt^m, read-only view."""
        return self._est_out

    def truncation_error_bound(self, max_abs_next_derivative: float | Array) -> Array:
        """Bound on the fit error from the first neglected Taylor term.

        Parameters
        ----------
        max_abs_next_derivative : float or (n,)
            ``M >= |d^(order+1) x / dt^(order+1)|`` over the window [unit / s^(order+1)].

        Returns
        -------
        (order+1,) or (order+1, n): ``M / (order+1)! * sum_j |C[m, j]| |t_j|^(order+1)``,
        the worst-case error of estimate m [unit / s^m] once the window is full.
        """
        q = self._order + 1
        t_pow = (np.arange(self._N) * self._dt_s) ** q / math.factorial(q)
        s = np.abs(self._C) @ t_pow
        return np.multiply.outer(s, np.asarray(max_abs_next_derivative, dtype=float))

    def frequency_response(self, freq_hz: Array) -> Array:
        """Complex response of each estimator, shape (order+1, len(freq_hz)).

        ``H_m(f) = sum_j C[m, j] exp(-i 2 pi f j dt)``; the ideal is ``(i 2 pi f)^m``.
        """
        f = np.atleast_1d(np.asarray(freq_hz, dtype=float))
        E = np.exp(-2j * np.pi * np.outer(np.arange(self._N) * self._dt_s, f))
        return self._C @ E

    # ------------------------------------------------------------------ stepping

    def reset(
        self,
        x0: Sequence[float] | Array,
        *,
        dx0: Sequence[float] | Array | None = None,
        ddx0: Sequence[float] | Array | None = None,
    ) -> None:
        """Restart with ``x0`` (n,) as the newest sample.

        ``"hold"`` warm-up: the history is back-filled with
        ``x0 + dx0 t + ddx0 t^2 / 2`` at ``t = -j dt`` (missing derivatives are 0),
        so the estimate is exactly ``(x0, dx0, ddx0, 0...)``.  ``"grow"``: ``x0`` is
        the only sample; ``dx0`` and ``ddx0`` are not accepted.
        """
        x0a = _as_finite_vector(x0, self._n, "x0")
        if self._warmup == "grow" and (dx0 is not None or ddx0 is not None):
            raise FilterConfigError("dx0/ddx0 need warmup='hold'")
        if ddx0 is not None and self._order < 2:
            raise FilterConfigError("ddx0 needs order >= 2")
        derivs = [x0a]
        for name, d in (("dx0", dx0), ("ddx0", ddx0)):
            derivs.append(np.zeros(self._n) if d is None else _as_finite_vector(d, self._n, name))
        self._ring[:] = 0.0
        self._est[:] = 0.0
        self.last_ok = True
        if self._warmup == "grow":
            self._ring[0] = x0a
            self._head, self._count = 1 % self._N, 1
            self._est[0] = x0a
            return
        # Head at 0: the newest sample (age 0) is in row N-1, age j in row N-1-j.
        ages_s = np.arange(self._N) * self._dt_s
        hist = (
            derivs[0][None, :] - np.outer(ages_s, derivs[1]) + np.outer(0.5 * ages_s**2, derivs[2])
        )
        self._ring[:] = hist[::-1]
        self._head, self._count = 0, self._N
        # The fit of this history is (x0, dx0, ddx0, 0, ...) up to rounding: set it exactly.
        for m in range(min(3, self._order + 1)):
            self._est[m] = derivs[m]

    def update(self, x: Array) -> Array:
        """Add the sample taken ``dt_s`` after the previous one; return the estimate.

        Parameters
        ----------
        x : (n,) float ndarray, the new sample.

        Returns
        -------
        (order+1, n) read-only view: row 0 the smoothed value, row m the m-th
        derivative [unit / s^m], overwritten by the next call.
        """
        try:
            if not math.isfinite(x.dot(x)):
                x = self._repair(x)
                if x is None:
                    return self._est_out
            else:
                self.last_ok = True
            if self._count == 0:
                if self._warmup == "hold":
                    self.reset(x)
                    return self._est_out
                self._head = 0
            h = self._head
            self._ring[h] = x
            h += 1
            if h == self._N:
                h = 0
            self._head = h
            if self._count < self._N:
                self._count += 1
                coef = self._grow[self._count] if self._count < self._N else self._rolled[h]
            else:
                coef = self._rolled[h]
            np.dot(coef, self._ring, out=self._est)
        except (ValueError, TypeError, IndexError, AttributeError):
            self.last_ok = False
        return self._est_out

    def _repair(self, x: Array) -> Array | None:
        """Replace non-finite components by the one-step prediction (slow path)."""
        xa = np.asarray(x, dtype=float)
        ok = np.isfinite(xa)
        if ok.all():  # x.x overflowed; the sample is finite
            self.last_ok = True
            return xa
        self.last_ok = False
        if self._count == 0:
            return None
        return np.where(ok, xa, self._predict @ self._est)


class LowPass:
    """First-order low-pass ``1 / (tau s + 1)`` of a vector signal, exact for a held input.

    ``y_k = a y_{k-1} + (1 - a) x_k`` with ``a = exp(-dt / tau)``: the zero-order-hold
    image of the pole ``-1/tau`` (no warping, never oscillatory). White noise of std
    ``sigma`` on ``x`` leaves ``sigma sqrt((1 - a) / (1 + a))`` (:meth:`noise_gain`).
    A non-finite sample is not used (the output holds).

    Parameters
    ----------
    n : int, the signal dimension.
    tau_s : float, the time constant [s], > 0.
    """

    def __init__(self, *, n: int, tau_s: float) -> None:
        if int(n) != n or n < 1:
            raise FilterConfigError(f"n must be a positive integer, got {n}")
        if not (math.isfinite(tau_s) and tau_s > 0.0):
            raise FilterConfigError(f"tau_s must be finite and > 0, got {tau_s}")
        self._tau_s = float(tau_s)
        self._y = np.zeros(int(n))
        self._y_out = _readonly_view(self._y)
        self._cached_dt_s = math.nan
        self._a = 0.0

    @property
    def tau_s(self) -> float:
        """Time constant [s]."""
        return self._tau_s

    def noise_gain(self, dt_s: float) -> float:
        """std(y) / std(x) for white x at a constant sample time: sqrt((1 - a) / (1 + a))."""
        a = math.exp(-dt_s / self._tau_s)
        return math.sqrt((1.0 - a) / (1.0 + a))

    def reset(self, x0: Sequence[float] | Array) -> None:
        """Start settled at ``x0`` (n,)."""
        self._y[:] = _as_finite_vector(x0, self._y.shape[0], "x0")

    def update(self, x: Array, dt_s: float) -> Array:
        """Filter one sample ``x`` (n,) held over ``dt_s`` [s]; returns a read-only view of y."""
        if not (dt_s > 0.0 and math.isfinite(dt_s) and math.isfinite(x.dot(x))):
            return self._y_out
        if dt_s != self._cached_dt_s:
            self._a = math.exp(-dt_s / self._tau_s)
            self._cached_dt_s = dt_s
        self._y *= self._a
        self._y += (1.0 - self._a) * x
        return self._y_out


class CommandFilter:
    """Second-order critically damped command filter x'' = w^2 (u - x) - 2 w x'.

    Its states are an exact (value, rate, acceleration) triple of a smooth signal
    that follows the input ``u`` with bandwidth ``omega_rad_s``: no numerical
    differentiation, so input noise reaches the acceleration through
    w^2 / (s + w)^2 (about w^2 = 900 s^-2 at most for w = 30) and not through the
    1246 s^-2 white-noise gain of the 15-sample Taylor fit. ``update`` advances the
    linear ODE exactly over one period of zero-order-held input (its transition
    matrix is e^{-wh} [[1 + wh, h], [-w^2 h, 1 - wh]]), so the triple is the
    filter's true state at the sample instants, whatever the period.
    """

    def __init__(self, *, n: int, dt_s: float, omega_rad_s: float) -> None:
        if not (dt_s > 0 and omega_rad_s > 0):
            raise FilterConfigError("dt_s and omega_rad_s must be > 0")
        self._n, self._dt_s, self._w = int(n), float(dt_s), float(omega_rad_s)
        w, h = self._w, self._dt_s
        wh = w * h
        phi = math.exp(-wh) * np.array([[1.0 + wh, h], [-w * wh, 1.0 - wh]])
        # (x - u, x') one period later, and x'' = -w^2 (x - u) - 2 w x' then: (3, 2).
        self._transition = np.vstack((phi, np.array([-w * w, -2.0 * w]).dot(phi)))
        self._deviation = np.zeros((2, self._n))  # scratch: (x - u, x') now
        self._est = np.zeros((3, self._n))

    def reset(self, x0: Array) -> None:
        """At rest at x0 (n,)."""
        self._est = np.zeros((3, self._n))
        self._est[0] = np.asarray(x0, dtype=float)

    def update(self, u: Array) -> Array:
        """One period with input u (n,) held; returns (3, n): value, rate, acceleration."""
        u = np.asarray(u, dtype=float)
        # Deviation from the equilibrium (u, 0) decays with the transition matrix.
        dev = self._deviation
        np.subtract(self._est[0], u, out=dev[0])
        dev[1] = self._est[1]
        est = self._transition.dot(dev)
        est[0] += u
        self._est = est
        return est.copy()
