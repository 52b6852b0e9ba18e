"""Adaptive RBF compensation of the inner loop (paper Sec. 4, eq. 44-47, and eq. 56).

The closed loop under the model-based law (22) is ``ddxi = alpha - delta + delta_hat``
(eq. 42), where ``delta = M^-1 (Delta_M alpha + d)`` gathers the model errors and
disturbances (eq. 43).  It is modelled as linear in constant parameters over a
radial-basis-function regressor,

    delta = Lambda(xi, dxi) chi + varsigma                                (44)
    delta_hat = Lambda(xi, dxi) chi_hat                                   (46)
    dchi_hat/dt = Pr[chi_hat, (1/beta) Lambda^T B^T Q [xi_err; xi_dot_err]]  (47), (56)

with ``B = [O_12  I_12]^T`` and errors ``xi_err = xi_r - xi`` (reference minus
measured).  The compensation fed to eq. (26), (33), (36) is ``r = M(xi) delta_hat``
(computed by the caller, which owns M).

Regressor layout
----------------
Every component ``i`` of ``delta`` (12 of them) has its own weights over one
shared set of ``n_b`` basis functions ``phi(z)``, so

    Lambda(z) = blkdiag(phi(z)^T, ..., phi(z)^T) = kron(I_12, phi(z)^T),   (12, 12 n_b)

and ``chi = [w_1; w_2; ...; w_12]`` with ``w_i`` the (n_b,) weights of component
``i``.  Hence ``W = chi.reshape(12, n_b)`` (row-major, numpy's default) satisfies
``Lambda(z) @ chi == W @ phi(z)`` exactly, and ``Lambda^T g == (outer(g, phi)).ravel()``:
the hot loop never builds Lambda.

Notes on the paper's gains (Table III)
--------------------------------------
``Q = diag(O_12, 25 I3, 8 I3, 100 I6)`` has a zero position block and no cross
block, so ``B^T Q z = Q22 xi_dot_err``: the law adapts on *velocity* errors only.
That ``Q`` is positive semi-definite, not definite as Theorem 1 assumes, and with
it the law has no integral action: for a constant regressor, integrating (47)
gives ``chi_hat = (Q22 / beta) (xi_err - xi_err(0))``, i.e. extra stiffness, and a
constant disturbance leaves the steady error ``delta / (K_P + Q22 / beta)``
instead of zero (tests/unit/test_adaptive.py shows both this and the
convergence obtained with a ``Q`` solving the Lyapunov equation (52)).

Composite adaptation (not in the paper)
---------------------------------------
With a measurement ``delta_meas`` of delta (the model observer's unmodelled
acceleration, negated: with u from eq. 22 its prediction is ``alpha + delta_hat`` and
the truth ``alpha - delta + delta_hat``, eq. 42), the update may add a prediction-error
term, the composite law of Slotine and Li:

    dchi_hat/dt = (1/beta) Lambda^T (B^T Q z + Gamma_p (delta_meas - Lambda chi_hat))

``Gamma_p = diag(prediction_gain) >= 0``.  If ``delta_meas = Lambda chi`` the derivative
of eq. (50) becomes ``-z^T P_z z - chi_tilde^T Lambda^T Gamma_p Lambda chi_tilde <= 0``:
Theorem 1's argument holds unchanged (Q > 0 still required), the estimate converges
faster, and ``Gamma_p = 0`` is eq. (47) exactly.
"""

from __future__ import annotations

import enum
import math

import numpy as np

from controller.adaptive_regressor import AdaptiveConfigError, RbfRegressor, _readonly_view

Array = np.ndarray

#: Table III: beta = 5.
PAPER_BETA = 5.0
#: Table III: diagonal of Q = diag(O_12, 25 I_3, 8 I_3, 100 I_6), shape (24,).
PAPER_Q_DIAG = np.concatenate((np.zeros(12), np.full(3, 25.0), np.full(3, 8.0), np.full(6, 100.0)))
PAPER_Q_DIAG.flags.writeable = False


class UpdateStatus(enum.IntEnum):
    """Outcome of :meth:`AdaptiveTerm.update`."""

    #: Plain Euler step of eq. (47).
    UPDATED = 0
    #: The projection (56) or the radial clip to rho was active this step.
    PROJECTED = 1
    #: ``enabled`` is False: no adaptation, delta_hat = 0.
    DISABLED = 2
    #: Non-finite or malformed input or dt: step skipped, last estimate returned.
    INVALID_INPUT = 3


def lyapunov_q(*, q22: Array, q12: Array, K_P: Array, K_V: Array) -> Array:
    """Q (2n, 2n) of eq. (47) from its velocity block Q22 and a cross block Q12 (diagonals, (n,)).

    Per coordinate i, ``Q_i = [[q11, q12], [q12, q22]]`` with ``q11 = q12 k_V + q22 k_P``:
    then eq. (52) gives ``P_z,i = diag(2 q12 k_P, 2 (q22 k_V - q12))`` for the error
    dynamics of eq. (48) (gains k_P = K_P[i], k_V = K_V[i]), positive definite for
    ``0 < q12 < q22 k_V`` -- Theorem 1's requirement, which Table III's Q (Q12 = 0, Q11 = 0,
    only semi-definite) does not meet.  The update then reads
    ``B^T Q z = Q22 (dxi_err + Lambda xi_err)`` with ``Lambda = Q12 / Q22``.
    ``q12 = 0`` gives Table III's block exactly (``q11 = 0``: Q11 never enters the law).

    Raises
    ------
    AdaptiveConfigError : shapes, non-finite or negative entries, or q12 outside [0, q22 k_V).
    """
    q22, q12, K_P, K_V = (np.asarray(a, dtype=float) for a in (q22, q12, K_P, K_V))
    n = q22.shape[0] if q22.ndim == 1 else -1
    if n < 1 or any(a.shape != (n,) for a in (q12, K_P, K_V)):
        raise AdaptiveConfigError("q22, q12, K_P, K_V must be vectors of one length")
    if not all(np.all(np.isfinite(a)) for a in (q22, q12, K_P, K_V)):
        raise AdaptiveConfigError("q22, q12, K_P, K_V must be finite")
    if np.any(q22 < 0.0) or np.any(q12 < 0.0) or np.any(K_P <= 0.0) or np.any(K_V <= 0.0):
        raise AdaptiveConfigError("q22, q12 must be >= 0 and K_P, K_V > 0")
    cross = q12 > 0.0
    if np.any(q12[cross] >= q22[cross] * K_V[cross]):
        raise AdaptiveConfigError(
            f"each q12 must lie in [0, q22 k_V) for P_z > 0 (eq. 52), got {q12.tolist()}"
        )
    Q = np.zeros((2 * n, 2 * n))
    i = np.arange(n)
    Q[i, i] = np.where(cross, q12 * K_V + q22 * K_P, 0.0)
    Q[i, n + i] = Q[n + i, i] = q12
    Q[n + i, n + i] = q22
    return Q


# --------------------------------------------------------------------- projection


def project(chi: Array, chi_dot: Array, rho: float) -> Array:
    """Projection operator Pr[chi, chi_dot] of eq. (56).

    ``chi_dot`` is returned unchanged if ``||chi|| < rho``, or if ``||chi|| >= rho``
    and ``chi . chi_dot <= 0`` (pointing inwards or tangent); otherwise its
    outward radial component is removed,
    ``chi_dot - (chi . chi_dot / ||chi||^2) chi``.  The paper writes the second
    case with ``||chi|| = rho``; it is read as ``>=`` because in discrete time
    and floating point the estimate is never exactly on the sphere, and the
    ``>`` part can only be reached by a discretisation overshoot.

    Parameters
    ----------
    chi : (p,) current estimate.
    chi_dot : (p,) unprojected update direction.
    rho : float
        Radius of the admissible ball ``||chi|| <= rho`` (> 0).

    Returns
    -------
    (p,) projected direction (a new array).
    """
    chi = np.asarray(chi, dtype=float)
    chi_dot = np.asarray(chi_dot, dtype=float)
    chi_sq = float(chi @ chi)
    inner = float(chi @ chi_dot)
    if chi_sq < rho * rho or inner <= 0.0:
        return chi_dot.copy()
    return chi_dot - (inner / chi_sq) * chi


# ------------------------------------------------------------------ adaptive term


class AdaptiveTerm:
    """Estimate delta_hat = Lambda chi_hat with the update law (47)/(56).

    Discretisation: explicit Euler at the control rate,

        chi_hat <- chi_hat + dt * Pr[chi_hat, (1/beta) Lambda(z)^T B^T Q [xi_err; xi_dot_err]],

    followed by a radial clip ``chi_hat <- chi_hat * rho / ||chi_hat||`` when
    ``||chi_hat|| > rho``.  The clip absorbs the Euler overshoot: a step tangent
    to the sphere (projection active) still grows the norm by ``O(dt^2)``, and
    a step from just inside can cross it; in continuous time (56) keeps
    ``||chi_hat|| <= rho`` and the clip restores exactly that invariant.

    ``update`` returns ``delta_hat = Lambda(z) chi_hat`` evaluated with the
    regressor at the current ``z`` and the estimate **after** the update
    (the freshest parameters; the difference from the pre-update value is
    ``O(dt)``).

    ``B^T Q [e; de] = Q21 e + Q22 de`` with ``Q = [[Q11, Q12], [Q21, Q22]]``
    (12x12 blocks, ``B = [O I]^T``); ``Q11`` does not enter the law.  With the
    paper's block-diagonal ``Q`` this is ``Q22 de``, computed as an
    element-wise product when ``Q22`` is diagonal and ``Q21 = 0``.

    Parameters
    ----------
    regressor : RbfRegressor
    beta : float
        Adaptation gain divisor beta > 0 (Table III: 5).
    q : (2 n_state,) or (2 n_state, 2 n_state)
        ``Q`` as its diagonal or as a full symmetric positive semi-definite matrix
        (Table III: :data:`PAPER_Q_DIAG`).  Theorem 1 assumes it positive definite
        and solving (52); the paper's is only semi-definite (see the module notes).
    rho : float
        Projection radius rho > 0 of eq. (56); ``math.inf`` disables projection
        (plain eq. 47).
    enabled : bool
        If False, ``update`` returns zeros and does not adapt (the paper's
        "model-based without adaptive compensation" of Fig. 4-5).

    Notes
    -----
    Errors are ``xi_err = xi_r - xi`` and ``xi_dot_err = dxi_r - dxi`` (reference
    minus measured); wrap the yaw error into (-pi, pi] before calling.
    ``delta_hat`` has the units of ``ddxi`` (m/s^2, rad/s^2).
    """

    def __init__(
        self,
        *,
        regressor: RbfRegressor,
        beta: float,
        q: Array,
        rho: float,
        enabled: bool = True,
        prediction_gain: Array | None = None,
    ) -> None:
        if not isinstance(regressor, RbfRegressor):
            raise AdaptiveConfigError("regressor must be an RbfRegressor")
        if not (math.isfinite(beta) and beta > 0.0):
            raise AdaptiveConfigError(f"beta must be finite and > 0, got {beta}")
        if not rho > 0.0:  # also rejects NaN; inf is allowed
            raise AdaptiveConfigError(f"rho must be > 0 (math.inf disables projection), got {rho}")
        n = regressor.n_state
        Q = np.array(q, dtype=float)
        if Q.shape == (2 * n,):
            Q = np.diag(Q)
        if Q.shape != (2 * n, 2 * n):
            raise AdaptiveConfigError(
                f"q must have shape ({2 * n},) or ({2 * n}, {2 * n}), got {Q.shape}"
            )
        if not np.all(np.isfinite(Q)):
            raise AdaptiveConfigError("q must be finite")
        scale = max(1.0, float(np.max(np.abs(Q))))
        if not np.allclose(Q, Q.T, rtol=0.0, atol=1e-12 * scale):
            raise AdaptiveConfigError("q must be symmetric")
        if float(np.min(np.linalg.eigvalsh(Q))) < -1e-12 * scale:
            raise AdaptiveConfigError("q must be positive semi-definite")
        gp = np.zeros(n) if prediction_gain is None else np.array(prediction_gain, dtype=float)
        if gp.shape != (n,) or not np.all(np.isfinite(gp)) or np.any(gp < 0.0):
            raise AdaptiveConfigError(
                f"prediction_gain must be {n} finite values >= 0, got {np.asarray(gp).tolist()}"
            )
        self._gp = gp
        self._gp_dt = np.zeros(n)
        self._has_prediction = bool(np.any(gp > 0.0))
        self._reg = regressor
        self._n = n
        self._nb = regressor.n_basis
        self._beta = float(beta)
        self._rho = float(rho)
        self._rho_sq = self._rho * self._rho
        self._enabled = bool(enabled)
        self._Q = Q
        self._Q21 = Q[n:, :n].copy()
        self._Q22 = Q[n:, n:].copy()
        self._diag_fast = not np.any(self._Q21) and np.array_equal(
            self._Q22, np.diag(np.diag(self._Q22))
        )
        self._q22_diag = np.diag(self._Q22).copy()
        # State and per-step buffers (no allocation in update).
        self._W = np.zeros((n, self._nb))
        self._chi = self._W.reshape(-1)  # a view: chi = W.ravel() (row-major)
        self._chi_sq = 0.0
        self._g = np.zeros(n)
        self._g2 = np.zeros(n)
        self._g_col = self._g.reshape(n, 1)
        self._phi_row = regressor.feature_row_view  # refreshed by every regressor.features()
        self._scale = np.zeros(n)
        self._q22_dt = np.zeros(n)
        self._cached_dt_s = math.nan
        self._outer = np.zeros((n, self._nb))
        self._delta = np.zeros(n)
        self._delta_out = _readonly_view(self._delta)
        self._zeros_out = _readonly_view(np.zeros(n))
        self.last_status = UpdateStatus.DISABLED if not self._enabled else UpdateStatus.UPDATED

    # ---------------------------------------------------------------- properties

    @property
    def regressor(self) -> RbfRegressor:
        """The regressor Lambda."""
        return self._reg

    @property
    def beta(self) -> float:
        """Adaptation gain divisor beta."""
        return self._beta

    @property
    def rho(self) -> float:
        """Projection radius rho."""
        return self._rho

    @property
    def q(self) -> Array:
        """Q (2 n_state, 2 n_state), read-only."""
        return _readonly_view(self._Q)

    @property
    def prediction_gain(self) -> Array:
        """(n_state,) diagonal of the prediction-error weight Gamma_p, read-only."""
        return _readonly_view(self._gp)

    @property
    def enabled(self) -> bool:
        """Whether update adapts and returns a compensation."""
        return self._enabled

    @enabled.setter
    def enabled(self, value: bool) -> None:
        self._enabled = bool(value)

    @property
    def chi_hat(self) -> Array:
        """(p,) parameter estimate, read-only view (``W.ravel()``)."""
        return _readonly_view(self._chi)

    @property
    def weights(self) -> Array:
        """(n_state, n_b) weights W = chi_hat.reshape(n_state, n_b), read-only view."""
        return _readonly_view(self._W)

    @property
    def chi_norm(self) -> float:
        """||chi_hat||."""
        return math.sqrt(self._chi_sq)

    # ------------------------------------------------------------------ stepping

    def reset(self, chi0: Array | None = None) -> None:
        """Set chi_hat to zero, or to ``chi0`` (p,) (which must satisfy ||chi0|| <= rho)."""
        if chi0 is None:
            self._W[:] = 0.0
        else:
            c = np.array(chi0, dtype=float)
            if c.shape != self._chi.shape or not np.all(np.isfinite(c)):
                raise AdaptiveConfigError(f"chi0 must be finite with shape {self._chi.shape}")
            if float(c @ c) > self._rho_sq * (1.0 + 1e-12):
                raise AdaptiveConfigError(
                    f"||chi0|| = {math.sqrt(c @ c)} exceeds rho = {self._rho}"
                )
            self._chi[:] = c
        self._chi_sq = float(self._chi @ self._chi)
        self._delta[:] = 0.0

    def delta_hat(self, z: Array) -> Array:
        """delta_hat = Lambda(z) chi_hat (n_state,), eq. (46), without adapting (a new array).

        Zero when disabled.
        """
        if not self._enabled:
            return np.zeros(self._n)
        return self._W @ self._reg.features(z)

    def update(
        self,
        *,
        z: Array,
        xi_err: Array,
        xi_dot_err: Array,
        dt_s: float,
        delta_meas: Array | None = None,
    ) -> Array:
        """One Euler step of eq. (47)/(56); return delta_hat at the new estimate.

        Parameters
        ----------
        z : (2 n_state,) float ndarray
            ``[xi, dxi]`` measured [m, rad, m/s, rad/s], the regressor input.
        xi_err : (n_state,) float ndarray
            ``xi_r - xi`` [m, rad].
        xi_dot_err : (n_state,) float ndarray
            ``dxi_r - dxi`` [m/s, rad/s].
        dt_s : float
            Control period [s], > 0.
        delta_meas : (n_state,) float ndarray, optional
            A measurement of delta [m/s^2, rad/s^2] (the observer's unmodelled
            acceleration, negated).  With a non-zero :attr:`prediction_gain` the step
            adds the composite term ``(1/beta) Lambda^T Gamma_p (delta_meas - Lambda
            chi_hat)`` (module notes); ignored when None or not finite.

        Returns
        -------
        (n_state,) read-only view of ``delta_hat = Lambda(z) chi_hat`` [m/s^2, rad/s^2],
        overwritten by the next call; zeros when disabled.  :attr:`last_status`
        tells what happened.  Never raises: on invalid input the step is
        skipped and the last estimate returned.
        """
        if not self._enabled:
            self.last_status = UpdateStatus.DISABLED
            return self._zeros_out
        try:
            if not (dt_s > 0.0 and math.isfinite(dt_s)):
                self.last_status = UpdateStatus.INVALID_INPUT
                return self._delta_out
            # One finiteness test for all inputs (x.x overflows only for garbage > 1e154).
            if not math.isfinite(z.dot(z) + xi_err.dot(xi_err) + xi_dot_err.dot(xi_dot_err)):
                self.last_status = UpdateStatus.INVALID_INPUT
                return self._delta_out
            phi = self._reg.features(z)
            if dt_s != self._cached_dt_s:
                k = dt_s / self._beta
                self._scale.fill(k)
                np.multiply(self._q22_diag, k, out=self._q22_dt)
                np.multiply(self._gp, k, out=self._gp_dt)
                self._cached_dt_s = dt_s
            predicting = (
                self._has_prediction
                and delta_meas is not None
                and math.isfinite(delta_meas.dot(delta_meas))
            )
            if predicting:  # prediction error delta_meas - Lambda chi_hat, pre-update estimate
                pred_err = delta_meas - self._W.dot(phi)
            # gs = (dt / beta) B^T Q [e; de] = (dt / beta) (Q21 e + Q22 de)
            gs = self._g
            if self._diag_fast:
                np.multiply(self._q22_dt, xi_dot_err, out=gs)
            else:
                np.dot(self._Q21, xi_err, out=gs)
                np.dot(self._Q22, xi_dot_err, out=self._g2)
                np.add(gs, self._g2, out=gs)
                np.multiply(gs, self._scale, out=gs)
            if predicting:  # gs += (dt / beta) Gamma_p (delta_meas - Lambda chi_hat)
                gs += self._gp_dt * pred_err
            # The unprojected step dt * y, y = (1/beta) Lambda^T g, is vec(outer(gs, phi)),
            # and dt * chi . y = gs . (W phi): the projection test needs no p-vector.
            status = UpdateStatus.UPDATED
            W = self._W
            if self._chi_sq >= self._rho_sq:
                np.dot(W, phi, out=self._delta)
                inner_dt = gs.dot(self._delta)
                if inner_dt > 0.0:
                    # chi += dt (y - (chi . y / ||chi||^2) chi)
                    W *= 1.0 - inner_dt / self._chi_sq
                    status = UpdateStatus.PROJECTED
            np.dot(self._g_col, self._phi_row, out=self._outer)
            np.add(W, self._outer, out=W)
            chi_sq = self._chi.dot(self._chi)
            if chi_sq > self._rho_sq:
                W *= self._rho / math.sqrt(chi_sq)
                chi_sq = self._chi.dot(self._chi)
                status = UpdateStatus.PROJECTED
            self._chi_sq = float(chi_sq)
            np.dot(W, phi, out=self._delta)
            self.last_status = status
        except (ValueError, TypeError, IndexError, AttributeError):
            self.last_status = UpdateStatus.INVALID_INPUT
        return self._delta_out
