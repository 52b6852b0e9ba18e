"""First-order filters of measured signals (paper Sec. 6): dirty derivative and low-pass.

Both pure (no clock: the caller passes the sample time, which may vary) and
allocation-free per step:

* :class:`FirstOrderDifferentiator` -- the "suitable first-order filter with a
  time constant of 0.03 s" that the paper (Sec. 6) uses to obtain dxi from the
  measured positions, the dirty derivative ``s / (tau s + 1)``.
* :class:`LowPass` -- ``1 / (tau s + 1)``, e.g. on the PID's attitude rates.

The roll/pitch references' derivatives (fixed period) are in
`controller.reference_filters`, which shares this module's conventions:

* ``update`` returns a **read-only view of an internal buffer** that is
  overwritten by the next ``update``/``reset``; copy it to keep it.
* A non-finite sample (or a non-positive or non-finite ``dt_s``) is not used
  (house style: the hot loop never raises); the filter coasts or holds (see
  each class).  Configuration errors raise :class:`FilterConfigError` at
  construction or on ``reset``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

Array = np.ndarray

_TWO_PI = 2.0 * math.pi

#: Time constant of the paper's velocity filter (Sec. 6) [s].
PAPER_VELOCITY_TAU_S = 0.03


class FilterConfigError(ValueError):
    """A filter was configured or reset with inconsistent values."""


# Shared with controller.reference_filters.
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
