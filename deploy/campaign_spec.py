"""Campaign specs (`amsitl campaign`): a TOML file -> the validated list of runs.

A spec has up to three tables (README, "Campaigns")::

    [campaign]                  # name, and any setting fixed for every run
    name = "robustness"
    duration_s = 60.0
    [factors]                   # the full grid of these lists (in this order)
    seed = { range = [0, 20] }  # 0..19; also { range = [a, b, step] }, { linspace = [a, b, n] }
    law = ["adaptive", "pid"]
    [sample]                    # optional: n random draws instead of, or on top of, the grid
    n = 100                     # every grid point is flown with each of the n draws
    seed = 7                    # the sampler's seed (not a run's)
    disturbance_gain = { uniform = [0.5, 1.5] }  # also normal, loguniform, choice
    [variants.clip]             # optional: named bundles of settings, one more factor
    "gains.model_based.allocation" = "clip"      # ("variant", outermost, in file order)
    [variants.taylor]
    "gains.model_based.reference_filter" = "taylor"
    duration_s = 5.0            # a variant's value beats [campaign]'s, and replaces the
    law = ["adaptive"]          # levels of a [factors] key (one value or a list)

A setting is one of `SETTINGS`, ``helix.<parameter>`` (`mission.trajectory.HelixTrajectory`),
or ``gains.<table>.<name>`` (a value of ``controller/gains.toml`` by its dotted name; a
number for a list-valued gain sets every entry). Dotted keys may be written as TOML
dotted keys or quoted. Everything is checked before anything runs: an unknown key, a
wrong type, an empty list, a range without values, a value out of range, or a run whose
gains or trajectory do not build raise `SpecError` naming the key.

A variant (an ablation's departure, a named tuning) is flown with every combination of
the factors, or of its own levels where it replaces a factor; ``variant = <name>`` is then
one of the run's settings, so that summaries group by it.

Each run is keyed by a hash of its full settings (`deploy.campaign_runs.Inputs.key`).
"""

from __future__ import annotations

import copy
import difflib
import itertools
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from deploy.campaign_runs import (
    HELIX_PARAMETERS,
    SETTINGS,
    VARIANT,
    Inputs,
    Setting,
    SpecError,
    gain_default,
)
from deploy.run_meta import is_number, typed

DISTRIBUTIONS = ("uniform", "normal", "loguniform", "choice")


@dataclass(frozen=True)
class Run:
    """One run of a campaign: its flat, JSON-able settings and their key."""

    index: int
    key: str
    settings: dict[str, Any]


@dataclass(frozen=True)
class Campaign:
    """A validated spec: its runs, and which keys vary (grid factors, then sampled)."""

    name: str
    path: Path
    runs: tuple[Run, ...]
    factors: tuple[str, ...]
    sampled: tuple[str, ...]


# ------------------------------------------------------------------ values


def _unknown(where: str, key: str) -> SpecError:
    known = [*SETTINGS, *(f"helix.{p}" for p in HELIX_PARAMETERS)]
    near = difflib.get_close_matches(key, known, n=1)
    hint = f" (did you mean {near[0]!r}?)" if near else ""
    return SpecError(
        f"{where}.{key}: unknown key{hint}; settings are {', '.join(known)}, "
        "helix.<parameter> and gains.<table>.<name> of controller/gains.toml"
    )


def _check_key(where: str, key: str) -> None:
    if key in SETTINGS:
        return
    if key.startswith("helix.") and key[6:] in HELIX_PARAMETERS:
        return
    if key.startswith("gains."):
        try:
            gain_default(key)
            return
        except KeyError:
            raise SpecError(f"{where}.{key}: no such value in controller/gains.toml") from None
    raise _unknown(where, key)


def _typed(where: str, key: str, v: Any) -> Any:
    """``v`` checked against the type and range of ``key``; lists as lists of floats."""

    def wrong(expected: str) -> SpecError:
        return SpecError(f"{where}.{key}: expected {expected}, got {v!r} ({type(v).__name__})")

    if key.startswith("gains."):
        ref = gain_default(key)
        if isinstance(ref, list):
            if is_number(v):
                return [float(v)] * len(ref)
            if not (isinstance(v, list) and len(v) == len(ref) and all(map(is_number, v))):
                raise wrong(f"{len(ref)} numbers or one number")
            return [float(x) for x in v]
        if isinstance(ref, bool):
            kind = "bool"
        elif isinstance(ref, int):
            kind = "int"
        else:
            kind = {float: "float", str: "str"}[type(ref)]
        setting = Setting(kind, ref)
    elif key.startswith("helix."):
        setting = Setting("float", None)
    else:
        setting = SETTINGS[key]
    try:
        v = typed(setting.kind, v)
    except TypeError as exc:
        raise wrong(str(exc)) from None
    problem = setting.check(v)
    if problem:
        raise SpecError(f"{where}.{key}: {problem}")
    return v


def _flatten(table: dict, prefix: str = "") -> dict[str, Any]:
    """Nested TOML tables -> dotted keys; a dict under a setting's name is its value."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        name = prefix + k
        if isinstance(v, dict) and not _is_setting(name):
            out.update(_flatten(v, name + "."))
        else:
            out[name] = v
    return out


def _is_setting(name: str) -> bool:
    try:
        _check_key("", name)
        return True
    except SpecError:
        return False


def _levels(key: str, v: Any, where: str = "factors") -> list[Any]:
    """The values of one factor: a list, ``{range = [a, b(, step)]}`` or ``{linspace = [a, b, n]}``."""
    if isinstance(v, dict):
        if set(v) == {"range"}:
            r = v["range"]
            if not (isinstance(r, list) and len(r) in (2, 3) and all(type(x) is int for x in r)):
                raise SpecError(
                    f"{where}.{key}: range must be [start, stop] or [start, stop, step] integers, got {r!r}"
                )
            if len(r) == 3 and r[2] == 0:
                raise SpecError(f"{where}.{key}: range step must not be 0")
            values = list(range(*r))
            if not values:
                raise SpecError(f"{where}.{key}: range {r!r} makes no run (stop is exclusive)")
        elif set(v) == {"linspace"}:
            r = v["linspace"]
            if not (
                isinstance(r, list)
                and len(r) == 3
                and all(map(is_number, r[:2]))
                and type(r[2]) is int
            ):
                raise SpecError(f"{where}.{key}: linspace must be [start, stop, count], got {r!r}")
            if r[2] < 1:
                raise SpecError(f"{where}.{key}: linspace {r!r} makes no run (count < 1)")
            values = np.linspace(r[0], r[1], r[2]).tolist()
        else:
            raise SpecError(
                f"{where}.{key}: expected a list, {{range = ...}} or {{linspace = ...}}, got {v!r}"
            )
    elif isinstance(v, list):
        values = v
        if not values:
            raise SpecError(f"{where}.{key}: empty list: no run")
    else:
        raise SpecError(f"{where}.{key}: expected a list of values, got {v!r} ({type(v).__name__})")
    return [_typed(where, key, x) for x in values]


def _sampler(key: str, v: Any) -> Callable[[np.random.Generator], Any]:
    """A draw of one sampled key: ``{uniform|loguniform = [lo, hi]}``, ``{normal = [mean, std]}``, ``{choice = [...]}``."""
    where = "sample"
    if not (isinstance(v, dict) and len(v) == 1 and next(iter(v)) in DISTRIBUTIONS):
        raise SpecError(
            f"{where}.{key}: expected one of {{{' | '.join(DISTRIBUTIONS)} = [...]}}, got {v!r}"
        )
    ((name, args),) = v.items()
    if name == "choice":
        if not (isinstance(args, list) and args):
            raise SpecError(f"{where}.{key}: choice needs a non-empty list, got {args!r}")
        options = [_typed(where, key, x) for x in args]
        return lambda rng: copy.deepcopy(options[int(rng.integers(len(options)))])
    if not (isinstance(args, list) and len(args) == 2 and all(map(is_number, args))):
        raise SpecError(f"{where}.{key}: {name} needs two numbers, got {args!r}")
    a, b = map(float, args)
    if (name == "normal" and b < 0) or (name != "normal" and not a < b):
        raise SpecError(f"{where}.{key}: {name} {args!r}: empty or negative spread")
    if name == "loguniform" and a <= 0:
        raise SpecError(f"{where}.{key}: loguniform needs 0 < low < high, got {args!r}")
    draw = {
        "uniform": lambda rng: float(rng.uniform(a, b)),
        "normal": lambda rng: float(rng.normal(a, b)),
        "loguniform": lambda rng: float(math.exp(rng.uniform(math.log(a), math.log(b)))),
    }[name]
    return lambda rng: _typed(
        where, key, round(draw(rng)) if _setting_kind(key) == "int" else draw(rng)
    )


def _setting_kind(key: str) -> str:
    if key in SETTINGS:
        return SETTINGS[key].kind
    if key.startswith("gains.") and type(gain_default(key)) is int:
        return "int"
    return "float"


# ------------------------------------------------------------------ the spec


def load_spec(path: str | Path, *, base=None) -> Campaign:
    """Read and validate a campaign spec; every run's scenario is built once to check it.

    ``base``: the `deploy.run_config.RunConfig` whose settings every run starts from
    (None: the defaults); the spec's settings win over it.

    Raises
    ------
    SpecError
        Naming the key, for anything that would not run as written (module notes).
    """
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except OSError as exc:
        raise SpecError(f"{path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{path}: not TOML: {exc}") from None
    for table in raw:
        if table not in ("campaign", "factors", "sample", "variants"):
            raise SpecError(
                f"{table}: unknown table; a spec has [campaign], [factors], [sample] and [variants]"
            )
        if not isinstance(raw[table], dict):
            raise SpecError(f"{table}: must be a table")
    head = dict(raw.get("campaign", {}))
    name = head.pop("name", path.stem)
    if not isinstance(name, str) or not name:
        raise SpecError(f"campaign.name: expected a non-empty string, got {name!r}")
    fixed = _flatten(head)
    factors = _flatten(raw.get("factors", {}))
    sample = dict(raw.get("sample", {}))
    n_draws, sample_seed = sample.pop("n", None), sample.pop("seed", 0)
    sampled = _flatten(sample)
    seen: dict[str, str] = {}
    for where, table in (("campaign", fixed), ("factors", factors), ("sample", sampled)):
        for key in table:
            _check_key(where, key)
            if key in seen:
                raise SpecError(f"{where}.{key}: already set in [{seen[key]}]")
            seen[key] = where
    if sampled or n_draws is not None:
        if not (type(n_draws) is int and n_draws >= 1):
            raise SpecError(f"sample.n: expected an integer >= 1, got {n_draws!r}")
        if type(sample_seed) is not int:
            raise SpecError(f"sample.seed: expected an integer, got {sample_seed!r}")
    variants = _variants(raw.get("variants", {}), factors, sampled)
    if "waypoints" in seen and any(k.startswith("helix.") for k in seen):
        raise SpecError("waypoints: cannot be set together with helix.* parameters")

    base = {k: s.default for k, s in SETTINGS.items()} if base is None else base.flat()
    base.update({k: _typed("campaign", k, v) for k, v in fixed.items()})
    grid = {k: _levels(k, v) for k, v in factors.items()}
    draws: list[dict[str, Any]] = [{}]
    if n_draws is not None:
        rng = np.random.default_rng(sample_seed)
        samplers = {k: _sampler(k, v) for k, v in sampled.items()}
        draws = [{k: f(rng) for k, f in samplers.items()} for _ in range(n_draws)]
    inputs = Inputs(spec_dir=path.parent)
    runs = []
    for variant, (fixed_v, levels_v) in (variants or {None: ({}, {})}).items():
        head_v = {} if variant is None else {VARIANT: variant, **fixed_v}
        grid_v = {**grid, **levels_v}
        for values in itertools.product(*grid_v.values()):
            for draw in draws:
                settings = {**base, **head_v, **dict(zip(grid_v, values, strict=True)), **draw}
                settings = {k: settings[k] for k in sorted(settings)}
                try:
                    inputs.build(settings)
                except SpecError as exc:
                    where = _varying(settings, [VARIANT, *seen])
                    raise SpecError(f"run {len(runs)} ({where}): {exc}") from None
                runs.append(Run(len(runs), inputs.key(settings), settings))
    names = (VARIANT,) * bool(variants) + tuple(factors)
    return Campaign(name, path, tuple(runs), names, tuple(sampled))


def _variants(table: dict, factors: dict, sampled: dict) -> dict[str, tuple[dict, dict]]:
    """``[variants]``: name -> (its settings, the factor levels it replaces), checked.

    A variant's setting beats the same key in [campaign]; one of a [factors] key replaces
    that factor's levels for the variant; a [sample] key cannot be set by a variant.
    """
    out: dict[str, tuple[dict, dict]] = {}
    for name, body in table.items():
        where = f"variants.{name}"
        if not isinstance(body, dict):
            raise SpecError(f"{where}: expected a table of settings, got {body!r}")
        settings, levels = {}, {}
        for key, v in _flatten(body).items():
            _check_key(where, key)
            if key in sampled:
                raise SpecError(f"{where}.{key}: also a [sample] key; a variant cannot set it")
            if key in factors:
                one = not isinstance(v, dict | list) or (_list_valued(key) and not _nested(v))
                levels[key] = [_typed(where, key, v)] if one else _levels(key, v, where)
            else:
                settings[key] = _typed(where, key, v)
        out[name] = (settings, levels)
    return out


def _list_valued(key: str) -> bool:
    """One value of ``key`` is a list (a list-valued gain, a vec3 or pair setting)."""
    if key.startswith("gains."):
        return isinstance(gain_default(key), list)
    return key in SETTINGS and SETTINGS[key].kind in ("vec3", "pair")


def _nested(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and isinstance(v[0], list)


def _varying(settings: dict, keys) -> str:
    return ", ".join(f"{k}={settings[k]!r}" for k in keys if k in settings)
