"""`amsitl mission fly` and `amsitl mission export`: a mission from the command line."""

from __future__ import annotations

import argparse
import sys


def mission_items(args: argparse.Namespace):
    """The items of ``mission fly helix`` / ``mission fly FILE``; raises ValueError on bad input."""
    import math

    from deploy.scenario import case_study_start_pose
    from mission.client import read_waypoint_file
    from mission.encoding import encode
    from mission.trajectory import HelixTrajectory

    if args.what != "helix":
        return encode(read_waypoint_file(args.what))
    from bridge.geometry import rotation_from_ypr

    p0, R0 = case_study_start_pose()
    if args.start is not None:
        p0 = args.start
    if args.start_ypr_deg is not None:
        R0 = rotation_from_ypr([math.radians(a) for a in args.start_ypr_deg])
    helix = HelixTrajectory(
        p0_W_m=p0,
        R0_WE=R0,
        radius_m=args.radius,
        rise_per_turn_m=args.pitch,
        turns=args.turns,
        duration_s=args.duration,
        hover_s=args.hover,
        t_start_s=args.delay,
        start_angle_rad=math.radians(args.start_angle_deg),
        yaw_change_rad=math.radians(args.yaw_change_deg),
        roll_change_rad=math.radians(args.roll_change_deg),
    )
    return encode(helix)


def _cmd_mission(args: argparse.Namespace) -> int:
    from mission.client import EXIT_USAGE, FlyOptions, fly

    try:
        items = mission_items(args)
    except ValueError as exc:  # TrajectoryError, EncodingError, MissionFileError
        print(f"amsitl mission: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    options = FlyOptions(
        url=args.connect,
        connect_timeout_s=args.connect_timeout,
        timeout_s=args.timeout,
        progress=not args.no_progress,
    )
    return fly(items, options)


def _cmd_mission_export(args: argparse.Namespace) -> int:
    from mission.client import EXIT_USAGE
    from mission.decoding import decode
    from mission.export import write_waypoints

    try:
        items = mission_items(args)
        mission = decode(items)
        path = write_waypoints(items, args.out, station=args.station)
    except (ValueError, OSError) as exc:  # bad mission or file: nothing half-written matters
        print(f"amsitl mission: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(
        f"wrote {len(items)} items ({mission.kind.name.lower()}, {mission.duration_s:.1f} s) "
        f"to {path} for {args.station}"
    )
    return 0


_WHAT_HELP = (
    "WHAT is 'helix' (the paper's, options below) or a pose-waypoint CSV "
    "file with the header t_s,x_m,y_m,z_m,yaw_deg,pitch_deg,roll_deg (see README)."
)


def add_mission_parser(sub) -> None:
    m = sub.add_parser("mission", help="end-effector missions: fly over MAVSDK, export to a GCS")
    msub = m.add_subparsers(dest="mission_command", required=True)
    p = msub.add_parser(
        "fly",
        help="upload, verify, arm, start and watch a mission; print its tracking figures",
        description=_WHAT_HELP,
    )
    p.add_argument("what", metavar="WHAT", help="helix | FILE")
    p.add_argument("--connect", default="udpin://127.0.0.1:14540", help="MAVSDK connection URL")
    p.add_argument("--connect-timeout", type=float, default=15.0, help="find the vehicle [s]")
    p.add_argument(
        "--timeout", type=float, default=None, help="wall time to completion [s] (3x + 30 s)"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_helix_arguments(p)
    p.set_defaults(func=_cmd_mission)
    e = msub.add_parser(
        "export",
        help="write a mission as a QGC WPL 110 file for a ground station (MAVProxy wp load, QGC)",
        description=_WHAT_HELP,
    )
    e.add_argument("what", metavar="WHAT", help="helix | FILE")
    e.add_argument("--out", required=True, help="the .waypoints file to write")
    e.add_argument(
        "--station",
        choices=["mavproxy", "qgc"],
        default="mavproxy",
        help="qgc: a planned-home line first, which QGC's import takes and does not upload",
    )
    _add_helix_arguments(e)
    e.set_defaults(func=_cmd_mission_export)


def _add_helix_arguments(p: argparse.ArgumentParser) -> None:
    import math

    from mission.trajectory import HELIX_DURATION_S, HELIX_HOVER_S, HELIX_TURNS

    h = p.add_argument_group("helix (WHAT = helix)")
    h.add_argument("--radius", type=float, default=1.0, help="radius [m] (1)")
    h.add_argument("--pitch", type=float, default=math.pi / 3, help="rise per turn [m] (pi/3)")
    h.add_argument("--turns", type=float, default=HELIX_TURNS, help=f"turns ({HELIX_TURNS})")
    h.add_argument("--duration", type=float, default=HELIX_DURATION_S, help="motion time [s] (55)")
    h.add_argument("--hover", type=float, default=HELIX_HOVER_S, help="final hover [s] (5)")
    h.add_argument("--delay", type=float, default=0.0, help="start delay [s] (0)")
    h.add_argument("--yaw-change-deg", type=float, default=45.0, help="yaw change (45)")
    h.add_argument("--roll-change-deg", type=float, default=45.0, help="roll change (45)")
    h.add_argument(
        "--start-angle-deg", type=float, default=180.0, help="start point about the axis (180)"
    )
    h.add_argument(
        "--start", type=float, nargs=3, metavar=("X", "Y", "Z"), default=None,
        help="start position [m] (default: the case study's initial end-effector pose)",
    )  # fmt: skip
    h.add_argument(
        "--start-ypr-deg", type=float, nargs=3, metavar=("YAW", "PITCH", "ROLL"), default=None,
        help="start orientation, ZYX [deg] (default: the case study's)",
    )  # fmt: skip
