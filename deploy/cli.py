"""The ``amsitl`` command line: one entry point for every job.

Each sub-command imports what it needs when it runs, so ``amsitl --help`` is fast.
"""

from __future__ import annotations

import argparse
import sys


def _cmd_check(args: argparse.Namespace) -> int:
    from deploy.model_check import run_model_check

    return run_model_check()


def _cmd_bench(args: argparse.Namespace) -> int:
    from deploy import bench

    if args.what == "model":
        bench.bench_model(calls=args.calls)
    elif args.what == "controller":
        bench.bench_controller(steps=args.calls)
    elif args.what == "scenario":
        bench.bench_scenario(duration_s=args.duration)
    elif args.what == "sitl":
        from deploy.bench_sitl import bench_sitl

        bench_sitl(duration_s=args.duration)
    elif args.what == "integrators":
        bench.bench_integrators(
            duration_s=args.duration, seeds=tuple(range(args.seeds)), jobs=args.jobs
        )
    return 0


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from pathlib import Path

    from controller.config import GainsError
    from deploy.reproduce import ProfileError, SeedsError, default_jobs, parse_seeds, reproduce
    from plant.mjcf import IntegratorError

    jobs = args.jobs or default_jobs()
    try:
        return reproduce(
            Path(args.out),
            seed=args.seed,
            duration_s=args.duration,
            jobs=jobs,
            rerun=not args.no_rerun,
            **_integrator(args),
            profile=args.profile,
            seeds=None if args.seeds is None else parse_seeds(args.seeds),
        )
    except (IntegratorError, ProfileError, GainsError, SeedsError) as exc:
        print(f"amsitl reproduce: error: {exc}", file=sys.stderr)
        return 2


def _cmd_campaign(args: argparse.Namespace) -> int:
    from deploy.campaign import EXIT_SPEC, RayStartError, run_campaign
    from deploy.campaign_spec import SpecError

    try:
        return run_campaign(
            args.spec,
            args.out,
            workers=args.workers,
            address=args.address,
            record_worst=args.record_worst,
        )
    except SpecError as exc:
        print(f"amsitl campaign: error: {exc}", file=sys.stderr)
        return EXIT_SPEC
    except RayStartError as exc:
        print(f"amsitl campaign: error: {exc}", file=sys.stderr)
        return 1


def _add_campaign_parser(sub) -> None:
    p = sub.add_parser("campaign", help="many in-process scenarios of a TOML spec, on Ray")
    p.add_argument("spec", metavar="SPEC.toml", help="the campaign spec (README, Campaigns)")
    p.add_argument("--out", required=True, help="output directory (resumed if it has rows)")
    p.add_argument("--workers", type=int, default=None, help="parallel runs (default: CPUs)")
    p.add_argument(
        "--address",
        default=None,
        help="join a Ray cluster: auto | ray://HOST:PORT (default: local)",
    )
    p.add_argument(
        "--record-worst", type=int, default=0, metavar="K", help="rerun the K worst with Rerun on"
    )
    p.set_defaults(func=_cmd_campaign)


def _cmd_plant(args: argparse.Namespace) -> int:
    import math

    from bridge.lockstep import LockstepConfig, LockstepConfigError
    from bridge.robot_description import DescriptionError
    from plant.failures import CrashConfig, CrashConfigError
    from plant.mjcf import Payload
    from plant.node import PlantConfigError, PlantNodeConfig, run_plant

    speed = args.speed_factor
    if speed is None and args.lockstep == "px4":
        speed = 1.0
    if speed is not None and speed <= 0.0:
        speed = None  # 0: as fast as possible
    try:
        config = PlantNodeConfig(
            instance=args.instance,
            host=args.host,
            port=args.port,
            zenoh_listen=args.zenoh_listen,
            lockstep=LockstepConfig(
                mode=args.lockstep,
                frame_period_us=round(args.frame_period_ms * 1000),
                speed_factor=speed,
                timeout_s=args.timeout,
                start_timeout_s=args.start_timeout or math.inf,
                max_unanswered=args.max_unanswered,
                require_torques=not args.no_arm_lockstep,
                on_timeout=args.on_timeout,
            ),
            duration_s=args.duration,
            seed=args.seed,
            stale_after_us=round(args.stale_after_ms * 1000),
            stale_action=args.stale_action,
            connect_timeout_s=args.connect_timeout or None,
            hello_timeout_s=args.hello_timeout or math.inf,
            health_period_s=args.health_period,
            zenoh_config=args.zenoh_config,
            zenoh_credentials=args.zenoh_credentials,
            rerun=args.rerun,
            recording_id=args.recording_id,
            record_path=args.record,
            failure_injection=not args.no_failure_injection,
            crash=CrashConfig(
                max_impact_speed_m_s=args.crash_speed, max_tilt_rad=math.radians(args.crash_tilt)
            ),
            on_crash=args.on_crash,
            payload=Payload(args.payload_kg, args.payload_offset) if args.payload_kg else None,
            **_integrator(args),
            **_plant_file_tables(args.plant_file),
        )
    except (LockstepConfigError, PlantConfigError, CrashConfigError, DescriptionError) as exc:
        print(f"amsitl plant: error: {exc}", file=sys.stderr)
        return 2
    return run_plant(config)


def _add_integrator_option(p: argparse.ArgumentParser) -> None:
    # Checked where it is used (plant.mjcf.check_integrator): importing plant.mjcf here
    # would cost --help ~0.8 s.
    p.add_argument(
        "--integrator",
        default=None,
        help="MuJoCo integrator: implicit (default), implicitfast, RK4 or Euler "
        "(docs/assumptions.md, Integrator)",
    )


def _integrator(args: argparse.Namespace) -> dict:
    """The ``integrator`` keyword of the configs, when --integrator was given."""
    return {} if args.integrator is None else {"integrator": args.integrator}


def _plant_file_tables(plant_file) -> dict:
    """PlantNodeConfig fields set by the tables of ``--config`` (none without a file)."""
    if plant_file is None:
        return {}
    from plant.sensors import SensorConfig

    out: dict = {}
    if plant_file.pose_noise is not None:
        out["noise"] = plant_file.pose_noise
    if plant_file.sensor_noise is not None:
        out["sensors"] = SensorConfig(noise=plant_file.sensor_noise)
    if plant_file.disturbances is not None:
        out["disturbances"] = plant_file.disturbances
    return out


def _add_payload_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--payload-kg", type=float, default=0.0, help="unmodelled point mass on the last link [kg]"
    )
    p.add_argument(
        "--payload-offset", type=float, nargs=3, metavar=("X", "Y", "Z"), default=(0.0, 0.0, 0.0),
        help="its offset from the end-effector origin, end-effector axes [m] (0 0 0)",
    )  # fmt: skip


def _add_plant_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "plant", help="the MuJoCo plant process (PX4 simulator protocol on TCP 4560+N, Zenoh arm)"
    )
    p.add_argument("--instance", type=int, default=0, help="vehicle instance N (default 0)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on")
    p.add_argument("--port", type=int, default=None, help="TCP port (default 4560 + N)")
    p.add_argument(
        "--zenoh-listen", default=None, help="Zenoh endpoint (default tcp/<host>:7447+N)"
    )
    p.add_argument("--lockstep", choices=["strict", "px4"], default="strict")
    p.add_argument(
        "--speed-factor",
        type=float,
        default=None,
        help="sim/wall pace; default: unpaced in strict, 1 in px4; 0 = as fast as possible",
    )
    p.add_argument("--frame-period-ms", type=float, default=5.0, help="frame period [ms]")
    p.add_argument("--duration", type=float, default=None, help="stop after S s of sim time")
    p.add_argument("--timeout", type=float, default=1.0, help="lockstep wall timeout [s]")
    p.add_argument(
        "--start-timeout",
        type=float,
        default=0.0,
        help="strict: wall timeout for frame 0's answer, which a gated controller holds until "
        "it is armed and started [s]; 0 = wait as long as it takes (default)",
    )
    p.add_argument(
        "--on-timeout", choices=["exit", "failsafe"], default="exit", help="strict mode stall"
    )
    p.add_argument(
        "--max-unanswered", type=int, default=10, help="px4 mode: frames before the brake"
    )
    p.add_argument(
        "--no-arm-lockstep", action="store_true", help="strict mode: do not wait for arm torques"
    )
    p.add_argument("--seed", type=int, default=0, help="noise seed")
    _add_payload_options(p)
    p.add_argument("--stale-after-ms", type=float, default=20.0, help="arm command max age")
    p.add_argument("--stale-action", choices=["hold", "limp"], default="hold")
    _add_integrator_option(p)
    p.add_argument(
        "--connect-timeout", type=float, default=30.0, help="wait for an autopilot [s]; 0 = forever"
    )
    p.add_argument(
        "--hello-timeout",
        type=float,
        default=5.0,
        help="drop a connection that sends no valid MAVLink frame within this [s]; 0 = never",
    )
    p.add_argument("--health-period", type=float, default=2.0, help="health line period [s]")
    p.add_argument(
        "--zenoh-config", default=None, help="Zenoh config file (ACL, TLS: deploy/zenoh/)"
    )
    p.add_argument("--zenoh-credentials", default=None, help="Zenoh user:password file")
    p.add_argument(
        "--rerun",
        default=None,
        help="Rerun sink for the plant's share: save=PATH.rrd | spawn | connect[=URL] | web",
    )
    p.add_argument("--recording-id", default=None, help="Rerun recording id shared by the run")
    p.add_argument("--record", default=None, help="write the per-frame truth (.npz) at exit")
    p.add_argument(
        "--no-failure-injection",
        action="store_true",
        help="answer MAV_CMD_INJECT_FAILURE with DENIED (default: accept; see plant/failures.py)",
    )
    p.add_argument(
        "--crash-speed", type=float, default=2.0, help="floor impact above this is a crash [m/s]"
    )
    p.add_argument(
        "--crash-tilt", type=float, default=90.0, help="tilt above this is a crash [deg]"
    )
    p.add_argument(
        "--on-crash",
        choices=["continue", "exit"],
        default="continue",
        help="after a crash: report and continue, or exit with code 7 (divergence always exits, 6)",
    )
    p.add_argument(
        "--config",
        default=None,
        help="TOML file: option defaults (long names without dashes) and the tables "
        "[pose_noise], [sensor_noise], [disturbances] (plant/config_file.py)",
    )
    p.set_defaults(func=_cmd_plant, plant_file=None)
    return p


def _cmd_controller(args: argparse.Namespace) -> int:
    from controller.config import DEFAULT_PATH, GainsError
    from controller.node import ControllerConfigError, ControllerNodeConfig, run_controller

    try:
        config = ControllerNodeConfig(
            instance=args.instance,
            host=args.host,
            port=args.port,
            zenoh_connect=args.zenoh_connect,
            law=args.law,
            gains_path=args.config or str(DEFAULT_PATH),
            autostart=args.autostart,
            duration_s=args.duration,
            connect_timeout_s=args.connect_timeout,
            frame_timeout_s=args.frame_timeout,
            joint_state_timeout_s=args.joint_timeout,
            log_path=args.log,
            vehicle=not args.no_vehicle,
            gcs_link=args.gcs_link,
            api_link=args.api_link,
            extra_links=tuple(args.extra_link),
            start_gate=not args.no_start_gate,
            rerun=args.rerun,
            recording_id=args.recording_id,
            zenoh_config=args.zenoh_config,
            zenoh_credentials=args.zenoh_credentials,
            signing_key_file=args.signing_key,
            signing=_signing_modes(args.signing, 2 + len(args.extra_link)),
            failure_injection=args.failure_injection,
        )
        return run_controller(config)
    except (ControllerConfigError, GainsError, OSError, ValueError) as exc:
        print(f"amsitl controller: error: {exc}", file=sys.stderr)
        return 2


def _signing_modes(text: str | None, n_links: int) -> tuple[str, ...]:
    """``--signing`` as one mode per link (ValueError for a bad value)."""
    from bridge.signing import link_modes

    return () if text is None else link_modes(text, n_links)


def _add_signing_options(p, links: str) -> None:
    p.add_argument(
        "--signing-key",
        default=None,
        help="MAVLink 2 signing key file (32 raw bytes or 64 hex characters)",
    )
    p.add_argument(
        "--signing",
        default=None,
        help=f"signing mode off|optional|required, one for every link or one per link, "
        f"comma separated, in the order {links} (default off; needs --signing-key)",
    )


def _add_controller_parser(sub) -> None:
    p = sub.add_parser(
        "controller",
        help="the controller process (our autopilot: TCP client of the plant, Zenoh arm)",
    )
    p.add_argument("--instance", type=int, default=0, help="vehicle instance N (default 0)")
    p.add_argument("--host", default="127.0.0.1", help="the plant's address")
    p.add_argument("--port", type=int, default=None, help="the plant's TCP port (default 4560 + N)")
    p.add_argument(
        "--zenoh-connect",
        default=None,
        help="the plant's Zenoh endpoint (default tcp/<host>:7447+N)",
    )
    p.add_argument("--law", choices=["adaptive", "model_based", "pid"], default="adaptive")
    p.add_argument("--config", default=None, help="gains TOML (default controller/gains.toml)")
    p.add_argument(
        "--autostart", action="store_true", help="arm at start and fly the paper's helix alone"
    )
    p.add_argument("--duration", type=float, default=None, help="stop at this sim time [s]")
    p.add_argument("--connect-timeout", type=float, default=30.0, help="reach the plant [s]")
    p.add_argument("--no-vehicle", action="store_true", help="no MAVLink vehicle endpoint")
    p.add_argument("--gcs-link", default=None, help="GCS link (default udpout:127.0.0.1:14550)")
    p.add_argument(
        "--api-link", default=None, help="API/MAVSDK link (default udpout:127.0.0.1:14540+N)"
    )
    p.add_argument(
        "--extra-link", action="append", default=[], help="another MAVLink link (repeatable)"
    )
    p.add_argument(
        "--no-start-gate",
        action="store_true",
        help="answer frame 0 at once (default: hold the plant at t=0 until armed and started)",
    )
    p.add_argument("--rerun", default=None, help="Rerun sink: save=PATH.rrd, spawn, connect, web")
    p.add_argument("--recording-id", default=None, help="Rerun recording id shared by the run")
    p.add_argument("--zenoh-config", default=None, help="Zenoh JSON5 configuration file")
    p.add_argument("--zenoh-credentials", default=None, help="Zenoh user/password file")
    p.add_argument(
        "--frame-timeout",
        type=float,
        default=1.0,
        help="plant silent this long after its first frame = gone (its lockstep timeout) [s]",
    )
    p.add_argument(
        "--joint-timeout", type=float, default=1.0, help="wait for a frame's joint state [s]"
    )
    p.add_argument("--log", default=None, help="write the per-step log (.npz) here at exit")
    p.add_argument(
        "--failure-injection",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="SYS_FAILURE_EN=1 at start: forward MAV_CMD_INJECT_FAILURE (MAVSDK failure.inject) "
        "to the plant (default: off, DENIED, PX4's SYS_FAILURE_EN=0)",
    )
    _add_signing_options(p, "GCS,API[,extra links]")
    p.set_defaults(func=_cmd_controller)


def _cmd_sitl(args: argparse.Namespace) -> int:
    from pathlib import Path

    from deploy.sitl import SitlConfig, SitlConfigError, run_sitl

    try:
        config = SitlConfig(
            law=args.law,
            duration_s=args.duration,
            out_dir=Path(args.out),
            seed=args.seed,
            speed_factor=args.speed_factor,
            instance=args.instance,
            gains_path=args.config,
            lockstep_timeout_s=args.timeout,
            mission=_sitl_mission(args),
            start_timeout_s=args.start_timeout,
            gcs=args.gcs,
            api_port=args.api_port,
            gcs_port=args.gcs_port,
            rerun="" if args.no_rerun else args.rerun,
            zenoh_config=args.zenoh_config,
            zenoh_credentials=args.zenoh_credentials,
            plant_zenoh_config=args.plant_zenoh_config,
            plant_zenoh_credentials=args.plant_zenoh_credentials,
            signing_key_file=args.signing_key,
            signing=_signing_modes(args.signing, 2),
            failure_injection=args.failure_injection,
            payload_kg=args.payload_kg,
            payload_offset_m=tuple(args.payload_offset),
            **_integrator(args),
        )
    except (SitlConfigError, ValueError) as exc:
        print(f"amsitl sitl: error: {exc}", file=sys.stderr)
        return 2
    return run_sitl(config)


def _sitl_mission(args: argparse.Namespace) -> tuple[str, ...] | None:
    """The ``amsitl mission fly`` arguments of a ``sitl`` run (None: --no-mission, --gcs)."""
    if args.gcs:
        from deploy.sitl import SitlConfigError

        helix = (args.mission_file, args.turns, args.helix_duration, args.hover)
        if args.no_mission or any(v is not None for v in helix):
            raise SitlConfigError(
                "--gcs flies what the ground station uploads: no --mission-file / --turns / "
                "--helix-duration / --hover / --no-mission (export the mission for the station: "
                "amsitl mission export helix ... --out plan.waypoints)"
            )
        return None
    if args.no_mission:
        return None
    if args.mission_file is not None:
        return (args.mission_file,)
    extra: list[str] = []
    for flag, value in (
        ("--turns", args.turns),
        ("--duration", args.helix_duration),
        ("--hover", args.hover),
    ):
        if value is not None:
            extra += [flag, repr(value)]
    return ("helix", *extra)


def _add_sitl_parser(sub) -> None:
    p = sub.add_parser(
        "sitl",
        help="plant, controller and mission client as processes: fly the paper's helix",
    )
    p.add_argument("--law", choices=["adaptive", "model_based", "pid"], default="adaptive")
    p.add_argument(
        "--speed-factor",
        type=float,
        default=None,
        help="sim/wall pace (default: unpaced; with --gcs: 1, real time)",
    )
    p.add_argument("--duration", type=float, default=None, help="sim seconds (default: 60)")
    p.add_argument("--out", default="sitl_out", help="output directory (results.json)")
    p.add_argument("--seed", type=int, default=0, help="noise seed")
    _add_payload_options(p)
    p.add_argument("--instance", type=int, default=0, help="vehicle instance N (ports 4560+N)")
    p.add_argument("--config", default=None, help="controller gains TOML")
    _add_integrator_option(p)
    p.add_argument("--timeout", type=float, default=1.0, help="strict lockstep timeout [s]")
    p.add_argument(
        "--no-mission",
        action="store_true",
        help="no mission client: the controller --autostarts the helix (--duration applies)",
    )
    p.add_argument(
        "--gcs",
        action="store_true",
        help="for a ground station: no mission client, the vehicle waits disarmed; paced at "
        "real time (--speed-factor); GCS link UDP 14550; runs until Ctrl-C (or --duration)",
    )
    p.add_argument("--mission-file", default=None, help="fly this pose-waypoint CSV file")
    p.add_argument("--turns", type=float, default=None, help="helix turns (default 3.25)")
    p.add_argument("--helix-duration", type=float, default=None, help="helix motion time [s] (55)")
    p.add_argument("--hover", type=float, default=None, help="helix final hover [s] (5)")
    p.add_argument(
        "--start-timeout", type=float, default=60.0, help="wall time for the mission to start [s]"
    )
    p.add_argument("--api-port", type=int, default=None, help="MAVLink API port (14540+N)")
    p.add_argument("--gcs-port", type=int, default=None, help="MAVLink GCS port (14550)")
    p.add_argument(
        "--rerun",
        default=None,
        help="Rerun: save=PATH.rrd writes one recording of both processes at PATH after the "
        "run (default save=OUT/run.rrd headless, spawn with a display); spawn | connect[=URL] | "
        "web[=PORT[:GRPC_PORT]] show both live",
    )
    p.add_argument("--no-rerun", action="store_true", help="no Rerun recording")
    p.add_argument("--zenoh-config", default=None, help="the controller's Zenoh JSON5 file")
    p.add_argument("--zenoh-credentials", default=None, help="the controller's credentials")
    p.add_argument("--plant-zenoh-config", default=None, help="the plant's Zenoh JSON5 file")
    p.add_argument("--plant-zenoh-credentials", default=None, help="the plant's credentials")
    _add_signing_options(p, "GCS,API; API required: the mission client is re-signed by a proxy")
    p.add_argument(
        "--failure-injection",
        action="store_true",
        help="start the controller with SYS_FAILURE_EN=1 (MAV_CMD_INJECT_FAILURE forwarded)",
    )
    p.set_defaults(func=_cmd_sitl)


def _mission_items(args: argparse.Namespace):
    """The items of ``mission fly helix`` / ``mission fly FILE``; raises ValueError on bad input."""
    import math

    from mission.client import case_study_start_pose, read_waypoint_file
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
        items = _mission_items(args)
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
    from mission.encoding import decode
    from mission.export import write_waypoints

    try:
        items = _mission_items(args)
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


def _add_mission_parser(sub) -> None:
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="amsitl", description="Software-in-the-loop for aerial manipulators."
    )
    sub = parser.add_subparsers(dest="command", required=True)

    check = sub.add_parser("check", help="build both models, cross-check them, print the figures")
    check.set_defaults(func=_cmd_check)

    bench = sub.add_parser("bench", help="benchmarks that print figures")
    bench.add_argument("what", choices=["model", "controller", "scenario", "sitl", "integrators"])
    bench.add_argument("--calls", type=int, default=5000, help="timed calls per row")
    bench.add_argument(
        "--duration", type=float, default=60.0, help="scenario: simulated seconds per law"
    )
    bench.add_argument("--seeds", type=int, default=5, help="integrators: seeds 0..N-1")
    bench.add_argument("--jobs", type=int, default=1, help="integrators: parallel runs")
    bench.set_defaults(func=_cmd_bench)

    rep = sub.add_parser(
        "reproduce", help="the paper's case study for the three laws: Figs. 3-8 and results"
    )
    rep.add_argument("--out", required=True, help="output directory")
    rep.add_argument("--seed", type=int, default=0, help="noise seed")
    rep.add_argument(
        "--seeds", default=None, metavar="0-9|0,3,5",
        help="several noise seeds: the first one's report plus per-law median/max (replaces --seed)",
    )  # fmt: skip
    rep.add_argument(
        "--profile", default="default",
        help="gains: default (controller/gains.toml) or controller/profiles/<NAME>.toml, e.g. paper",
    )  # fmt: skip
    rep.add_argument(
        "--duration", type=float, default=None, help="simulated seconds (default: the helix, 60)"
    )
    rep.add_argument("--jobs", type=int, default=0, help="parallel runs (default: one per core)")
    rep.add_argument(
        "--no-rerun", action="store_true", help="do not write the <law>.rrd recordings"
    )
    _add_integrator_option(rep)
    rep.set_defaults(func=_cmd_reproduce)

    _add_campaign_parser(sub)
    parser.plant_parser = _add_plant_parser(sub)
    _add_controller_parser(sub)
    _add_sitl_parser(sub)
    _add_mission_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "plant" and args.config:
        # The file replaces the plant options' defaults; the command line still wins.
        from plant.config_file import PlantFileError, load_plant_file

        plant_parser = parser.plant_parser
        types = {a.dest: a.type for a in plant_parser._actions if a.dest != "help"}
        try:
            args.plant_file = load_plant_file(args.config, option_types=types)
        except PlantFileError as exc:
            print(f"amsitl plant: error: --config: {exc}", file=sys.stderr)
            return 2
        plant_parser.set_defaults(**args.plant_file.option_defaults)
        plant_file = args.plant_file
        args = parser.parse_args(argv)
        args.plant_file = plant_file
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
