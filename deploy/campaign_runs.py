"""The runs of a campaign: the settings a spec can give, and what a run's settings build.

`SETTINGS` are the keys besides ``helix.<parameter>`` and ``gains.<table>.<name>``
(`deploy.campaign_spec`), generated from the run configuration (`deploy.run_config`:
a key is a setting's name without its section). `Inputs.build` turns a run's flat settings into the law,
`deploy.scenario.Scenario` and `controller.config.ControllerConfig` that
`deploy.scenario.run_in_process` flies; `Inputs.key` is the run's key: a hash of its
full settings, the project version and the contents of ``gains.toml``, ``robot.toml``
and any waypoint file.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import json
import subprocess
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bridge.robot_description import DEFAULT_PATH as ROBOT_PATH
from controller.config import ControllerConfig, GainsError
from controller.gains_file import DEFAULT_PATH as GAINS_PATH
from deploy.run_config import RunConfig, RunConfigError, entries
from deploy.run_meta import problem
from deploy.scenario import Scenario

ROOT = Path(__file__).resolve().parent.parent


class SpecError(ValueError):
    """A campaign spec that cannot run as written; the message names the key."""


@dataclass(frozen=True)
class Setting:
    """One settable key: its type (``int float bool str vec3 pair``), default and range check."""

    kind: str
    default: Any
    check: Callable[[Any], str] = lambda v: ""  # returns what is wrong, "" if nothing
    nullable: bool = False  # default None allowed (TOML has no null: never written)


def _setting(e) -> Setting:
    default = list(e.default) if isinstance(e.default, tuple) else e.default
    return Setting(e.meta.kind, default, functools.partial(problem, e.meta), e.meta.nullable)


# The run configuration's settings a campaign takes (`deploy.run_config`), by key.
_CAMPAIGN = [e for e in entries() if "campaign" in e.meta.commands]
SETTINGS: dict[str, Setting] = {
    e.key: _setting(e) for e in _CAMPAIGN if not e.key.startswith("helix.")
}
HELIX_PARAMETERS = tuple(e.path[-1] for e in _CAMPAIGN if e.key.startswith("helix."))
#: The setting a spec's ``[variants]`` add: the run's variant name (a label; it sets nothing).
VARIANT = "variant"


@functools.cache
def _gains_raw() -> dict:
    with open(GAINS_PATH, "rb") as f:
        return tomllib.load(f)


def gain_default(key: str) -> Any:
    """The value of ``gains.a.b`` in gains.toml; SpecError if there is none."""
    node: Any = _gains_raw()
    for part in key.split(".")[1:]:
        if not isinstance(node, dict) or part not in node:
            raise KeyError(key)
        node = node[part]
    if isinstance(node, dict):
        raise KeyError(key)
    return node


class Inputs:
    """Builds the law, `Scenario` and `ControllerConfig` of a run's settings (cached by part).

    ``spec_dir``: where relative waypoint paths are read from.
    """

    def __init__(self, spec_dir: Path = Path(".")) -> None:
        self.spec_dir = Path(spec_dir)
        self._configs: dict[str, ControllerConfig] = {}
        self._trajectories: dict[str, Any] = {}
        self._files: dict[str, str] = {}
        self.version = project_version()

    def _file_sha(self, path: Path) -> str:
        key = str(path)
        if key not in self._files:
            self._files[key] = hashlib.sha256(path.read_bytes()).hexdigest()
        return self._files[key]

    def key(self, settings: dict) -> str:
        """The run key: settings, project version, gains/robot/waypoint file contents."""
        doc = {
            "settings": settings,
            "version": self.version,
            "gains.toml": self._file_sha(GAINS_PATH),
            "robot.toml": self._file_sha(ROBOT_PATH),
        }
        if settings.get("waypoints"):
            doc["waypoints"] = self._file_sha(self.spec_dir / settings["waypoints"])
        text = json.dumps(doc, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def config(self, settings: dict) -> ControllerConfig:
        gains = {k: v for k, v in settings.items() if k.startswith("gains.")}
        ident = json.dumps(gains, sort_keys=True)
        if ident not in self._configs:
            raw = copy.deepcopy(_gains_raw())
            for key, value in gains.items():
                *tables, leaf = key.split(".")[1:]
                node = raw
                for t in tables:
                    node = node[t]
                node[leaf] = value
            try:
                self._configs[ident] = ControllerConfig.from_dict(raw, source="gains")
            except GainsError as exc:
                raise SpecError(f"{', '.join(gains) or 'controller/gains.toml'}: {exc}") from None
        return self._configs[ident]

    def trajectory(self, settings: dict):
        """None (the paper's helix), a modified helix, or the waypoint file's trajectory."""
        helix = {k: v for k, v in settings.items() if k.startswith("helix.")}
        path = settings.get("waypoints")
        if not helix and not path:
            return None
        ident = json.dumps([helix, path], sort_keys=True)
        if ident not in self._trajectories:
            try:
                mission = RunConfig().with_values({**helix, "waypoints": path}).mission
                self._trajectories[ident] = mission.trajectory(self.spec_dir)
            except RunConfigError as exc:
                raise SpecError(str(exc).removeprefix("mission.")) from None
        return self._trajectories[ident]

    def build(self, settings: dict) -> tuple[str, Scenario, ControllerConfig]:
        """(law, scenario, controller config) of one run's settings; SpecError if they do not build."""
        config = self.config(settings)
        try:
            run = RunConfig().with_values(
                {k: v for k, v in settings.items() if not k.startswith("gains.") and k != VARIANT}
            )
        except RunConfigError as exc:
            raise SpecError(str(exc)) from None
        scenario = run.scenario_of(
            control_rate_hz=config.control_rate_hz, trajectory=self.trajectory(settings)
        )
        ratio = scenario.physics_rate_hz / scenario.control_rate_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise SpecError(
                f"physics_rate_hz: {scenario.physics_rate_hz:g} Hz is not a whole multiple "
                f"of the control rate {scenario.control_rate_hz:g} Hz"
            )
        return run.controller.law, scenario, config


def project_version() -> str:
    """The project's version (pyproject.toml beside the package, else the installed one)."""
    try:
        with open(ROOT / "pyproject.toml", "rb") as f:
            return str(tomllib.load(f)["project"]["version"])
    except (OSError, KeyError, tomllib.TOMLDecodeError):
        from importlib.metadata import PackageNotFoundError, version

        try:
            return version("amsitl")
        except PackageNotFoundError:
            return "unknown"


def code_commit() -> str:
    """The git commit of the code (``-dirty`` with uncommitted changes), or "" outside git."""
    try:
        head = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "--short=12", "HEAD"],
            capture_output=True, text=True, timeout=10, check=True,
        ).stdout.strip()  # fmt: skip
        dirty = subprocess.run(
            ["git", "-C", str(ROOT), "diff", "--quiet", "HEAD", "--"], timeout=10
        ).returncode
    except (OSError, subprocess.SubprocessError):
        return ""
    return head + ("-dirty" if dirty else "")
