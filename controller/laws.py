"""The paper's control laws: CLIK on top, model-based (adaptive) or PID at the bottom.

Pure code (no sockets, clocks or files). Each law is a `controller.interfaces.Law`
(PX4's PositionControl pattern): configure once (the constructor, then
``set_gains`` whenever a gain changes), then every control step ``set_state`` ->
``set_reference`` -> ``update(dt_s)`` (returns a `Status`, never raises) -> read
``output``. Both run in the shell of `controller.hierarchical_law` (CLIK, guards,
allocation).

* `ModelBasedLaw` — eq. (22)-(36) with the adaptive term r = M(xi) delta_hat
  (eq. 43-47, 56), or without it (``adaptive=False``: the paper's
  "model-based without compensation").
* `PidLaw` — eq. (37)-(40) with the same CLIK (Table IV gains).

`make_law` builds one by its name (`LAW_NAMES`).
"""

from __future__ import annotations

import math

import numpy as np

from bridge.geometry import ZETA_IDX, body_rate_matrix_inverse, rotation_from_ypr
from controller.adaptive import AdaptiveConfigError, AdaptiveTerm, lyapunov_q
from controller.adaptive_regressor import RbfRegressor, grid_centres
from controller.clik import wrap_angle
from controller.config import AdaptiveGains, ControllerConfig, ModelBasedGains
from controller.filters import FirstOrderDifferentiator, LowPass
from controller.hierarchical_law import HierarchicalLaw, body_torque_from_u_mu
from controller.interfaces import Law, Status
from controller.model import RobotModel
from controller.payload import payload_model
from controller.reference_filters import CommandFilter, TaylorDifferentiator

#: The laws `make_law` builds, by name (what ``--law`` takes).
LAW_NAMES = ("adaptive", "model_based", "pid")


def _stacked_gains(g: ModelBasedGains) -> tuple[np.ndarray, np.ndarray]:
    """(K_P, K_V) (12,) each: blkdiag(K_p, K_phi, K_q) of eq. (23)-(25), as diagonals."""
    return np.concatenate((g.K_pP, g.K_phiP, g.K_qP)), np.concatenate((g.K_pV, g.K_phiV, g.K_qV))


_ONES3 = np.ones(3)
_ONES3.flags.writeable = False
_ZEROS3 = np.zeros(3)
_ZEROS3.flags.writeable = False


class ModelBasedLaw(HierarchicalLaw):
    """Model-based inner/outer loop (eq. 22-36), optionally with the adaptive term.

    Parameters
    ----------
    robot : the Pinocchio model in xi coordinates.
    config : Tables III-IV and the open choices.
    adaptive : add r = M(xi) delta_hat (eq. 43-47, 56). The estimate used at step
        k is the one updated at step k-1 (the update needs this step's roll/pitch
        references, which need r).

    Raises
    ------
    controller.adaptive.AdaptiveConfigError
        If Q of eq. (47) is not positive definite with these K_P, K_V.
    """

    def __init__(
        self, *, robot: RobotModel, config: ControllerConfig, adaptive: bool = True
    ) -> None:
        g = config.model_based
        super().__init__(
            robot=robot, config=config, clik_gains=g.clik, with_coriolis=g.compensate_coriolis
        )
        self.K_P, self.K_V = _stacked_gains(g)
        self._command_filter = g.reference_filter == "command"
        if self._command_filter:
            self.sigma_r_filter = CommandFilter(
                n=2, dt_s=config.dt_s, omega_rad_s=g.command_filter_omega_rad_s
            )
        else:
            self.sigma_r_filter = TaylorDifferentiator(
                n=2, dt_s=config.dt_s, order=g.differentiator_order, window=g.differentiator_window
            )
        a = config.adaptive
        regressor = RbfRegressor(
            centres=grid_centres(
                ranges=np.column_stack((a.grid_min, a.grid_max)), counts=a.grid_count
            ),
            width=a.width,
            input_indices=a.input_indices,
            include_bias=a.include_bias,
        )
        self.adaptive = AdaptiveTerm(
            regressor=regressor,
            beta=a.beta,
            q=lyapunov_q(q22=a.Q_velocity, q12=a.Q_cross, K_P=self.K_P, K_V=self.K_V),
            rho=a.rho,
            enabled=adaptive,
            prediction_gain=a.prediction_gain,
        )
        self._delta_hat = np.zeros(12)
        self._z = np.zeros(24)
        self._vehicle_rows_joint_feedback = g.joint_feedback_in_vehicle_rows
        tau = g.disturbance_feedforward_tau_s
        self._disturbance_filter = LowPass(n=3, tau_s=tau) if tau > 0.0 else None

    def set_gains(self, config: ControllerConfig) -> None:
        """Use the ``model_based`` and ``adaptive`` gains of ``config`` from the next step.

        Live: K_P, K_V (eq. 23-25, 31-32), the CLIK gains (eq. 19), the guards of
        Remark 3.2, and the adaptive beta, rho and Q (eq. 47, 56; Q follows K_P, K_V
        too): the estimate chi_hat is kept, projected into the new ball if rho
        shrank. A Q that the new gains make indefinite (a K_V lowered below
        Q_cross / Q_velocity) is not taken: the previous Q stays. The ``pid``
        section is stored only. Fixed at construction: the reference filter, the
        Coriolis compensation, the allocation mode, the vehicle rows' joint feedback,
        the disturbance feedforward and the regressor (its grid).
        """
        super().set_gains(config)
        g = config.model_based
        self.K_P, self.K_V = _stacked_gains(g)
        self.clik.gains = g.clik
        self._retune_adaptive(config.adaptive)

    def _retune_adaptive(self, a: AdaptiveGains) -> None:
        """A new adaptive term with a's beta, rho, prediction gain and the current Q, chi_hat kept."""
        old = self.adaptive
        try:
            q = lyapunov_q(q22=a.Q_velocity, q12=a.Q_cross, K_P=self.K_P, K_V=self.K_V)
        except AdaptiveConfigError:  # keep the Q the term was proven with
            q = np.array(old.q)
        if (
            (a.beta, a.rho) == (old.beta, old.rho)
            and np.array_equal(old.q, q)
            and np.array_equal(old.prediction_gain, a.prediction_gain)
        ):
            return
        new = AdaptiveTerm(
            regressor=old.regressor,
            beta=a.beta,
            q=q,
            rho=a.rho,
            enabled=old.enabled,
            prediction_gain=a.prediction_gain,
        )
        chi = np.array(old.chi_hat)
        norm = float(np.linalg.norm(chi))
        new.reset(chi if norm <= a.rho else chi * (a.rho / norm))  # onto the ball of eq. (56)
        self.adaptive = new

    def _reset_bottom(self, xi0: np.ndarray) -> None:
        self.sigma_r_filter.reset(xi0[4:6])
        self.adaptive.reset()
        self._delta_hat = np.zeros(12)
        if self._disturbance_filter is not None:
            self._disturbance_filter.reset(np.zeros(3))

    def _bottom(self, terms, zeta_r, zeta_r_dot, zeta_r_ddot, dt_s):
        xi, xi_dot = self._xi, self._xi_dot
        M = terms.M
        payload_b = None
        if self._payload_kg > 0.0:
            # The estimator's payload estimate in the model (controller/payload.py (i)): its
            # weight and drift Delta_b in every row, its inertia m J_p^T J_p on the joint-joint
            # block only (the whole Delta_M couples the wrist's inertia into the position and
            # attitude rows, and that loop diverged with the true mass: docs/assumptions.md).
            dM, payload_b = payload_model(terms, self._payload_kg)
            M = M.copy()
            M[6:12, 6:12] += dM[6:12, 6:12]
        out = self.output
        adaptive = self.adaptive
        adapting = adaptive.enabled
        # Auxiliary inputs eq. (23)-(25): p, psi, q (indices of zeta in xi). The roll/pitch
        # entries hold the measured state (zero error) until their references exist, below.
        xi_r = xi.copy()
        xi_r_dot = xi_dot.copy()
        xi_r[ZETA_IDX] = zeta_r
        xi_r_dot[ZETA_IDX] = zeta_r_dot
        err = xi_r - xi
        err[3] = wrap_angle(err[3])
        err_dot = xi_r_dot - xi_dot  # its roll/pitch rows too are zero until set below
        alpha = np.zeros(12)
        alpha[ZETA_IDX] = zeta_r_ddot
        alpha += self.K_V * err_dot + self.K_P * err
        # g + C dxi + r, eq. (26), (33), (36) (C dxi is zero unless compensate_coriolis).
        bias = terms.g + terms.c if self.with_coriolis else terms.g
        if adapting:
            bias = bias + M.dot(self._delta_hat)
        if payload_b is not None:
            bias = bias + payload_b
        if self._disturbance_filter is not None and self._unmodelled_acc is not None:
            w = self._disturbance_filter.update(self._unmodelled_acc[0:3], dt_s)
            bias = bias.copy()
            bias[0:3] -= M[0:3, 0:3].dot(w)
        # The vehicle rows' alpha (joint_feedback_in_vehicle_rows): "full", eq. (26) and (33) as
        # printed; "position", the arm rows without the joint loop's rate feedback K_qV de_q,
        # "none", without K_qP e_q too. The tilt compensation drives de_q through the commanded
        # tilt's rate, which closed a loop within the step (commanded tilt -> dq_r -> u_f ->
        # commanded tilt; docs/assumptions.md, "What limits the nominal peak").
        alpha_v = alpha
        if self._vehicle_rows_joint_feedback != "full":
            alpha_v = alpha.copy()
            alpha_v[6:12] = zeta_r_ddot[4:10]
            if self._vehicle_rows_joint_feedback == "position":
                alpha_v[6:12] += self.K_P[6:12] * err[6:12]
        # Position controller eq. (26) with M_bar: alpha's roll/pitch rows are still zero, so
        # M[0:3] alpha uses only the psi column of M_pphi.
        u_f = M[0:3].dot(alpha_v) + bias[0:3]
        status, f_z, theta_r, phi_r = self._attitude_reference(u_f, float(zeta_r[3]))
        # Attitude controller eq. (31)-(32) with Taylor-differentiated references [36].
        est = self.sigma_r_filter.update(np.array([theta_r, phi_r]))
        # Rows of est are read before the filter's next update, which may overwrite them.
        sigma_r_dot, sigma_r_ddot = est[1], est[2]
        # With the command filter its state is the (smooth) roll/pitch reference.
        xi_r[4:6] = est[0] if self._command_filter else (theta_r, phi_r)
        xi_r_dot[4:6] = sigma_r_dot
        # The commanded tilt, for the next step's tilt compensation (tilt_from_reference).
        self._sigma_reference = (xi_r[4:6].copy(), xi_r_dot[4:6].copy())
        err[4:6] = xi_r[4:6] - xi[4:6]
        err_dot[4:6] = sigma_r_dot - xi_dot[4:6]
        alpha[4:6] = sigma_r_ddot + self.K_V[4:6] * err_dot[4:6] + self.K_P[4:6] * err[4:6]
        # eq. (33) and (36): the lower rows of M alpha + C dxi + g + r (full M there).
        u_rest = M[3:12].dot(alpha) + bias[3:12]
        if alpha_v is not alpha:  # eq. (33): the attitude rows with the vehicle rows' alpha
            alpha_v[4:6] = alpha[4:6]
            u_rest[0:3] = M[3:6].dot(alpha_v) + bias[3:6]
        mu_B = body_torque_from_u_mu(xi[3:6], u_rest[0:3])  # eq. (34)
        tau = u_rest[3:9]
        # Adaptive update eq. (47)/(56) with this step's errors; used next step.
        if adapting:
            z = self._z
            z[:12], z[12:] = xi, xi_dot
            # The observer's unmodelled acceleration is -delta (eq. 42 with u from eq. 22).
            acc = self._unmodelled_acc
            delta_hat = adaptive.update(
                z=z,
                xi_err=err,
                xi_dot_err=err_dot,
                dt_s=dt_s,
                delta_meas=None if acc is None else -acc,
            )
            self._delta_hat = delta_hat.copy()  # the update returns a view of its buffer
            out.chi_hat_norm = adaptive.chi_norm
        out.delta_hat_norm = math.sqrt(self._delta_hat.dot(self._delta_hat))
        out.xi_r, out.xi_r_dot, out.alpha, out.u_f_W_n = xi_r, xi_r_dot, alpha, u_f
        return status, f_z, mu_B, tau


class PidLaw(HierarchicalLaw):
    """PID baseline, eq. (37)-(40), under the CLIK with Table IV gains.

    The integrators start settled at the initial hover (bumpless start: the
    z-position integral holds the weight, the attitude-rate integral the arm's
    gravity moment, the joint integrals its gravity torques), as if the vehicle
    had been hovering before t = 0 — the model-based laws get the same from g(xi).
    The Euler-angle acceleration of the D term of eq. (39) is the first-order
    filtered derivative of the Euler rates.

    Two departures from Table IV, each switchable in ``gains.toml`` (docs/assumptions.md,
    "PID baseline"): ``rate_filter_tau_s`` low-passes the attitude rates that eq. (39)
    feeds back (the estimator's rate noise through K_phi,P,PID otherwise asks for more
    yaw torque than the rotors' drag can give), and ``anti_windup`` is conditional
    integration: an integrator holds while its channel is saturated and its error has
    the sign that would ask more of it (the allocation's shortfall for thrust and body
    torques, the servo limit for the joints).
    """

    def __init__(self, *, robot: RobotModel, config: ControllerConfig) -> None:
        super().__init__(
            robot=robot, config=config, clik_gains=config.pid.clik, with_coriolis=False
        )
        self.gains = config.pid
        self.rate_derivative = FirstOrderDifferentiator(n=3, tau_s=config.velocity_filter_tau_s)
        tau = self.gains.rate_filter_tau_s
        self.rate_filter = LowPass(n=3, tau_s=tau) if tau > 0.0 else None
        self._tau_max = np.asarray(robot.desc.max_torque_nm, dtype=float)
        self._int_p = np.zeros(3)
        self._int_phi = np.zeros(3)
        self._int_rate = np.zeros(3)
        self._int_q = np.zeros(6)
        self._tau_last = np.zeros(6)

    def set_gains(self, config: ControllerConfig) -> None:
        """Use the ``pid`` gains of ``config`` from the next step, the integrators kept.

        Live: every gain of eq. (37)-(40) (an integrator keeps its value, so a new
        K_I scales its integral at once; the bumpless start uses the new K_I at the
        next `reset`), the CLIK gains (eq. 19), ``anti_windup`` and the guards of
        Remark 3.2 (``model_based.min_thrust_fraction``, ``max_tilt_rad``: both laws'
        guards); the rest of ``model_based`` and ``adaptive`` is stored only. Fixed
        at construction: ``rate_filter_tau_s`` (whether the filter exists, and its tau).
        """
        super().set_gains(config)
        self.gains = config.pid
        self.clik.gains = config.pid.clik

    def _reset_bottom(self, xi0: np.ndarray) -> None:
        g = self.gains
        gravity = self.robot.gravity(xi0)
        self._int_p = gravity[0:3] / g.K_pI
        self._int_phi = np.zeros(3)
        self._int_rate = gravity[3:6] / g.K_phiI_PID
        self._int_q = gravity[6:12] / g.K_qI
        self._tau_last = gravity[6:12].copy()
        self.rate_derivative.reset(np.zeros(3))
        if self.rate_filter is not None:
            self.rate_filter.reset(np.zeros(3))

    def _held(self, error: np.ndarray, shortfall: np.ndarray) -> np.ndarray:
        """1 where an integrator may integrate ``error``, 0 where its channel fell ``shortfall``
        short of the command and the error asks for more of the same sign (conditional
        integration); all ones with anti-windup off or nothing short."""
        if not self.gains.anti_windup:
            return _ONES3
        return 1.0 - ((np.abs(shortfall) > 1e-9) & (error * shortfall > 0.0))

    def _bottom(self, terms, zeta_r, zeta_r_dot, zeta_r_ddot, dt_s):
        g = self.gains
        xi, xi_dot = self._xi, self._xi_dot
        # Shortfalls of the last step's command (zero unless the allocation saturated): the
        # thrust along the body z axis in the world frame, and the Euler-coordinate torque
        # u_mu = E^T mu_b (eq. 34 inverted), both where eq. (37) and (39) act.
        short = self.wrench_shortfall
        if g.anti_windup and short.any():
            f_short = short[0] * rotation_from_ypr(xi[3:6])[:, 2]
            u_short = np.linalg.solve(body_rate_matrix_inverse(xi[3:6]).T, short[1:4])
        else:
            f_short = u_short = _ZEROS3
        e_p = zeta_r[0:3] - xi[0:3]
        self._int_p += dt_s * e_p * self._held(e_p, f_short)
        u_f = (
            g.K_pP * e_p + g.K_pD * (zeta_r_dot[0:3] - xi_dot[0:3]) + g.K_pI * self._int_p
        )  # eq. (37)
        status, f_z, theta_r, phi_r = self._attitude_reference(u_f, float(zeta_r[3]))
        if g.anti_windup and status != Status.OK:  # thrust floored or tilt clamped
            self._int_p -= dt_s * e_p * self._held(e_p, f_short)  # eq. (37) not realised: undo
        phi_r_vec = np.array([zeta_r[3], theta_r, phi_r])
        e_phi = phi_r_vec - xi[3:6]
        e_phi[0] = wrap_angle(e_phi[0])
        self._int_phi += dt_s * e_phi * self._held(e_phi, u_short)
        rate_r = g.K_phiP_PI * e_phi + g.K_phiI_PI * self._int_phi  # eq. (38)
        rates = xi_dot[3:6]
        if self.rate_filter is not None:
            rates = self.rate_filter.update(rates, dt_s)
        e_rate = rate_r - rates
        self._int_rate += dt_s * e_rate * self._held(e_rate, u_short)
        phi_ddot = self.rate_derivative.update(rates, dt_s)
        u_mu = (
            g.K_phiP_PID * e_rate - g.K_phiD_PID * phi_ddot + g.K_phiI_PID * self._int_rate
        )  # eq. (39)
        mu_B = body_torque_from_u_mu(xi[3:6], u_mu)
        e_q = zeta_r[4:10] - xi[6:12]
        if g.anti_windup:  # the servos clip at +-tau_max: hold what pushes beyond
            beyond = (np.abs(self._tau_last) >= self._tau_max) & (e_q * self._tau_last > 0.0)
            self._int_q += dt_s * e_q * (1.0 - beyond)
        else:
            self._int_q += dt_s * e_q
        tau = (
            g.K_qP * e_q + g.K_qD * (zeta_r_dot[4:10] - xi_dot[6:12]) + g.K_qI * self._int_q
        )  # eq. (40)
        self._tau_last = tau
        out = self.output
        out.xi_r = np.concatenate((zeta_r[0:4], [theta_r, phi_r], zeta_r[4:10]))
        out.xi_r_dot = np.concatenate((zeta_r_dot[0:4], [0.0, 0.0], zeta_r_dot[4:10]))
        out.u_f_W_n = u_f
        return status, f_z, mu_B, tau


def make_law(name: str, *, robot: RobotModel, config: ControllerConfig) -> Law:
    """A configured law by name, one of `LAW_NAMES` (ValueError otherwise)."""
    if name == "adaptive":
        return ModelBasedLaw(robot=robot, config=config, adaptive=True)
    if name == "model_based":
        return ModelBasedLaw(robot=robot, config=config, adaptive=False)
    if name == "pid":
        return PidLaw(robot=robot, config=config)
    raise ValueError(f"unknown law {name!r}: choose one of {', '.join(LAW_NAMES)}")
