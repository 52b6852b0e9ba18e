"""Rotations and generalised coordinates in the paper's conventions.

This module is the one place where attitude representations and the velocity
conventions of MuJoCo and Pinocchio are mapped to the paper's coordinates

    xi = [p_b, phi_b, q] in R^12,  phi_b = [psi, theta, phi]  (ZYX yaw-pitch-roll),

with the world frame and the body frame z-up (paper Sec. 2.1). It is pure numpy,
so the plant shell, the controller and the trajectories may all use it.

Velocity conventions mapped here:

* MuJoCo free joint: ``qvel = [v_WB_W, omega_B_B, dq]`` (linear velocity of the
  body origin in world axes, angular velocity in body axes).
* Pinocchio free flyer: ``v = [v_WB_B, omega_B_B, dq]`` (both in body axes),
  ``q = [p_WB_W, quat_xyzw, q]``.

In both, ``omega_B = R_b^T T(phi_b) dphi_b`` (eq. 9), so each is ``J_map(xi) dxi``
with a block-diagonal ``J_map``; the time derivative of that map is all that the
acceleration conversions need.
"""

from __future__ import annotations

import math

import numpy as np

Array = np.ndarray

#: Index sets of xi = [p_b (0:3), psi (3), theta (4), phi (5), q (6:12)].
P_IDX = slice(0, 3)
PHI_IDX = slice(3, 6)
Q_IDX = slice(6, 12)
#: Controlled variables zeta = [p_b, psi, q] and the roll/pitch pair sigma = [theta, phi] (eq. 10).
ZETA_IDX = np.array([0, 1, 2, 3, 6, 7, 8, 9, 10, 11])
SIGMA_IDX = np.array([4, 5])


def _floats(v: Array) -> list[float]:
    """Components of a small vector as Python floats.

    Scalar arithmetic on them is ~2.5x cheaper than on numpy scalars, and the rotation
    helpers below run several times per control step.
    """
    return np.asarray(v, dtype=float).tolist()


def skew(v: Array) -> Array:
    """Skew-symmetric matrix S(v) with S(v) w = v x w.  ``v`` shape (3,)."""
    x, y, z = _floats(v)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rot_x(a_rad: float) -> Array:
    """Elementary rotation about x, shape (3, 3)."""
    c, s = math.cos(a_rad), math.sin(a_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a_rad: float) -> Array:
    """Elementary rotation about y, shape (3, 3)."""
    c, s = math.cos(a_rad), math.sin(a_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a_rad: float) -> Array:
    """Elementary rotation about z, shape (3, 3)."""
    c, s = math.cos(a_rad), math.sin(a_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _cos_sin(
    yaw: float, pitch: float, roll: float
) -> tuple[float, float, float, float, float, float]:
    """(c_psi, s_psi, c_theta, s_theta, c_phi, s_phi) of the ZYX angles [rad]."""
    return (
        math.cos(yaw),
        math.sin(yaw),
        math.cos(pitch),
        math.sin(pitch),
        math.cos(roll),
        math.sin(roll),
    )


# The closed forms below take the sines and cosines, so that the callers that need
# several of R_b, T, E and their derivatives at one attitude evaluate them once.


def _rotation(cy: float, sy: float, cp: float, sp: float, cr: float, sr: float) -> Array:
    """R_b of eq. (1) from the cosines and sines of yaw, pitch and roll."""
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _euler_rate(cy: float, sy: float, cp: float, sp: float) -> Array:
    """T(phi_b) of eq. (9) from the cosines and sines of yaw and pitch."""
    return np.array([[0.0, -sy, cy * cp], [0.0, cy, sy * cp], [1.0, 0.0, -sp]])


def _euler_rate_dot(cy: float, sy: float, cp: float, sp: float, dy: float, dp: float) -> Array:
    """dT/dt from the cosines and sines of yaw and pitch and their rates dy, dp [rad/s]."""
    return np.array(
        [
            [0.0, -cy * dy, -sy * cp * dy - cy * sp * dp],
            [0.0, -sy * dy, cy * cp * dy - sy * sp * dp],
            [0.0, 0.0, -cp * dp],
        ]
    )


def _body_rate(cp: float, sp: float, cr: float, sr: float) -> Array:
    """E = R_b^T T of eq. (9) from the cosines and sines of pitch and roll."""
    return np.array([[-sp, 0.0, 1.0], [cp * sr, cr, 0.0], [cp * cr, -sr, 0.0]])


def _body_rate_dot(cp: float, sp: float, cr: float, sr: float, dp: float, dr: float) -> Array:
    """dE/dt from the cosines and sines of pitch and roll and their rates dp, dr [rad/s]."""
    return np.array(
        [
            [-cp * dp, 0.0, 0.0],
            [cp * cr * dr - sp * sr * dp, -sr * dr, 0.0],
            [-cp * sr * dr - sp * cr * dp, -cr * dr, 0.0],
        ]
    )


def rotation_from_ypr(ypr_rad: Array) -> Array:
    """Rotation matrix R_b(phi_b) = Rz(psi) Ry(theta) Rx(phi), eq. (1).

    Parameters
    ----------
    ypr_rad : (3,) yaw psi, pitch theta, roll phi [rad].

    Returns
    -------
    (3, 3) rotation from body to world axes.
    """
    return _rotation(*_cos_sin(*_floats(ypr_rad)))


def ypr_from_rotation(R: Array) -> Array:
    """ZYX yaw-pitch-roll angles of a rotation matrix, inverse of eq. (1).

    Pitch is returned in [-pi/2, pi/2]; yaw and roll in (-pi, pi].
    """
    (r00, _, _), (r10, _, _), (r20, r21, r22) = np.asarray(R, dtype=float).tolist()
    yaw = math.atan2(r10, r00)
    pitch = math.atan2(-r20, math.hypot(r21, r22))
    roll = math.atan2(r21, r22)
    return np.array([yaw, pitch, roll])


def quat_wxyz_from_ypr(ypr_rad: Array) -> Array:
    """Unit quaternion [w, x, y, z] of Rz(psi) Ry(theta) Rx(phi)."""
    return np.array(_quat_wxyz(*_floats(ypr_rad)))


def _quat_wxyz(yaw: float, pitch: float, roll: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of `quat_wxyz_from_ypr` from the ZYX angles [rad]."""
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def rotation_from_quat_wxyz(q: Array) -> Array:
    """Rotation matrix of a unit quaternion [w, x, y, z] (normalised here)."""
    w, x, y, z = _floats(q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_wxyz_from_rotation(R: Array) -> Array:
    """Unit quaternion [w, x, y, z] with w >= 0 of a rotation matrix (Shepperd's method)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = np.asarray(R, dtype=float).tolist()
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = [0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s]
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        q = [(r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s]
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        q = [(r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        q = [(r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s]
    if q[0] < 0.0:  # the sign flip on the Python floats: one array less per call
        q = [-c for c in q]
    return np.array(q)


def euler_rate_matrix(ypr_rad: Array) -> Array:
    """T(phi_b) of eq. (9): omega_W = T(phi_b) dphi_b (angular velocity in world axes).

    Singular at theta = +-pi/2 (Remark 5.1).
    """
    cy, sy, cp, sp, _, _ = _cos_sin(*_floats(ypr_rad))
    return _euler_rate(cy, sy, cp, sp)


def euler_rate_matrix_dot(ypr_rad: Array, ypr_dot_rad_s: Array) -> Array:
    """Time derivative dT/dt of eq. (9) along the rates ``ypr_dot_rad_s``, shape (3, 3)."""
    cy, sy, cp, sp, _, _ = _cos_sin(*_floats(ypr_rad))
    dy, dp, _ = _floats(ypr_dot_rad_s)
    return _euler_rate_dot(cy, sy, cp, sp, dy, dp)


def rotation_and_euler_rate_matrices(
    ypr_rad: Array, ypr_dot_rad_s: Array
) -> tuple[Array, Array, Array]:
    """R_b (eq. 1), T (eq. 9) and dT/dt along ``ypr_dot_rad_s``, each (3, 3), at one attitude.

    `rotation_from_ypr`, `euler_rate_matrix` and `euler_rate_matrix_dot` with one
    evaluation of the sines and cosines.
    """
    cy, sy, cp, sp, cr, sr = _cos_sin(*_floats(ypr_rad))
    dy, dp, _ = _floats(ypr_dot_rad_s)
    return (
        _rotation(cy, sy, cp, sp, cr, sr),
        _euler_rate(cy, sy, cp, sp),
        _euler_rate_dot(cy, sy, cp, sp, dy, dp),
    )


def body_rate_matrix(ypr_rad: Array) -> Array:
    """E(phi_b) = R_b^T T(phi_b) (3, 3), with omega_B = E dphi_b (eq. 9 in body axes).

    In closed form (ZYX angles: psi, theta, phi):
    E = [[-s_theta, 0, 1], [c_theta s_phi, c_phi, 0], [c_theta c_phi, -s_phi, 0]].
    """
    _, _, cp, sp, cr, sr = _cos_sin(*_floats(ypr_rad))
    return _body_rate(cp, sp, cr, sr)


def body_rate_matrix_dot(ypr_rad: Array, ypr_dot_rad_s: Array) -> Array:
    """dE/dt (3, 3) of `body_rate_matrix` along the rates ``ypr_dot_rad_s``."""
    _, _, cp, sp, cr, sr = _cos_sin(*_floats(ypr_rad))
    _, dp, dr = _floats(ypr_dot_rad_s)
    return _body_rate_dot(cp, sp, cr, sr, dp, dr)


def body_rate_matrix_inverse(ypr_rad: Array) -> Array:
    """E^-1 = T^-1 R_b (3, 3), with dphi_b = E^-1 omega_B (eq. 9); singular at theta = +-pi/2.

    In closed form: E^-1 = [[0, s_phi / c_theta, c_phi / c_theta], [0, c_phi, -s_phi],
    [1, s_phi t_theta, c_phi t_theta]].
    """
    _, pitch, roll = _floats(ypr_rad)
    cp, tp = math.cos(pitch), math.tan(pitch)
    cr, sr = math.cos(roll), math.sin(roll)
    return np.array([[0.0, sr / cp, cr / cp], [0.0, cr, -sr], [1.0, sr * tp, cr * tp]])


def euler_rates_from_body_rate(ypr_rad: Array, omega_B_rad_s: Array) -> Array:
    """dphi_b from the body-axes angular velocity: dphi_b = T^-1 R_b omega_B (eq. 9)."""
    return body_rate_matrix_inverse(ypr_rad) @ omega_B_rad_s


def body_rate_from_euler_rates(ypr_rad: Array, ypr_dot_rad_s: Array) -> Array:
    """omega_B = R_b^T T(phi_b) dphi_b (eq. 9), shape (3,)."""
    return body_rate_matrix(ypr_rad) @ ypr_dot_rad_s


# --------------------------------------------------------------------------- MuJoCo


def xi_from_mujoco(qpos: Array) -> Array:
    """xi = [p_b, phi_b, q] from a MuJoCo ``qpos = [p, quat_wxyz, q]`` (13,) -> (12,)."""
    R = rotation_from_quat_wxyz(qpos[3:7])
    return np.concatenate((qpos[0:3], ypr_from_rotation(R), qpos[7:]))


def mujoco_qpos_from_xi(xi: Array) -> Array:
    """MuJoCo ``qpos`` (13,) of a configuration xi (12,)."""
    return np.concatenate((xi[0:3], quat_wxyz_from_ypr(xi[3:6]), xi[6:]))


def xi_dot_from_mujoco(xi: Array, qvel: Array) -> Array:
    """dxi (12,) from MuJoCo ``qvel = [v_W, omega_B, dq]`` (12,) at configuration xi."""
    return np.concatenate((qvel[0:3], euler_rates_from_body_rate(xi[3:6], qvel[3:6]), qvel[6:]))


def mujoco_qvel_from_xi_dot(xi: Array, xi_dot: Array) -> Array:
    """MuJoCo ``qvel`` (12,) of the rates dxi (12,) at configuration xi."""
    return np.concatenate(
        (xi_dot[0:3], body_rate_from_euler_rates(xi[3:6], xi_dot[3:6]), xi_dot[6:])
    )


def mujoco_velocity_map(xi: Array) -> Array:
    """J_mj (12, 12) with MuJoCo's ``qvel = J_mj dxi``: blkdiag(I_3, R_b^T T(phi_b), I_6).

    Generalised forces transform as u = J_mj^T qfrc.
    """
    J = np.eye(12)
    J[3:6, 3:6] = body_rate_matrix(xi[3:6])
    return J


def xi_ddot_from_mujoco(xi: Array, xi_dot: Array, qacc: Array) -> Array:
    """ddxi (12,) from MuJoCo ``qacc`` (12,).

    omega_B = R^T T dphi, so domega_B = R^T (T ddphi + dT dphi) (the S(omega_B) omega_B
    term of d(R^T)/dt vanishes), hence ddphi = T^-1 (R domega_B - dT dphi).
    """
    ypr, ypr_dot = xi[3:6], xi_dot[3:6]
    R = rotation_from_ypr(ypr)
    rhs = R @ qacc[3:6] - euler_rate_matrix_dot(ypr, ypr_dot) @ ypr_dot
    T_inv = body_rate_matrix_inverse(ypr) @ R.T  # T^-1 = E^-1 R_b^T
    return np.concatenate((qacc[0:3], T_inv @ rhs, qacc[6:]))


# ------------------------------------------------------------------------ Pinocchio


class PinocchioFreeFlyerMap:
    """Map between xi coordinates and Pinocchio's free flyer, with reused buffers.

    After ``update(xi, xi_dot)``:

    * ``q`` (13,): Pinocchio configuration ``[p, quat_xyzw, q]``;
    * ``J`` (12, 12): J_map with ``v = [v_B, omega_B, dq] = J_map dxi``,
      ``J_map = blkdiag(R_b^T, R_b^T T(phi_b), I_6)``; dynamics transform as
      M(xi) = J_map^T M_v J_map and u = J_map^T tau_v (this gives eq. 12);
    * ``J_dot`` (12, 12): dJ_map/dt along dxi,
      ``blkdiag(-S(omega_B) R^T, dE/dt, 0)`` with E = R^T T (`body_rate_matrix`);
    * ``R`` (3, 3): R_b(phi_b).

    The buffers are overwritten by the next update; copy what you keep.
    """

    def __init__(self) -> None:
        self.q = np.zeros(13)
        self.J = np.eye(12)
        self.J_dot = np.zeros((12, 12))
        self.R = np.eye(3)
        # Views of the blocks `update` writes: assigning through them skips the
        # slicing of the buffers, twice per update.
        self._J_R, self._J_E = self.J[0:3, 0:3], self.J[3:6, 3:6]
        self._J_dot_R, self._J_dot_E = self.J_dot[0:3, 0:3], self.J_dot[3:6, 3:6]

    def update(self, xi: Array, xi_dot: Array | None = None) -> None:
        """Refresh the buffers at configuration xi (12,) and, if given, rates dxi (12,)."""
        # One evaluation of the angles' sines and cosines for R, E and dE/dt, and Python
        # floats for the scalar work: this runs once or twice per control step.
        x = _floats(xi)
        yaw, pitch, roll = x[3:6]
        cy, sy, cp, sp, cr, sr = _cos_sin(yaw, pitch, roll)
        R = _rotation(cy, sy, cp, sp, cr, sr)
        Rt = R.T
        E = _body_rate(cp, sp, cr, sr)
        qw, qx, qy, qz = _quat_wxyz(yaw, pitch, roll)
        self.q[:] = [*x[0:3], qx, qy, qz, qw, *x[6:]]  # Pinocchio stores [x, y, z, w]
        self.R = R
        self._J_R[...] = Rt
        self._J_E[...] = E
        if xi_dot is not None:
            ypr_dot = xi_dot[3:6]
            # d(R^T)/dt = -S(omega_B) R^T; .dot, not @: half the cost on 3x3 operands
            self._J_dot_R[...] = skew(-E.dot(ypr_dot)).dot(Rt)
            _, dp, dr = _floats(ypr_dot)
            self._J_dot_E[...] = _body_rate_dot(cp, sp, cr, sr, dp, dr)


def pinocchio_q_from_xi(xi: Array) -> Array:
    """Pinocchio free-flyer configuration ``[p, quat_xyzw, q]`` (13,) of xi (12,)."""
    m = PinocchioFreeFlyerMap()
    m.update(xi)
    return m.q


def pinocchio_velocity_map(xi: Array) -> Array:
    """J_map (12, 12) with Pinocchio's ``v = J_map(xi) dxi`` (see `PinocchioFreeFlyerMap`)."""
    m = PinocchioFreeFlyerMap()
    m.update(xi)
    return m.J


def pinocchio_velocity_map_dot(xi: Array, xi_dot: Array) -> Array:
    """dJ_map/dt (12, 12) along dxi (see `PinocchioFreeFlyerMap`)."""
    m = PinocchioFreeFlyerMap()
    m.update(xi, xi_dot)
    return m.J_dot


# ------------------------------------------------------------------ pose errors


def orientation_error(R_e: np.ndarray, R_d: np.ndarray) -> np.ndarray:
    """e_O of eq. (18): vector part of the unit quaternion of R_d R_e^T, scalar part >= 0.

    The paper writes R_e R_d^T; that orientation error has the opposite sign
    and with +K_p,O e_O in eq. (16) would push away from the target. R_d R_e^T
    is the definition of its ref. [33] (Siciliano et al.), used here.
    """
    q = quat_wxyz_from_rotation(R_d.dot(R_e.T))  # w >= 0 by construction
    return q[1:4]


def pose_error(p_e: np.ndarray, R_e: np.ndarray, p_d: np.ndarray, R_d: np.ndarray) -> np.ndarray:
    """e = [p_e,d - p_e, e_O] (6,) of eq. (18) [m, -]."""
    return np.concatenate((p_d - p_e, orientation_error(R_e, R_d)))


def right_pseudo_inverse(J: np.ndarray, damping: float = 0.0) -> np.ndarray:
    """J^dagger = J^T (J J^T + damping^2 I)^-1 (eq. 16; damping 0 gives the exact right inverse)."""
    A = J.dot(J.T)
    if damping > 0.0:
        A = A + damping * damping * np.eye(A.shape[0])
    return np.linalg.solve(A, J).T
