"""Checks a decoded end-effector mission must pass before it may fly: pure functions.

Run on the *decoded* mission (:func:`mission.decoding.decode`), i.e. on exactly
what the vehicle would fly after the float32/0.1 mm rounding of the wire. In order:

1. finite: every sampled reference (pose, twist, acceleration) is finite;
2. duration: the mission ends within ``max_duration_s``;
3. limits: end-effector speed, acceleration, angular rate and angular
   acceleration stay within :class:`MissionLimits`, on a time grid that contains
   the analytic peaks of the time law (:func:`mission.trajectory.smooth_step`:
   speed at u = 1/2, acceleration at u = (1 -+ 1/sqrt 5) / 2);
4. workspace: every sampled end-effector position lies in the workspace box;
5. reachability (:class:`Reachability`): a first-order CLIK on the kinematic model
   (a :class:`KinematicModel` the caller injects; vehicle roll and pitch held at 0,
   i.e. hover, the attitude the vehicle has at low accelerations) converges to
   every pose sampled along the path, at most ``path_step_m`` / ``path_step_rad``
   apart, warm-started from the previous solution so the posture evolves as the
   flying CLIK's would, with the joints inside their limits (less a margin) and
   the vehicle above a minimum altitude.

A failed check raises :class:`MissionRejectedError` naming the item to blame and, where
one field decides it (a waypoint time that makes a segment too fast, the helix
duration), that field; its message says what was exceeded, where, and by how much.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from bridge.geometry import ZETA_IDX, pose_error, right_pseudo_inverse
from bridge.mission_items import MissionItem, MissionRefusedError
from mission.decoding import decode
from mission.encoding import EndEffectorMission, Kind
from mission.trajectory import HelixTrajectory, PoseWaypointTrajectory

Array = np.ndarray
#: u of the speed peak and of the two acceleration peaks of the septic time law.
_PEAK_U = (0.5, 0.5 * (1.0 - 1.0 / math.sqrt(5.0)), 0.5 * (1.0 + 1.0 / math.sqrt(5.0)))


class MissionRejectedError(MissionRefusedError):
    """A decoded mission failed a check.

    Attributes
    ----------
    seq : index of the item to blame, or None.
    field : the item field that decides it (``"param1"`` .. ``"z"``) or None when no
        single field does (the vehicle answers MAV_MISSION_INVALID then).
    """


@dataclass(frozen=True, kw_only=True)
class MissionLimits:
    """What a mission may ask of the end-effector (world axes, SI units).

    Attributes
    ----------
    max_speed_m_s : bound on |dp_e,d| [m/s].
    max_acceleration_m_s2 : bound on |ddp_e,d| [m/s^2].
    max_angular_rate_rad_s : bound on |omega_e,d| [rad/s].
    max_angular_acceleration_rad_s2 : bound on |domega_e,d| [rad/s^2].
    max_duration_s : longest mission [s].
    workspace_min_W_m, workspace_max_W_m : (3,) corners of the box the end-effector
        must stay in [m] (z = 0 is the ground).
    sample_dt_s : largest time step of the limit check grid [s].
    """

    max_speed_m_s: float = 1.5
    max_acceleration_m_s2: float = 3.0
    max_angular_rate_rad_s: float = 1.5
    max_angular_acceleration_rad_s2: float = 5.0
    max_duration_s: float = 900.0
    workspace_min_W_m: tuple[float, float, float] = (-50.0, -50.0, 0.05)
    workspace_max_W_m: tuple[float, float, float] = (50.0, 50.0, 30.0)
    sample_dt_s: float = 0.05


# --------------------------------------------------------------------- sampling


def _limit_grid(mission: EndEffectorMission, dt_s: float) -> list[tuple[Array, int, str]]:
    """Sample times of each moving segment with the item and field that set its rates.

    Every grid contains the analytic peaks of the time law. A helix segment gets a
    time grid of step <= dt_s as well (its path curvature and the Euler-rate map
    change along it). A waypoint segment is a straight line in position and in the
    ZYX angles, so its speed and acceleration peak exactly at those u; only the
    map T(ypr) of eq. (9) varies, so a grid of <= 0.1 rad of angle change is added.
    """
    traj = mission.trajectory
    peaks = np.array(_PEAK_U)
    if isinstance(traj, HelixTrajectory):
        t0, t1 = traj.t_start_s, traj.motion_end_s
        u = np.concatenate((np.linspace(0.0, 1.0, max(8, math.ceil((t1 - t0) / dt_s)) + 1), peaks))
        # The helix's motion duration (EE_HELIX_TIMING p2) sets every rate.
        return [(t0 + (t1 - t0) * np.sort(u), 2, "param2")]
    assert isinstance(traj, PoseWaypointTrajectory)
    wps = traj.waypoints
    out = []
    for k in range(len(wps) - 1):
        a, b = wps[k], wps[k + 1]
        n = math.ceil(float(np.abs(b.ypr_rad - a.ypr_rad).max()) / 0.1)
        u = np.concatenate((np.linspace(0.0, 1.0, n + 1)[1:-1], peaks)) if n > 1 else peaks
        # A segment is too fast because its end time (that waypoint's p1) is too early.
        out.append((a.t_s + (b.t_s - a.t_s) * np.sort(u), k + 2, "param1"))
    return out


# ----------------------------------------------------------------------- checks


def check_limits(mission: EndEffectorMission, limits: MissionLimits) -> None:
    """Finite references, duration and rate limits (checks 1-3 of the module docstring).

    Raises
    ------
    MissionRejectedError
        At the first violation, blaming the segment's time-defining field.
    """
    if mission.duration_s > limits.max_duration_s:
        last = len(mission.items) - 1
        seq, field = (2, "param2") if mission.kind is Kind.HELIX else (last, "param1")
        raise MissionRejectedError(
            f"item {seq}: the mission lasts {mission.duration_s:.1f} s, "
            f"longer than {limits.max_duration_s:.1f} s",
            seq=seq,
            field=field,
        )
    bounds = (
        ("speed", "v_W_m_s", limits.max_speed_m_s, "m/s"),
        ("acceleration", "a_W_m_s2", limits.max_acceleration_m_s2, "m/s^2"),
        ("angular rate", "omega_W_rad_s", limits.max_angular_rate_rad_s, "rad/s"),
        (
            "angular acceleration",
            "alpha_W_rad_s2",
            limits.max_angular_acceleration_rad_s2,
            "rad/s^2",
        ),
    )
    traj = mission.trajectory
    for times, seq, field in _limit_grid(mission, limits.sample_dt_s):
        peak = np.zeros(len(bounds))
        peak_t = np.zeros(len(bounds))
        for t in times:
            ref = traj.at(float(t))
            values = (ref.p_W_m, ref.R_WE, ref.v_W_m_s, ref.omega_W_rad_s, ref.a_W_m_s2)
            if not all(np.all(np.isfinite(v)) for v in (*values, ref.alpha_W_rad_s2)):
                raise MissionRejectedError(
                    f"item {seq}: the reference is not finite at t = {t:.3f} s", seq=seq
                )
            for i, (_, attr, _, _) in enumerate(bounds):
                value = float(np.linalg.norm(getattr(ref, attr)))
                if value > peak[i]:
                    peak[i], peak_t[i] = value, t
        # Report the segment's peak, not the first sample over the bound: it says by how
        # much the motion must slow down.
        for (what, _, bound, unit), value, t in zip(bounds, peak, peak_t, strict=True):
            if value > bound:
                raise MissionRejectedError(
                    f"item {seq}: peak end-effector {what} {value:.3g} {unit} at t = {t:.3f} s "
                    f"exceeds {bound:.3g} {unit}: give the motion more time",
                    seq=seq,
                    field=field,
                )


def path_samples(
    mission: EndEffectorMission, *, step_m: float, step_rad: float
) -> list[tuple[float, int]]:
    """(time, blamed item) of poses along the path, at most ``step_m`` / ``step_rad`` apart.

    The first entry is the start pose; for waypoints, every waypoint is included.
    """
    traj = mission.trajectory
    out: list[tuple[float, int]] = []
    if isinstance(traj, HelixTrajectory):
        r, turns = traj.radius_m, traj.turns
        length = turns * math.hypot(2.0 * math.pi * r, traj.rise_per_turn_m)
        turn = abs(traj.yaw_change_rad) + abs(traj.roll_change_rad)
        n = max(4, math.ceil(length / step_m), math.ceil(turn / step_rad))
        out.append((traj.t_start_s, 1))
        for k in range(1, n + 1):
            # Equal steps of the path parameter s (not of time): invert s(t) by bisection.
            out.append((_segment_time_at_progress(traj.t_start_s, traj.motion_end_s, k / n), 1))
        return out
    assert isinstance(traj, PoseWaypointTrajectory)
    wps = traj.waypoints
    out.append((wps[0].t_s, 1))
    for k in range(len(wps) - 1):
        a, b = wps[k], wps[k + 1]
        n = max(
            1,
            math.ceil(float(np.linalg.norm(b.p_W_m - a.p_W_m)) / step_m),
            math.ceil(float(np.abs(b.ypr_rad - a.ypr_rad).max()) / step_rad),
        )
        # Equal steps in s: u(s) for the septic law is not linear, bisection as above.
        out.extend((_segment_time_at_progress(a.t_s, b.t_s, j / n), k + 2) for j in range(1, n + 1))
    return out


def _segment_time_at_progress(t0: float, t1: float, s: float) -> float:
    """t in [t0, t1] where the septic progress equals ``s`` (monotonic: bisection)."""
    if s >= 1.0:
        return t1
    lo, hi = 0.0, 1.0
    for _ in range(40):
        u = 0.5 * (lo + hi)
        if u**4 * (35.0 + u * (-84.0 + u * (70.0 - 20.0 * u))) < s:
            lo = u
        else:
            hi = u
    return t0 + (t1 - t0) * 0.5 * (lo + hi)


def check_workspace(
    mission: EndEffectorMission, limits: MissionLimits, samples: Sequence[tuple[float, int]]
) -> None:
    """Every sampled end-effector position inside the workspace box (check 4)."""
    lo, hi = np.asarray(limits.workspace_min_W_m), np.asarray(limits.workspace_max_W_m)
    is_helix = isinstance(mission.trajectory, HelixTrajectory)
    for t, seq in samples:
        p = mission.trajectory.at(t).p_W_m
        out = np.flatnonzero((p < lo) | (p > hi))
        if out.size:
            axis = int(out[0])
            raise MissionRejectedError(
                f"item {seq}: end-effector at {np.round(p, 3).tolist()} m (t = {t:.2f} s) "
                f"leaves the workspace: {'xyz'[axis]} outside [{lo[axis]}, {hi[axis]}] m",
                seq=seq,
                field=None if is_helix else "xyz"[axis],
            )


# ----------------------------------------------------------------- reachability


class KinematicTerms(Protocol):
    """The model terms :class:`Reachability` reads at one configuration (paper coordinates).

    p_e (3,) end-effector position [m] (eq. 2), R_e (3, 3) its orientation (eq. 4),
    J (6, 12) the Jacobian J_xi, v_e = J dxi in world axes (eq. 7-8).
    """

    @property
    def p_e(self) -> Array: ...
    @property
    def R_e(self) -> Array: ...
    @property
    def J(self) -> Array: ...


class KinematicModel(Protocol):
    """Forward kinematics and the Jacobian of the robot, injected by the caller.

    ``controller.model.RobotModel`` has this shape; the mission layer knows no
    controller code, so its composition root passes one in.
    """

    def end_effector_pose(self, xi: Array) -> tuple[Array, Array]:
        """End-effector position (3,) [m] and orientation (3, 3) at ``xi`` (12,)."""
        ...

    def terms(self, xi: Array, xi_dot: Array, *, with_coriolis: bool = ...) -> KinematicTerms:
        """The terms at (xi (12,), dxi (12,)), of which p_e, R_e and J are read."""
        ...


@dataclass(frozen=True)
class ReachResult:
    """Outcome of one CLIK solve.

    Attributes
    ----------
    converged : pose error within tolerance with every bound respected.
    xi : (12,) last configuration [p_b, psi, theta = 0, phi = 0, q].
    position_error_m, orientation_error_rad : remaining error (angle of R_d R_e^T).
    iterations : iterations used.
    active : bounds the solution rests on (``"joint 5 at 2.15 rad"``, ...).
    """

    converged: bool
    xi: Array
    position_error_m: float
    orientation_error_rad: float
    iterations: int
    active: tuple[str, ...]


class Reachability:
    """Kinematic CLIK reachability check (check 5 of the module docstring).

    Parameters
    ----------
    robot : the kinematic model (:class:`KinematicModel`), called with
        ``with_coriolis=False``.
    joint_limits_rad : (6, 2) lower/upper joint limits (``RobotDescription.joint_limit_rad``).
    xi_nominal : (12,) nominal configuration: the posture the null-space term pulls
        the joints towards and the first guess (``RobotDescription.initial_xi()``).
    joint_margin_rad : the joints must stay this far inside their limits [rad].
    min_vehicle_altitude_m : lowest vehicle height (z of p_b) [m].
    position_tolerance_m, orientation_tolerance_rad : convergence thresholds.
    path_step_m, path_step_rad : largest spacing of the checked poses along the path.
    max_iterations : per pose (the first pose gets four times as many).
    """

    def __init__(
        self,
        robot: KinematicModel,
        *,
        joint_limits_rad: Array,
        xi_nominal: Array,
        joint_margin_rad: float = 0.05,
        min_vehicle_altitude_m: float = 0.3,
        position_tolerance_m: float = 1e-3,
        orientation_tolerance_rad: float = 2e-3,
        path_step_m: float = 0.1,
        path_step_rad: float = 0.1,
        max_iterations: int = 50,
    ) -> None:
        self.robot = robot
        limits = np.asarray(joint_limits_rad, dtype=float)
        self.q_lo = limits[:, 0] + joint_margin_rad
        self.q_hi = limits[:, 1] - joint_margin_rad
        self.xi_nominal = np.array(xi_nominal, dtype=float)
        self.xi_nominal[4:6] = 0.0  # hover: roll and pitch of the vehicle held at 0
        self.min_vehicle_altitude_m = min_vehicle_altitude_m
        self.position_tolerance_m = position_tolerance_m
        self.orientation_tolerance_rad = orientation_tolerance_rad
        self.path_step_m = path_step_m
        self.path_step_rad = path_step_rad
        self.max_iterations = max_iterations

    def solve(
        self, p_W_m: Array, R_WE: Array, xi_guess: Array, *, max_iterations: int | None = None
    ) -> ReachResult:
        """CLIK from ``xi_guess`` (12,) to the end-effector pose (p_W_m (3,), R_WE (3, 3)).

        zeta <- clamp(zeta + J_zeta^+ K e + N (q_nominal - q)), e = [p_d - p_e, e_O] of
        eq. (18) with e_O doubled (so that it is the rotation angle for small errors),
        J_zeta^+ the damped right pseudo-inverse of eq. (16), N = I - J^+ J its null
        space (eq. 19) carrying a posture pull on the joints, steps capped at 0.3.
        """
        n_max = self.max_iterations if max_iterations is None else max_iterations
        xi = np.array(xi_guess, dtype=float)
        xi[4:6] = 0.0
        zero = np.zeros(12)
        posture = np.zeros(10)
        e = np.full(6, np.inf)
        for it in range(n_max + 1):
            t = self.robot.terms(xi, zero, with_coriolis=False)
            e = pose_error(t.p_e, t.R_e, p_W_m, R_WE)
            e[3:] *= 2.0
            if self._converged(e):
                return self._result(True, xi, e, it)
            if it == n_max:
                break
            J = t.J[:, ZETA_IDX]
            J_pinv = right_pseudo_inverse(J, 1e-3)
            posture[4:] = 0.5 * (self.xi_nominal[6:] - xi[6:])
            dz = J_pinv @ e + posture - J_pinv @ (J @ posture)
            step = float(np.abs(dz).max())
            if step > 0.3:
                dz *= 0.3 / step
            zeta = xi[ZETA_IDX] + dz
            zeta[2] = max(zeta[2], self.min_vehicle_altitude_m)
            zeta[4:] = np.clip(zeta[4:], self.q_lo, self.q_hi)
            xi[ZETA_IDX] = zeta
        return self._result(False, xi, e, n_max)

    def check(self, mission: EndEffectorMission, *, xi_start: Array | None = None) -> None:
        """Every sampled pose of ``mission`` reachable, else :class:`MissionRejectedError`.

        Parameters
        ----------
        mission : the decoded mission.
        xi_start : (12,) configuration to start the first solve from (the vehicle's
            current one); default: the nominal configuration moved under the first pose.
        """
        traj = mission.trajectory
        samples = path_samples(mission, step_m=self.path_step_m, step_rad=self.path_step_rad)
        xi = self._first_guess(traj.at(samples[0][0]).p_W_m) if xi_start is None else xi_start
        for k, (t, seq) in enumerate(samples):
            ref = traj.at(t)
            n = 4 * self.max_iterations if k == 0 else self.max_iterations
            res = self.solve(ref.p_W_m, ref.R_WE, xi, max_iterations=n)
            if not res.converged:
                bounds = f" ({', '.join(res.active)})" if res.active else ""
                raise MissionRejectedError(
                    f"item {seq}: end-effector pose at t = {t:.2f} s is not reachable: the CLIK "
                    f"stopped {100.0 * res.position_error_m:.1f} cm / "
                    f"{math.degrees(res.orientation_error_rad):.1f} deg from it after "
                    f"{res.iterations} iterations{bounds}",
                    seq=seq,
                )
            xi = res.xi

    def _first_guess(self, p_W_m: Array) -> Array:
        """The nominal posture with the vehicle shifted so that the end-effector is at p."""
        xi = self.xi_nominal.copy()
        p_e, _ = self.robot.end_effector_pose(xi)
        xi[0:3] += p_W_m - p_e
        xi[2] = max(xi[2], self.min_vehicle_altitude_m)
        return xi

    def _converged(self, e: Array) -> bool:
        return bool(
            np.linalg.norm(e[:3]) <= self.position_tolerance_m
            and np.linalg.norm(e[3:]) <= self.orientation_tolerance_rad
        )

    def _result(self, ok: bool, xi: Array, e: Array, iterations: int) -> ReachResult:
        q = xi[6:]
        active = [
            f"joint {i + 1} at {q[i]:+.2f} rad"
            for i in range(6)
            if q[i] <= self.q_lo[i] + 1e-9 or q[i] >= self.q_hi[i] - 1e-9
        ]
        if xi[2] <= self.min_vehicle_altitude_m + 1e-9:
            active.append(f"vehicle at its minimum altitude {self.min_vehicle_altitude_m} m")
        return ReachResult(
            converged=ok,
            xi=xi.copy(),
            position_error_m=float(np.linalg.norm(e[:3])),
            orientation_error_rad=float(np.linalg.norm(e[3:])),
            iterations=iterations,
            active=tuple(active),
        )


# -------------------------------------------------------------------- all of it


def validate(
    mission: EndEffectorMission,
    *,
    limits: MissionLimits,
    reachability: Reachability | None = None,
    xi_start: Array | None = None,
) -> None:
    """All checks of the module docstring, cheapest first; raises :class:`MissionRejectedError`."""
    check_limits(mission, limits)
    step_m = reachability.path_step_m if reachability else 0.1
    step_rad = reachability.path_step_rad if reachability else 0.1
    check_workspace(mission, limits, path_samples(mission, step_m=step_m, step_rad=step_rad))
    if reachability is not None:
        reachability.check(mission, xi_start=xi_start)


def mission_validator(
    *,
    limits: Callable[[], MissionLimits] | MissionLimits,
    reachability: Reachability | None = None,
) -> Callable[[Sequence[MissionItem]], EndEffectorMission]:
    """``items -> decoded mission`` that decodes and validates, for the vehicle endpoint.

    Parameters
    ----------
    limits : the limits, or a callable returning the current ones (so that limits
        exposed as vehicle parameters apply from the next upload on).
    reachability : the CLIK check, or None to skip it.

    The returned callable raises ``mission.encoding.EncodingError`` or
    :class:`MissionRejectedError`.
    """

    def validator(items: Sequence[MissionItem]) -> EndEffectorMission:
        mission = decode(items)
        validate(
            mission,
            limits=limits() if callable(limits) else limits,
            reachability=reachability,
        )
        return mission

    return validator


def start_pose_error(
    mission: EndEffectorMission, p_WE_W_m: Array, R_WE: Array
) -> tuple[float, float]:
    """Distance [m] and angle [rad] from a measured end-effector pose to the mission's start.

    The vehicle refuses to start a mission whose start pose is far from where the
    end-effector is (the reference would jump).
    """
    ref = mission.trajectory.at(0.0)
    e = pose_error(np.asarray(p_WE_W_m), np.asarray(R_WE), ref.p_W_m, ref.R_WE)
    # |e_O| = sin(angle / 2) for the quaternion vector part of eq. (18).
    return float(np.linalg.norm(e[:3])), 2.0 * math.asin(min(1.0, float(np.linalg.norm(e[3:]))))
