"""The run configuration on the command line: options generated from its metadata.

`add_run_options` gives a command (``sitl``, ``reproduce``) ``--run-config FILE.toml``
and one option per setting whose `deploy.run_config.Meta` names a flag for it;
`run_config_of` reads the file (if any), lets every option given on the command line
win over it, and checks that the command takes every setting given. Nothing is
imported here that ``amsitl --help`` would wait for.
"""

from __future__ import annotations

import argparse

from deploy.run_config import RunConfig, entries, load_run_config
from deploy.run_meta import Entry, RunConfigError

_PREFIX = "run:"


def _help(e: Entry) -> str:
    unit = f" [{e.meta.unit}]" if e.meta.unit else ""
    default = "" if e.default is None else f"default {_text(e.default)}; "
    return f"{e.meta.help}{unit} ({default}{e.name})"


def _text(v) -> str:
    return " ".join(map(repr, v)) if isinstance(v, tuple) else str(v)


def add_option(p: argparse.ArgumentParser, name: str, **overrides) -> None:
    """The option of one setting (by dotted name), as `add_run_options` makes it."""
    e = next(x for x in entries() if x.name == name)
    kw: dict = {"dest": _PREFIX + e.name, "default": argparse.SUPPRESS, "help": _help(e)}
    kw["metavar"] = e.path[-1].upper()
    kind = e.meta.kind
    if kind == "vec3":
        kw.update(type=float, nargs=3, metavar=("X", "Y", "Z"))
    elif kind in ("int", "float"):
        kw.update(type=int if kind == "int" else float)
    elif kind == "bool":
        kw.update(action=argparse.BooleanOptionalAction)
    kw.update(overrides)
    p.add_argument(e.meta.flag, **kw)


def add_run_options(p: argparse.ArgumentParser, command: str) -> None:
    """``--run-config`` and the options of the settings ``command`` has flags for."""
    p.add_argument(
        "--run-config",
        metavar="FILE.toml",
        default=None,
        help="the run configuration ([plant], [controller], [mission], [scenario]; "
        "docs/run.example.toml); the options below win over it",
    )
    for e in entries():
        if e.meta.flag is not None and command in e.meta.flag_commands:
            add_option(p, e.name)


def given_options(args: argparse.Namespace) -> dict:
    """The settings given on the command line, by dotted name."""
    return {k[len(_PREFIX) :]: v for k, v in vars(args).items() if k.startswith(_PREFIX)}


def run_config_of(args: argparse.Namespace, command: str) -> RunConfig:
    """The file of ``--run-config`` (or the defaults), the options over it, checked.

    Raises
    ------
    RunConfigError
        Naming the setting (and its option): a bad file, a bad value, or a setting
        ``command`` does not take.
    """
    run = RunConfig() if args.run_config is None else load_run_config(args.run_config)
    for name, value in given_options(args).items():
        flag = next(e.meta.flag for e in entries() if e.name == name)
        try:
            run = run.with_values({name: list(value) if isinstance(value, list) else value})
        except RunConfigError as exc:
            raise RunConfigError(f"{flag}: {exc}") from None
    run.check_command(command)
    return run
