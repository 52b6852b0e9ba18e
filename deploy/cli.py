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
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="amsitl", description="Software-in-the-loop for aerial manipulators."
    )
    sub = parser.add_subparsers(dest="command", required=True)

    check = sub.add_parser("check", help="build both models, cross-check them, print the figures")
    check.set_defaults(func=_cmd_check)

    bench = sub.add_parser("bench", help="benchmarks that print figures")
    bench.add_argument("what", choices=["model"])
    bench.add_argument("--calls", type=int, default=5000, help="timed calls per row")
    bench.set_defaults(func=_cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
