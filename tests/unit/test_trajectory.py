"""Unit tests of mission/trajectory.py: time law, helix and pose waypoints (Sec. 6).

Derivatives are checked against central finite differences of the quantity one
order lower; the helix geometry against its closed form (radius 1 m, pi/3 m per
turn, yaw and roll +pi/4); the helix defaults against the disturbance peaks of
the paper's Fig. 8.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridge.geometry import rotation_from_ypr, skew, ypr_from_rotation
from mission.trajectory import (
    EndEffectorReference,
    EndEffectorTrajectory,
    HelixTrajectory,
    PoseWaypoint,
    PoseWaypointTrajectory,
    TrajectoryError,
    smooth_step,
)
from plant.disturbances import aerodynamic_force_peaks_n

H_S = 1e-5  # finite-difference step [s]
FD_TOL = 1e-6

P0_W_M = np.array([0.4, -0.3, 1.2])
YPR0_RAD = np.array([0.3, 0.15, -0.2])


# ----------------------------------------------------------------------- helpers


def make_helix(**overrides: float) -> HelixTrajectory:
    """The default helix from a generic start pose (non-zero yaw, pitch and roll)."""
    return HelixTrajectory(p0_W_m=P0_W_M, R0_WE=rotation_from_ypr(YPR0_RAD), **overrides)


def make_waypoints() -> PoseWaypointTrajectory:
    return PoseWaypointTrajectory(
        [
            (1.0, [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]),
            (4.0, [1.0, -0.5, 1.5], [0.8, 0.2, -0.3]),
            PoseWaypoint(
                t_s=6.5, p_W_m=np.array([0.5, 0.5, 1.0]), ypr_rad=np.array([-0.4, 0.0, 0.5])
            ),
        ]
    )


def so3_rate_from_fd(traj: EndEffectorTrajectory, t_s: float) -> np.ndarray:
    """omega_W from (R(t+h) R(t-h)^T - I) / (2h) ~ S(omega); the skew part drops O(h) terms."""
    M = traj.at(t_s + H_S).R_WE @ traj.at(t_s - H_S).R_WE.T
    A = 0.5 * (M - M.T) / (2.0 * H_S)
    return np.array([A[2, 1], A[0, 2], A[1, 0]])


def central_fd(traj: EndEffectorTrajectory, t_s: float, attr: str) -> np.ndarray:
    return (getattr(traj.at(t_s + H_S), attr) - getattr(traj.at(t_s - H_S), attr)) / (2.0 * H_S)


def assert_rest(ref: EndEffectorReference) -> None:
    for attr in ("v_W_m_s", "omega_W_rad_s", "a_W_m_s2", "alpha_W_rad_s2"):
        np.testing.assert_allclose(getattr(ref, attr), np.zeros(3), atol=1e-12, err_msg=attr)


def assert_same_pose(a: EndEffectorReference, b: EndEffectorReference) -> None:
    np.testing.assert_allclose(a.p_W_m, b.p_W_m, atol=1e-12)
    np.testing.assert_allclose(a.R_WE, b.R_WE, atol=1e-12)


def wrap_rad(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + math.pi) % (2.0 * math.pi) - math.pi


HELIX_TIMES_S = [0.3, 3.0, 11.7, 20.0, 27.5, 33.3, 41.0, 50.2, 54.6]
WAYPOINT_TIMES_S = [1.2, 2.0, 2.5, 3.9, 4.1, 5.0, 6.3]


# ------------------------------------------------------------------- smooth_step


@pytest.mark.parametrize("duration_s", [0.7, 55.0])
def test_smooth_step_is_rest_to_rest(duration_s: float) -> None:
    # Given the septic time law, then s goes 0 -> 1 with zero rate and acceleration at both ends.
    assert smooth_step(0.0, duration_s) == (0.0, 0.0, 0.0)
    assert smooth_step(duration_s, duration_s) == (1.0, 0.0, 0.0)
    # and the jerk d3s/dt3 vanishes too: d2s/dt2 is flat at the ends.
    h = 1e-6 * duration_s
    for t in (h, duration_s - h):
        _, s_dot, s_ddot = smooth_step(t, duration_s)
        assert abs(s_dot) < 1e-12 and abs(s_ddot) < 1e-9 / duration_s**2


def test_smooth_step_midpoint_and_peak_rate() -> None:
    # s(1/2) = 1/2 by symmetry; ds/du at u = 1/2 is 140/64 = 35/16; d2s is 0 there.
    s, s_dot, s_ddot = smooth_step(5.0, 10.0)
    assert s == pytest.approx(0.5)
    assert s_dot == pytest.approx(35.0 / 16.0 / 10.0)
    assert s_ddot == pytest.approx(0.0, abs=1e-15)


def test_smooth_step_derivatives_match_finite_differences() -> None:
    duration_s = 3.0
    for t in np.linspace(0.05, 2.95, 17):
        s_p, ds_p, _ = smooth_step(t + H_S, duration_s)
        s_m, ds_m, _ = smooth_step(t - H_S, duration_s)
        _, s_dot, s_ddot = smooth_step(t, duration_s)
        assert s_dot == pytest.approx((s_p - s_m) / (2 * H_S), abs=FD_TOL)
        assert s_ddot == pytest.approx((ds_p - ds_m) / (2 * H_S), abs=FD_TOL)


def test_smooth_step_is_monotonic_and_clamped() -> None:
    s = [smooth_step(t, 2.0)[0] for t in np.linspace(-1.0, 3.0, 401)]
    assert np.all(np.diff(s) >= 0.0)
    assert smooth_step(-5.0, 2.0) == (0.0, 0.0, 0.0)
    assert smooth_step(7.0, 2.0) == (1.0, 0.0, 0.0)


@pytest.mark.parametrize("duration_s", [0.0, -1.0, math.nan, math.inf])
def test_smooth_step_rejects_bad_duration(duration_s: float) -> None:
    with pytest.raises(TrajectoryError, match="duration must be finite and > 0"):
        smooth_step(1.0, duration_s)


# ------------------------------------------------------------------------- helix


@pytest.mark.parametrize("t_s", HELIX_TIMES_S)
def test_helix_derivatives_match_finite_differences(t_s: float) -> None:
    helix = make_helix()
    ref = helix.at(t_s)
    np.testing.assert_allclose(ref.v_W_m_s, central_fd(helix, t_s, "p_W_m"), atol=FD_TOL)
    np.testing.assert_allclose(ref.a_W_m_s2, central_fd(helix, t_s, "v_W_m_s"), atol=FD_TOL)
    np.testing.assert_allclose(ref.omega_W_rad_s, so3_rate_from_fd(helix, t_s), atol=FD_TOL)
    np.testing.assert_allclose(
        ref.alpha_W_rad_s2, central_fd(helix, t_s, "omega_W_rad_s"), atol=FD_TOL
    )


def test_helix_omega_is_consistent_with_dR_dt() -> None:
    # dR/dt = S(omega_W) R, checked element-wise (independent of the skew-part trick above).
    helix = make_helix()
    for t_s in HELIX_TIMES_S:
        dR = central_fd(helix, t_s, "R_WE")
        ref = helix.at(t_s)
        np.testing.assert_allclose(dR, skew(ref.omega_W_rad_s) @ ref.R_WE, atol=FD_TOL)


def test_helix_starts_at_the_given_pose_at_rest() -> None:
    helix = make_helix()
    ref = helix.at(0.0)
    np.testing.assert_allclose(ref.p_W_m, P0_W_M, atol=1e-12)
    np.testing.assert_allclose(ref.R_WE, rotation_from_ypr(YPR0_RAD), atol=1e-12)
    assert_rest(ref)


def test_helix_radius_about_its_axis_is_one_metre() -> None:
    # Given the default start angle pi, the axis passes 1 m in +x from p0.
    helix = make_helix()
    np.testing.assert_allclose(helix.center_W_m, P0_W_M + np.array([1.0, 0.0, 0.0]), atol=1e-12)
    for t_s in np.linspace(0.0, helix.total_duration_s, 61):
        p = helix.at(t_s).p_W_m
        assert math.hypot(*(p - helix.center_W_m)[0:2]) == pytest.approx(1.0, abs=1e-12)


def test_helix_climbs_pi_over_3_per_turn_counter_clockwise() -> None:
    helix = make_helix()
    p_end = helix.at(helix.motion_end_s).p_W_m
    assert p_end[2] - P0_W_M[2] == pytest.approx(helix.turns * math.pi / 3.0, abs=1e-12)
    # The polar angle ends at pi + 2 pi turns; seen from above it first moves towards -y
    # (counter-clockwise from the -x side of the axis).
    angle = math.atan2(*(p_end - helix.center_W_m)[[1, 0]])
    assert wrap_rad(angle - (math.pi + 2 * math.pi * helix.turns)) == pytest.approx(0.0, abs=1e-9)
    assert helix.at(1.0).v_W_m_s[1] < 0.0
    # z never decreases.
    z = [helix.at(t).p_W_m[2] for t in np.linspace(0.0, helix.total_duration_s, 121)]
    assert np.all(np.diff(z) >= 0.0)


def test_helix_final_orientation_adds_pi_over_4_yaw_and_roll() -> None:
    helix = make_helix()
    ypr_end = ypr_from_rotation(helix.at(helix.motion_end_s).R_WE)
    expected = YPR0_RAD + np.array([math.pi / 4, 0.0, math.pi / 4])
    np.testing.assert_allclose(wrap_rad(ypr_end - expected), np.zeros(3), atol=1e-12)


def test_helix_hover_is_constant_at_rest() -> None:
    # Given the defaults (55 s motion + 5 s hover), the last 5 s hold the final pose.
    helix = make_helix()
    assert helix.total_duration_s == pytest.approx(60.0)
    assert helix.motion_end_s == pytest.approx(55.0)
    final = helix.at(55.0)
    for t_s in (55.0, 57.3, 60.0, 100.0):
        ref = helix.at(t_s)
        assert_same_pose(ref, final)
        assert_rest(ref)


def test_helix_holds_start_pose_before_a_delayed_start() -> None:
    helix = make_helix(t_start_s=2.0, duration_s=10.0, hover_s=1.0)
    assert helix.total_duration_s == pytest.approx(13.0)
    for t_s in (-1.0, 0.0, 2.0):
        ref = helix.at(t_s)
        np.testing.assert_allclose(ref.p_W_m, P0_W_M, atol=1e-12)
        assert_rest(ref)
    assert np.linalg.norm(helix.at(2.5).v_W_m_s) > 0.0
    for t_s in (2.4, 7.0, 11.9):
        ref = helix.at(t_s)
        np.testing.assert_allclose(ref.v_W_m_s, central_fd(helix, t_s, "p_W_m"), atol=FD_TOL)
        np.testing.assert_allclose(ref.omega_W_rad_s, so3_rate_from_fd(helix, t_s), atol=FD_TOL)


def test_helix_arrays_are_read_only() -> None:
    helix = make_helix()
    with pytest.raises(ValueError, match="read-only"):
        helix.p0_W_m[0] = 1.0


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"radius_m": 0.0}, "radius_m must be finite and > 0"),
        ({"duration_s": -1.0}, "duration_s must be finite and > 0"),
        ({"hover_s": -0.1}, "hover_s must be finite and >= 0"),
        ({"turns": math.nan}, "turns must be finite"),
        ({"yaw_change_rad": math.inf}, "yaw_change_rad must be finite"),
        ({"p0_W_m": [0.0, 1.0]}, r"p0_W_m must have shape \(3,\)"),
        ({"p0_W_m": [0.0, math.nan, 1.0]}, "p0_W_m must be finite"),
        ({"R0_WE": 2.0 * np.eye(3)}, "R0_WE is not a rotation matrix"),
        ({"R0_WE": np.diag([1.0, 1.0, -1.0])}, "R0_WE is not a rotation matrix"),
        ({"R0_WE": rotation_from_ypr([0.0, math.pi / 2, 0.0])}, "pitch"),
    ],
)
def test_helix_rejects_bad_parameters(overrides: dict, match: str) -> None:
    kwargs = {"p0_W_m": P0_W_M, "R0_WE": np.eye(3)} | overrides
    with pytest.raises(TrajectoryError, match=match):
        HelixTrajectory(**kwargs)


# ------------------------------------------------ helix defaults vs the paper's Fig. 8

PAPER_FORCE_PEAKS_N = np.array([5.8, 5.8, 1.6])  # Sec. 6, Fig. 8


def helix_force_peaks_n(helix: HelixTrajectory, *, dt_s: float = 0.01) -> np.ndarray:
    """Peaks of |d_x|, |d_y|, |d_z| of eq. (73) over t in [20, 60] s.

    The end-effector twist stands in for the vehicle twist: the vehicle carries the
    end-effector, and the angular velocity enters the force only through ||v_b||.
    """
    t_s = np.arange(20.0, 60.0 + 0.5 * dt_s, dt_s)
    refs = [helix.at(t) for t in t_s]
    return aerodynamic_force_peaks_n(
        t_s, np.array([r.v_W_m_s for r in refs]), np.array([r.omega_W_rad_s for r in refs])
    )


def test_default_helix_reproduces_paper_xy_disturbance_peaks() -> None:
    # Given the default helix (3.25 turns in 55 s from t = 0, then 5 s of hover),
    peaks_n = helix_force_peaks_n(make_helix())
    # then the x and y peaks of eq. (73) are within 20 % of Fig. 8's 5.8 N (they are ~5.9 N),
    np.testing.assert_allclose(peaks_n[0:2], PAPER_FORCE_PEAKS_N[0:2], rtol=0.2)
    # while z reaches only ~1.1 N of the reported 1.6 N: with pi/3 m per turn no helix can
    # do better without overshooting x/y (next test). Pinned so a change is noticed.
    assert 0.9 < peaks_n[2] < PAPER_FORCE_PEAKS_N[2]


def test_rise_per_turn_bounds_the_z_to_xy_peak_ratio() -> None:
    # At any instant v_z / ||v_xy|| = rise / (2 pi r), and max(|v_x|, |v_y|) >= ||v_xy|| / sqrt 2,
    # so peak |d_z| <= sqrt(2) rise / (2 pi r) * max(peak |d_x|, peak |d_y|) whatever the
    # time law, turns or phase. For pi/3 m per turn that is 0.236 < 1.6 / 5.8 = 0.276 (Fig. 8).
    bound = math.sqrt(2.0) * (math.pi / 3.0) / (2.0 * math.pi)
    assert bound < PAPER_FORCE_PEAKS_N[2] / PAPER_FORCE_PEAKS_N[0]
    for turns in (3.0, 3.25, 4.0):
        peaks_n = helix_force_peaks_n(make_helix(turns=turns), dt_s=0.02)
        assert peaks_n[2] <= bound * max(peaks_n[0], peaks_n[1]) * (1.0 + 1e-9)


def test_default_helix_disturbance_fades_after_the_motion() -> None:
    # "almost zero after about 55 s": the motion ends at 55 s, so d = 0 during the hover.
    helix = make_helix()
    ref = helix.at(55.0)
    assert np.linalg.norm(ref.v_W_m_s) == 0.0 and np.linalg.norm(ref.omega_W_rad_s) == 0.0


# --------------------------------------------------------------------- waypoints


@pytest.mark.parametrize("t_s", WAYPOINT_TIMES_S)
def test_waypoint_derivatives_match_finite_differences(t_s: float) -> None:
    traj = make_waypoints()
    ref = traj.at(t_s)
    np.testing.assert_allclose(ref.v_W_m_s, central_fd(traj, t_s, "p_W_m"), atol=FD_TOL)
    np.testing.assert_allclose(ref.a_W_m_s2, central_fd(traj, t_s, "v_W_m_s"), atol=FD_TOL)
    np.testing.assert_allclose(ref.omega_W_rad_s, so3_rate_from_fd(traj, t_s), atol=FD_TOL)
    np.testing.assert_allclose(
        ref.alpha_W_rad_s2, central_fd(traj, t_s, "omega_W_rad_s"), atol=FD_TOL
    )


def test_waypoints_are_reached_at_rest_and_held_outside() -> None:
    traj = make_waypoints()
    assert traj.total_duration_s == pytest.approx(6.5)
    for wp in traj.waypoints:
        ref = traj.at(wp.t_s)
        np.testing.assert_allclose(ref.p_W_m, wp.p_W_m, atol=1e-12)
        np.testing.assert_allclose(ref.R_WE, rotation_from_ypr(wp.ypr_rad), atol=1e-12)
        assert_rest(ref)
    assert_same_pose(traj.at(-3.0), traj.at(1.0))
    assert_rest(traj.at(-3.0))
    assert_same_pose(traj.at(50.0), traj.at(6.5))
    assert_rest(traj.at(50.0))


def test_waypoint_segment_midpoint_is_halfway() -> None:
    traj = make_waypoints()
    ref = traj.at(2.5)  # middle of [1, 4]: s = 1/2 on position and angles
    np.testing.assert_allclose(ref.p_W_m, [0.5, -0.25, 1.25], atol=1e-12)
    np.testing.assert_allclose(ypr_from_rotation(ref.R_WE), [0.4, 0.1, -0.15], atol=1e-12)


def test_single_waypoint_is_a_constant_reference() -> None:
    traj = PoseWaypointTrajectory([(0.0, [1.0, 2.0, 3.0], [0.1, 0.0, 0.0])])
    assert traj.total_duration_s == 0.0
    for t_s in (-1.0, 0.0, 10.0):
        ref = traj.at(t_s)
        np.testing.assert_allclose(ref.p_W_m, [1.0, 2.0, 3.0])
        assert_rest(ref)


@pytest.mark.parametrize(
    ("waypoints", "match"),
    [
        ([], "at least one waypoint"),
        ([(0.0, [0, 0, 0], [0, 0, 0]), (0.0, [1, 0, 0], [0, 0, 0])], "strictly increasing"),
        ([(2.0, [0, 0, 0], [0, 0, 0]), (1.0, [1, 0, 0], [0, 0, 0])], "strictly increasing"),
        ([(math.nan, [0, 0, 0], [0, 0, 0])], "waypoint 0 time must be finite"),
        ([(0.0, [0, 0, 0], [0, 0, 0]), (1.0, [0, math.inf, 0], [0, 0, 0])], "waypoint 1 p_W_m"),
        ([(0.0, [0, 0], [0, 0, 0])], r"waypoint 0 p_W_m must have shape \(3,\)"),
        ([(0.0, [0, 0, 0], [0, 0, math.nan])], "waypoint 0 ypr_rad must be finite"),
        ([(0.0, [0, 0, 0])], r"waypoint 0 must be a PoseWaypoint or \(t_s, p_W_m, ypr_rad\)"),
        ([(0.0, "abc", [0, 0, 0])], "waypoint 0 p_W_m must be"),
    ],
)
def test_waypoints_reject_bad_input(waypoints: list, match: str) -> None:
    with pytest.raises(TrajectoryError, match=match):
        PoseWaypointTrajectory(waypoints)
