"""Unit tests of mission/validation.py: the checks a decoded mission passes before it flies.

Limits are checked against the analytic peaks of the septic time law; reachability
on the case study's robot (Pinocchio) and on a hand-solvable kinematic model, which
shows that any `mission.validation.KinematicModel` can be injected.
"""

from __future__ import annotations

import numpy as np
import pytest

from bridge.geometry import rotation_from_ypr, ypr_from_rotation
from mission.decoding import decode
from mission.encoding import EncodingError, Kind, encode
from mission.trajectory import HelixTrajectory, PoseWaypointTrajectory
from mission.validation import (
    MissionLimits,
    MissionRejectedError,
    Reachability,
    check_limits,
    mission_validator,
    path_samples,
    start_pose_error,
    validate,
)


@pytest.fixture(scope="module")
def start_pose(robot, desc) -> tuple[np.ndarray, np.ndarray]:
    """End-effector pose of the scenario's initial configuration (hover at 2 m)."""
    return robot.end_effector_pose(desc.initial_xi())


@pytest.fixture(scope="module")
def reach(robot, desc) -> Reachability:
    return Reachability(robot, joint_limits_rad=desc.joint_limit_rad, xi_nominal=desc.initial_xi())


def scenario_helix(start_pose, **overrides) -> HelixTrajectory:
    p, R = start_pose
    return HelixTrajectory(p0_W_m=p, R0_WE=R, **overrides)


def pose_line(start_pose, dp, *, dt_s: float = 5.0, ypr1=None) -> PoseWaypointTrajectory:
    """Two waypoints: the start pose at t = 0, then the start moved by dp at dt_s."""
    p, R = start_pose
    ypr = ypr_from_rotation(R)
    return PoseWaypointTrajectory(
        [(0.0, p, ypr), (dt_s, p + np.asarray(dp), ypr if ypr1 is None else ypr1)]
    )


def rejection(mission, **kwargs) -> MissionRejectedError:
    with pytest.raises(MissionRejectedError) as info:
        validate(mission, **kwargs)
    return info.value


def test_the_papers_helix_passes_every_check(start_pose, reach) -> None:
    validate(decode(encode(scenario_helix(start_pose))), limits=MissionLimits(), reachability=reach)


def test_speed_limit_blames_the_helix_duration_and_says_by_how_much(start_pose) -> None:
    # 3.25 hypot(2 pi, pi/3) = 20.70 m of path in 10 s: peak speed 35/16 * 20.70 / 10 = 4.53 m/s.
    err = rejection(
        decode(encode(scenario_helix(start_pose, duration_s=10.0))), limits=MissionLimits()
    )
    assert (err.seq, err.field) == (2, "param2")
    assert "speed 4.53 m/s" in str(err) and "exceeds 1.5 m/s" in str(err)


def test_speed_peak_of_a_waypoint_segment_is_the_analytic_one(start_pose) -> None:
    # Peak speed 35/16 * d / T of the septic law: 1 m in 1.5 s gives 1.458 m/s (passes),
    # in 1.45 s 1.509 m/s (fails) against a 1.5 m/s bound.
    limits = MissionLimits(max_acceleration_m_s2=10.0)
    check_limits(decode(encode(pose_line(start_pose, [1.0, 0, 0], dt_s=1.5))), limits)
    err = rejection(decode(encode(pose_line(start_pose, [1.0, 0, 0], dt_s=1.45))), limits=limits)
    assert (err.seq, err.field) == (2, "param1") and "speed 1.51 m/s" in str(err)


def test_acceleration_peak_of_a_waypoint_segment_is_the_analytic_one(start_pose) -> None:
    # Peak |a| = 420 / (25 sqrt 5) d / T^2 = 7.513 d / T^2: 0.4 m in 1 s gives 3.005 m/s^2.
    err = rejection(
        decode(encode(pose_line(start_pose, [0, 0.4, 0], dt_s=1.0))), limits=MissionLimits()
    )
    assert (err.seq, err.field) == (2, "param1")
    assert "acceleration 3.01 m/s^2" in str(err)


def test_angular_rate_limit(start_pose) -> None:
    ypr1 = ypr_from_rotation(start_pose[1]) + np.array([2.0, 0.0, 0.0])
    err = rejection(
        decode(encode(pose_line(start_pose, [0, 0, 0], dt_s=2.0, ypr1=ypr1))),
        limits=MissionLimits(),
    )
    assert (err.seq, err.field) == (2, "param1") and "angular rate 2.19 rad/s" in str(err)


def test_duration_limit() -> None:
    traj = PoseWaypointTrajectory([(0.0, [0, 0, 2], [0, 0, 0]), (1000.0, [0, 0, 2], [0, 0, 0])])
    err = rejection(decode(encode(traj)), limits=MissionLimits(max_duration_s=900.0))
    assert (err.seq, err.field) == (2, "param1") and "lasts 1000.0 s" in str(err)


def test_workspace_names_the_axis(start_pose) -> None:
    err = rejection(
        decode(encode(pose_line(start_pose, [0, 0, -1.5], dt_s=8.0))), limits=MissionLimits()
    )
    assert (err.seq, err.field) == (2, "z") and "z outside [0.05, 30.0] m" in str(err)


def test_unreachable_below_the_minimum_vehicle_altitude(robot, desc, start_pose) -> None:
    # The arm reaches about 0.58 m below the vehicle: with the vehicle held at >= 1.2 m
    # an end-effector at 0.3 m is out of reach.
    high = Reachability(
        robot,
        joint_limits_rad=desc.joint_limit_rad,
        xi_nominal=desc.initial_xi(),
        min_vehicle_altitude_m=1.2,
    )
    p, _ = start_pose
    err = rejection(
        decode(encode(pose_line(start_pose, [0, 0, 0.3 - p[2]], dt_s=8.0))),
        limits=MissionLimits(),
        reachability=high,
    )
    assert err.seq == 2 and err.field is None
    assert "not reachable" in str(err) and "minimum altitude 1.2 m" in str(err)


def test_unreachable_orientation_with_narrow_joint_limits(robot, desc, start_pose) -> None:
    # Joints held within +-0.9 rad of 0: the end-effector cannot turn to point up.
    narrow = Reachability(
        robot,
        joint_limits_rad=np.tile([-0.9, 0.9], (6, 1)),
        xi_nominal=desc.initial_xi(),
    )
    ypr = ypr_from_rotation(start_pose[1])
    up = pose_line(start_pose, [0, 0, 0], dt_s=10.0, ypr1=ypr * [1.0, 1.0, 0.0])
    err = rejection(decode(encode(up)), limits=MissionLimits(), reachability=narrow)
    assert err.seq == 2 and "joint" in str(err) and "at" in str(err)
    # The same pose with the robot's real limits is reachable.
    validate(
        decode(encode(up)),
        limits=MissionLimits(),
        reachability=Reachability(
            robot, joint_limits_rad=desc.joint_limit_rad, xi_nominal=desc.initial_xi()
        ),
    )


def test_solve_converges_to_the_pose_of_a_known_configuration(robot, desc, reach) -> None:
    # Given the pose of a configuration in hover, the CLIK finds a configuration with it.
    xi = desc.initial_xi()
    xi[[0, 1, 2, 3]] = [0.3, -0.2, 2.5, 0.4]
    xi[6:] += [0.2, -0.1, 0.3, 0.2, -0.2, 0.1]
    p, R = robot.end_effector_pose(xi)
    res = reach.solve(p, R, desc.initial_xi(), max_iterations=200)
    assert res.converged and res.position_error_m < 1e-3 and res.orientation_error_rad < 2e-3
    p2, _ = robot.end_effector_pose(res.xi)
    assert np.abs(p2 - p).max() < 1e-3 and res.xi[4:6].tolist() == [0.0, 0.0]


def test_path_samples_are_dense_enough(start_pose) -> None:
    mission = decode(encode(scenario_helix(start_pose)))
    samples = path_samples(mission, step_m=0.1, step_rad=0.1)
    points = np.array([mission.trajectory.at(t).p_W_m for t, _ in samples])
    assert np.linalg.norm(np.diff(points, axis=0), axis=1).max() <= 0.1 + 1e-9
    assert samples[-1][0] == mission.trajectory.motion_end_s


def test_validator_decodes_then_validates(start_pose) -> None:
    validator = mission_validator(limits=MissionLimits())
    assert validator(encode(scenario_helix(start_pose))).kind is Kind.HELIX
    with pytest.raises(EncodingError):
        validator(encode(scenario_helix(start_pose))[:3])
    with pytest.raises(MissionRejectedError):
        validator(encode(scenario_helix(start_pose, duration_s=5.0)))


def test_start_pose_error(start_pose) -> None:
    mission = decode(encode(scenario_helix(start_pose)))
    p, R = start_pose
    d, a = start_pose_error(
        mission, p + np.array([0.0, 0.03, 0.04]), R @ rotation_from_ypr([0.1, 0, 0])
    )
    assert d == pytest.approx(0.05, abs=1e-4) and a == pytest.approx(0.1, abs=1e-6)


# ------------------------------------------------- an injected kinematic model


class GantryTerms:
    def __init__(self, p_e: np.ndarray, R_e: np.ndarray, J: np.ndarray) -> None:
        self.p_e, self.R_e, self.J = p_e, R_e, J


class GantryModel:
    """A `KinematicModel` solvable by hand: p_e = p_b + q[0:3], R_e = Rz(psi + q[3]).

    Joints 1-3 are a Cartesian gantry under the vehicle, joint 4 turns the tool about
    z, joints 5-6 move nothing. J is constant: dp_e = dp_b + dq[0:3] and
    omega_e = (0, 0, dpsi + dq[3]).
    """

    J = np.zeros((6, 12))
    J[0:3, 0:3] = np.eye(3)
    J[0:3, 6:9] = np.eye(3)
    J[5, [3, 9]] = 1.0

    def end_effector_pose(self, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return xi[0:3] + xi[6:9], rotation_from_ypr([xi[3] + xi[9], 0.0, 0.0])

    def terms(self, xi, xi_dot, *, with_coriolis: bool = True) -> GantryTerms:
        return GantryTerms(*self.end_effector_pose(xi), self.J.copy())


def gantry_reach(**kwargs) -> Reachability:
    limits = np.array([[-0.5, 0.5]] * 3 + [[-1.0, 1.0]] * 3)
    xi_nominal = np.zeros(12)
    xi_nominal[2] = 2.0
    return Reachability(GantryModel(), joint_limits_rad=limits, xi_nominal=xi_nominal, **kwargs)


def test_an_injected_model_reaches_a_pose_with_the_vehicle_and_the_joints() -> None:
    reach = gantry_reach()
    p_d, R_d = np.array([1.0, -2.0, 1.5]), rotation_from_ypr([0.7, 0.0, 0.0])
    res = reach.solve(p_d, R_d, reach.xi_nominal, max_iterations=200)
    assert res.converged and res.active == ()
    p, R = GantryModel().end_effector_pose(res.xi)
    assert np.abs(p - p_d).max() < 1e-3 and np.abs(R - R_d).max() < 2e-3
    # The vehicle stays level; joints 5-6 (zero columns, nominal 0) are never moved.
    assert res.xi[4:6].tolist() == [0.0, 0.0] and res.xi[10:].tolist() == [0.0, 0.0]
    # The damped pseudo-inverse splits each step between the vehicle and the joints.
    assert 0.0 < abs(res.xi[3]) < 0.7 and 0.0 < abs(res.xi[9]) < 0.7


def test_an_injected_model_bounded_below_says_by_how_much_and_why() -> None:
    # Vehicle at >= 1 m and joint 3 at >= -0.5 + 0.05 rad (margin): the tool gets no lower
    # than z = 1.0 - 0.45 = 0.55 m, 0.35 m above a target at 0.2 m.
    reach = gantry_reach(min_vehicle_altitude_m=1.0)
    res = reach.solve(np.array([0.0, 0.0, 0.2]), np.eye(3), reach.xi_nominal, max_iterations=200)
    assert not res.converged
    assert res.position_error_m == pytest.approx(0.35, abs=1e-9)
    assert res.xi[2] == 1.0 and res.xi[8] == pytest.approx(-0.45)
    assert res.active == ("joint 3 at -0.45 rad", "vehicle at its minimum altitude 1.0 m")
