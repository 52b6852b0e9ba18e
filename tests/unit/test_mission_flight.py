"""Unit tests of `controller.autopilot.navigator` (the mission clock, holds) and the figures."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.autopilot.navigator import FlightPlan, TrackingAccumulator
from mission.decoding import decode
from mission.encoding import encode
from mission.figures import TrackingFigures
from mission.trajectory import HelixTrajectory


@pytest.fixture
def mission():
    helix = HelixTrajectory(p0_W_m=[1.0, 0.0, 1.5], R0_WE=np.eye(3), duration_s=10.0, hover_s=2.0)
    return decode(encode(helix))


def test_the_peak_is_taken_after_20_s_when_the_mission_gets_there() -> None:
    acc = TrackingAccumulator()
    acc.add(5.0, 0.05, 0.1)  # before the disturbance onset: in the RMS, not in the peak
    acc.add(25.0, 0.03, 0.2)
    f = acc.figures()
    assert (f.pos_peak_m, f.ori_peak_rad) == (0.03, 0.2)
    assert f.pos_rms_m == pytest.approx(math.sqrt((0.05**2 + 0.03**2) / 2))
    short = TrackingAccumulator()
    short.add(1.0, 0.02, 0.01)
    short.add(2.0, math.nan, 0.5)  # a non-finite sample is skipped
    assert short.figures() == TrackingFigures(0.02, 0.02, 0.01, 0.01)


def test_the_mission_clock_starts_holds_resumes_and_completes(mission) -> None:
    plan = FlightPlan(trajectory=None)
    assert math.isnan(plan.mission_time_s(3.0))
    # Given a mission started at sim t = 3 s
    plan.start(mission, resume=False, t_s=3.0)
    assert plan.mission_time_s(4.5) == 1.5
    np.testing.assert_array_equal(plan.trajectory.at(4.5).p_W_m, mission.trajectory.at(1.5).p_W_m)
    assert plan.record(4.5, 0.01, 0.02) is None
    # When it is held at t = 5 s, its clock stops and the reference stays at that pose
    pose = (mission.trajectory.at(2.0).p_W_m, mission.trajectory.at(2.0).R_WE)
    plan.hold(5.0, pose)
    assert plan.mission_time_s(9.0) == 2.0
    ref = plan.trajectory.at(9.0)
    np.testing.assert_allclose(ref.p_W_m, pose[0])
    assert np.all(ref.v_W_m_s == 0.0)
    assert plan.record(9.0, 1.0, 1.0) is None  # not counted while held
    # and a resume at t = 20 s continues from mission time 2 s
    plan.start(mission, resume=True, t_s=20.0)
    assert plan.mission_time_s(21.0) == 3.0
    # Then the step at the mission's end (12 s of mission time) completes it, once
    assert plan.record(20.0 + 9.99, 0.03, 0.04) is None
    figures = plan.record(20.0 + 10.0, 0.5, 0.5)
    assert figures is not None and figures.pos_peak_m == 0.03
    assert plan.record(20.0 + 10.005, 0.5, 0.5) is None


def test_the_waypoint_file_reads_as_documented(tmp_path) -> None:
    from mission.client import MissionFileError, read_waypoint_file

    path = tmp_path / "wp.csv"
    path.write_text(
        "# a comment, then the header\n"
        "t_s,x_m,y_m,z_m,yaw_deg,pitch_deg,roll_deg\n"
        "0.0,1.0,0.0,1.5,180,-2,0\n"
        "\n"
        "4.0,1.2,0.1,1.6,90,0,45\n"
    )
    traj = read_waypoint_file(path)
    assert traj.total_duration_s == 4.0
    last = traj.waypoints[-1]
    np.testing.assert_allclose(last.p_W_m, [1.2, 0.1, 1.6])
    np.testing.assert_allclose(last.ypr_rad, np.radians([90.0, 0.0, 45.0]))
    for text, why in (
        ("t,x\n1,2\n", "header must be"),
        ("t_s,x_m,y_m,z_m,yaw_deg,pitch_deg,roll_deg\n0,1,2\n", "3 values, expected 7"),
        ("t_s,x_m,y_m,z_m,yaw_deg,pitch_deg,roll_deg\n0,1,2,x,0,0,0\n", "not 7 numbers"),
        (
            "t_s,x_m,y_m,z_m,yaw_deg,pitch_deg,roll_deg\n1,0,0,1,0,0,0\n1,0,0,1,0,0,0\n",
            "increasing",
        ),
    ):
        path.write_text(text)
        with pytest.raises(MissionFileError, match=why):
            read_waypoint_file(path)
