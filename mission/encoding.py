"""End-effector trajectories -> MAVLink mission items (encoding version 1): the format.

This module defines the format (below), its item and mission types and the encoder;
`mission.decoding` is its inverse, checking every field.

A mission is a list of MISSION_ITEM_INT items (``mission_type`` 0, MISSION) in the
MAV_CMD user range, so that any MAVLink mission client (MAVSDK's ``MissionRaw``,
QGroundControl, MAVProxy) can upload, store and download it unchanged; only this
vehicle gives them a meaning. Item 0 is a header; the items after it describe one
trajectory of :mod:`mission.trajectory`, either the paper's helix or timed pose
waypoints. Positions are in the project's world frame W, which is ENU (x East,
y North, z Up), so items that carry one use ``MAV_FRAME_LOCAL_ENU`` and need no
axis change; the others use ``MAV_FRAME_MISSION``. Times are mission time: seconds
since the mission was started (mode AUTO.MISSION entered).

======  =======================  =====  =========================================
cmd     name (MAV_CMD alias)     frame  fields
======  =======================  =====  =========================================
31014   EE_MISSION (USER_5)      2      p1 encoding version (1), p2 kind (1 helix,
                                        2 pose waypoints); p3, p4, x, y, z = 0
31005   EE_HELIX                 4      x, y = helix centre East, North [m * 1e4],
        (SPATIAL_USER_1)                z = centre Up [m] (at the start height),
                                        p1 radius [m] > 0, p2 rise per turn [m],
                                        p3 turns >= 0, p4 start angle [rad] of the
                                        start point about the axis (from +x, CCW)
31010   EE_HELIX_TIMING          2      p1 start delay [s] >= 0, p2 motion duration
        (USER_1)                        [s] > 0, p3 final hover [s] >= 0; p4, x, y,
                                        z = 0
31011   EE_ATTITUDE_START        2      p1, p2, p3 ZYX yaw, pitch, roll [rad] of the
        (USER_2)                        start orientation (yaw, roll in [-pi, pi],
                                        |pitch| < pi/2); p4, x, y, z = 0
31012   EE_ATTITUDE_CHANGE       2      p1 yaw change, p2 pitch change (must be 0),
        (USER_3)                        p3 roll change [rad] over the motion;
                                        p4, x, y, z = 0
31000   EE_POSE                  4      p1 time [s] >= 0, strictly increasing,
        (WAYPOINT_USER_1)               p2, p3, p4 ZYX yaw, pitch, roll [rad] (as
                                        interpolated: not wrapped), x, y East, North
                                        [m * 1e4], z Up [m]
======  =======================  =====  =========================================

A helix mission is exactly [EE_MISSION, EE_HELIX, EE_HELIX_TIMING,
EE_ATTITUDE_START, EE_ATTITUDE_CHANGE] (5 items); a waypoint mission is EE_MISSION
followed by one EE_POSE per waypoint (N + 1 items). Item 0 has ``current = 1``,
every item ``autocontinue = 1``. Reserved fields must be 0: a decoder that
accepted junk there could not promise that decode -> encode gives the items back.

Precision. The wire types are fixed: p1-p4 and z are float32, x and y int32.
The encoder rounds every value to its wire type once (x, y to 0.1 mm, the MAVLink
convention for local frames, +-214 km of range; z and the params to float32:
relative error <= 6e-8, i.e. < 1 um at 10 m, <= 61 us for times below 1024 s and
<= 2.4e-7 rad for angles up to pi). Angles that would round beyond +-pi (pitch
beyond +-pi/2) are rounded towards zero instead, so the decoded start orientation
stays inside the principal range. ``decode(encode(t))`` is therefore the
trajectory the vehicle flies (`mission.decoding.quantise` gives it to a client), and
``encode(decode(items)) == items`` holds bit for bit for every valid item list.

Progress. Each item is *reached* at a mission time (:attr:`EndEffectorMission.
reached_at_s`): the header at 0, a pose waypoint at its time, and the four helix
items at 1/4, 2/4, 3/4 and 4/4 of the helix's total duration (start delay +
motion + hover), so that MISSION_CURRENT / MISSION_ITEM_REACHED give a coarse
progress bar and the last item is reached when the trajectory is complete.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from bridge.geometry import ypr_from_rotation
from bridge.mission_items import MissionItem, MissionRefusedError
from mission.trajectory import HelixTrajectory, PoseWaypointTrajectory

ENCODING_VERSION = 1
MAV_FRAME_MISSION = 2
MAV_FRAME_LOCAL_ENU = 4
#: x, y of MISSION_ITEM_INT in local frames are metres * 1e4 (common.xml).
POSITION_SCALE = 10_000.0
INT32_RANGE = (-(2**31), 2**31 - 1)


class Command(IntEnum):
    """The MAV_CMD user-range ids of encoding version 1."""

    EE_POSE = 31000  # MAV_CMD_WAYPOINT_USER_1
    EE_HELIX = 31005  # MAV_CMD_SPATIAL_USER_1
    EE_HELIX_TIMING = 31010  # MAV_CMD_USER_1
    EE_ATTITUDE_START = 31011  # MAV_CMD_USER_2
    EE_ATTITUDE_CHANGE = 31012  # MAV_CMD_USER_3
    EE_MISSION = 31014  # MAV_CMD_USER_5


class Kind(IntEnum):
    """Header p2: which trajectory the mission describes."""

    HELIX = 1
    POSE_WAYPOINTS = 2


#: The commands of a helix mission's items, in order.
HELIX_LAYOUT = (
    Command.EE_MISSION,
    Command.EE_HELIX,
    Command.EE_HELIX_TIMING,
    Command.EE_ATTITUDE_START,
    Command.EE_ATTITUDE_CHANGE,
)
#: Largest |start pitch| [rad]: the float32 just below pi/2 (ZYX angles stay principal).
PITCH_LIMIT_RAD = float(np.nextafter(np.float32(math.pi / 2), np.float32(0.0)))


class EncodingError(MissionRefusedError):
    """An item list is not a valid mission of this encoding, or a value does not fit.

    Attributes
    ----------
    seq : index of the offending item, or None for the list as a whole.
    field : ``"count"``, ``"sequence"``, ``"command"``, ``"frame"``, ``"mission_type"``,
        ``"param1"`` .. ``"param4"``, ``"x"``, ``"y"`` or ``"z"`` (the MISSION_ACK result
        the vehicle answers with is chosen from it).
    """

    def __init__(self, message: str, *, seq: int | None, field: str) -> None:
        super().__init__(message, seq=seq, field=field)


@dataclass(frozen=True, eq=False)
class EndEffectorMission:
    """A decoded mission: the trajectory it flies, its items and when each is reached.

    Attributes
    ----------
    trajectory : :class:`HelixTrajectory` or :class:`PoseWaypointTrajectory`, times
        in mission time [s].
    items : the items it was decoded from (what the vehicle stores and serves).
    reached_at_s : (len(items),) mission time [s] at which each item counts as
        reached, non-decreasing; the last one is the end of the trajectory.
    """

    trajectory: HelixTrajectory | PoseWaypointTrajectory
    items: tuple[MissionItem, ...]
    reached_at_s: tuple[float, ...]

    @property
    def kind(self) -> Kind:
        """Helix or pose waypoints."""
        return Kind.HELIX if isinstance(self.trajectory, HelixTrajectory) else Kind.POSE_WAYPOINTS

    @property
    def duration_s(self) -> float:
        """Mission time [s] at which the last item is reached (the mission is complete)."""
        return self.reached_at_s[-1]

    def reached_count(self, t_s: float) -> int:
        """Number of items reached at mission time ``t_s`` [s]: MISSION_CURRENT's seq.

        ``len(items)`` means the mission is complete (MAVSDK's convention:
        progress ``current == total``).
        """
        return int(np.searchsorted(np.asarray(self.reached_at_s), t_s, side="right"))


# ------------------------------------------------------------------- wire types


def _f32(name: str, value: float, *, seq: int) -> float:
    """``value`` rounded to float32 (round to nearest), or EncodingError if it overflows."""
    with np.errstate(over="ignore"):
        v = float(np.float32(value))
    if math.isfinite(value) and not math.isfinite(v):
        raise EncodingError(f"item {seq}: {name} = {value} overflows float32", seq=seq, field=name)
    return v


def _f32_angle(name: str, value: float, *, seq: int, limit: float) -> float:
    """float32 of an angle in [-limit, limit], rounded towards zero where nearest would exceed it."""
    v = _f32(name, value, seq=seq)
    if abs(v) > limit and abs(value) <= limit + 1e-12:
        v = math.copysign(float(np.nextafter(np.float32(abs(v)), np.float32(0.0))), value)
    return v


def _i32_position(name: str, value_m: float, *, seq: int) -> int:
    """Metres -> int32 of 0.1 mm (common.xml local-frame x, y), or EncodingError."""
    scaled = round(value_m * POSITION_SCALE)
    if not INT32_RANGE[0] <= scaled <= INT32_RANGE[1]:
        raise EncodingError(
            f"item {seq}: {name} = {value_m} m is outside the int32 range of 0.1 mm",
            seq=seq,
            field=name,
        )
    return int(scaled)


def metres(x: int) -> float:
    """int32 of 0.1 mm -> metres (correctly rounded division, inverse of ``_i32_position``)."""
    return x / POSITION_SCALE


# ---------------------------------------------------------------------- encode


def encode(trajectory: HelixTrajectory | PoseWaypointTrajectory) -> tuple[MissionItem, ...]:
    """Mission items of a helix or pose-waypoint trajectory (see the module docstring).

    Parameters
    ----------
    trajectory : the trajectory in mission time [s].

    Returns
    -------
    The items, ``seq`` 0..n-1, item 0 ``current = 1``.

    Raises
    ------
    EncodingError
        If a value does not fit its wire type (float32 overflow, position beyond
        +-214 km) or the trajectory type has no encoding.
    """
    if isinstance(trajectory, HelixTrajectory):
        return _encode_helix(trajectory)
    if isinstance(trajectory, PoseWaypointTrajectory):
        return _encode_waypoints(trajectory)
    raise EncodingError(
        f"no mission encoding for {type(trajectory).__name__}", seq=None, field="command"
    )


def _header(kind: Kind) -> MissionItem:
    return MissionItem(
        seq=0,
        command=Command.EE_MISSION,
        frame=MAV_FRAME_MISSION,
        param1=float(ENCODING_VERSION),
        param2=float(kind),
        current=1,
    )


def _encode_helix(h: HelixTrajectory) -> tuple[MissionItem, ...]:
    c = h.center_W_m
    ypr0 = ypr_from_rotation(h.R0_WE)
    return (
        _header(Kind.HELIX),
        MissionItem(
            seq=1,
            command=Command.EE_HELIX,
            frame=MAV_FRAME_LOCAL_ENU,
            param1=_f32("param1", h.radius_m, seq=1),
            param2=_f32("param2", h.rise_per_turn_m, seq=1),
            param3=_f32("param3", h.turns, seq=1),
            param4=_f32("param4", h.start_angle_rad, seq=1),
            x=_i32_position("x", c[0], seq=1),
            y=_i32_position("y", c[1], seq=1),
            z=_f32("z", c[2], seq=1),
        ),
        MissionItem(
            seq=2,
            command=Command.EE_HELIX_TIMING,
            frame=MAV_FRAME_MISSION,
            param1=_f32("param1", h.t_start_s, seq=2),
            param2=_f32("param2", h.duration_s, seq=2),
            param3=_f32("param3", h.hover_s, seq=2),
        ),
        MissionItem(
            seq=3,
            command=Command.EE_ATTITUDE_START,
            frame=MAV_FRAME_MISSION,
            param1=_f32_angle("param1", ypr0[0], seq=3, limit=math.pi),
            param2=_f32_angle("param2", ypr0[1], seq=3, limit=PITCH_LIMIT_RAD),
            param3=_f32_angle("param3", ypr0[2], seq=3, limit=math.pi),
        ),
        MissionItem(
            seq=4,
            command=Command.EE_ATTITUDE_CHANGE,
            frame=MAV_FRAME_MISSION,
            param1=_f32("param1", h.yaw_change_rad, seq=4),
            param3=_f32("param3", h.roll_change_rad, seq=4),
        ),
    )


def _encode_waypoints(w: PoseWaypointTrajectory) -> tuple[MissionItem, ...]:
    items = [_header(Kind.POSE_WAYPOINTS)]
    for k, wp in enumerate(w.waypoints, start=1):
        items.append(
            MissionItem(
                seq=k,
                command=Command.EE_POSE,
                frame=MAV_FRAME_LOCAL_ENU,
                param1=_f32("param1", wp.t_s, seq=k),
                param2=_f32("param2", wp.ypr_rad[0], seq=k),
                param3=_f32("param3", wp.ypr_rad[1], seq=k),
                param4=_f32("param4", wp.ypr_rad[2], seq=k),
                x=_i32_position("x", wp.p_W_m[0], seq=k),
                y=_i32_position("y", wp.p_W_m[1], seq=k),
                z=_f32("z", wp.p_W_m[2], seq=k),
            )
        )
    return tuple(items)
