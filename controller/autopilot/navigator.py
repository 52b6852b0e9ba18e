"""What the vehicle flies and how well: the mission clock, holds, and the tracking figures.

Pure (no sockets, clocks or files): the controller shell (`controller.node`) tells a
:class:`FlightPlan` what the vehicle endpoint decided (arm, mission start, hold,
takeoff, land) at a simulated time, and flies ``plan.trajectory``, whose ``at(t)``
takes *simulated* time. A mission's trajectory is in mission time, so the plan
shifts it by the simulated time at which the mission started; holding freezes the
mission clock and a resume continues it.

The tracking figures (`mission.figures`: what they are and their STATUSTEXT) are
accumulated over the steps the mission flies (mission time in [0, duration)) from
the controller's *estimate* of the end-effector pose, and sent once at completion.
"""

from __future__ import annotations

import math

import numpy as np

from bridge.geometry import ypr_from_rotation
from mission.encoding import EndEffectorMission
from mission.figures import TrackingFigures
from mission.trajectory import EndEffectorReference, PoseWaypointTrajectory

Array = np.ndarray
#: The paper's disturbance onset t_w [s]: the peak figure is taken after it.
PEAK_AFTER_S = 20.0
#: Speed of takeoff and landing moves of the end-effector [m/s].
CLIMB_SPEED_M_S = 0.3
#: End-effector height [m] a LAND descends to (the airframe has no landing gear).
LAND_EE_HEIGHT_M = 0.1


class ShiftedTrajectory:
    """A trajectory in mission time flown on simulated time: ``at(t) = inner.at(t - t0)``.

    Parameters
    ----------
    inner : the mission's trajectory (anything with ``at`` and ``total_duration_s``).
    t0_s : simulated time [s] at which mission time 0 falls.
    """

    def __init__(self, inner, t0_s: float) -> None:
        self.inner = inner
        self.t0_s = float(t0_s)

    @property
    def total_duration_s(self) -> float:
        """Simulated time [s] after which the reference is constant."""
        return self.t0_s + self.inner.total_duration_s

    def at(self, t_s: float) -> EndEffectorReference:
        """Reference at simulated time ``t_s`` [s]."""
        return self.inner.at(t_s - self.t0_s)


def hold_trajectory(p_W_m: Array, R_WE: Array) -> PoseWaypointTrajectory:
    """A constant reference at the pose (p, R) with zero twist and acceleration."""
    return PoseWaypointTrajectory([(0.0, np.asarray(p_W_m, dtype=float), ypr_from_rotation(R_WE))])


def move_trajectory(
    t_s: float, p_W_m: Array, R_WE: Array, p_to_W_m: Array, *, speed_m_s: float
) -> PoseWaypointTrajectory:
    """Rest-to-rest straight move from (p, R) at ``t_s`` to ``p_to`` (orientation kept).

    The septic time law peaks at 35/16 of the mean speed; the duration is chosen so
    that the peak stays at ``speed_m_s`` (at least 1 s).
    """
    p, p_to = np.asarray(p_W_m, dtype=float), np.asarray(p_to_W_m, dtype=float)
    duration = max(1.0, 35.0 / 16.0 * float(np.linalg.norm(p_to - p)) / speed_m_s)
    ypr = ypr_from_rotation(R_WE)
    return PoseWaypointTrajectory([(t_s, p, ypr), (t_s + duration, p_to, ypr)])


# ---------------------------------------------------------------- figures


class TrackingAccumulator:
    """Running peak and RMS of the end-effector errors over a mission."""

    def __init__(self) -> None:
        self.n = 0
        self._sq = np.zeros(2)
        self._peak_all = np.zeros(2)
        self._peak_after = np.full(2, -math.inf)

    def add(self, mission_time_s: float, pos_err_m: float, ori_err_rad: float) -> None:
        """One control step's errors at ``mission_time_s`` [s] (non-finite ones are skipped)."""
        e = np.array([pos_err_m, ori_err_rad])
        if not np.all(np.isfinite(e)):
            return
        self.n += 1
        self._sq += e * e
        self._peak_all = np.maximum(self._peak_all, e)
        if mission_time_s >= PEAK_AFTER_S:
            self._peak_after = np.maximum(self._peak_after, e)

    def figures(self) -> TrackingFigures:
        """Peaks (after 20 s if the mission got there) and RMS so far (NaN with no sample)."""
        if self.n == 0:
            return TrackingFigures(math.nan, math.nan, math.nan, math.nan)
        peak = self._peak_after if np.all(np.isfinite(self._peak_after)) else self._peak_all
        rms = np.sqrt(self._sq / self.n)
        return TrackingFigures(float(peak[0]), float(rms[0]), float(peak[1]), float(rms[1]))


# ---------------------------------------------------------------- the plan


class FlightPlan:
    """The trajectory to fly and the mission clock, on simulated time.

    Parameters
    ----------
    trajectory : what is flown before any event (the controller's default).

    Attributes
    ----------
    trajectory : the reference to fly now (``at(t)`` on simulated time).
    mission : the mission started last, or None.
    active : the mission is flying (its clock runs).
    completed : the started mission reached its end.
    """

    def __init__(self, trajectory) -> None:
        self.trajectory = trajectory
        self.mission: EndEffectorMission | None = None
        self.active = False
        self.completed = False
        self.accumulator = TrackingAccumulator()
        self._t0_s = math.nan
        self._held_s = math.nan  # mission time at which a hold stopped the clock

    def mission_time_s(self, t_s: float) -> float:
        """Mission time [s] at simulated time ``t_s``: NaN with no mission, frozen while held."""
        if self.mission is None:
            return math.nan
        return t_s - self._t0_s if self.active else self._held_s

    def start(self, mission: EndEffectorMission, *, resume: bool, t_s: float) -> None:
        """Fly ``mission`` from mission time 0 at ``t_s`` [s], or from where it was held."""
        if resume and self.mission is mission and math.isfinite(self._held_s):
            self._t0_s = t_s - self._held_s
        else:
            self._t0_s = t_s
            self.accumulator = TrackingAccumulator()
            self.completed = False
        self.mission, self.active = mission, True
        self._held_s = math.nan
        self.trajectory = ShiftedTrajectory(mission.trajectory, self._t0_s)

    def hold(self, t_s: float, pose: tuple[Array, Array]) -> None:
        """Hold ``pose`` = (p, R) from ``t_s``; a flying mission's clock stops there."""
        if self.active:
            self._held_s = t_s - self._t0_s
            self.active = False
        self.trajectory = hold_trajectory(*pose)

    def move(self, t_s: float, pose: tuple[Array, Array], p_to_W_m: Array) -> None:
        """Move the end-effector from ``pose`` to ``p_to`` (takeoff, land), then hold there."""
        self.hold(t_s, pose)
        self.trajectory = move_trajectory(t_s, *pose, p_to_W_m, speed_m_s=CLIMB_SPEED_M_S)

    def record(self, t_s: float, pos_err_m: float, ori_err_rad: float) -> TrackingFigures | None:
        """One control step at ``t_s`` [s]; the figures at the step that completes the mission."""
        if not self.active or self.completed or self.mission is None:
            return None
        tau = t_s - self._t0_s
        if tau < self.mission.duration_s:
            self.accumulator.add(tau, pos_err_m, ori_err_rad)
            return None
        self.completed = True
        return self.accumulator.figures()
