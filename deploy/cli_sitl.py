"""`amsitl sitl`: the launcher's options and the `deploy.sitl_config.SitlConfig` they build.

What is flown comes from the run configuration (``--run-config FILE.toml`` and the
options generated from it, `deploy.run_options`); the rest are the launcher's own.
"""

from __future__ import annotations

import argparse
import sys

from deploy.cli_controller import add_signing_options, signing_modes
from deploy.run_options import add_run_options


def cmd_sitl(args: argparse.Namespace) -> int:
    from pathlib import Path

    from deploy.run_config import RunConfigError
    from deploy.run_options import run_config_of
    from deploy.sitl import run_sitl
    from deploy.sitl_config import SitlConfig, SitlConfigError

    try:
        if args.gcs and args.no_mission:
            raise SitlConfigError(
                "--gcs flies what the ground station uploads: no --no-mission (export the "
                "mission for the station: amsitl mission export helix ... --out plan.waypoints)"
            )
        config = SitlConfig(
            run=run_config_of(args, "sitl"),
            mode="gcs" if args.gcs else "autostart" if args.no_mission else "mission",
            out_dir=Path(args.out),
            speed_factor=args.speed_factor,
            instance=args.instance,
            lockstep_timeout_s=args.timeout,
            start_timeout_s=args.start_timeout,
            api_port=args.api_port,
            gcs_port=args.gcs_port,
            rerun="" if args.no_rerun else args.rerun,
            zenoh_config=args.zenoh_config,
            zenoh_credentials=args.zenoh_credentials,
            plant_zenoh_config=args.plant_zenoh_config,
            plant_zenoh_credentials=args.plant_zenoh_credentials,
            signing_key_file=args.signing_key,
            signing=signing_modes(args.signing, 2),
            failure_injection=args.failure_injection,
        )
    except (SitlConfigError, RunConfigError, ValueError) as exc:
        print(f"amsitl sitl: error: {exc}", file=sys.stderr)
        return 2
    return run_sitl(config)


def add_sitl_parser(sub) -> None:
    p = sub.add_parser(
        "sitl",
        help="plant, controller and mission client as processes: fly the paper's helix",
    )
    add_run_options(p, "sitl")
    p.add_argument(
        "--speed-factor",
        type=float,
        default=None,
        help="sim/wall pace (default: unpaced; with --gcs: 1, real time)",
    )
    p.add_argument("--out", default="sitl_out", help="output directory (results.json)")
    p.add_argument("--instance", type=int, default=0, help="vehicle instance N (ports 4560+N)")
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
    add_signing_options(p, "GCS,API; API required: the mission client is re-signed by a proxy")
    p.add_argument(
        "--failure-injection",
        action="store_true",
        help="start the controller with SYS_FAILURE_EN=1 (MAV_CMD_INJECT_FAILURE forwarded)",
    )
    p.set_defaults(func=cmd_sitl)
