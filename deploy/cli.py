"""The ``amsitl`` command line: one entry point for every job.

Each sub-command imports what it needs when it runs, so ``amsitl --help`` is fast.
The process commands' parsers are `deploy.cli_plant`, `deploy.cli_controller`,
`deploy.cli_sitl` and `deploy.cli_mission`; the small ones are here.
"""

from __future__ import annotations

import argparse
import sys

from deploy.cli_controller import add_controller_parser
from deploy.cli_mission import add_mission_parser
from deploy.cli_plant import add_plant_parser
from deploy.cli_sitl import add_sitl_parser
from deploy.run_options import add_run_options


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


def _add_bench_parser(sub) -> None:
    bench = sub.add_parser("bench", help="benchmarks that print figures")
    bench.add_argument("what", choices=["model", "controller", "scenario", "sitl", "integrators"])
    bench.add_argument("--calls", type=int, default=5000, help="timed calls per row")
    bench.add_argument(
        "--duration", type=float, default=60.0, help="scenario: simulated seconds per law"
    )
    bench.add_argument("--seeds", type=int, default=5, help="integrators: seeds 0..N-1")
    bench.add_argument("--jobs", type=int, default=1, help="integrators: parallel runs")
    bench.set_defaults(func=_cmd_bench)


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from pathlib import Path

    from controller.config import GainsError
    from deploy.reproduce import default_jobs, reproduce
    from deploy.reproduce_inputs import ProfileError, SeedsError, parse_seeds
    from deploy.run_config import RunConfigError
    from deploy.run_options import run_config_of

    try:  # every setting, the profile and the seeds are checked before anything runs
        run = run_config_of(args, "reproduce")
        seeds = None if args.seeds is None else parse_seeds(args.seeds)
        jobs = args.jobs or default_jobs()
        return reproduce(
            Path(args.out),
            run=run,
            jobs=jobs,
            rerun=not args.no_rerun,
            profile=args.profile,
            seeds=seeds,
        )
    except (RunConfigError, ProfileError, GainsError, SeedsError) as exc:
        print(f"amsitl reproduce: error: {exc}", file=sys.stderr)
        return 2


def _add_reproduce_parser(sub) -> None:
    rep = sub.add_parser(
        "reproduce", help="the paper's case study for the three laws: Figs. 3-8 and results"
    )
    rep.add_argument("--out", required=True, help="output directory")
    rep.add_argument("--jobs", type=int, default=0, help="parallel runs (default: one per core)")
    rep.add_argument(
        "--no-rerun", action="store_true", help="do not write the <law>.rrd recordings"
    )
    rep.add_argument(
        "--seeds", default=None, metavar="0-9|0,3,5",
        help="several noise seeds: the first one's report plus per-law median/max (replaces --seed)",
    )  # fmt: skip
    rep.add_argument(
        "--profile", default="default",
        help="gains: default (controller/gains.toml) or controller/profiles/<NAME>.toml, e.g. paper",
    )  # fmt: skip
    add_run_options(rep, "reproduce")  # --run-config, --seed, --duration, --integrator, ...
    rep.set_defaults(func=_cmd_reproduce)


def _cmd_campaign(args: argparse.Namespace) -> int:
    from deploy.campaign import EXIT_SPEC, RayStartError, run_campaign
    from deploy.campaign_spec import SpecError
    from deploy.run_config import RunConfigError, load_run_config

    try:
        base = None
        if args.run_config is not None:
            base = load_run_config(args.run_config)
            base.check_command("campaign")
        return run_campaign(
            args.spec,
            args.out,
            workers=args.workers,
            address=args.address,
            record_worst=args.record_worst,
            base=base,
        )
    except (SpecError, RunConfigError) as exc:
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
    p.add_argument(
        "--run-config",
        metavar="FILE.toml",
        default=None,
        help="the run configuration every run starts from (the spec's settings win over it)",
    )
    p.set_defaults(func=_cmd_campaign)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="amsitl", description="Software-in-the-loop for aerial manipulators."
    )
    sub = parser.add_subparsers(dest="command", required=True)

    check = sub.add_parser("check", help="build both models, cross-check them, print the figures")
    check.set_defaults(func=_cmd_check)
    _add_bench_parser(sub)
    _add_reproduce_parser(sub)
    _add_campaign_parser(sub)
    parser.plant_parser = add_plant_parser(sub)
    add_controller_parser(sub)
    add_sitl_parser(sub)
    add_mission_parser(sub)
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
