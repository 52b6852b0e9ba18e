"""What both laws share: eq. (27)-(30), (34) and the step CLIK -> bottom layer -> rotors.

Pure code (no sockets, clocks or files). `HierarchicalLaw` is the common shell of
`controller.laws.ModelBasedLaw` and `controller.laws.PidLaw` (a
`controller.interfaces.Law` each): it holds the state and the reference, runs the
CLIK (eq. 19), hands its configuration references to the law's bottom layer, and
turns the bottom layer's thrust f_z and body torques mu_b into rotor forces by
eq. (35), clipped to [0, f_max] (the plant cannot do otherwise; the output says
when that happened). It also holds the guards of Remark 3.2 on the attitude
reference of eq. (28)-(30).

The per-step code writes products as ``A.dot(B)``: for operands this small NumPy's
``@`` costs about twice as much (the matmul ufunc's dispatch).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from bridge.geometry import ZETA_IDX, body_rate_matrix_inverse, rotation_from_ypr
from controller.allocation import Allocation
from controller.clik import Clik, ClikGains, arm_inverse, wrap_angle
from controller.config import ControllerConfig
from controller.interfaces import EndEffectorReference, LawOutput, Status
from controller.model import RobotModel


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


#: The CLIK's roll/pitch acceleration input (`Clik.acceleration`'s sigma_ddot): zero, shared.
_NO_SIGMA_DDOT = np.zeros(2)
_NO_SIGMA_DDOT.flags.writeable = False


def _finite_reference(ref: EndEffectorReference) -> bool:
    """Every field of an end-effector reference is finite (sums of squares: NaN and inf propagate)."""
    p, v, w, a, dw = ref.p_W_m, ref.v_W_m_s, ref.omega_W_rad_s, ref.a_W_m_s2, ref.alpha_W_rad_s2
    R = ref.R_WE
    return math.isfinite(p.dot(p) + v.dot(v) + w.dot(w) + a.dot(a) + dw.dot(dw) + np.vdot(R, R))


class HierarchicalLaw:
    """Shared shell of both laws: state, reference, CLIK, guards, allocation, output.

    A law subclasses it with its bottom layer (``_reset_bottom``, ``_bottom``) and
    extends `set_gains` with its own gains.
    """

    def __init__(
        self,
        *,
        robot: RobotModel,
        config: ControllerConfig,
        clik_gains: ClikGains,
        with_coriolis: bool,
    ) -> None:
        self.robot = robot
        self.config = config
        self.allocation = Allocation(robot.desc)
        self.clik = Clik(clik_gains)
        self.with_coriolis = with_coriolis
        self.weight_n = robot.total_mass_kg * 9.81
        self._tau_max_nm = np.asarray(robot.desc.max_torque_nm, dtype=float)
        self.output = LawOutput()
        self._xi: np.ndarray | None = None
        self._xi_dot: np.ndarray | None = None
        self._unmodelled_acc: np.ndarray | None = None
        self._payload_kg = 0.0
        # The roll/pitch reference and its rate (2,) each that the bottom layer commanded
        # at the last step, if it has a smooth one (`ClikGains.tilt_from_reference`).
        self._sigma_reference: tuple[np.ndarray, np.ndarray] | None = None
        self._ref = None
        self._started = False
        self._allocation_mode = config.model_based.allocation
        # [f_z, mu_x, mu_y, mu_z] asked minus realised by the last step's rotor forces (4,)
        # [N, N m]: zero unless the allocation saturated (the PID's anti-windup reads it).
        self.wrench_shortfall = np.zeros(4)

    # ------------------------------------------------------------------ inputs
    def set_state(
        self,
        xi: np.ndarray,
        xi_dot: np.ndarray,
        unmodelled_acc: np.ndarray | None = None,
        payload_kg: float = 0.0,
    ) -> None:
        """Measured configuration xi (12,), its filtered rates (12,) and, if the estimator
        has them, its unmodelled-acceleration estimate (12,) [m/s^2, rad/s^2] (issue 14:
        the adaptive law's prediction error, `controller.adaptive`) and its payload-mass
        estimate [kg] (`controller.payload`; the model-based laws' model carries it)."""
        self._xi, self._xi_dot = xi, xi_dot
        self._unmodelled_acc = unmodelled_acc
        self._payload_kg = payload_kg

    def set_reference(self, ref: EndEffectorReference) -> None:
        """End-effector reference of this step (e.g. a `mission.trajectory` sample)."""
        self._ref = ref

    def set_gains(self, config: ControllerConfig) -> None:
        """Store ``config``: the guards of Remark 3.2 read it from the next step on.

        ``model_based.min_thrust_fraction`` and ``max_tilt_rad`` are thus live in both
        laws; each law extends this with its own gains. ``model_based.allocation``
        is fixed at construction.
        """
        self.config = config

    def reset(self, xi0: np.ndarray) -> None:
        """Start at rest in xi0: references at the measured pose, integrators settled at hover."""
        self.clik.reset(xi0[ZETA_IDX])
        self._sigma_reference = None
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
        load_gradient = None
        if gains.joint_load_gain > 0.0:
            # At the CLIK's own joint references (no encoder noise), on last step's torques.
            xi_ref = xi.copy()
            xi_ref[6:12] = self.clik.zeta_r[4:10]
            load_gradient = self.robot.joint_load_gradient(
                xi_ref, self.output.joint_torques_nm, self._tau_max_nm, gains.joint_load_threshold
            )
        zeta_r, zeta_r_dot, zeta_r_ddot = self.clik.update(
            terms=clik_terms,
            xi_dot=clik_rates,
            sigma_ddot=_NO_SIGMA_DDOT,
            ref=ref,
            dt_s=dt_s,
            load_gradient=load_gradient,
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
            sigma, sigma_dot = xi[4:6], xi_dot[4:6]
            if gains.tilt_from_reference and self._sigma_reference is not None:
                # The commanded tilt, one step old: smooth (no pose noise on the arm's
                # references) and no loop through the vehicle's attitude, which follows it
                # at the attitude loop's bandwidth (docs/assumptions.md, departure 14).
                sigma, sigma_dot = self._sigma_reference
            q_r += A.dot(sigma)
            q_r_dot += A.dot(sigma_dot)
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
