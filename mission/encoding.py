"""End-effector trajectories <-> MAVLink mission items (encoding version 1).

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
trajectory the vehicle flies (:func:`quantise` gives it to a client), and
``encode(decode(items)) == items`` holds bit for bit for every valid item list.

Progress. Each item is *reached* at a mission time (:attr:`EndEffectorMission.
reached_at_s`): the header at 0, a pose waypoint at its time, and the four helix
items at 1/4, 2/4, 3/4 and 4/4 of the helix's total duration (start delay +
motion + hover), so that MISSION_CURRENT / MISSION_ITEM_REACHED give a coarse
progress bar and the last item is reached when the trajectory is complete.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np

from bridge.geometry import rotation_from_ypr, ypr_from_rotation
from bridge.mission_items import MISSION_TYPE_MISSION, MissionItem, MissionRefusedError
from mission.trajectory import (
    HelixTrajectory,
    PoseWaypoint,
    PoseWaypointTrajectory,
    TrajectoryError,
)

ENCODING_VERSION = 1
MAV_FRAME_MISSION = 2
MAV_FRAME_LOCAL_ENU = 4
#: x, y of MISSION_ITEM_INT in local frames are metres * 1e4 (common.xml).
POSITION_SCALE = 10_000.0
_INT32 = (-(2**31), 2**31 - 1)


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


_HELIX_LAYOUT = (
    Command.EE_MISSION,
    Command.EE_HELIX,
    Command.EE_HELIX_TIMING,
    Command.EE_ATTITUDE_START,
    Command.EE_ATTITUDE_CHANGE,
)
_HALF_PI_F32 = float(np.nextafter(np.float32(math.pi / 2), np.float32(0.0)))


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
    if not _INT32[0] <= scaled <= _INT32[1]:
        raise EncodingError(
            f"item {seq}: {name} = {value_m} m is outside the int32 range of 0.1 mm",
            seq=seq,
            field=name,
        )
    return int(scaled)


def _metres(x: int) -> float:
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
            param2=_f32_angle("param2", ypr0[1], seq=3, limit=_HALF_PI_F32),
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


# ---------------------------------------------------------------------- decode


def decode(items: Sequence[MissionItem]) -> EndEffectorMission:
    """The trajectory an item list describes, checked field by field.

    Parameters
    ----------
    items : mission items in upload order.

    Returns
    -------
    The decoded mission (trajectory, items, reach times).

    Raises
    ------
    EncodingError
        On the first item or field that breaks the encoding, naming both.
    """
    items = tuple(items)
    if not items:
        raise EncodingError("the mission is empty", seq=None, field="count")
    for k, it in enumerate(items):
        if it.seq != k:
            raise EncodingError(f"item {k} carries seq {it.seq}", seq=k, field="sequence")
        _expect_wire_types(it)
        if it.mission_type != MISSION_TYPE_MISSION:
            raise EncodingError(
                f"item {k} has mission_type {it.mission_type}, not 0 (MISSION)",
                seq=k,
                field="mission_type",
            )
    head = items[0]
    _expect_command(head, Command.EE_MISSION)
    _expect_frame(head, MAV_FRAME_MISSION)
    if head.param1 != ENCODING_VERSION:
        raise EncodingError(
            f"item 0: encoding version {head.param1} is not supported (only {ENCODING_VERSION})",
            seq=0,
            field="param1",
        )
    _expect_zero(head, ("param3", "param4", "x", "y", "z"))
    if head.param2 == Kind.HELIX:
        return _decode_helix(items)
    if head.param2 == Kind.POSE_WAYPOINTS:
        return _decode_waypoints(items)
    raise EncodingError(
        f"item 0: mission kind {head.param2} is neither 1 (helix) nor 2 (pose waypoints)",
        seq=0,
        field="param2",
    )


def quantise(
    trajectory: HelixTrajectory | PoseWaypointTrajectory,
) -> HelixTrajectory | PoseWaypointTrajectory:
    """The trajectory as the vehicle will fly it: ``decode(encode(trajectory)).trajectory``."""
    return decode(encode(trajectory)).trajectory


def _decode_helix(items: tuple[MissionItem, ...]) -> EndEffectorMission:
    if len(items) != len(_HELIX_LAYOUT):
        raise EncodingError(
            f"a helix mission has {len(_HELIX_LAYOUT)} items, got {len(items)}",
            seq=None,
            field="count",
        )
    for it, command in zip(items, _HELIX_LAYOUT, strict=True):
        _expect_command(it, command)
    geo, timing, att0, datt = items[1:]
    _expect_frame(geo, MAV_FRAME_LOCAL_ENU)
    for it in (timing, att0, datt):
        _expect_frame(it, MAV_FRAME_MISSION)
    _expect_finite(geo, ("param1", "param2", "param3", "param4", "z"))
    _expect_range(geo, "param1", "radius [m]", lo=0.0, lo_open=True)
    _expect_range(geo, "param3", "turns", lo=0.0)
    _expect_finite(timing, ("param1", "param2", "param3"))
    _expect_range(timing, "param1", "start delay [s]", lo=0.0)
    _expect_range(timing, "param2", "motion duration [s]", lo=0.0, lo_open=True)
    _expect_range(timing, "param3", "final hover [s]", lo=0.0)
    _expect_zero(timing, ("param4", "x", "y", "z"))
    _expect_finite(att0, ("param1", "param2", "param3"))
    _expect_range(att0, "param1", "start yaw [rad]", lo=-math.pi, hi=math.pi)
    _expect_range(att0, "param2", "start pitch [rad]", lo=-_HALF_PI_F32, hi=_HALF_PI_F32)
    _expect_range(att0, "param3", "start roll [rad]", lo=-math.pi, hi=math.pi)
    _expect_zero(att0, ("param4", "x", "y", "z"))
    _expect_finite(datt, ("param1", "param3"))
    if datt.param2 != 0.0:
        raise EncodingError(
            f"item {datt.seq}: a pitch change ({datt.param2} rad) is not supported by the helix",
            seq=datt.seq,
            field="param2",
        )
    _expect_zero(datt, ("param4", "x", "y", "z"))
    r, a0 = geo.param1, geo.param4
    c = np.array([_metres(geo.x), _metres(geo.y), geo.z])
    # The helix is defined by its start point: p0 = c + r [cos a0, sin a0, 0] (trajectory.py).
    p0 = c + r * np.array([math.cos(a0), math.sin(a0), 0.0])
    try:
        helix = HelixTrajectory(
            p0_W_m=p0,
            R0_WE=rotation_from_ypr(np.array([att0.param1, att0.param2, att0.param3])),
            radius_m=r,
            rise_per_turn_m=geo.param2,
            turns=geo.param3,
            duration_s=timing.param2,
            hover_s=timing.param3,
            t_start_s=timing.param1,
            start_angle_rad=a0,
            yaw_change_rad=datt.param1,
            roll_change_rad=datt.param3,
        )
    except TrajectoryError as exc:  # unreachable after the checks above; kept as a guard
        raise EncodingError(f"helix rejected: {exc}", seq=1, field="param1") from exc
    T = helix.total_duration_s
    reached = (0.0, 0.25 * T, 0.5 * T, 0.75 * T, T)
    return EndEffectorMission(trajectory=helix, items=items, reached_at_s=reached)


def _decode_waypoints(items: tuple[MissionItem, ...]) -> EndEffectorMission:
    if len(items) < 2:
        raise EncodingError(
            "a pose-waypoint mission needs at least one EE_POSE item", seq=None, field="count"
        )
    waypoints = []
    t_prev = -math.inf
    for it in items[1:]:
        _expect_command(it, Command.EE_POSE)
        _expect_frame(it, MAV_FRAME_LOCAL_ENU)
        _expect_finite(it, ("param1", "param2", "param3", "param4", "z"))
        _expect_range(it, "param1", "waypoint time [s]", lo=0.0)
        if not it.param1 > t_prev:
            raise EncodingError(
                f"item {it.seq}: waypoint time {it.param1} s does not come after {t_prev} s",
                seq=it.seq,
                field="param1",
            )
        t_prev = it.param1
        waypoints.append(
            PoseWaypoint(
                t_s=it.param1,
                p_W_m=np.array([_metres(it.x), _metres(it.y), it.z]),
                ypr_rad=np.array([it.param2, it.param3, it.param4]),
            )
        )
    trajectory = PoseWaypointTrajectory(waypoints)
    reached = (0.0, *(w.t_s for w in trajectory.waypoints))
    return EndEffectorMission(trajectory=trajectory, items=items, reached_at_s=reached)


def _expect_wire_types(it: MissionItem) -> None:
    """Params and z must be float32 values and x, y int32, as they are on the wire."""
    for name in ("param1", "param2", "param3", "param4", "z"):
        v = getattr(it, name)
        if math.isfinite(v) and float(np.float32(v)) != v:
            raise EncodingError(
                f"item {it.seq}: {name} = {v!r} is not a float32 value", seq=it.seq, field=name
            )
    for name in ("x", "y"):
        v = getattr(it, name)
        if not (isinstance(v, int) and _INT32[0] <= v <= _INT32[1]):
            raise EncodingError(
                f"item {it.seq}: {name} = {v!r} is not an int32", seq=it.seq, field=name
            )


def _expect_command(it: MissionItem, command: Command) -> None:
    if it.command != command:
        raise EncodingError(
            f"item {it.seq}: command {it.command} where {command.name} ({int(command)}) belongs",
            seq=it.seq,
            field="command",
        )


def _expect_frame(it: MissionItem, frame: int) -> None:
    if it.frame != frame:
        raise EncodingError(
            f"item {it.seq}: frame {it.frame}, {Command(it.command).name} needs frame {frame}",
            seq=it.seq,
            field="frame",
        )


def _expect_finite(it: MissionItem, fields: Iterable[str]) -> None:
    for name in fields:
        if not math.isfinite(getattr(it, name)):
            raise EncodingError(
                f"item {it.seq}: {name} is not a finite number ({getattr(it, name)})",
                seq=it.seq,
                field=name,
            )


def _expect_zero(it: MissionItem, fields: Iterable[str]) -> None:
    for name in fields:
        if getattr(it, name) != 0:
            raise EncodingError(
                f"item {it.seq}: {name} is reserved and must be 0, got {getattr(it, name)}",
                seq=it.seq,
                field=name,
            )


def _expect_range(
    it: MissionItem,
    name: str,
    what: str,
    *,
    lo: float = -math.inf,
    hi: float = math.inf,
    lo_open: bool = False,
) -> None:
    v = getattr(it, name)
    if v < lo or v > hi or (lo_open and v == lo):
        low = f"{'(' if lo_open else '['}{lo}"
        raise EncodingError(
            f"item {it.seq}: {what} = {v} outside {low}, {hi}]", seq=it.seq, field=name
        )


# -------------------------------------------------------------- MAVSDK helpers


def to_mavsdk(items: Sequence[MissionItem]) -> list[Any]:
    """``mavsdk.plugins.mission_raw.MissionItem`` list of ``items`` (for ``upload_mission``)."""
    from mavsdk.plugins.mission_raw import MissionItem as RawItem  # only the client needs mavsdk

    return [
        RawItem(
            seq=it.seq,
            frame=it.frame,
            command=it.command,
            current=it.current,
            autocontinue=it.autocontinue,
            param1=it.param1,
            param2=it.param2,
            param3=it.param3,
            param4=it.param4,
            x=it.x,
            y=it.y,
            z=it.z,
            mission_type=it.mission_type,
        )
        for it in items
    ]


def from_mavsdk(raw_items: Iterable[Any]) -> tuple[MissionItem, ...]:
    """Our items from MAVSDK ``MissionItem`` objects (e.g. from ``download_mission``)."""
    return tuple(
        MissionItem(
            seq=int(r.seq),
            command=int(r.command),
            frame=int(r.frame),
            param1=float(r.param1),
            param2=float(r.param2),
            param3=float(r.param3),
            param4=float(r.param4),
            x=int(r.x),
            y=int(r.y),
            z=float(r.z),
            current=int(r.current),
            autocontinue=int(r.autocontinue),
            mission_type=int(r.mission_type),
        )
        for r in raw_items
    )
