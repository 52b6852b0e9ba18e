"""Unit tests of mission/encoding.py and decoding.py: trajectories <-> MAV_CMD user-range items.

Round trips are checked bit for bit on the items (encode(decode(items)) == items)
and to the documented wire precision on the trajectories (0.1 mm on x/y, float32
elsewhere); each way an item list can break the encoding is checked for the item
and the field the error names, since the vehicle's MISSION_ACK result is chosen
from them.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from bridge.geometry import rotation_from_ypr, ypr_from_rotation
from bridge.mission_items import MissionItem
from mission.client import from_mavsdk, to_mavsdk
from mission.decoding import decode, quantise
from mission.encoding import (
    MAV_FRAME_LOCAL_ENU,
    MAV_FRAME_MISSION,
    Command,
    EncodingError,
    Kind,
    encode,
)
from mission.trajectory import HelixTrajectory, PoseWaypointTrajectory

P0_W_M = np.array([0.2386834, 0.0, 1.5324361])
#: The start orientation of the paper's scenario: yaw and roll at +-pi (gripper down).
YPR0_RAD = np.array([math.pi, -0.0292036732, -math.pi])


def make_helix(**overrides: float) -> HelixTrajectory:
    return HelixTrajectory(p0_W_m=P0_W_M, R0_WE=rotation_from_ypr(YPR0_RAD), **overrides)


def make_waypoints(n: int = 4) -> PoseWaypointTrajectory:
    rng = np.random.default_rng(5)
    return PoseWaypointTrajectory(
        [(0.7 * k + 0.1, rng.uniform(-3.0, 3.0, 3), rng.uniform(-4.0, 4.0, 3)) for k in range(n)]
    )


def assert_items_identical(a: tuple[MissionItem, ...], b: tuple[MissionItem, ...]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x.same_as(y), f"{x} != {y}"


# ---------------------------------------------------------------------- layout


def test_helix_items_follow_the_documented_layout() -> None:
    items = encode(make_helix(t_start_s=2.0, hover_s=4.0, turns=2.5, radius_m=0.8))
    assert [it.command for it in items] == [31014, 31005, 31010, 31011, 31012]
    assert [it.frame for it in items] == [2, 4, 2, 2, 2]
    assert [it.seq for it in items] == [0, 1, 2, 3, 4]
    assert [it.current for it in items] == [1, 0, 0, 0, 0]
    assert all(it.autocontinue == 1 and it.mission_type == 0 for it in items)
    head, geo, timing, att0, datt = items
    assert (head.param1, head.param2) == (1.0, float(Kind.HELIX))
    # Centre 0.8 m in +x of the start point (start angle pi), at the start height.
    assert geo.x == round((P0_W_M[0] + 0.8) * 1e4) and geo.y == 0
    assert geo.z == pytest.approx(P0_W_M[2], abs=1e-6)
    assert (geo.param1, geo.param3) == (pytest.approx(0.8), 2.5)
    assert geo.param2 == pytest.approx(math.pi / 3, rel=1e-7)
    assert (timing.param1, timing.param2, timing.param3) == (2.0, 55.0, 4.0)
    assert datt.param1 == pytest.approx(math.pi / 4, rel=1e-7) and datt.param2 == 0.0
    # Start angles at +-pi are rounded towards zero: they stay inside [-pi, pi].
    assert -math.pi <= att0.param1 <= math.pi and -math.pi <= att0.param3 <= math.pi
    assert att0.param1 == pytest.approx(math.pi, abs=3e-7)


def test_waypoint_items_carry_time_pose_and_scaled_position() -> None:
    traj = make_waypoints(3)
    items = encode(traj)
    assert items[0].command == Command.EE_MISSION and items[0].param2 == Kind.POSE_WAYPOINTS
    for it, wp in zip(items[1:], traj.waypoints, strict=True):
        assert (it.command, it.frame) == (Command.EE_POSE, MAV_FRAME_LOCAL_ENU)
        assert it.param1 == pytest.approx(wp.t_s, rel=1e-7)
        assert [it.param2, it.param3, it.param4] == pytest.approx(wp.ypr_rad, rel=1e-7)
        assert (it.x, it.y) == (round(wp.p_W_m[0] * 1e4), round(wp.p_W_m[1] * 1e4))
        assert it.z == pytest.approx(wp.p_W_m[2], rel=1e-7)


# ------------------------------------------------------------------ round trips


@pytest.mark.parametrize(
    "overrides",
    [
        {},
        {"t_start_s": 1.5, "hover_s": 0.0, "turns": 0.0},
        {"start_angle_rad": -0.7, "yaw_change_rad": -2.0, "roll_change_rad": 0.0},
        {"rise_per_turn_m": -0.4, "radius_m": 2.5e-3, "duration_s": 1234.5678},
    ],
)
def test_helix_round_trip_is_exact_on_items_and_within_wire_precision(overrides) -> None:
    h = make_helix(**overrides)
    items = encode(h)
    mission = decode(items)
    assert_items_identical(encode(mission.trajectory), items)
    q = mission.trajectory
    assert isinstance(q, HelixTrajectory)
    assert np.abs(q.center_W_m - h.center_W_m)[:2].max() <= 0.5e-4 + 1e-12  # 0.1 mm grid
    assert q.center_W_m[2] == pytest.approx(h.center_W_m[2], rel=6e-8)
    for name in ("radius_m", "rise_per_turn_m", "turns", "duration_s", "hover_s", "t_start_s"):
        assert getattr(q, name) == pytest.approx(getattr(h, name), rel=6e-8, abs=1e-12)
    assert np.abs(ypr_from_rotation(q.R0_WE) - ypr_from_rotation(h.R0_WE)).max() < 3e-7
    # The path itself moves by no more than the quantisation (radius-scaled angle error).
    for t in (0.0, 17.3, 40.0, 70.0):
        assert np.abs(q.at(t).p_W_m - h.at(t).p_W_m).max() < 1e-4


def test_waypoint_round_trip_is_exact_on_items() -> None:
    traj = make_waypoints(50)
    items = encode(traj)
    mission = decode(items)
    assert_items_identical(encode(mission.trajectory), items)
    for a, b in zip(mission.trajectory.waypoints, traj.waypoints, strict=True):
        assert np.abs(a.p_W_m[:2] - b.p_W_m[:2]).max() <= 0.5e-4 + 1e-12
        assert a.p_W_m[2] == pytest.approx(b.p_W_m[2], rel=6e-8)
        assert a.ypr_rad == pytest.approx(b.ypr_rad, rel=6e-8)


def test_quantise_is_idempotent() -> None:
    q = quantise(make_helix())
    assert_items_identical(encode(quantise(q)), encode(q))


def test_items_survive_the_mavsdk_item_type_unchanged() -> None:
    items = encode(make_helix())
    assert_items_identical(from_mavsdk(to_mavsdk(items)), items)


# ---------------------------------------------------------------------- progress


def test_helix_items_are_reached_at_quarters_of_the_total_duration() -> None:
    mission = decode(encode(make_helix(t_start_s=4.0)))  # 4 + 55 + 5 = 64 s
    assert mission.reached_at_s == (0.0, 16.0, 32.0, 48.0, 64.0)
    assert [mission.reached_count(t) for t in (-1.0, 0.0, 15.9, 16.0, 63.9, 64.0)] == [
        0,
        1,
        1,
        2,
        4,
        5,
    ]
    assert mission.duration_s == 64.0 and mission.kind is Kind.HELIX


def test_waypoint_items_are_reached_at_their_times() -> None:
    mission = decode(encode(make_waypoints(3)))  # times 0.1, 0.8, 1.5 s
    assert mission.reached_count(0.0) == 1
    assert mission.reached_count(0.5) == 2
    assert mission.reached_count(1.5 + 1e-6) == 4 == len(mission.items)


# ---------------------------------------------------------------------- rejects


def _replace(items, k: int, **changes):
    out = list(items)
    out[k] = dataclasses.replace(out[k], **changes)
    return tuple(out)


HELIX_ITEMS = encode(make_helix())
WP_ITEMS = encode(make_waypoints(3))


@pytest.mark.parametrize(
    ("items", "seq", "field"),
    [
        ((), None, "count"),
        (HELIX_ITEMS[:4], None, "count"),
        (WP_ITEMS[:1], None, "count"),
        (_replace(HELIX_ITEMS, 2, seq=7), 2, "sequence"),
        (_replace(HELIX_ITEMS, 0, command=16), 0, "command"),
        (_replace(HELIX_ITEMS, 2, command=Command.EE_HELIX), 2, "command"),
        (_replace(WP_ITEMS, 2, command=16), 2, "command"),
        (_replace(HELIX_ITEMS, 1, frame=MAV_FRAME_MISSION), 1, "frame"),
        (_replace(WP_ITEMS, 1, frame=1), 1, "frame"),  # LOCAL_NED: not our axes
        (_replace(HELIX_ITEMS, 3, mission_type=1), 3, "mission_type"),
        (_replace(HELIX_ITEMS, 0, param1=2.0), 0, "param1"),
        (_replace(HELIX_ITEMS, 0, param2=3.0), 0, "param2"),
        (_replace(HELIX_ITEMS, 0, z=1.0), 0, "z"),
        (_replace(HELIX_ITEMS, 1, param1=0.0), 1, "param1"),
        (_replace(HELIX_ITEMS, 1, param1=math.nan), 1, "param1"),
        (_replace(HELIX_ITEMS, 1, param3=-1.0), 1, "param3"),
        (_replace(HELIX_ITEMS, 1, z=math.inf), 1, "z"),
        (_replace(HELIX_ITEMS, 1, param2=0.1), 1, "param2"),  # not a float32 value
        (_replace(HELIX_ITEMS, 2, param2=0.0), 2, "param2"),
        (_replace(HELIX_ITEMS, 2, param3=-5.0), 2, "param3"),
        (_replace(HELIX_ITEMS, 2, x=3), 2, "x"),
        (_replace(HELIX_ITEMS, 3, param1=4.0), 3, "param1"),
        (_replace(HELIX_ITEMS, 3, param2=1.5707964), 3, "param2"),
        (_replace(HELIX_ITEMS, 4, param2=0.5), 4, "param2"),
        (_replace(HELIX_ITEMS, 4, param3=math.nan), 4, "param3"),
        (_replace(WP_ITEMS, 2, param1=WP_ITEMS[1].param1), 2, "param1"),
        (_replace(WP_ITEMS, 1, param1=-1.0), 1, "param1"),
        (_replace(WP_ITEMS, 3, param4=math.nan), 3, "param4"),
        (_replace(WP_ITEMS, 3, y=2**31), 3, "y"),
    ],
)
def test_decode_names_the_offending_item_and_field(items, seq, field) -> None:
    with pytest.raises(EncodingError) as info:
        decode(items)
    assert (info.value.seq, info.value.field) == (seq, field), str(info.value)


def test_encode_refuses_values_that_do_not_fit_the_wire_types() -> None:
    far = PoseWaypointTrajectory([(0.0, [3.0e5, 0.0, 1.0], [0.0, 0.0, 0.0])])
    with pytest.raises(EncodingError, match="int32 range") as info:
        encode(far)
    assert (info.value.seq, info.value.field) == (1, "x")
    huge = PoseWaypointTrajectory([(0.0, [0.0, 0.0, 1e39], [0.0, 0.0, 0.0])])
    with pytest.raises(EncodingError, match="overflows float32"):
        encode(huge)
