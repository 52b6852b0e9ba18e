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
    return 0


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from pathlib import Path

    from deploy.reproduce import default_jobs, reproduce

    jobs = args.jobs or default_jobs()
    return reproduce(
        Path(args.out), seed=args.seed, duration_s=args.duration, jobs=jobs, rerun=not args.no_rerun
    )


def _cmd_plant(args: argparse.Namespace) -> int:
    from bridge.lockstep import LockstepConfig, LockstepConfigError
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
                max_unanswered=args.max_unanswered,
                require_torques=not args.no_arm_lockstep,
                on_timeout=args.on_timeout,
            ),
            duration_s=args.duration,
            seed=args.seed,
            stale_after_us=round(args.stale_after_ms * 1000),
            stale_action=args.stale_action,
            connect_timeout_s=args.connect_timeout or None,
            health_period_s=args.health_period,
            zenoh_config=args.zenoh_config,
            zenoh_credentials=args.zenoh_credentials,
            rerun=args.rerun,
            recording_id=args.recording_id,
            record_path=args.record,
        )
    except (LockstepConfigError, PlantConfigError) as exc:
        print(f"amsitl plant: error: {exc}", file=sys.stderr)
        return 2
    return run_plant(config)


def _add_plant_parser(sub) -> None:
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
        "--on-timeout", choices=["exit", "failsafe"], default="exit", help="strict mode stall"
    )
    p.add_argument(
        "--max-unanswered", type=int, default=10, help="px4 mode: frames before the brake"
    )
    p.add_argument(
        "--no-arm-lockstep", action="store_true", help="strict mode: do not wait for arm torques"
    )
    p.add_argument("--seed", type=int, default=0, help="noise seed")
    p.add_argument("--stale-after-ms", type=float, default=20.0, help="arm command max age")
    p.add_argument("--stale-action", choices=["hold", "limp"], default="hold")
    p.add_argument(
        "--connect-timeout", type=float, default=30.0, help="wait for an autopilot [s]; 0 = forever"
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
    p.set_defaults(func=_cmd_plant)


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
        )
        return run_controller(config)
    except (ControllerConfigError, GainsError, OSError) as exc:
        print(f"amsitl controller: error: {exc}", file=sys.stderr)
        return 2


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
    p.add_argument("--autostart", action="store_true", help="arm at start (no mission link yet)")
    p.add_argument("--duration", type=float, default=None, help="stop at this sim time [s]")
    p.add_argument("--connect-timeout", type=float, default=30.0, help="reach the plant [s]")
    p.add_argument(
        "--frame-timeout", type=float, default=10.0, help="plant silent this long = gone [s]"
    )
    p.add_argument(
        "--joint-timeout", type=float, default=1.0, help="wait for a frame's joint state [s]"
    )
    p.add_argument("--log", default=None, help="write the per-step log (.npz) here at exit")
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
        )
    except SitlConfigError as exc:
        print(f"amsitl sitl: error: {exc}", file=sys.stderr)
        return 2
    return run_sitl(config)


def _add_sitl_parser(sub) -> None:
    p = sub.add_parser(
        "sitl", help="plant and controller as two processes in strict lockstep: fly the helix"
    )
    p.add_argument("--law", choices=["adaptive", "model_based", "pid"], default="adaptive")
    p.add_argument(
        "--speed-factor", type=float, default=None, help="sim/wall pace (default: unpaced)"
    )
    p.add_argument("--duration", type=float, default=None, help="sim seconds (default: 60)")
    p.add_argument("--out", default="sitl_out", help="output directory (results.json)")
    p.add_argument("--seed", type=int, default=0, help="noise seed")
    p.add_argument("--instance", type=int, default=0, help="vehicle instance N (ports 4560+N)")
    p.add_argument("--config", default=None, help="controller gains TOML")
    p.add_argument("--timeout", type=float, default=1.0, help="strict lockstep timeout [s]")
    p.set_defaults(func=_cmd_sitl)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="amsitl", description="Software-in-the-loop for aerial manipulators."
    )
    sub = parser.add_subparsers(dest="command", required=True)

    check = sub.add_parser("check", help="build both models, cross-check them, print the figures")
    check.set_defaults(func=_cmd_check)

    bench = sub.add_parser("bench", help="benchmarks that print figures")
    bench.add_argument("what", choices=["model", "controller", "scenario", "sitl"])
    bench.add_argument("--calls", type=int, default=5000, help="timed calls per row")
    bench.add_argument(
        "--duration", type=float, default=60.0, help="scenario: simulated seconds per law"
    )
    bench.set_defaults(func=_cmd_bench)

    rep = sub.add_parser(
        "reproduce", help="the paper's case study for the three laws: Figs. 3-8 and results"
    )
    rep.add_argument("--out", required=True, help="output directory")
    rep.add_argument("--seed", type=int, default=0, help="noise seed")
    rep.add_argument(
        "--duration", type=float, default=None, help="simulated seconds (default: the helix, 60)"
    )
    rep.add_argument("--jobs", type=int, default=0, help="parallel runs (default: one per core)")
    rep.add_argument("--no-rerun", action="store_true", help="do not write the <law>.rrd recordings")
    rep.set_defaults(func=_cmd_reproduce)

    _add_plant_parser(sub)
    _add_controller_parser(sub)
    _add_sitl_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
