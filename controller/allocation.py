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
torque is balanced by the arm opposite (6.4 / 3.2 N). A rotor stuck at a
known thrust f_s (the plant's STUCK) is taken out the same way, and its wrench
Gamma_s f_s is taken off the demand before the others are allocated: they fly
the rest, and the stuck rotor's thrust is part of every answer.

When eq. (35) asks for forces out of [0, f_max], `Allocation.forces_yaw_last`
solves a small box-constrained weighted least squares over the null space of
Gamma instead (thrust, then roll/pitch, yaw last).

Motor commands follow PX4's HIL_ACTUATOR_CONTROLS convention for multicopter
motors: u in [0, 1], with rotor speed omega = u omega_max (as Gazebo's motor model
maps it), hence f = gamma_t omega^2 = f_max u^2.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

# Saturated allocation (`Allocation.forces_yaw_last`): weights of the thrust, roll, pitch
# and yaw errors (each in newtons of one rotor), and of the distance to eq. (35)'s f*.
PRIORITY_WEIGHTS = (1e4, 1.0, 1.0, 1e-5)
PREFERENCE_WEIGHT = 1e-9
MAX_ITERATIONS = 24
MULTIPLIER_TOLERANCE = 1e-9


class Allocation:
    """X8 allocation matrix, its inverse and the motor-command map.

    Parameters
    ----------
    desc : `bridge.robot_description.RobotDescription` (rotor layout and coefficients).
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
        return frozenset(self._held)

    @property
    def held_thrusts_n(self) -> dict[int, float]:
        """Thrust [N] each failed rotor is held at (0 off, > 0 stuck), by index."""
        return dict(self._held)

    def set_failed_rotors(self, rotors: Iterable[int] | Mapping[int, float]) -> None:
        """Allocate around ``rotors`` (empty: all eight fly), eq. (35) with zero columns.

        ``rotors``: indices 0-7 of rotors that are off, or a mapping index -> the
        thrust [N] a rotor is stuck at (0: off); the others then fly
        v - Gamma_s f_s, and the held thrusts are added back to their forces.
        Raises ValueError for an index or thrust out of range, or a set that leaves
        Gamma rank deficient (no thrust/torque allocation exists); the previous
        set is kept.
        """
        n = self.gamma_all.shape[1]
        items = rotors.items() if isinstance(rotors, Mapping) else ((i, 0.0) for i in rotors)
        held = {int(i): float(f) for i, f in items}
        if not set(held) <= set(range(n)):
            raise ValueError(f"rotor indices must be 0-{n - 1}: {sorted(held)}")
        if not all(0.0 <= f <= self.max_force_n for f in held.values()):
            raise ValueError(f"held thrusts must be in [0, {self.max_force_n}] N: {held}")
        failed = sorted(held)
        gamma = self.gamma_all.copy()
        gamma[:, failed] = 0.0
        if np.linalg.matrix_rank(gamma) < 4:
            raise ValueError(f"without rotors {failed} the wrench cannot be allocated")
        self._held = held
        self._held_f_n = np.zeros(n)
        self._held_f_n[failed] = [held[i] for i in failed]
        self._stuck = any(f > 0.0 for f in held.values())
        self._held_wrench = self.gamma_all @ self._held_f_n  # [f_z, mu_x, mu_y, mu_z]
        self.gamma = gamma
        self.gamma_inv = gamma.T @ np.linalg.inv(gamma @ gamma.T)
        # Its columns as contiguous arrays, for the per-step sum of `forces_yaw_last`.
        self._gamma_inv_columns = tuple(np.ascontiguousarray(c) for c in self.gamma_inv.T)
        # The largest thrust alone keeps every rotor <= f_max: 8 f_max with all eight.
        self.max_thrust_n = self.max_force_n / float(np.max(self.gamma_inv[:, 0]))
        # The least squares of `forces_yaw_last`: || A f - b || with A = [W^1/2 S Gamma; lambda^1/2 I].
        self._row_weights = np.sqrt(PRIORITY_WEIGHTS) / np.abs(self.gamma_all).max(axis=1)
        self._preference = np.sqrt(PREFERENCE_WEIGHT)
        self._ls_matrix = np.vstack(
            (self._row_weights[:, None] * gamma, self._preference * np.eye(n))
        )
        self._working = np.ones(n, dtype=bool)
        self._working[failed] = False
        self._upper = np.where(self._working, self.max_force_n, 0.0)
        self._pinv_cache: dict[bytes, np.ndarray] = {}

    def wrench_from_forces(self, f_n: np.ndarray) -> np.ndarray:
        """[f_z, mu_x, mu_y, mu_z] (4,) [N, N m] of rotor forces f (8,) [N], eq. (13)."""
        return self.gamma_all @ f_n

    def forces_from_wrench(self, f_z_n: float, mu_B_nm: np.ndarray) -> np.ndarray:
        """Rotor forces f (8,) [N] producing thrust f_z and body torques mu_b^b (3,), eq. (35).

        Not clipped: the caller decides what saturation means (and reports it).
        """
        v = np.array([f_z_n, *np.asarray(mu_B_nm, dtype=float).tolist()])
        if self._stuck:
            return self.gamma_inv.dot(v - self._held_wrench) + self._held_f_n
        return self.gamma_inv.dot(v)  # .dot, not @: cheaper on operands this small

    def command_from_force(self, f_n: np.ndarray) -> np.ndarray:
        """Normalised motor commands u = sqrt(f / f_max) in [0, 1] (forces clipped to [0, f_max])."""
        return np.sqrt(np.clip(f_n, 0.0, self.max_force_n) / self.max_force_n)

    def force_from_command(self, u: np.ndarray) -> np.ndarray:
        """Rotor forces f = f_max u^2 [N] of normalised commands u (clipped to [0, 1])."""
        u = np.clip(u, 0.0, 1.0)
        return self.max_force_n * u * u

    def forces_yaw_last(self, f_z_n: float, mu_B_nm: np.ndarray) -> np.ndarray:
        """Rotor forces in [0, f_max]: thrust first, then roll/pitch torque, yaw torque last.

        Eq. (35), f* = Gamma^+ v with v = [f_z, mu_b^b], whenever f* is in range (each
        rotor in [0, f_max], a failed one at its held thrust): nominal flight is the
        exact inverse, bit for bit. Otherwise the box-constrained weighted least squares

            min_f  || W^(1/2) S (Gamma f - v) ||^2 + lambda || f - f* ||^2,  0 <= f <= f_max,

        where S scales each row of Gamma to a largest entry of 1 (each wrench error in
        newtons of one rotor) and W = diag(`PRIORITY_WEIGHTS`) puts thrust far above
        roll/pitch torque and roll/pitch far above yaw torque: the yaw authority (drag
        arm c ~ 0.016 m against 0.247 m for roll/pitch) is the first given up, as in
        PX4's mixer, the thrust the last (weighted, not strict: 25 N m of tilt torque
        out of reach costs 0.01 N of thrust). The small `PREFERENCE_WEIGHT` lambda
        makes the minimiser unique, and zero at f*. Unlike scaling fixed eq. (35)
        directions, this uses the null space of Gamma (4-dimensional with eight rotors, 3 with one out) to move
        load off the saturated rotors: with rotor 0 out it gives about 1.5 times the
        roll/pitch and yaw authority at hover. The thrust target is clipped to
        [0, ``max_thrust_n``] (8 f_max, less with a rotor out); with stuck rotors,
        v is what they leave to the others (v - Gamma_s f_s, module notes), and that
        remainder's thrust is the one clipped.

        Solved by the primal active-set method of Härkegård ("Efficient active set
        algorithms for solving constrained least squares problems in aircraft control
        allocation", IEEE CDC 2002) from clip(f*): every iterate is in range, and the
        optimum is reached in a few iterations (at most `MAX_ITERATIONS`; the last
        iterate is returned if not).
        """
        if self._stuck:  # the others fly what the stuck rotors do not (module notes)
            w = self._held_wrench
            f_z_n, mu_B_nm = f_z_n - w[0], np.asarray(mu_B_nm) - w[1:]
        # Gamma^+'s columns: the forces of unit thrust, roll, pitch and yaw torque.
        g_t, g_x, g_y, g_z = self._gamma_inv_columns
        f_t = min(max(f_z_n, 0.0), self.max_thrust_n)
        mu_x, mu_y, mu_z = np.asarray(mu_B_nm, dtype=float).tolist()
        f_star = g_t * f_t + (g_x * mu_x + g_y * mu_y) + g_z * mu_z
        forces = f_star.tolist()  # Python's min/max: cheaper than two array reductions
        if not (min(forces) >= 0.0 and max(forces) <= self.max_force_n):
            b = np.concatenate(
                (self._row_weights * (f_t, mu_x, mu_y, mu_z), self._preference * f_star)
            )
            f_star = self._active_set(b, f_star.clip(0.0, self._upper))
        return f_star + self._held_f_n if self._stuck else f_star

    def _active_set(self, b: np.ndarray, f: np.ndarray) -> np.ndarray:
        """min || A f - b ||^2 over 0 <= f <= f_max (failed rotors: 0), from the in-range f (8,)."""
        A, ub, working = self._ls_matrix, self._upper, self._working
        lower = f <= 0.0  # held at a bound (a failed rotor: at both, never released)
        upper = f >= ub
        for _ in range(MAX_ITERATIONS):
            held = lower | upper
            f_held = f * held
            f_new = f_held + self._free_pinv(held).dot(b - A.dot(f_held))  # held rows: exact
            outside = (f_new < 0.0) | (f_new > ub)
            if not outside.any():
                f = f_new
                # KKT: the gradient A^T (A f - b) is >= 0 at a lower bound, <= 0 at an upper one.
                grad = A.T.dot(A.dot(f) - b)
                push = np.where(upper, grad, -grad) * (held & working)
                i = int(push.argmax())
                if push[i] <= MULTIPLIER_TOLERANCE:
                    return f
                lower[i] = upper[i] = False  # release the rotor that most wants to leave
            else:  # step towards f_new up to the first bound it crosses, and hold that rotor
                d = f_new - f
                with np.errstate(all="ignore"):  # d is 0 only where not outside
                    steps = np.where(outside, np.where(d < 0.0, -f, ub - f) / d, np.inf)
                i = int(steps.argmin())
                f = f + max(0.0, float(steps[i])) * d
                lower[i], upper[i] = d[i] < 0.0, d[i] > 0.0
                f[i] = ub[i] if upper[i] else 0.0
        return f.clip(0.0, ub)

    def _free_pinv(self, held: np.ndarray) -> np.ndarray:
        """Pseudo-inverse (8, 12) of A's free columns, zero rows for held rotors; cached."""
        key = held.tobytes()
        p = self._pinv_cache.get(key)
        if p is None:
            free = np.flatnonzero(~held)
            p = np.zeros(self._ls_matrix.T.shape)
            if free.size:
                p[free] = np.linalg.pinv(self._ls_matrix[:, free])
            self._pinv_cache[key] = p
        return p
