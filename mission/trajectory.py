"""End-effector reference trajectories of the paper's simulation case study (Sec. 6).

A trajectory maps a time ``t_s`` [s] to the desired end-effector pose, twist and
acceleration that the inverse-kinematics layer consumes (Sec. 3: p_e,d, R_e,d,
dp_e,d, omega_e,d, ddp_e,d, domega_e,d). Everything here is pure numpy: no clock,
no file, no simulator. Orientation paths are written in the ZYX yaw-pitch-roll
angles of ``bridge.geometry`` (eq. 1), and their rates are mapped to
world-axes angular velocity and acceleration with T(phi) of eq. (9):

    omega_W = T(ypr) dypr,        alpha_W = T(ypr) ddypr + dT(ypr, dypr) dypr.

Every path here is ``x(s(t))`` for a geometric path ``x(s)``, s in [0, 1], and the
time law ``s(t)`` of :func:`smooth_step`, so position, velocity and acceleration
follow from the chain rule

    dx/dt = x'(s) ds/dt,      d2x/dt2 = x''(s) (ds/dt)^2 + x'(s) d2s/dt2.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from bridge.geometry import rotation_and_euler_rate_matrices, ypr_from_rotation

Array = np.ndarray
Vec3 = tuple[float, float, float] | list[float]

#: Tolerance on ||R^T R - I|| and |det R - 1| for a start orientation to count as a rotation.
_ROTATION_TOL = 1e-6
#: |cos(pitch)| below this is treated as the ZYX singularity (Remark 5.1).
_GIMBAL_LOCK_COS = 1e-6


class TrajectoryError(ValueError):
    """A trajectory was configured with inconsistent or non-finite parameters."""


@dataclass(frozen=True, eq=False)
class EndEffectorReference:
    """Desired end-effector motion at one instant, all in world axes (Sec. 3).

    ``eq=False``: the fields are numpy arrays, compare them with ``np.allclose``.

    Attributes
    ----------
    p_W_m : (3,) position p_e,d of the end-effector frame origin [m].
    R_WE : (3, 3) orientation R_e,d, rotation from end-effector to world axes.
    v_W_m_s : (3,) linear velocity dp_e,d [m/s].
    omega_W_rad_s : (3,) angular velocity omega_e,d, world axes [rad/s].
    a_W_m_s2 : (3,) linear acceleration ddp_e,d [m/s^2].
    alpha_W_rad_s2 : (3,) angular acceleration domega_e,d, world axes [rad/s^2].
    """

    p_W_m: Array
    R_WE: Array
    v_W_m_s: Array
    omega_W_rad_s: Array
    a_W_m_s2: Array
    alpha_W_rad_s2: Array


class EndEffectorTrajectory(Protocol):
    """What the mission layer needs from any end-effector trajectory."""

    @property
    def total_duration_s(self) -> float:
        """Time [s] after which the reference stays constant with zero twist."""
        ...

    def at(self, t_s: float) -> EndEffectorReference:
        """Reference at time ``t_s`` [s]."""
        ...


def smooth_step(t_s: float, duration_s: float) -> tuple[float, float, float]:
    """Rest-to-rest time law s(t) with continuous acceleration and jerk.

    The 7th-order ("septic") polynomial in u = t / duration,

        s(u) = 35 u^4 - 84 u^5 + 70 u^6 - 20 u^7,
        ds/du = 140 u^3 (1 - u)^3,
        d2s/du2 = 420 u^2 (1 - u)^2 (1 - 2 u),

    has zero velocity, acceleration and jerk at u = 0 and u = 1, so a reference
    built on it starts and stops without a jump in any derivative that the
    controller feeds forward. The peak rate is ds/dt = 35 / (16 duration) at u = 1/2.

    Parameters
    ----------
    t_s : time since the start of the motion [s]; clamped to [0, duration_s].
    duration_s : motion time [s], > 0.

    Returns
    -------
    s : progress in [0, 1] [-].
    s_dot : ds/dt [1/s]; 0 outside (0, duration_s).
    s_ddot : d2s/dt2 [1/s^2]; 0 outside (0, duration_s).

    Raises
    ------
    TrajectoryError
        If ``duration_s`` is not a finite positive number.
    """
    if not (math.isfinite(duration_s) and duration_s > 0.0):
        raise TrajectoryError(f"smooth_step duration must be finite and > 0 s, got {duration_s!r}")
    if t_s <= 0.0:
        return 0.0, 0.0, 0.0
    if t_s >= duration_s:
        return 1.0, 0.0, 0.0
    u = t_s / duration_s
    w = u * (1.0 - u)
    s = u**4 * (35.0 + u * (-84.0 + u * (70.0 - 20.0 * u)))
    s_dot = 140.0 * w**3 / duration_s
    s_ddot = 420.0 * w**2 * (1.0 - 2.0 * u) / duration_s**2
    return s, s_dot, s_ddot


def _reference_on_path(
    *,
    p_W_m: Vec3,
    dp_ds_W_m: Vec3,
    d2p_ds2_W_m: Vec3,
    ypr_rad: Vec3,
    dypr_ds_rad: Vec3,
    s_dot: float,
    s_ddot: float,
) -> EndEffectorReference:
    """Pose, twist and acceleration of a path x(s(t)) with ZYX angles linear in s.

    Chain rule on the position, and eq. (9) on the orientation; ``d2ypr/ds2 = 0``
    for every path in this module, so ddypr = dypr/ds * d2s/dt2. Each vector is three
    floats: position [m] and its s-derivatives [m], ZYX angles [rad] and their
    s-derivative [rad]; s_dot [1/s], s_ddot [1/s^2].
    """
    # This runs every control step: the element-wise products in Python floats (the
    # roundings of numpy's element-wise ones) and one array for all the vectors.
    dx, dy, dz = dp_ds_W_m
    ddx, ddy, ddz = d2p_ds2_W_m
    dyaw, dpitch, droll = dypr_ds_rad
    s_dot2 = s_dot**2
    p, v, a, ypr, ypr_dot, ypr_ddot = np.array(
        [
            p_W_m,
            (dx * s_dot, dy * s_dot, dz * s_dot),
            (ddx * s_dot2 + dx * s_ddot, ddy * s_dot2 + dy * s_ddot, ddz * s_dot2 + dz * s_ddot),
            ypr_rad,
            (dyaw * s_dot, dpitch * s_dot, droll * s_dot),
            (dyaw * s_ddot, dpitch * s_ddot, droll * s_ddot),
        ]
    )
    R, T, T_dot = rotation_and_euler_rate_matrices(ypr, ypr_dot)
    # .dot, not @: half the cost on 3x3 operands.
    return EndEffectorReference(
        p_W_m=p,
        R_WE=R,
        v_W_m_s=v,
        omega_W_rad_s=T.dot(ypr_dot),
        a_W_m_s2=a,
        alpha_W_rad_s2=T.dot(ypr_ddot) + T_dot.dot(ypr_dot),
    )


def _finite_vector(name: str, value: object, size: int = 3) -> Array:
    """``value`` as a read-only float array of shape (size,), or TrajectoryError."""
    try:
        v = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TrajectoryError(f"{name} must be {size} numbers, got {value!r}") from exc
    if v.shape != (size,):
        raise TrajectoryError(f"{name} must have shape ({size},), got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise TrajectoryError(f"{name} must be finite, got {v}")
    v.flags.writeable = False
    return v


def _finite_scalar(name: str, value: object, *, minimum: float, strict: bool) -> float:
    """``value`` as a finite float >= (or > if ``strict``) ``minimum``, or TrajectoryError."""
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise TrajectoryError(f"{name} must be a number, got {value!r}") from exc
    if not math.isfinite(x) or x < minimum or (strict and x == minimum):
        bound = ">" if strict else ">="
        raise TrajectoryError(f"{name} must be finite and {bound} {minimum}, got {value!r}")
    return x


# ---------------------------------------------------------------------------- helix


#: Defaults of the paper's helix (Sec. 6): motion from t = 0 to 55 s, then 5 s of hover
#: (60 s in all). 3.25 turns was chosen by scanning 3..6 turns for the eq. (73) force
#: peaks closest to Fig. 8 (5.8, 5.8, 1.6 N), with the end-effector velocity standing in
#: for the vehicle velocity: it gives (5.9, 5.9, 1.1) N. With pi/3 m per turn no choice
#: reaches 1.6 N in z (see ``tests/unit/test_trajectory.py``).
HELIX_TURNS = 3.25
HELIX_DURATION_S = 55.0
HELIX_HOVER_S = 5.0


@dataclass(frozen=True, kw_only=True, eq=False)
class HelixTrajectory:
    """The helical end-effector path of the paper's case study (Sec. 6, Fig. 3).

    Radius 1 m and pitch pi/3, read as the rise per turn in metres: the axis is
    world +z and the helix climbs, counter-clockwise seen from above. With the
    progress s(t) of :func:`smooth_step` over ``duration_s``,

        a(s) = start_angle + 2 pi turns s,
        p(s) = c + [r cos a(s), r sin a(s), rise_per_turn turns s],
        c = p0 - r [cos(start_angle), sin(start_angle), 0],

    so the helix passes through ``p0_W_m`` at s = 0 and its centre ``c`` lies 1 m
    in +x from p0 with the default ``start_angle_rad = pi``. The orientation
    follows the ZYX angles

        ypr(s) = ypr(R0) + s [yaw_change, 0, roll_change],

    i.e. "rotating the end-effector frame of pi/4 around yaw and roll" while the
    pitch stays that of ``R0_WE``. The reference holds the start pose for
    ``t_start_s``, moves for ``duration_s``, then holds the final pose (zero twist
    and acceleration) for ``hover_s`` and forever after.

    Attributes
    ----------
    p0_W_m : (3,) start position of the end-effector [m].
    R0_WE : (3, 3) start orientation, end-effector to world axes; its pitch must
        be away from +-pi/2 so that its ZYX angles are defined.
    radius_m : helix radius r [m], > 0.
    rise_per_turn_m : climb along +z per full turn [m] (pi/3 in the paper).
    turns : number of turns, >= 0 (fractions allowed).
    duration_s : motion time [s], > 0.
    hover_s : final hover time [s], >= 0 (5 s in the paper).
    t_start_s : time at which the motion starts [s], >= 0.
    start_angle_rad : polar angle of p0 about the helix axis [rad].
    yaw_change_rad : change of the ZYX yaw over the motion [rad].
    roll_change_rad : change of the ZYX roll over the motion [rad].

    Raises
    ------
    TrajectoryError
        At construction, for non-finite or out-of-range parameters, or an ``R0_WE``
        that is not a rotation matrix or sits at the ZYX singularity.
    """

    p0_W_m: Array
    R0_WE: Array
    radius_m: float = 1.0
    rise_per_turn_m: float = math.pi / 3.0
    turns: float = HELIX_TURNS
    duration_s: float = HELIX_DURATION_S
    hover_s: float = HELIX_HOVER_S
    t_start_s: float = 0.0
    start_angle_rad: float = math.pi
    yaw_change_rad: float = math.pi / 4.0
    roll_change_rad: float = math.pi / 4.0
    _ypr0_rad: Array = field(init=False, repr=False)
    _dypr_ds_rad: Array = field(init=False, repr=False)
    _c_W_m: Array = field(init=False, repr=False)

    def __post_init__(self) -> None:
        set_ = object.__setattr__  # the dataclass is frozen; normalise once, here
        set_(self, "p0_W_m", _finite_vector("p0_W_m", self.p0_W_m))
        set_(self, "R0_WE", _rotation_matrix("R0_WE", self.R0_WE))
        set_(self, "radius_m", _finite_scalar("radius_m", self.radius_m, minimum=0.0, strict=True))
        set_(self, "turns", _finite_scalar("turns", self.turns, minimum=0.0, strict=False))
        set_(
            self,
            "duration_s",
            _finite_scalar("duration_s", self.duration_s, minimum=0.0, strict=True),
        )
        set_(self, "hover_s", _finite_scalar("hover_s", self.hover_s, minimum=0.0, strict=False))
        set_(
            self,
            "t_start_s",
            _finite_scalar("t_start_s", self.t_start_s, minimum=0.0, strict=False),
        )
        for name in ("rise_per_turn_m", "start_angle_rad", "yaw_change_rad", "roll_change_rad"):
            set_(
                self,
                name,
                _finite_scalar(name, getattr(self, name), minimum=-math.inf, strict=False),
            )
        ypr0 = ypr_from_rotation(self.R0_WE)
        ypr0.flags.writeable = False
        a0 = self.start_angle_rad
        c = self.p0_W_m - self.radius_m * np.array([math.cos(a0), math.sin(a0), 0.0])
        c.flags.writeable = False
        dypr_ds = np.array([self.yaw_change_rad, 0.0, self.roll_change_rad])
        dypr_ds.flags.writeable = False
        set_(self, "_ypr0_rad", ypr0)
        set_(self, "_dypr_ds_rad", dypr_ds)
        set_(self, "_c_W_m", c)

    @property
    def center_W_m(self) -> Array:
        """(3,) point of the helix axis at the start height [m]."""
        return self._c_W_m

    @property
    def total_duration_s(self) -> float:
        """Start delay + motion + final hover [s] (60 s for the paper's scenario)."""
        return self.t_start_s + self.duration_s + self.hover_s

    @property
    def motion_end_s(self) -> float:
        """Time [s] at which the end-effector comes to rest at the top of the helix."""
        return self.t_start_s + self.duration_s

    def at(self, t_s: float) -> EndEffectorReference:
        """Reference at time ``t_s`` [s]; constant before the start and after the motion."""
        s, s_dot, s_ddot = smooth_step(t_s - self.t_start_s, self.duration_s)
        r = self.radius_m
        da_ds = 2.0 * math.pi * self.turns
        dz_ds = self.rise_per_turn_m * self.turns
        a = self.start_angle_rad + da_ds * s
        ca, sa = math.cos(a), math.sin(a)
        cx, cy, cz = self._c_W_m.tolist()
        yaw0, pitch0, roll0 = self._ypr0_rad.tolist()
        dypr_ds = dyaw, dpitch, droll = self._dypr_ds_rad.tolist()
        return _reference_on_path(
            p_W_m=(cx + r * ca, cy + r * sa, cz + dz_ds * s),
            dp_ds_W_m=(-r * da_ds * sa, r * da_ds * ca, dz_ds),
            d2p_ds2_W_m=(-r * da_ds**2 * ca, -r * da_ds**2 * sa, 0.0),
            ypr_rad=(yaw0 + s * dyaw, pitch0 + s * dpitch, roll0 + s * droll),
            dypr_ds_rad=dypr_ds,
            s_dot=s_dot,
            s_ddot=s_ddot,
        )


def _rotation_matrix(name: str, value: object) -> Array:
    """``value`` as a read-only (3, 3) rotation matrix away from gimbal lock, or TrajectoryError."""
    try:
        R = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TrajectoryError(f"{name} must be a 3x3 rotation matrix, got {value!r}") from exc
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise TrajectoryError(f"{name} must be a finite 3x3 rotation matrix, got shape {R.shape}")
    if (
        np.linalg.norm(R.T @ R - np.eye(3)) > _ROTATION_TOL
        or abs(np.linalg.det(R) - 1.0) > _ROTATION_TOL
    ):
        raise TrajectoryError(f"{name} is not a rotation matrix (R^T R != I or det R != 1)")
    if math.hypot(R[2, 1], R[2, 2]) < _GIMBAL_LOCK_COS:
        raise TrajectoryError(f"{name} has pitch +-pi/2: its ZYX angles are not defined")
    R.flags.writeable = False
    return R


# ------------------------------------------------------------------------ waypoints


@dataclass(frozen=True, eq=False)
class PoseWaypoint:
    """A timed end-effector pose at which the reference is at rest.

    Attributes
    ----------
    t_s : time [s].
    p_W_m : (3,) position, world axes [m].
    ypr_rad : (3,) ZYX yaw, pitch, roll of the end-effector frame [rad]; interpolated
        as given (not wrapped), so the sign of a yaw step chooses the turning direction.
    """

    t_s: float
    p_W_m: Array
    ypr_rad: Array


@dataclass(frozen=True, eq=False)
class PoseWaypointTrajectory:
    """Rest-to-rest motion through timed pose waypoints.

    Between waypoints k and k+1 both the position and the ZYX angles move along the
    straight line between them with the progress s of :func:`smooth_step` over
    ``t_{k+1} - t_k``, so the end-effector rests at each waypoint. Before the first
    waypoint and after the last the reference is that waypoint, with zero twist.

    Parameters
    ----------
    waypoints : sequence of :class:`PoseWaypoint` or ``(t_s, p_W_m, ypr_rad)`` tuples,
        at least one, with finite entries and strictly increasing times.

    Raises
    ------
    TrajectoryError
        At construction, for an empty list, non-finite values, wrong shapes or
        times that do not strictly increase.
    """

    waypoints: Sequence[PoseWaypoint | tuple[float, Sequence[float], Sequence[float]]]
    _times_s: Array = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if isinstance(self.waypoints, (str, bytes)) or len(self.waypoints) == 0:
            raise TrajectoryError("a PoseWaypointTrajectory needs at least one waypoint")
        normalised = tuple(_pose_waypoint(k, w) for k, w in enumerate(self.waypoints))
        for k in range(1, len(normalised)):
            t_prev, t_k = normalised[k - 1].t_s, normalised[k].t_s
            if not t_k > t_prev:
                raise TrajectoryError(
                    f"waypoint times must be strictly increasing: waypoint {k} at {t_k} s "
                    f"does not come after waypoint {k - 1} at {t_prev} s"
                )
        object.__setattr__(self, "waypoints", normalised)
        times = np.array([w.t_s for w in normalised])
        times.flags.writeable = False
        object.__setattr__(self, "_times_s", times)

    @property
    def total_duration_s(self) -> float:
        """Time of the last waypoint [s]; the reference is constant afterwards."""
        return float(self._times_s[-1])

    def at(self, t_s: float) -> EndEffectorReference:
        """Reference at time ``t_s`` [s]."""
        wps = self.waypoints
        # Index of the segment [k, k+1] holding t; clamped at both ends, where s is 0 or 1.
        k = int(np.searchsorted(self._times_s, t_s, side="right")) - 1
        k = min(max(k, 0), max(len(wps) - 2, 0))
        a = wps[k]
        b = wps[k + 1] if k + 1 < len(wps) else a
        if b is a:
            s, s_dot, s_ddot = 0.0, 0.0, 0.0
        else:
            s, s_dot, s_ddot = smooth_step(t_s - a.t_s, b.t_s - a.t_s)
        dp = b.p_W_m - a.p_W_m
        dypr = b.ypr_rad - a.ypr_rad
        return _reference_on_path(
            p_W_m=(a.p_W_m + s * dp).tolist(),
            dp_ds_W_m=dp.tolist(),
            d2p_ds2_W_m=(0.0, 0.0, 0.0),
            ypr_rad=(a.ypr_rad + s * dypr).tolist(),
            dypr_ds_rad=dypr.tolist(),
            s_dot=s_dot,
            s_ddot=s_ddot,
        )


def _pose_waypoint(k: int, w: object) -> PoseWaypoint:
    """Waypoint ``k`` as a validated :class:`PoseWaypoint` with read-only arrays."""
    if isinstance(w, PoseWaypoint):
        t, p, ypr = w.t_s, w.p_W_m, w.ypr_rad
    else:
        try:
            t, p, ypr = w  # type: ignore[misc]
        except (TypeError, ValueError) as exc:
            raise TrajectoryError(
                f"waypoint {k} must be a PoseWaypoint or (t_s, p_W_m, ypr_rad), got {w!r}"
            ) from exc
    return PoseWaypoint(
        t_s=_finite_scalar(f"waypoint {k} time", t, minimum=-math.inf, strict=False),
        p_W_m=_finite_vector(f"waypoint {k} p_W_m", p),
        ypr_rad=_finite_vector(f"waypoint {k} ypr_rad", ypr),
    )
