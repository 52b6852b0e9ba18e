"""A run-configuration setting's metadata (`Meta`) and the checks generated from it.

`deploy.run_config` declares the settings as dataclass fields made by `setting`;
`typed`, `problem` and `coerce` are the one check of a value, which the configuration's
construction, its file, the command-line options and the campaign specs all run.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

COMMANDS = ("sitl", "reproduce", "campaign")
IN_PROCESS = ("reproduce", "campaign")


class RunConfigError(ValueError):
    """A run configuration that cannot run as written; the message names the setting."""


@dataclass(frozen=True)
class Meta:
    """What the generated loader, options and checks know of one setting.

    ``kind``: int | float | bool | str | vec3 (3 numbers) | pair (2 numbers).
    ``low`` (with ``strict``: excluded) bounds a number; ``choices`` returns the allowed
    strings (a function: the modules that define them are imported only to check);
    ``nullable``: None is allowed (TOML has no null: it is the unset default).
    ``flag``: the command-line option of the commands in ``flag_commands``;
    ``commands``: the commands that take the setting (another command refuses a value
    other than the default).
    """

    kind: str
    help: str
    unit: str = ""
    low: float | None = None
    strict: bool = False
    choices: Callable[[], tuple[str, ...]] | None = None
    nullable: bool = False
    flag: str | None = None
    flag_commands: tuple[str, ...] = ("sitl", "reproduce")
    commands: tuple[str, ...] = COMMANDS
    extra: Callable[[Any], str] | None = None  # a further check: what is wrong, "" if nothing


def setting(default: Any, kind: str, help: str, **meta: Any) -> Any:
    """A section field with its `Meta`."""
    return field(default=default, metadata={"meta": Meta(kind, help, **meta)})


@dataclass(frozen=True)
class Entry:
    """One setting: its path in `RunConfig`, default and `Meta`.

    ``name`` is the dotted path (``plant.payload_kg``); ``key`` the campaign's name for
    it, the path without its section (``payload_kg``, ``helix.turns``).
    """

    path: tuple[str, ...]
    default: Any
    meta: Meta

    @property
    def name(self) -> str:
        return ".".join(self.path)

    @property
    def key(self) -> str:
        return ".".join(self.path[1:])


def is_number(v: Any) -> bool:
    """A finite int or float (not a bool)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def typed(kind: str, v: Any) -> Any:
    """``v`` as a value of ``kind`` (floats as float, vectors as lists of floats).

    Raises TypeError with what was expected ("an integer", "a finite number", ...).
    """
    if kind == "int" and not (isinstance(v, int) and not isinstance(v, bool)):
        raise TypeError("an integer")
    if kind == "float":
        if not is_number(v):
            raise TypeError("a finite number")
        return float(v)
    if kind == "bool" and not isinstance(v, bool):
        raise TypeError("true or false")
    if kind == "str" and not isinstance(v, str):
        raise TypeError("a string")
    if kind in ("vec3", "pair"):
        n = 3 if kind == "vec3" else 2
        if not (isinstance(v, (list, tuple)) and len(v) == n and all(map(is_number, v))):
            raise TypeError(f"a list of {n} numbers")
        return [float(x) for x in v]
    return v


def problem(meta: Meta, v: Any) -> str:
    """What is wrong with a typed value of ``meta``'s setting ("" if nothing)."""
    if v is None:
        return "" if meta.nullable else "must be set"
    if meta.low is not None:
        ok = v > meta.low if meta.strict else v >= meta.low
        if not ok:
            return f"must be {'>' if meta.strict else '>='} {meta.low:g}, got {v!r}"
    if meta.choices is not None and v not in (options := meta.choices()):
        return f"must be one of {', '.join(options)}; got {v!r}"
    return meta.extra(v) if meta.extra is not None else ""


def coerce(e: Entry, v: Any) -> Any:
    """``v`` checked and typed for the setting ``e`` (tuples for vectors); RunConfigError."""
    if v is not None:
        try:
            v = typed(e.meta.kind, v)
        except TypeError as exc:
            raise RunConfigError(
                f"{e.name}: expected {exc}, got {v!r} ({type(v).__name__})"
            ) from None
    why = problem(e.meta, v)
    if why:
        raise RunConfigError(f"{e.name}: {why}")
    return tuple(v) if isinstance(v, list) else v
