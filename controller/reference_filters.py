"""Derivatives of the roll/pitch references for eq. (31)-(32): Taylor fit or command filter.

The attitude controller needs theta_r, phi_r and their first two time derivatives
(``model_based.reference_filter`` in ``controller/gains.toml`` picks the filter):

* :class:`TaylorDifferentiator` -- the noise-robust differentiator of the
  paper's ref. [36]: a causal sliding-window least-squares fit of a truncated
  Taylor polynomial about the newest sample (an FIR filter, see the class
  docstring for its properties).
* :class:`CommandFilter` -- a second-order critically damped filter whose
  states are the smoothed reference and its exact derivatives.

Both run at a fixed period and raise `controller.filters.FilterConfigError` on
bad settings. The Taylor fit follows that module's conventions (a read-only view
of its buffer, non-finite samples predicted over); the command filter returns a
copy of its state.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import numpy as np

from controller.filters import FilterConfigError, _as_finite_vector, _readonly_view

Array = np.ndarray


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
