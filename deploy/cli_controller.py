"""`amsitl controller`: the controller process's options, and the MAVLink signing options."""

from __future__ import annotations

import argparse
import sys


def cmd_controller(args: argparse.Namespace) -> int:
    from controller.config import GainsError
    from controller.gains_file import DEFAULT_PATH
    from controller.node import run_controller
    from controller.node_config import ControllerConfigError, ControllerNodeConfig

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
            signing=signing_modes(args.signing, 2 + len(args.extra_link)),
            failure_injection=args.failure_injection,
        )
        return run_controller(config)
    except (ControllerConfigError, GainsError, OSError, ValueError) as exc:
        print(f"amsitl controller: error: {exc}", file=sys.stderr)
        return 2


def signing_modes(text: str | None, n_links: int) -> tuple[str, ...]:
    """``--signing`` as one mode per link (ValueError for a bad value)."""
    from bridge.signing import link_modes

    return () if text is None else link_modes(text, n_links)


def add_signing_options(p, links: str) -> None:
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


def add_controller_parser(sub) -> None:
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
    add_signing_options(p, "GCS,API[,extra links]")
    p.set_defaults(func=cmd_controller)
