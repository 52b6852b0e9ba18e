"""The paper's control laws: CLIK on top, model-based (adaptive) or PID at the bottom.

Pure code (no sockets, clocks or files). Each law follows PX4's
PositionControl pattern: configure once, then every control step
``set_state`` -> ``set_reference`` -> ``update(dt_s)`` (returns a `Status`,
never raises) -> read ``output``.

* `ModelBasedLaw` — eq. (22)-(36) with the adaptive term r = M(xi) delta_hat
  (eq. 43-47, 56), or without it (``adaptive=False``: the paper's
  "model-based without compensation").
* `PidLaw` — eq. (37)-(40) with the same CLIK (Table IV gains).

Both turn the bottom layer's thrust f_z and body torques mu_b into rotor forces
by eq. (35) and clip them to [0, f_max] (the plant cannot do otherwise); the
output says when that happened.

The per-step code writes products as ``A.dot(B)``: for operands this small NumPy's
``@`` costs about twice as much (the matmul ufunc's dispatch).
"""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass, field

import numpy as np

from bridge.geometry import ZETA_IDX, body_rate_matrix_inverse, rotation_from_ypr
from controller.adaptive import AdaptiveTerm, lyapunov_q
from controller.adaptive_regressor import RbfRegressor, grid_centres
from controller.allocation import Allocation
from controller.clik import Clik, arm_inverse, wrap_angle
from controller.config import ControllerConfig
from controller.filters import (
    CommandFilter,
    FirstOrderDifferentiator,
    LowPass,
    TaylorDifferentiator,
)
from controller.model import RobotModel


class Status(enum.IntEnum):
    """Outcome of one control step (0 is success)."""

    OK = 0
    NONFINITE_INPUT = 1  # state or reference not finite: outputs held from the last good step
    THRUST_TOO_LOW = 2  # Remark 3.2: ||u_f|| (or u_f,z) below the guard; thrust floored
    TILT_LIMITED = 3  # Remark 3.2: roll/pitch reference clamped inside (-pi/2, pi/2)
    NO_STATE = 4  # update() before set_state()/set_reference()
    NONFINITE_REFERENCE = 5  # the CLIK's references diverged: restarted at the measured pose
    NUMERICAL_FAILURE = 6  # singular matrix or non-finite output: law restarted, outputs held


@dataclass
class LawOutput:
    """What a law produces each step (and what is logged)."""

    rotor_forces_n: np.ndarray = field(default_factory=lambda: np.zeros(8))
    joint_torques_nm: np.ndarray = field(default_factory=lambda: np.zeros(6))
    thrust_n: float = 0.0
    mu_B_nm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    xi_r: np.ndarray = field(default_factory=lambda: np.zeros(12))  # [zeta_r with sigma_r inserted]
    xi_r_dot: np.ndarray = field(default_factory=lambda: np.zeros(12))
    alpha: np.ndarray = field(default_factory=lambda: np.zeros(12))  # eq. (22) auxiliary input
    u_f_W_n: np.ndarray = field(
        default_factory=lambda: np.zeros(3)
    )  # commanded force, eq. (26)/(37)
    ee_error: np.ndarray = field(default_factory=lambda: np.zeros(6))  # e of eq. (18)
    delta_hat_norm: float = 0.0
    chi_hat_norm: float = 0.0
    saturated: bool = False  # some rotor force was clipped to [0, f_max]
    status: Status = Status.NO_STATE


def thrust_and_attitude_reference(u_f: np.ndarray, psi_r: float) -> tuple[float, float, float]:
    """f_z, theta_r, phi_r from the desired force u_f (3,) and yaw reference, eq. (28)-(30).

    Inverts eq. (27) exactly when u_f,z > 0.
    """
    fx, fy, fz = u_f.tolist()  # Python floats: cheaper scalar arithmetic than numpy's
    norm = math.sqrt(fx * fx + fy * fy + fz * fz)
    c, s = math.cos(psi_r), math.sin(psi_r)
    theta = math.atan((fx * c + fy * s) / fz)
    phi = math.asin(max(-1.0, min(1.0, (fx * s - fy * c) / norm)))
    return norm, theta, phi


def force_from_thrust_and_attitude(f_z: float, psi: float, theta: float, phi: float) -> np.ndarray:
    """u_f = R_b(phi_b) [0, 0, f_z], eq. (27)."""
    return rotation_from_ypr(np.array([psi, theta, phi]))[:, 2] * f_z


def body_torque_from_u_mu(ypr: np.ndarray, u_mu: np.ndarray) -> np.ndarray:
    """mu_b^b = R_b^T T^-T u_mu, eq. (34), with R_b^T T^-T = (T^-1 R_b)^T in closed form."""
    return body_rate_matrix_inverse(ypr).T.dot(u_mu)


_ONES3 = np.ones(3)
_ONES3.flags.writeable = False
_ZEROS3 = np.zeros(3)
_ZEROS3.flags.writeable = False

#: The CLIK's roll/pitch acceleration input (`Clik.acceleration`'s sigma_ddot): zero, shared.
_NO_SIGMA_DDOT = np.zeros(2)
_NO_SIGMA_DDOT.flags.writeable = False


def _finite_reference(ref) -> bool:
    """Every field of an end-effector reference is finite (sums of squares: NaN and inf propagate)."""
    p, v, w, a, dw = ref.p_W_m, ref.v_W_m_s, ref.omega_W_rad_s, ref.a_W_m_s2, ref.alpha_W_rad_s2
    R = ref.R_WE
    return math.isfinite(p.dot(p) + v.dot(v) + w.dot(w) + a.dot(a) + dw.dot(dw) + np.vdot(R, R))


class _HierarchicalLaw:
    """Shared shell of both laws: state, reference, CLIK, guards, allocation, output."""

    def __init__(
        self, *, robot: RobotModel, config: ControllerConfig, clik_gains, with_coriolis: bool
    ) -> None:
        self.robot = robot
        self.config = config
        self.allocation = Allocation(robot.desc)
        self.clik = Clik(clik_gains)
        self.with_coriolis = with_coriolis
        self.weight_n = robot.total_mass_kg * 9.81
        self.output = LawOutput()
        self._xi: np.ndarray | None = None
        self._xi_dot: np.ndarray | None = None
        self._unmodelled_acc: np.ndarray | None = None
        self._ref = None
        self._started = False
        self._allocation_mode = config.model_based.allocation
        # [f_z, mu_x, mu_y, mu_z] asked minus realised by the last step's rotor forces (4,)
        # [N, N m]: zero unless the allocation saturated (the PID's anti-windup reads it).
        self.wrench_shortfall = np.zeros(4)

    # ------------------------------------------------------------------ inputs
    def set_state(
        self, xi: np.ndarray, xi_dot: np.ndarray, unmodelled_acc: np.ndarray | None = None
    ) -> None:
        """Measured configuration xi (12,), its filtered rates (12,) and, if the estimator
        has one, its unmodelled-acceleration estimate (12,) [m/s^2, rad/s^2] (issue 14:
        the adaptive law's prediction error, `controller.adaptive`)."""
        self._xi, self._xi_dot = xi, xi_dot
        self._unmodelled_acc = unmodelled_acc

    def set_reference(self, ref) -> None:
        """End-effector reference (a `mission.trajectory.EndEffectorReference`)."""
        self._ref = ref

    def reset(self, xi0: np.ndarray) -> None:
        """Start at rest in xi0: references at the measured pose, integrators settled at hover."""
        self.clik.reset(xi0[ZETA_IDX])
        self._reset_bottom(xi0)
        self.wrench_shortfall = np.zeros(4)
        self._started = True

    def _reset_bottom(self, xi0: np.ndarray) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _bottom(self, terms, zeta_r, zeta_r_dot, zeta_r_ddot, dt_s):  # pragma: no cover
        raise NotImplementedError

    # ------------------------------------------------------------------ step
    def update(self, dt_s: float) -> Status:
        """One control step; the result is in ``self.output``."""
        xi, xi_dot, ref = self._xi, self._xi_dot, self._ref
        if xi is None or ref is None:
            self.output.status = Status.NO_STATE
            return Status.NO_STATE
        if not (math.isfinite(xi.dot(xi) + xi_dot.dot(xi_dot)) and _finite_reference(ref)):
            self.output.status = Status.NONFINITE_INPUT
            return Status.NONFINITE_INPUT
        if not self._started:
            self.reset(xi)
        try:
            return self._step(xi, xi_dot, ref, dt_s)
        except np.linalg.LinAlgError:  # e.g. J_zeta singular with the exact pseudo-inverse
            self.reset(xi)
            self.output.status = Status.NUMERICAL_FAILURE
            return Status.NUMERICAL_FAILURE

    def _step(self, xi, xi_dot, ref, dt_s: float) -> Status:
        gains = self.clik.gains
        clik_rates = xi_dot
        if gains.rates_from_reference:
            # J_dot along [dzeta_r, dsigma]: no measured zeta rate in the CLIK's rate terms.
            clik_rates = xi_dot.copy()
            clik_rates[ZETA_IDX] = self.clik.zeta_r_dot
        if self.with_coriolis and clik_rates is not xi_dot:  # C dxi needs the measured rates
            terms = self.robot.terms(xi, xi_dot)
            J_dot = self.robot.jacobian_dot(xi, clik_rates)
            clik_terms = dataclasses.replace(
                terms, J_dot=J_dot, v_e=terms.J @ clik_rates, J_dot_xi_dot=J_dot @ clik_rates
            )
        else:  # one pass: M, g and the kinematics do not depend on the rates
            terms = clik_terms = self.robot.terms(xi, clik_rates, with_coriolis=self.with_coriolis)
        zeta_r, zeta_r_dot, zeta_r_ddot = self.clik.update(
            terms=clik_terms, xi_dot=clik_rates, sigma_ddot=_NO_SIGMA_DDOT, ref=ref, dt_s=dt_s
        )
        if not math.isfinite(
            zeta_r.dot(zeta_r) + zeta_r_dot.dot(zeta_r_dot) + zeta_r_ddot.dot(zeta_r_ddot)
        ):
            # Checked before the bottom layer so that no NaN reaches its integrators or chi_hat.
            self.clik.reset(xi[ZETA_IDX])
            self.output.status = Status.NONFINITE_REFERENCE
            return Status.NONFINITE_REFERENCE
        damping = gains.tilt_compensation_damping
        if damping > 0.0:
            # The tilt the vehicle needs (against the disturbance, to accelerate) swings the
            # end-effector 0.47 m below it; the arm takes it out as a feedforward on the joint
            # references, and the CLIK's own state stays that of a level vehicle.
            J = terms.J
            P = arm_inverse(J, damping)
            A = -P.dot(J[:, 4:6])  # dq = A dsigma cancels the tilt's end-effector motion
            zeta_r, zeta_r_dot = zeta_r.copy(), zeta_r_dot.copy()
            q_r, q_r_dot = zeta_r[4:10], zeta_r_dot[4:10]  # views: the += below write through
            q_r += A.dot(xi[4:6])
            q_r_dot += A.dot(xi_dot[4:6])
            if gains.vehicle_error_compensation:
                # Where the vehicle lags its reference the end-effector moves by -J_v e_v;
                # the arm puts it back (the vehicle error itself is left to the inner loop).
                B = P.dot(J[:, 0:4])
                e_v = zeta_r[0:4] - xi[0:4]
                e_v[3] = wrap_angle(e_v[3])
                q_r += B.dot(e_v)
                q_r_dot += B.dot(zeta_r_dot[0:4] - xi_dot[0:4])
        out = self.output
        out.ee_error = self.clik.e
        status, f_z, mu_B, tau = self._bottom(terms, zeta_r, zeta_r_dot, zeta_r_ddot, dt_s)
        if not math.isfinite(f_z + mu_B.dot(mu_B) + tau.dot(tau)):
            self.reset(xi)
            out.status = Status.NUMERICAL_FAILURE
            return Status.NUMERICAL_FAILURE
        f = self.allocation.forces_from_wrench(f_z, mu_B)
        if self._allocation_mode == "yaw_last":
            f_prio = self.allocation.forces_yaw_last(f_z, mu_B)
            # Array methods, not np.any/np.clip: half the cost (no function dispatch).
            out.saturated = bool((np.abs(f_prio - f) > 1e-9).any())  # wrench not fully realised
            f_clipped = f_prio.clip(0.0, self.allocation.max_force_n)
        else:
            f_clipped = f.clip(0.0, self.allocation.max_force_n)
            out.saturated = bool((f_clipped != f).any())
        if out.saturated:
            realised = self.allocation.wrench_from_forces(f_clipped)
            self.wrench_shortfall = np.array([f_z, *mu_B.tolist()]) - realised
        elif self.wrench_shortfall.any():
            self.wrench_shortfall = np.zeros(4)
        out.rotor_forces_n = f_clipped
        out.joint_torques_nm = tau
        out.thrust_n = f_z
        out.mu_B_nm = mu_B
        out.status = status
        return status

    # ------------------------------------------------------------------ shared pieces
    def _attitude_reference(
        self, u_f: np.ndarray, psi_r: float
    ) -> tuple[Status, float, float, float]:
        """Eq. (28)-(30) with the guards of Remark 3.2 (thrust floor, tilt clamp)."""
        g = self.config.model_based
        status = Status.OK
        f_min = g.min_thrust_fraction * self.weight_n
        if u_f[2] < f_min:  # thrust would vanish or point down: floor it, keep the direction sane
            u_f = np.array([u_f[0], u_f[1], f_min])
            status = Status.THRUST_TOO_LOW
        f_z, theta_r, phi_r = thrust_and_attitude_reference(u_f, psi_r)
        lim = g.max_tilt_rad
        if abs(theta_r) > lim or abs(phi_r) > lim:
            theta_r, phi_r = max(-lim, min(lim, theta_r)), max(-lim, min(lim, phi_r))
            status = Status.TILT_LIMITED
        return status, f_z, theta_r, phi_r


class ModelBasedLaw(_HierarchicalLaw):
    """Model-based inner/outer loop (eq. 22-36), optionally with the adaptive term.

    Parameters
    ----------
    robot : the Pinocchio model in xi coordinates.
    config : Tables III-IV and the open choices.
    adaptive : add r = M(xi) delta_hat (eq. 43-47, 56). The estimate used at step
        k is the one updated at step k-1 (the update needs this step's roll/pitch
        references, which need r).
    """

    def __init__(
        self, *, robot: RobotModel, config: ControllerConfig, adaptive: bool = True
    ) -> None:
        g = config.model_based
        super().__init__(
            robot=robot, config=config, clik_gains=g.clik, with_coriolis=g.compensate_coriolis
        )
        self.K_P = np.concatenate((g.K_pP, g.K_phiP, g.K_qP))  # blkdiag(K_p,P, K_phi,P, K_q,P)
        self.K_V = np.concatenate((g.K_pV, g.K_phiV, g.K_qV))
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

    def _reset_bottom(self, xi0: np.ndarray) -> None:
        self.sigma_r_filter.reset(xi0[4:6])
        self.adaptive.reset()
        self._delta_hat = np.zeros(12)

    def _bottom(self, terms, zeta_r, zeta_r_dot, zeta_r_ddot, dt_s):
        xi, xi_dot = self._xi, self._xi_dot
        M = terms.M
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
        # Position controller eq. (26) with M_bar: alpha's roll/pitch rows are still zero, so
        # M[0:3] alpha uses only the psi column of M_pphi.
        u_f = M[0:3].dot(alpha) + bias[0:3]
        status, f_z, theta_r, phi_r = self._attitude_reference(u_f, float(zeta_r[3]))
        # Attitude controller eq. (31)-(32) with Taylor-differentiated references [36].
        est = self.sigma_r_filter.update(np.array([theta_r, phi_r]))
        # Rows of est are read before the filter's next update, which may overwrite them.
        sigma_r_dot, sigma_r_ddot = est[1], est[2]
        # With the command filter its state is the (smooth) roll/pitch reference.
        xi_r[4:6] = est[0] if self._command_filter else (theta_r, phi_r)
        xi_r_dot[4:6] = sigma_r_dot
        err[4:6] = xi_r[4:6] - xi[4:6]
        err_dot[4:6] = sigma_r_dot - xi_dot[4:6]
        alpha[4:6] = sigma_r_ddot + self.K_V[4:6] * err_dot[4:6] + self.K_P[4:6] * err[4:6]
        # eq. (33) and (36): the lower rows of M alpha + C dxi + g + r (full M there).
        u_rest = M[3:12].dot(alpha) + bias[3:12]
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


class PidLaw(_HierarchicalLaw):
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


def make_law(name: str, *, robot: RobotModel, config: ControllerConfig):
    """``adaptive`` | ``model_based`` | ``pid`` -> a configured law."""
    if name == "adaptive":
        return ModelBasedLaw(robot=robot, config=config, adaptive=True)
    if name == "model_based":
        return ModelBasedLaw(robot=robot, config=config, adaptive=False)
    if name == "pid":
        return PidLaw(robot=robot, config=config)
    raise ValueError(f"unknown law {name!r}: choose adaptive, model_based or pid")
