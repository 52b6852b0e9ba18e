"""The regressor of the adaptive term: RBF centres and Lambda(xi, dxi) of eq. (44)-(46).

``controller.adaptive`` builds the update law (47)/(56) on it.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np

Array = np.ndarray

#: Dimension of xi = [p_b, psi, theta, phi, q] (Sec. 2); z = [xi, dxi] has twice that.
N_STATE = 12

#: Largest number of centres :func:`grid_centres` will build (guards against 12-D grids).
MAX_GRID_CENTRES = 100_000


class AdaptiveConfigError(ValueError):
    """The regressor or the adaptive term was configured with inconsistent values."""


def _readonly_view(a: Array) -> Array:
    v = a.view()
    v.flags.writeable = False
    return v


def _ranges_array(ranges: Sequence[Sequence[float]] | Array) -> Array:
    r = np.array(ranges, dtype=float)
    if r.ndim != 2 or r.shape[1] != 2 or r.shape[0] < 1:
        raise AdaptiveConfigError(
            f"ranges must have shape (d, 2) = (low, high) rows, got {r.shape}"
        )
    if not np.all(np.isfinite(r)) or np.any(r[:, 1] < r[:, 0]):
        raise AdaptiveConfigError(f"ranges must be finite with low <= high, got {r.tolist()}")
    return r


# ------------------------------------------------------------------------ centres


def grid_centres(*, ranges: Sequence[Sequence[float]] | Array, counts: Sequence[int]) -> Array:
    """Centres on a regular grid over a box.

    Parameters
    ----------
    ranges : (d, 2)
        ``[low, high]`` of each input [unit of that input].
    counts : (d,) ints >= 1
        Points per axis, ``linspace(low, high, count)``; a count of 1 takes the midpoint.

    Returns
    -------
    (prod(counts), d) centres, the last axis varying fastest (deterministic).
    """
    r = _ranges_array(ranges)
    c = [int(k) for k in counts]
    if len(c) != r.shape[0] or any(k < 1 or k != kk for k, kk in zip(c, counts, strict=True)):
        raise AdaptiveConfigError(f"counts must be {r.shape[0]} integers >= 1, got {counts}")
    total = math.prod(c)
    if total > MAX_GRID_CENTRES:
        raise AdaptiveConfigError(
            f"grid of {total} centres exceeds {MAX_GRID_CENTRES}; use fewer inputs or random_centres"
        )
    axes = [
        np.array([0.5 * (lo + hi)]) if k == 1 else np.linspace(lo, hi, k)
        for (lo, hi), k in zip(r, c, strict=True)
    ]
    return np.array(list(itertools.product(*axes)), dtype=float).reshape(total, r.shape[0])


def random_centres(*, ranges: Sequence[Sequence[float]] | Array, count: int, seed: int) -> Array:
    """``count`` centres drawn uniformly in a box with ``numpy.random.default_rng(seed)``.

    Returns
    -------
    (count, d) centres; the same seed gives the same centres.
    """
    r = _ranges_array(ranges)
    if int(count) != count or count < 1:
        raise AdaptiveConfigError(f"count must be an integer >= 1, got {count}")
    rng = np.random.default_rng(seed)
    return r[:, 0] + (r[:, 1] - r[:, 0]) * rng.random((int(count), r.shape[0]))


# ---------------------------------------------------------------------- regressor


class RbfRegressor:
    """Gaussian RBF regressor of eq. (44)-(46), with an optional bias basis.

    ``lambda_h(z) = exp(-||z_sel - c_h||^2 / (2 sigma^2))``, ``z = [xi, dxi]`` (24,),
    ``z_sel = z[input_indices]``.  The paper writes the RBFs over all of ``z``; a
    grid over 24 dimensions is hopeless (3 points per axis are 2.8e11 centres), so
    the inputs are selectable.  The default is the velocity part ``dxi``
    (indices 12..23): the uncertainties of the Sec. 6 case study are functions
    of the velocities -- the neglected Coriolis/centrifugal term ``C(xi, dxi) dxi``
    (quadratic in dxi), the aerodynamic drag of eq. (73) (``|v_b| v_b``) and the
    joint friction of eq. (74) (``|dq| dq``) -- while ``xi`` contains the
    unbounded position ``p_b`` whose value the disturbances do not depend on.

    ``include_bias`` appends the constant basis function ``phi_{n_b-1} = 1``, so
    constant uncertainties (mass or gravity mismatch, a steady wind) are
    represented exactly rather than through overlapping Gaussians; this is
    the standard "RBF network with bias" extension, not in the paper.

    Parameters
    ----------
    centres : (n_c, len(input_indices))
        RBF centres ``c_h`` [units of the selected inputs]; ``n_c = 0`` is allowed
        with ``include_bias``.
    width : float
        Common width ``sigma`` > 0 [units of the inputs].  Inputs of different
        units share it (as in the paper), so scale the centres accordingly.
    input_indices : sequence of int, optional
        Components of ``z`` feeding the RBFs (default ``n_state .. 2 n_state - 1``).
    include_bias : bool
        Append a constant basis function (default False, as in the paper).
    n_state : int
        Dimension of xi (default 12); z has ``2 n_state`` components.

    Notes
    -----
    The features are computed as ``exp(c_h.z/sigma^2 - ||c_h||^2/(2 sigma^2) -
    ||z||^2/(2 sigma^2))`` with one matrix-vector product; the rounding error of the
    exponent is ``~1e-16 (||z||^2 + ||c||^2) / sigma^2``, negligible here.
    """

    def __init__(
        self,
        *,
        centres: Array,
        width: float,
        input_indices: Sequence[int] | Array | None = None,
        include_bias: bool = False,
        n_state: int = N_STATE,
    ) -> None:
        if int(n_state) != n_state or n_state < 1:
            raise AdaptiveConfigError(f"n_state must be a positive integer, got {n_state}")
        self._n_state = int(n_state)
        n_z = 2 * self._n_state
        if input_indices is None:
            input_indices = range(self._n_state, n_z)
        idx = np.array(list(input_indices), dtype=np.intp)
        if idx.ndim != 1 or idx.size < 1:
            raise AdaptiveConfigError("input_indices must be a non-empty sequence of integers")
        if np.any(idx < 0) or np.any(idx >= n_z) or np.unique(idx).size != idx.size:
            raise AdaptiveConfigError(
                f"input_indices must be distinct integers in [0, {n_z}), got {idx.tolist()}"
            )
        d = idx.size
        C = np.array(centres, dtype=float)
        if C.size == 0:
            C = C.reshape(0, d)
        if C.ndim != 2 or C.shape[1] != d:
            raise AdaptiveConfigError(
                f"centres must have shape (n_c, {d}) for {d} inputs, got {C.shape}"
            )
        if not np.all(np.isfinite(C)):
            raise AdaptiveConfigError("centres must be finite")
        if C.shape[0] == 0 and not include_bias:
            raise AdaptiveConfigError("no basis functions: give centres or include_bias=True")
        if not (math.isfinite(width) and width > 0.0):
            raise AdaptiveConfigError(f"width must be finite and > 0, got {width}")
        self._idx = idx
        self._centres = C
        self._width = float(width)
        self._include_bias = bool(include_bias)
        self._n_c = C.shape[0]
        self._n_b = self._n_c + int(self._include_bias)
        # A contiguous increasing index set is read through a slice view (no gather).
        lo = int(idx[0])
        contiguous = np.array_equal(idx, np.arange(lo, lo + d))
        self._slice = slice(lo, lo + d) if contiguous else None
        # exponent = [C/s^2 | -||c||^2/(2 s^2) | -1/(2 s^2)] @ [z_sel; 1; ||z_sel||^2]
        inv2s2 = 1.0 / (2.0 * self._width**2)
        self._A = np.empty((self._n_c, d + 2))
        self._A[:, :d] = C * (2.0 * inv2s2)
        self._A[:, d] = -inv2s2 * np.einsum("ij,ij->i", C, C)
        self._A[:, d + 1] = -inv2s2
        self._aug = np.zeros(d + 2)
        self._aug[d] = 1.0
        self._zsel = self._aug[:d]
        self._phi = np.ones(self._n_b)
        self._phi_rbf = self._phi[: self._n_c]
        self._phi_out = _readonly_view(self._phi)
        self._phi_row_out = self._phi_out.reshape(1, self._n_b)

    @property
    def n_state(self) -> int:
        """Dimension of xi (rows of Lambda)."""
        return self._n_state

    @property
    def n_basis(self) -> int:
        """Number of basis functions n_b (centres, plus one with the bias)."""
        return self._n_b

    @property
    def n_params(self) -> int:
        """Number of parameters p = n_state * n_b."""
        return self._n_state * self._n_b

    @property
    def input_indices(self) -> Array:
        """Components of z feeding the RBFs."""
        return _readonly_view(self._idx)

    @property
    def centres(self) -> Array:
        """(n_c, d) centres."""
        return _readonly_view(self._centres)

    @property
    def width(self) -> float:
        """Common RBF width sigma."""
        return self._width

    @property
    def include_bias(self) -> bool:
        """Whether the last basis function is the constant 1."""
        return self._include_bias

    @property
    def feature_row_view(self) -> Array:
        """(1, n_b) read-only view of the buffer :meth:`features` fills (for outer products)."""
        return self._phi_row_out

    def features(self, z: Array) -> Array:
        """Basis functions phi(z), eq. (44).

        Parameters
        ----------
        z : (2 n_state,) float ndarray, ``[xi, dxi]``.

        Returns
        -------
        (n_b,) read-only view ``[lambda_1(z), ..., lambda_{n_c}(z), (1)]``, overwritten by
        the next call.
        """
        if self._n_c:
            zs = self._zsel
            if self._slice is not None:
                zs[:] = z[self._slice]
            else:
                np.take(z, self._idx, out=zs)
            self._aug[-1] = zs.dot(zs)
            np.dot(self._A, self._aug, out=self._phi_rbf)
            np.exp(self._phi_rbf, out=self._phi_rbf)
        return self._phi_out

    def matrix(self, z: Array) -> Array:
        """Regressor Lambda(z) = kron(I, phi(z)^T), shape (n_state, n_state n_b), eq. (44).

        For tests and analysis; the controller uses :meth:`features`.
        """
        return np.kron(np.eye(self._n_state), np.array(self.features(z))[None, :])

    def weights_from_params(self, chi: Array) -> Array:
        """W (n_state, n_b) with ``W @ phi == Lambda @ chi``: ``chi.reshape(n_state, n_b)``."""
        return np.asarray(chi).reshape(self._n_state, self._n_b)
