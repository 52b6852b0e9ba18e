"""`amsitl plant`: the plant process's options and the configuration they build."""

from __future__ import annotations

import argparse
import sys

from deploy.run_options import add_option


def cmd_plant(args: argparse.Namespace) -> int:
    import math

    from bridge.lockstep import LockstepConfig, LockstepConfigError
    from bridge.robot_description import DescriptionError
    from plant.guards import CrashConfig, CrashConfigError
    from plant.mjcf import Payload
    from plant.node import run_plant
    from plant.node_config import PlantConfigError, PlantNodeConfig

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
    if plant_file.motor is not None:
        out["motor"] = plant_file.motor
    return out


def add_plant_parser(sub) -> argparse.ArgumentParser:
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
    # The run configuration's own options (deploy.run_config), under their plain names.
    add_option(p, "plant.payload_kg", dest="payload_kg", default=0.0)
    add_option(p, "plant.payload_offset_m", dest="payload_offset", default=(0.0, 0.0, 0.0))
    p.add_argument("--stale-after-ms", type=float, default=20.0, help="arm command max age")
    p.add_argument("--stale-action", choices=["hold", "limp"], default="hold")
    add_option(p, "plant.integrator", dest="integrator", default=None)  # None: the plant's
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
    p.set_defaults(func=cmd_plant, plant_file=None)
    return p
