"""Model-based velocity observer: xi and dxi from the pose feed and the applied inputs.

The paper (Sec. 6) differentiates the measured configuration with a first-order
filter (tau = 0.03 s, `controller.filters.FirstOrderDifferentiator`). With the
paper's measurement noise that gives 3.2 cm/s of velocity noise per axis, and
its lag destabilises the two-loop scheme (docs/assumptions.md, "Velocity
estimate"). This observer replaces it: per coordinate a three-state
predictor-corrector (value, rate, unmodelled acceleration) whose prediction
integrates the model's acceleration

    ddxi_model = M(xi)^-1 (u - g(xi))                      (eq. 11 with C, d left out)

from the generalised input u of eq. (12) that the law applied over the last
period. The unmodelled acceleration state absorbs what the model lacks (the
aerodynamic disturbance of eq. 73, joint friction, Coriolis terms), so the
estimate does not lag behind known accelerations and the correction gains can
be low (noise-robust). The measurement is still the paper's: pose only.

Error dynamics per coordinate are linear and independent of the model's
quality: the discrete poles are placed at exp(-omega dt) (triple).

With ``payload`` the model is the robot carrying an end-effector point mass m_hat, and
m_hat is learnt from the joints' unmodelled acceleration (`controller.payload`, eq. iii
there) on a time scale (1/k = 2 s by default) slow against those poles.
"""

from __future__ import annotations

import math

import numpy as np

from bridge.geometry import body_rate_matrix, rotation_from_ypr
from controller.filters import FirstOrderDifferentiator
from controller.interfaces import Estimator
from controller.model import RobotModel
from controller.payload import (
    PayloadEstimateGains,
    PayloadMassEstimator,
    payload_model,
    payload_regressor,
)

_WRAPPED = (3, 4, 5)  # Euler angles: innovations wrapped into (-pi, pi]
_NO_RATES = np.zeros(12)
_NO_RATES.flags.writeable = False


def observer_gains(omega_rad_s: float, dt_s: float) -> np.ndarray:
    """Correction gains L (3,) placing the error poles of (I - L C) A at exp(-omega dt).

    A is the constant-acceleration transition over dt_s, C = [1, 0, 0]. The
    characteristic polynomial of (I - L C) A is affine in L, so L solves a
    3x3 linear system.
    """
    dt = dt_s
    A = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    C = np.array([[1.0, 0.0, 0.0]])
    z = math.exp(-omega_rad_s * dt)
    target = np.poly([z, z, z])[1:]  # monic: drop the leading 1

    def coeffs(L):
        return np.poly((np.eye(3) - np.outer(L, C)) @ A)[1:]

    base = coeffs(np.zeros(3))
    basis = np.column_stack([coeffs(e) - base for e in np.eye(3)])
    return np.linalg.solve(basis, target - base)


def generalized_input(xi: np.ndarray, wrench: np.ndarray, tau_nm: np.ndarray) -> np.ndarray:
    """u (12,) of eq. (12) from thrust/body torques [f_z, mu_b^b] (4,) and joint torques (6,).

    u = [R_b e_z f_z, T^T R_b mu_b^b, tau]: the inverse of eq. (34); T^T R_b = (R_b^T T)^T
    is the closed-form `body_rate_matrix` transposed.
    """
    ypr = xi[3:6]
    u = np.empty(12)
    u[0:3] = rotation_from_ypr(ypr)[:, 2] * wrench[0]
    u[3:6] = body_rate_matrix(ypr).T.dot(wrench[1:4])
    u[6:12] = tau_nm
    return u


class ModelObserver:
    """Estimate xi (12,) and dxi (12,) from noisy pose samples and the applied inputs.

    A `controller.interfaces.Estimator`.

    Parameters
    ----------
    robot : the model (M and g at the estimated configuration).
    dt_s : sampling period [s] (the control period).
    bandwidth_rad_s : pole magnitude omega of the error dynamics [rad/s].
    joint_bandwidth_rad_s : (6,) omega of each joint coordinate [rad/s]; None: omega.
        The nominal arm model misses an unmodelled payload's inertia (on the wrist
        several times its own), so its predicted joint accelerations are that much too
        large; a faster correction leans on the joint encoders (noise 5e-4 rad) instead.
    payload : the on-line payload-mass estimate of `controller.payload` (eq. iii there);
        None or rate 0: none. With it the model is the robot carrying the point mass
        m_hat at the end effector (``payload_kg``), learnt from the joints' unmodelled
        acceleration.
    """

    def __init__(
        self,
        robot: RobotModel,
        *,
        dt_s: float,
        bandwidth_rad_s: float,
        joint_bandwidth_rad_s=None,
        payload: PayloadEstimateGains | None = None,
    ) -> None:
        joint_bw = np.full(6, bandwidth_rad_s, dtype=float)
        if joint_bandwidth_rad_s is not None:
            joint_bw[:] = joint_bandwidth_rad_s
        if not (dt_s > 0 and bandwidth_rad_s > 0 and np.all(joint_bw > 0)):
            raise ValueError("dt_s and the bandwidths must be positive")
        self.robot = robot
        self.dt_s = float(dt_s)
        # (3, 12): the correction gains L of each coordinate (columns), vehicle then joints.
        self.gains = np.repeat(observer_gains(bandwidth_rad_s, dt_s)[:, None], 12, axis=1)
        for j, w in enumerate(joint_bw):
            self.gains[:, 6 + j] = observer_gains(float(w), dt_s)
        self.xi = np.zeros(12)
        self.xi_dot = np.zeros(12)
        self.unmodelled = np.zeros(12)  # acceleration the model does not explain [m/s^2, rad/s^2]
        self._u = np.zeros(12)
        self._started = False
        self._payload = (
            PayloadMassEstimator(payload) if payload is not None and payload.enabled else None
        )

    @property
    def payload_kg(self) -> float:
        """The payload-mass estimate m_hat [kg] its model carries (0 without the estimate)."""
        return 0.0 if self._payload is None else self._payload.mass_kg

    def reset(self, xi0: np.ndarray, u0: np.ndarray) -> None:
        """Start at rest at xi0 with input u0 (12,) applied (e.g. the hover input)."""
        self.xi = np.array(xi0, dtype=float)
        self.xi_dot = np.zeros(12)
        self.unmodelled = np.zeros(12)
        self._u = np.array(u0, dtype=float)
        self._started = True
        if self._payload is not None:
            self._payload.reset()

    def reanchor(self, xi_meas: np.ndarray) -> None:
        """Take the configuration xi_meas (12,) as the estimate; keep the predicted rates.

        After an outage the prediction has drifted from the pose, and the correction
        gains, tuned for one sample's noise, would turn the whole drift into a kick of
        the rate and unmodelled-acceleration states at once. The pose is taken (the
        next `update` predicts one step on from it and corrects with the same sample);
        the rates and accelerations predicted through the outage are kept (zeroing
        them instead is a velocity error of the vehicle's whole speed, 0.3-0.8 m/s on
        the helix: docs/assumptions.md, "A pose-feed outage").
        """
        self.xi = np.array(xi_meas, dtype=float)

    def set_input(self, u: np.ndarray) -> None:
        """The generalised input (12,) applied from now until the next sample."""
        self._u = np.array(u, dtype=float)

    def update(self, xi_meas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predict over one period with the held input, correct with xi_meas (12,).

        Returns read-only views of (xi_hat, dxi_hat). A non-finite sample is
        skipped (prediction only).
        """
        if not self._started:
            self.reset(xi_meas, self._u)
        dt = self.dt_s
        if self._payload is None:
            M, g = self.robot.mass_matrix_and_gravity(self.xi)
            acc = np.linalg.solve(M, self._u - g) + self.unmodelled
        else:  # the model with m_hat (controller.payload (i)); then m_hat's step (iii)
            terms = self.robot.terms(self.xi, self.xi_dot, with_coriolis=False)
            dM, db = payload_model(terms, self._payload.mass_kg)
            M = terms.M + dM
            acc = np.linalg.solve(M, self._u - terms.g - db) + self.unmodelled
            y = payload_regressor(terms, M, acc)
            self._payload.update(y[6:12], self.unmodelled[6:12], dt)
        xi = self.xi + dt * self.xi_dot + 0.5 * dt * dt * acc
        xi_dot = self.xi_dot + dt * acc
        if np.isfinite(xi_meas).all():
            r = xi_meas - xi
            for i in _WRAPPED:
                r[i] = math.remainder(r[i], 2.0 * math.pi)
            L = self.gains
            xi += L[0] * r
            xi_dot += L[1] * r
            self.unmodelled = self.unmodelled + L[2] * r
        self.xi, self.xi_dot = xi, xi_dot
        return self.xi, self.xi_dot

    def reported_state(self) -> tuple[np.ndarray, np.ndarray]:
        """The estimate (xi_hat, dxi_hat) (12,) each, as the last `update` left it."""
        return self.xi, self.xi_dot


class FilteredDifferentiatorEstimator:
    """The paper's estimate (Sec. 6): measured xi as is, dxi from the first-order filter.

    A `controller.interfaces.Estimator` like `ModelObserver` (the input is ignored).
    """

    #: No unmodelled-acceleration estimate (the `ModelObserver` attribute): the filter has no model.
    unmodelled = None
    #: No payload estimate: the filter has no model to carry one.
    payload_kg = 0.0

    def __init__(self, *, tau_s: float, dt_s: float) -> None:
        self.dt_s = float(dt_s)
        self._filter = FirstOrderDifferentiator(
            n=12, tau_s=tau_s, wrap_mask=[False] * 3 + [True] * 3 + [False] * 6
        )
        self._xi_meas = np.full(12, math.nan)  # the last sample given to `update`

    def reset(self, xi0: np.ndarray, u0: np.ndarray) -> None:
        """Start at rest at xi0 (u0 unused)."""
        self._filter.reset(xi0)

    def reanchor(self, xi_meas: np.ndarray) -> None:
        """Restart the filter at xi_meas (12,), at rest: it has no prediction to keep."""
        self._filter.reset(xi_meas)

    def set_input(self, u: np.ndarray) -> None:
        """Unused: the filter knows no model."""

    def update(self, xi_meas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(xi_meas, filtered dxi) (12,) each."""
        self._xi_meas = xi_meas
        return xi_meas, self._filter.update(xi_meas, self.dt_s)

    def reported_state(self) -> tuple[np.ndarray, np.ndarray]:
        """(the last sample, zeros) (12,) each: the filtered rates feed the law only.

        Telemetry and logs report the sample as is (NaN where it was missing) and no
        velocity: the controller process has done so since the observer existed.
        """
        return self._xi_meas, _NO_RATES


def make_estimator(config, robot: RobotModel) -> Estimator:
    """The state estimator named by ``config.estimator`` (``first_order`` | ``observer``)."""
    if config.estimator == "observer":
        return ModelObserver(
            robot,
            dt_s=config.dt_s,
            bandwidth_rad_s=config.observer_bandwidth_rad_s,
            joint_bandwidth_rad_s=config.observer_joint_bandwidth_rad_s,
            payload=config.payload_estimate,
        )
    return FilteredDifferentiatorEstimator(tau_s=config.velocity_filter_tau_s, dt_s=config.dt_s)
