"""MAVLink mission items -> the end-effector mission they describe, checked field by field.

The inverse of `mission.encoding.encode` (the format is in that module's notes):
:func:`decode` accepts exactly the item lists the encoder can produce, so that
``encode(decode(items)) == items`` bit for bit, and refuses any other with an
`mission.encoding.EncodingError` naming the first item and field that break the
format (the vehicle chooses its MISSION_ACK result from them).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

from bridge.geometry import rotation_from_ypr
from bridge.mission_items import MISSION_TYPE_MISSION, MissionItem
from mission.encoding import (
    ENCODING_VERSION,
    HELIX_LAYOUT,
    INT32_RANGE,
    MAV_FRAME_LOCAL_ENU,
    MAV_FRAME_MISSION,
    PITCH_LIMIT_RAD,
    Command,
    EncodingError,
    EndEffectorMission,
    Kind,
    encode,
    metres,
)
from mission.trajectory import (
    HelixTrajectory,
    PoseWaypoint,
    PoseWaypointTrajectory,
    TrajectoryError,
)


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
    if len(items) != len(HELIX_LAYOUT):
        raise EncodingError(
            f"a helix mission has {len(HELIX_LAYOUT)} items, got {len(items)}",
            seq=None,
            field="count",
        )
    for it, command in zip(items, HELIX_LAYOUT, strict=True):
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
    _expect_range(att0, "param2", "start pitch [rad]", lo=-PITCH_LIMIT_RAD, hi=PITCH_LIMIT_RAD)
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
    c = np.array([metres(geo.x), metres(geo.y), geo.z])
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
                p_W_m=np.array([metres(it.x), metres(it.y), it.z]),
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
        if not (isinstance(v, int) and INT32_RANGE[0] <= v <= INT32_RANGE[1]):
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
