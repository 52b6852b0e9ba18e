"""Disturbances of the paper's simulation case study (Sec. 6, eqs. 73-74).

Pure numpy, so the plant shell applies them and the tests check them without a
simulator.

Sign conventions
----------------
The paper writes the dynamics (eq. 11) as

    M(xi) ddxi + C(xi, dxi) dxi + g(xi) + d(xi, dxi) = u,

with the disturbance ``d`` on the *left* side, next to gravity. The generalised
force that the disturbance exerts on the system is therefore ``-d``:

* :func:`aerodynamic_wrench` returns ``d`` of eq. (73), exactly as printed. The
  plant applies the wrench ``-d`` to the vehicle: the force ``-d[0:3]`` [N] at the
  vehicle centre of mass and the torque ``-d[3:6]`` [N m], both in world axes
  (e.g. MuJoCo ``xfrc_applied`` of the vehicle body, after shifting the force to the
  CoM if the body origin differs). The paper does not say in which axes the
  rotational part acts; we take world axes, like ``omega``. Mapped to the
  coordinates of eq. (11) that torque would be ``T(phi_b)^T tau_W`` (cf. eq. 12).
* :func:`joint_friction_torque` returns ``tau_f`` of eq. (74), which already carries
  its minus sign: it is the torque *acting on* the joints (it opposes the motion) and
  the plant adds it as is (e.g. MuJoCo ``qfrc_applied``). In eq. (11) it is the
  term ``d_q = -tau_f``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

Array = np.ndarray

#: Eq. (73) gains K_w = diag{10 I_3, I_3} (Sec. 6).
AERO_FORCE_GAIN = 10.0
AERO_TORQUE_GAIN = 1.0
#: Onset t_w and period T_w of eq. (73) [s] (Sec. 6).
AERO_ONSET_S = 20.0
AERO_PERIOD_S = 10.0
#: Eq. (74) friction coefficient, F = diag{0.02 I_6} (Sec. 6).
JOINT_FRICTION_GAIN = 0.02


class DisturbanceConfigError(ValueError):
    """A disturbance parameter is non-finite or out of range."""


def _norm(v: Array) -> float:
    """Euclidean norm of a contiguous real vector, `numpy.linalg.norm`'s bits.

    That is ``sqrt(v . v)`` after argument checks that cost twice the sum itself;
    the plant evaluates eqs. (73)-(74) every physics step.
    """
    return math.sqrt(v.dot(v))


def aerodynamic_gain_matrix(*, force_gain: float, torque_gain: float) -> Array:
    """K_w = diag{force_gain I_3, torque_gain I_3} of eq. (73), shape (6, 6)."""
    return np.diag([force_gain] * 3 + [torque_gain] * 3).astype(float)


def aerodynamic_wrench(
    t_s: float,
    v_WB_W_m_s: Array,
    omega_W_rad_s: Array,
    *,
    K_w: Array | None = None,
    t_w_s: float = AERO_ONSET_S,
    T_w_s: float = AERO_PERIOD_S,
) -> Array:
    """Aerodynamic disturbance d(t) on the vehicle vessel, eq. (73).

        d(t) = K_w ||v_b|| sin(2 pi (t - t_w) / T_w) v_b   for t >= t_w,  0 before,

    with v_b = [dp_b, omega_b] the vehicle twist. ``||v_b||`` mixes m/s and rad/s,
    as in the paper.

    Parameters
    ----------
    t_s : simulation time [s].
    v_WB_W_m_s : (3,) linear velocity dp_b of the vehicle centre of mass, world axes [m/s].
    omega_W_rad_s : (3,) angular velocity omega_b of the vehicle, world axes [rad/s].
    K_w : (6, 6) gain matrix; ``None`` gives the paper's diag{10 I_3, I_3}
        [N s^2/m^2 on the force rows, N m s^2/rad^2 on the torque rows].
    t_w_s : onset time t_w [s] (20 s in the paper).
    T_w_s : period T_w [s] (10 s in the paper), > 0.

    Returns
    -------
    (6,) d = [d_force_W_n, d_torque_W_n_m] as it appears on the left side of eq. (11):
    the plant applies **-d** (force at the vehicle CoM, world axes; torque, world axes).
    """
    if t_s < t_w_s:
        return np.zeros(6)
    if K_w is None:
        K_w = aerodynamic_gain_matrix(force_gain=AERO_FORCE_GAIN, torque_gain=AERO_TORQUE_GAIN)
    v_b = np.concatenate((np.asarray(v_WB_W_m_s, dtype=float), np.asarray(omega_W_rad_s, float)))
    gust = math.sin(2.0 * math.pi * (t_s - t_w_s) / T_w_s)
    return np.asarray(K_w, dtype=float) @ v_b * (_norm(v_b) * gust)


def joint_friction_torque(dq_rad_s: Array, *, F: float | Array = JOINT_FRICTION_GAIN) -> Array:
    """Joint friction torque tau_f = -F ||dq|| dq, eq. (74).

    Quadratic in the joint speed and opposed to it. Not modelled by the controller
    (Sec. 6).

    Parameters
    ----------
    dq_rad_s : (n,) joint velocities [rad/s].
    F : friction coefficient, a scalar f for F = f I_n or an (n, n) matrix
        [N m s^2/rad^2] (0.02 I_6 in the paper).

    Returns
    -------
    (n,) torque acting on the joints [N m]; the plant adds it as is (``d_q = -tau_f``).
    """
    dq = np.ascontiguousarray(dq_rad_s, dtype=float)
    # A Python float F (the plant's, every physics step) skips np.ndim's cost.
    scalar = isinstance(F, float) or np.ndim(F) == 0
    F_dq = F * dq if scalar else np.asarray(F, dtype=float) @ dq
    return -_norm(dq) * F_dq


@dataclass(frozen=True, kw_only=True)
class DisturbanceConfig:
    """Disturbances of the scenario (Sec. 6), defaults as in the paper.

    Attributes
    ----------
    aerodynamic_enabled : apply eq. (73) to the vehicle.
    force_gain : K_w on the force rows [N s^2/m^2], >= 0.
    torque_gain : K_w on the torque rows [N m s^2/rad^2], >= 0.
    t_w_s : onset time of eq. (73) [s].
    T_w_s : period of eq. (73) [s], > 0.
    joint_friction_enabled : apply eq. (74) to the arm joints.
    joint_friction_gain : F = gain * I_6 of eq. (74) [N m s^2/rad^2], >= 0.

    Raises
    ------
    DisturbanceConfigError
        At construction, for a non-finite or out-of-range value.
    """

    aerodynamic_enabled: bool = True
    force_gain: float = AERO_FORCE_GAIN
    torque_gain: float = AERO_TORQUE_GAIN
    t_w_s: float = AERO_ONSET_S
    T_w_s: float = AERO_PERIOD_S
    joint_friction_enabled: bool = True
    joint_friction_gain: float = JOINT_FRICTION_GAIN

    def __post_init__(self) -> None:
        for name in ("force_gain", "torque_gain", "t_w_s", "T_w_s", "joint_friction_gain"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise DisturbanceConfigError(f"{name} must be a finite number, got {value!r}")
        for name in ("force_gain", "torque_gain", "joint_friction_gain"):
            if getattr(self, name) < 0.0:
                raise DisturbanceConfigError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if self.T_w_s <= 0.0:
            raise DisturbanceConfigError(f"T_w_s must be > 0 s, got {self.T_w_s!r}")

    @functools.cached_property
    def K_w(self) -> Array:
        """(6, 6) gain matrix of eq. (73)."""
        return aerodynamic_gain_matrix(force_gain=self.force_gain, torque_gain=self.torque_gain)

    def aerodynamic_wrench(self, t_s: float, v_WB_W_m_s: Array, omega_W_rad_s: Array) -> Array:
        """(6,) d of eq. (73) with these parameters, zeros if disabled; the plant applies -d."""
        if not self.aerodynamic_enabled:
            return np.zeros(6)
        return aerodynamic_wrench(
            t_s, v_WB_W_m_s, omega_W_rad_s, K_w=self.K_w, t_w_s=self.t_w_s, T_w_s=self.T_w_s
        )

    def joint_friction_torque(self, dq_rad_s: Array) -> Array:
        """(n,) tau_f of eq. (74) with these parameters, zeros if disabled; applied as is."""
        if not self.joint_friction_enabled:
            return np.zeros(np.shape(dq_rad_s))
        return joint_friction_torque(dq_rad_s, F=self.joint_friction_gain)


def aerodynamic_force_peaks_n(
    t_s: Array,
    v_WB_W_m_s: Array,
    omega_W_rad_s: Array,
    *,
    config: DisturbanceConfig | None = None,
) -> Array:
    """Peak |d_x|, |d_y|, |d_z| of the force part of eq. (73) over sampled motion.

    Used to compare a scenario with the paper's Fig. 8 (peaks of about 5.8 N in x
    and y and 1.6 N in z).

    Parameters
    ----------
    t_s : (N,) sample times [s].
    v_WB_W_m_s : (N, 3) vehicle linear velocity at those times, world axes [m/s].
    omega_W_rad_s : (N, 3) vehicle angular velocity, world axes [rad/s].
    config : disturbance parameters; ``None`` gives the paper's.

    Returns
    -------
    (3,) max over the samples of |d_force| per world axis [N].
    """
    cfg = DisturbanceConfig() if config is None else config
    peaks = np.zeros(3)
    for t, v, w in zip(t_s, v_WB_W_m_s, omega_W_rad_s, strict=True):
        peaks = np.maximum(peaks, np.abs(cfg.aerodynamic_wrench(float(t), v, w)[0:3]))
    return peaks
