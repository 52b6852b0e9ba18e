"""Top layer: second-order closed-loop inverse kinematics (paper Sec. 3.1, eq. 16-19).

The CLIK closes the loop on the *measured* end-effector pose (the error e and
v_e come from the measured xi, dxi): this outer loop is what keeps the
end-effector accurate even when the inner loop is not (paper Sec. 6 and eq. 70).
It outputs the reference acceleration of the controlled variables
zeta = [p_b, psi, q] and integrates it into zeta_r, dzeta_r for the bottom layer.

The per-step code writes products as ``A.dot(B)`` and gathers columns with
``take``: for operands this small NumPy's ``@`` and fancy indexing cost about twice
as much (ufunc dispatch, index machinery).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bridge.geometry import SIGMA_IDX, ZETA_IDX, pose_error, right_pseudo_inverse


@dataclass(frozen=True)
class ClikGains:
    """Gains of eq. (16)-(19) (Table III for the model-based law, Table IV for the PID).

    Attributes
    ----------
    K_p : (6,) diagonal of K_p = diag(K_p,P, K_p,O) [1/s^2].
    K_v : (6,) diagonal of K_v = diag(K_v,P, k_v,O I3) [1/s].
    k_N : null-space damping of eq. (19) [1/s].
    damping : lambda of the optional damped least-squares inverse
        J^T (J J^T + lambda^2 I)^-1; 0 (default) is the paper's right pseudo-inverse.
    """

    K_p: np.ndarray
    K_v: np.ndarray
    k_N: float
    damping: float = 0.0
    attitude_feedthrough: bool = True
    # v_e, dJ dzeta and the null-space terms on dzeta_r (see `Clik.acceleration`).
    rates_from_reference: bool = False
    # > 0: the arm's references absorb the end-effector motion of the measured roll/pitch
    # (dq = -P J_sigma dsigma, P = `arm_inverse`), with this damping of P; 0: off.
    tilt_compensation_damping: float = 0.0
    # With tilt compensation on: the arm also absorbs the vehicle's position and yaw
    # tracking error (dq = P J_[p,psi] e_v), as a fast micro-manipulator on the vehicle.
    vehicle_error_compensation: bool = False
    # With tilt compensation on: the roll/pitch (and rates) it cancels are those the bottom
    # layer commanded at the last step (its filtered reference of eq. 31-32), not the
    # measured ones; False, or a law without such a reference: the measured ones.
    tilt_from_reference: bool = False
    # Null-space posture gain k_P,N [1/s^2] (not in the paper): eq. (19)'s null-space input
    # gains k_P,N (q_0 - q_r) on the joints, towards the configuration the CLIK was reset
    # at (``Clik.reset``); 0: the paper's damping only.
    posture_gain: float = 0.0
    # The posture term's dead band d [rad] per joint: it pulls on the excess
    # sign(q_0 - q_r) max(0, |q_0 - q_r| - d) only, so motions within d of q_0 cost nothing;
    # 0: the whole offset.
    posture_deadband_rad: float = 0.0
    # Null-space joint-load gain k_G [rad^2/s^2] (not in the paper): eq. (19)'s null-space
    # input also descends H(q) = 1/2 sum_j max(0, |tau_j| / tau_max,j - s)^2, the commanded
    # joint torques as fractions of their servo limits (`controller.model.RobotModel.joint_load_gradient`);
    # 0: off.
    joint_load_gain: float = 0.0
    # The fraction s of each servo's limit that the joint load leaves free [-]: H counts
    # only max(0, |tau_j| / tau_max,j - s); 0: the whole torque.
    joint_load_threshold: float = 0.0


def null_space_projector(J: np.ndarray, J_pinv: np.ndarray) -> np.ndarray:
    """N(J) = I - J^dagger J (eq. 19); the control step applies it as x - J^dagger (J x)."""
    return np.eye(J.shape[1]) - J_pinv @ J


def null_space_projector_dot(*, J: np.ndarray, J_dot: np.ndarray, J_pinv: np.ndarray) -> np.ndarray:
    """dN/dt = -(dJ^dagger J + J^dagger dJ) for J^dagger = J^T (J J^T)^-1 (eq. 19, App. A).

    d(J^dagger)/dt = dJ^T A^-1 - J^T A^-1 (dJ J^T + J dJ^T) A^-1 with A = J J^T.
    The control step applies it to a vector with `null_space_projector_dot_times`.
    """
    A_inv = np.linalg.inv(J @ J.T)
    J_pinv_dot = J_dot.T @ A_inv - J_pinv @ (J_dot @ J.T + J @ J_dot.T) @ A_inv
    return -(J_pinv_dot @ J + J_pinv @ J_dot)


def null_space_projector_dot_times(
    *, J: np.ndarray, J_dot: np.ndarray, J_pinv: np.ndarray, x: np.ndarray, damping: float = 0.0
) -> np.ndarray:
    """dN/dt x (n,): `null_space_projector_dot` applied to x by matrix-vector products only.

    dN/dt x = -(dJ^dagger (J x) + J^dagger (dJ x)), and with A = J J^T, y = A^-1 J x:
    dJ^dagger J x = dJ^T y - J^dagger (dJ (J^T y) + J (dJ^T y)).
    ``J_pinv`` is ``right_pseudo_inverse(J, damping)``; with damping 0 it is J^T A^-1, so
    y = J_pinv^T x needs no second factorisation of A.
    """
    if damping == 0.0:
        y = J_pinv.T.dot(x)
    else:  # the formula is that of the exact inverse, as in `null_space_projector_dot`
        y = np.linalg.solve(J.dot(J.T), J.dot(x))
    dJt_y = J_dot.T.dot(y)
    dJ_pinv_Jx = dJt_y - J_pinv.dot(J_dot.dot(J.T.dot(y)) + J.dot(dJt_y))
    return -(dJ_pinv_Jx + J_pinv.dot(J_dot.dot(x)))


class Clik:
    """Second-order CLIK with null-space damping, eq. (19), and its reference integrator.

    Use: ``reset(zeta0)``, then at each control step ``update(...)`` which returns
    zeta_r, dzeta_r, ddzeta_r (10,) each. The references are integrated with the
    exact double-integrator step of the zero-order-held acceleration.
    """

    def __init__(self, gains: ClikGains) -> None:
        self.gains = gains
        self.zeta_r = np.zeros(10)
        self.zeta_r_dot = np.zeros(10)
        self.zeta_r_ddot = np.zeros(10)
        self.e = np.zeros(6)
        self.zeta_posture = np.zeros(10)  # the joints' rest configuration of the posture term

    def reset(self, zeta0: np.ndarray) -> None:
        """Start the reference at the measured zeta0 (10,) at rest; its joints are the posture."""
        self.zeta_r = np.array(zeta0, dtype=float)
        self.zeta_posture = self.zeta_r.copy()
        self.zeta_r_dot = np.zeros(10)
        self.zeta_r_ddot = np.zeros(10)

    def acceleration(
        self,
        *,
        terms,
        xi_dot: np.ndarray,
        sigma_ddot: np.ndarray,
        ref,
        load_gradient: np.ndarray | None = None,
    ) -> np.ndarray:
        """ddzeta_r (10,) of eq. (19) at the measured state.

        Parameters
        ----------
        terms : `controller.model.ModelTerms` at the measured (xi, dxi).
        xi_dot : (12,) measured rates.
        sigma_ddot : (2,) roll/pitch acceleration used for J_sigma ddsigma_b (the
            attitude loop's reference acceleration: the measured one would need
            a second numerical derivative of noisy angles).
        ref : end-effector reference (``p_W_m, R_WE, v_W_m_s, omega_W_rad_s,
            a_W_m_s2, alpha_W_rad_s2``).
        load_gradient : (6,) dH/dq of the joint load H [1/rad]
            (`controller.model.RobotModel.joint_load_gradient`), descended in the null
            space with ``joint_load_gain``; None: not descended.
        """
        g = self.gains
        J = terms.J
        J_z = J.take(ZETA_IDX, axis=1)
        Jd = terms.J_dot
        Jd_z = Jd.take(ZETA_IDX, axis=1)
        # rates_from_reference: v_e, the drift dJ_zeta dzeta and the null-space terms use the
        # CLIK's own dzeta_r, so no measured rate enters ddzeta_r; the pose error e stays
        # closed on the measured pose. The caller evaluates J_dot along the same rates.
        zeta_dot = self.zeta_r_dot if g.rates_from_reference else xi_dot[ZETA_IDX]
        self.e = pose_error(terms.p_e, terms.R_e, ref.p_W_m, ref.R_WE)
        v_d = np.concatenate((ref.v_W_m_s, ref.omega_W_rad_s))
        a_d = np.concatenate((ref.a_W_m_s2, ref.alpha_W_rad_s2))
        J_pinv = right_pseudo_inverse(J_z, g.damping)
        if g.attitude_feedthrough:  # eq. (16) as written
            v_e = terms.v_e
            drift = Jd.dot(xi_dot) + J[:, SIGMA_IDX].dot(
                sigma_ddot
            )  # dJ_zeta dzeta + dJ_sigma dsigma + J_sigma ddsigma
        else:  # roll/pitch motion left to the pose-error feedback (see docs/assumptions.md)
            v_e = J_z.dot(zeta_dot)
            drift = Jd_z.dot(zeta_dot)
        task = a_d + g.K_v * (v_d - v_e) + g.K_p * self.e
        # N (k_N dzeta + dN dzeta) with N x = x - J^dagger (J x): no (10, 10) matrix is formed.
        x = g.k_N * zeta_dot + null_space_projector_dot_times(
            J=J_z, J_dot=Jd_z, J_pinv=J_pinv, x=zeta_dot, damping=g.damping
        )
        if g.posture_gain > 0.0:
            # Eq. (19)'s null-space input becomes -N (k_N dzeta + dN dzeta - k_P,N (q_0 - q_r)):
            # the lower-priority posture task of the task-priority scheme Sec. 3.1 points to
            # (refs. [28, 34]), joints only, on the CLIK's own reference q_r (no measurement
            # noise). Projected by N, J_zeta does not see it: eq. (16)'s task is unchanged.
            offset = self.zeta_posture[4:10] - self.zeta_r[4:10]
            if g.posture_deadband_rad > 0.0:
                offset = np.sign(offset) * np.maximum(np.abs(offset) - g.posture_deadband_rad, 0.0)
            x[4:10] -= g.posture_gain * offset
        if g.joint_load_gain > 0.0 and load_gradient is not None:
            # Descend H(q) in the null space: configurations that hold the same end-effector
            # pose with less of each servo's range spent (a payload loads the same lever arms
            # until a servo saturates).
            x[4:10] += g.joint_load_gain * load_gradient
        return J_pinv.dot(task - drift) - (x - J_pinv.dot(J_z.dot(x)))

    def update(self, *, terms, xi_dot, sigma_ddot, ref, dt_s: float, load_gradient=None):
        """Compute ddzeta_r, integrate the references over ``dt_s``; returns (zeta_r, dzeta_r, ddzeta_r).

        The returned zeta_r, dzeta_r are those at the start of the step (they
        pair with the measured state); the integration prepares the next step.
        """
        a = self.acceleration(
            terms=terms,
            xi_dot=xi_dot,
            sigma_ddot=sigma_ddot,
            ref=ref,
            load_gradient=load_gradient,
        )
        zeta_r, zeta_r_dot = self.zeta_r, self.zeta_r_dot
        self.zeta_r_ddot = a
        self.zeta_r = zeta_r + dt_s * zeta_r_dot + 0.5 * dt_s * dt_s * a
        self.zeta_r_dot = zeta_r_dot + dt_s * a
        return zeta_r, zeta_r_dot, a


def arm_inverse(J: np.ndarray, damping: float) -> np.ndarray:
    """P = J_q^T (J_q J_q^T + damping^2 I)^-1 (6, 6): the damped least-squares inverse of J_q.

    dq = P dx moves the end-effector by dx (6,) as closely as the arm alone can,
    damped because J_q is singular at the stretched-elbow start pose. J is J_xi (6, 12)
    of eq. (7)-(10).
    """
    J_q = J[:, 6:12]
    A = J_q.dot(J_q.T)
    A.flat[::7] += damping * damping  # + damping^2 I, on the diagonal of the (6, 6) A
    return J_q.T.dot(np.linalg.inv(A))


def wrap_angle(a: float) -> float:
    """Wrap an angle difference into (-pi, pi]."""
    a = float(a)  # a numpy scalar would make each operation below ~2.5x slower
    return a - 2.0 * math.pi * math.floor((a + math.pi) / (2.0 * math.pi))
