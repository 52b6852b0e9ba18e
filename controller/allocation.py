"""Control allocation of the coaxial X8 and the normalised motor-command map.

Eq. (13) is written for a quadrotor; for eight rotors at positions p_i (body
axes, origin at the vehicle CoM) with thrust f_i along +z_B and drag torque
s_i c f_i about +z_B (s_i = +-1, c = gamma_d / gamma_t):

    [f_z, mu_x, mu_y, mu_z]^T = Gamma f,   Gamma (4, 8) columns [1, y_i, -x_i, s_i c].

Rows 2-4 are the body-axis torques mu_b^b of eq. (12) (see docs/assumptions.md
on the paper's [mu_psi mu_theta mu_phi] naming). Gamma has full row rank, so
eq. (35) becomes the minimum-norm right inverse Gamma^+ = Gamma^T (Gamma Gamma^T)^-1.

A rotor known to have failed (`Allocation.set_failed_rotors`, PX4's
``CA_FAILURE_MODE`` = 1: "remove the failed motor from the effectiveness") gets
a zero column: Gamma keeps full row rank with any one rotor (or one coaxial
pair) gone, so the same right inverse spreads its share over the others. With
rotor 0 gone the hover needs 9.6 N of the partner (f_max 12.3 N) and the yaw
torque is balanced by the arm opposite (6.4 / 3.2 N).

Motor commands follow PX4's HIL_ACTUATOR_CONTROLS convention for multicopter
motors: u in [0, 1], with rotor speed omega = u omega_max (as Gazebo's motor model
maps it), hence f = gamma_t omega^2 = f_max u^2.
"""

from __future__ import annotations

import numpy as np


class Allocation:
    """X8 allocation matrix, its inverse and the motor-command map.

    Parameters
    ----------
    desc : `plant.description.RobotDescription` (rotor layout and coefficients).
    """

    def __init__(self, desc) -> None:
        c = desc.drag_to_thrust_m
        self.gamma_all = np.array(
            [[1.0, r.p_B_m[1], -r.p_B_m[0], r.yaw_sign * c] for r in desc.rotors]
        ).T
        self.max_force_n = desc.max_rotor_force_n
        self.set_failed_rotors(())

    @property
    def failed_rotors(self) -> frozenset[int]:
        """Indices (0-7) of the rotors taken out of the allocation."""
        return self._failed

    def set_failed_rotors(self, rotors) -> None:
        """Allocate around ``rotors`` (indices 0-7; empty: all eight), eq. (35) with zero columns.

        Raises ValueError for an index out of range or a set that leaves Gamma rank
        deficient (no thrust/torque allocation exists); the previous set is kept.
        """
        failed = frozenset(int(i) for i in rotors)
        if not failed <= set(range(self.gamma_all.shape[1])):
            raise ValueError(f"rotor indices must be 0-{self.gamma_all.shape[1] - 1}: {failed}")
        gamma = self.gamma_all.copy()
        gamma[:, sorted(failed)] = 0.0
        if np.linalg.matrix_rank(gamma) < 4:
            raise ValueError(f"without rotors {sorted(failed)} the wrench cannot be allocated")
        self._failed = failed
        self.gamma = gamma
        self.gamma_inv = gamma.T @ np.linalg.inv(gamma @ gamma.T)
        # The largest thrust alone keeps every rotor <= f_max: 8 f_max with all eight.
        self.max_thrust_n = self.max_force_n / float(np.max(self.gamma_inv[:, 0]))

    def wrench_from_forces(self, f_n: np.ndarray) -> np.ndarray:
        """[f_z, mu_x, mu_y, mu_z] (4,) [N, N m] of rotor forces f (8,) [N], eq. (13)."""
        return self.gamma @ f_n

    def forces_from_wrench(self, f_z_n: float, mu_B_nm: np.ndarray) -> np.ndarray:
        """Rotor forces f (8,) [N] producing thrust f_z and body torques mu_b^b (3,), eq. (35).

        Not clipped: the caller decides what saturation means (and reports it).
        """
        return self.gamma_inv @ np.array([f_z_n, mu_B_nm[0], mu_B_nm[1], mu_B_nm[2]])

    def command_from_force(self, f_n: np.ndarray) -> np.ndarray:
        """Normalised motor commands u = sqrt(f / f_max) in [0, 1] (forces clipped to [0, f_max])."""
        return np.sqrt(np.clip(f_n, 0.0, self.max_force_n) / self.max_force_n)

    def force_from_command(self, u: np.ndarray) -> np.ndarray:
        """Rotor forces f = f_max u^2 [N] of normalised commands u (clipped to [0, 1])."""
        u = np.clip(u, 0.0, 1.0)
        return self.max_force_n * u * u

    def forces_yaw_last(self, f_z_n: float, mu_B_nm: np.ndarray) -> np.ndarray:
        """Rotor forces in [0, f_max]: thrust first, then roll/pitch torque, yaw torque last.

        f = f_T + r f_rp + s f_yaw with the largest r, then s, in [0, 1] that keep every
        rotor in range. The yaw authority (drag arm c ~ 0.016 m against 0.247 m for
        roll/pitch) is the first given up, as in PX4's mixer. Thrust alone is clipped
        to [0, ``max_thrust_n``] (8 f_max, less with a rotor out).
        """
        f_max = self.max_force_n
        g = self.gamma_inv  # its columns: the forces of unit thrust, roll, pitch, yaw torque
        f_t = g[:, 0] * min(max(f_z_n, 0.0), self.max_thrust_n)
        f_rp = g[:, 1] * mu_B_nm[0] + g[:, 2] * mu_B_nm[1]
        f_y = g[:, 3] * mu_B_nm[2]
        r = _max_scale(f_t, f_rp, f_max)
        base = f_t + r * f_rp
        s = _max_scale(base, f_y, f_max) if r >= 1.0 else 0.0
        return base + s * f_y


def _max_scale(base: np.ndarray, d: np.ndarray, f_max: float) -> float:
    """Largest s in [0, 1] with 0 <= base + s d <= f_max elementwise (base in range)."""
    s = 1.0
    for b, di in zip(base.tolist(), d.tolist(), strict=True):  # Python floats: 2x faster here
        if di > 1e-12:
            s = min(s, (f_max - b) / di)
        elif di < -1e-12:
            s = min(s, -b / di)
    return max(0.0, s)
