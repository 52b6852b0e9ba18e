"""The run configuration: what one run flies (plant, controller, mission, scenario), typed.

One definition for `amsitl sitl`, `amsitl reproduce` and `amsitl campaign`. Each setting
is a field of a frozen section dataclass whose metadata (`Meta`: kind, unit, bounds,
choices, help, command-line flag, the commands that take it) generates everything else:
the TOML loader (`load_run_config`), the command-line options and their merge over a file
(`deploy.run_options`), the campaign's settable keys (`deploy.campaign_runs.SETTINGS`)
and the checks, which every construction runs. A file::

    [plant]
    payload_kg = 0.25
    [controller]
    law = "pid"
    [mission.helix]
    turns = 1.0
    [scenario]
    seed = 3

A setting's name is its dotted path (``plant.payload_kg``); its campaign key drops the
section (``payload_kg``, ``helix.turns``: `deploy.run_meta.Entry.key`). Every error names
the setting; the metadata and the one check of a value are `deploy.run_meta`.
Only numpy-free modules are imported here (``amsitl --help`` builds its options from it);
the defaults that live elsewhere are pinned equal by tests/unit/test_run_config.py.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from deploy.run_meta import (
    IN_PROCESS,
    Entry,
    RunConfigError,
    coerce,
    setting,
)


def _law_names() -> tuple[str, ...]:
    from controller.laws import LAW_NAMES

    return LAW_NAMES


def _integrator_problem(name: str) -> str:
    # The plant's own check and words (plant.mjcf.check_integrator), imported only to check.
    from plant.mjcf import IntegratorError, check_integrator

    try:
        check_integrator(name)
    except IntegratorError as exc:
        return str(exc)
    return ""


def _ordered_window(v: list | tuple) -> str:
    return (
        "" if 0 <= v[0] < v[1] else f"must be [start, end] with 0 <= start < end, got {list(v)!r}"
    )


# ------------------------------------------------------------------ the sections


@dataclass(frozen=True)
class PlantSettings:
    """The simulated vehicle: what the plant is, beyond `bridge/robot.toml`."""

    payload_kg: float = setting(
        0.0, "float", "unmodelled point mass on the last link, in the plant only",
        unit="kg", low=0.0, flag="--payload-kg",
    )  # fmt: skip
    payload_offset_m: tuple[float, float, float] = setting(
        (0.0, 0.0, 0.0), "vec3", "its offset from the end-effector origin, end-effector axes",
        unit="m", flag="--payload-offset",
    )  # fmt: skip
    integrator: str = setting(
        "implicit", "str", "MuJoCo's integrator (docs/assumptions.md, Integrator)",
        extra=_integrator_problem, flag="--integrator",
    )  # fmt: skip
    physics_rate_hz: float = setting(
        1000.0, "float", "physics rate", unit="Hz", low=0.0, strict=True, commands=IN_PROCESS
    )
    disturbance_gain: float = setting(
        1.0, "float", "scales K_w of eq. (73)", low=0.0, commands=IN_PROCESS
    )
    disturbance_start_s: float = setting(
        20.0, "float", "t_w of eq. (73)", unit="s", low=0.0, commands=IN_PROCESS
    )
    pose_noise_scale: float = setting(
        1.0, "float", "scales the Sec. 6 pose-feed noise stds", low=0.0, commands=IN_PROCESS
    )
    friction_gain: float = setting(
        1.0, "float", "scales F of eq. (74)", low=0.0, commands=IN_PROCESS
    )

    def __post_init__(self) -> None:
        _check_section(self, "plant")


@dataclass(frozen=True)
class ControllerSettings:
    """The controller: its law and its gains."""

    law: str = setting(
        "adaptive", "str", "the control law", choices=_law_names, flag="--law",
        flag_commands=("sitl",),
    )  # fmt: skip
    gains: str | None = setting(
        None, "str", "the gains TOML (default controller/gains.toml; a campaign sets "
        "gains.<table>.<name>)", nullable=True, flag="--config", flag_commands=("sitl",),
        commands=("sitl",),
    )  # fmt: skip

    def __post_init__(self) -> None:
        _check_section(self, "controller")


_HELIX = "helix parameter of mission.trajectory.HelixTrajectory (unset: the paper's)"


@dataclass(frozen=True)
class HelixSettings:
    """The helix's parameters (`mission.trajectory.HelixTrajectory`); None: the paper's.

    Their ranges are the trajectory's own (it checks them when it is built).
    """

    radius_m: float | None = setting(None, "float", _HELIX, unit="m", nullable=True)
    rise_per_turn_m: float | None = setting(None, "float", _HELIX, unit="m", nullable=True)
    turns: float | None = setting(
        None, "float", "helix turns (3.25)", nullable=True, flag="--turns"
    )
    duration_s: float | None = setting(
        None, "float", "helix motion time (55)", unit="s", nullable=True, flag="--helix-duration"
    )
    hover_s: float | None = setting(
        None, "float", "helix final hover (5)", unit="s", nullable=True, flag="--hover"
    )
    t_start_s: float | None = setting(None, "float", _HELIX, unit="s", nullable=True)
    start_angle_rad: float | None = setting(None, "float", _HELIX, unit="rad", nullable=True)
    yaw_change_rad: float | None = setting(None, "float", _HELIX, unit="rad", nullable=True)
    roll_change_rad: float | None = setting(None, "float", _HELIX, unit="rad", nullable=True)

    def __post_init__(self) -> None:
        _check_section(self, "mission.helix")

    def given(self) -> dict[str, float]:
        """The parameters set, by `HelixTrajectory`'s names."""
        return {
            f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None
        }


@dataclass(frozen=True)
class MissionSettings:
    """The end-effector reference: the paper's helix, a modified helix or a waypoint file."""

    waypoints: str | None = setting(
        None, "str", "a pose-waypoint CSV file (the format of `amsitl mission fly FILE`)",
        nullable=True, flag="--mission-file",
    )  # fmt: skip
    helix: HelixSettings = field(default_factory=HelixSettings)

    def __post_init__(self) -> None:
        _check_section(self, "mission")
        if self.waypoints is not None and self.helix.given():
            raise RunConfigError("mission.waypoints: cannot be set together with mission.helix.*")

    @property
    def is_default(self) -> bool:
        """The paper's helix."""
        return self == MissionSettings()

    def trajectory(self, base_dir: Path = Path(".")):
        """The reference (`mission.trajectory`); None for the paper's helix.

        ``base_dir``: where a relative waypoint file is read from.

        Raises
        ------
        RunConfigError
            ``mission.waypoints`` or ``mission.helix`` with the trajectory's reason.
        """
        return None if self.is_default else self._build(base_dir)

    def _build(self, base_dir: Path):
        from deploy.scenario import case_study_start_pose
        from mission.client import MissionFileError, read_waypoint_file
        from mission.trajectory import HelixTrajectory, TrajectoryError

        try:
            if self.waypoints is not None:
                return read_waypoint_file(Path(base_dir) / self.waypoints)
            p0, R0 = case_study_start_pose()
            return HelixTrajectory(p0_W_m=p0, R0_WE=R0, **self.helix.given())
        except MissionFileError as exc:
            raise RunConfigError(f"mission.waypoints: {exc}") from None
        except TrajectoryError as exc:
            raise RunConfigError(f"mission.helix: {exc}") from None

    def duration_s(self, base_dir: Path = Path(".")) -> float:
        """The mission's time [s] as its MAVLink items give it (what the vehicle flies).

        Raises
        ------
        RunConfigError
            If the trajectory does not build or does not fit the items.
        """
        from mission.decoding import decode
        from mission.encoding import encode

        try:
            return decode(encode(self._build(base_dir))).duration_s
        except RunConfigError:
            raise
        except ValueError as exc:  # EncodingError
            raise RunConfigError(f"mission: {exc}") from None

    def client_args(self) -> tuple[str, ...]:
        """The arguments of ``amsitl mission fly`` for this mission."""
        if self.waypoints is not None:
            return (self.waypoints,)
        args: list[str] = ["helix"]
        for name, value in self.helix.given().items():
            flag, to_flag = _CLIENT_FLAGS[name]
            args += [flag, repr(to_flag(value))]
        return tuple(args)


# HelixSettings name -> the mission client's flag (`amsitl mission fly helix`) and unit change.
_CLIENT_FLAGS: dict[str, tuple[str, Callable[[float], float]]] = {
    "radius_m": ("--radius", float),
    "rise_per_turn_m": ("--pitch", float),
    "turns": ("--turns", float),
    "duration_s": ("--duration", float),
    "hover_s": ("--hover", float),
    "t_start_s": ("--delay", float),
    "start_angle_rad": ("--start-angle-deg", math.degrees),
    "yaw_change_rad": ("--yaw-change-deg", math.degrees),
    "roll_change_rad": ("--roll-change-deg", math.degrees),
}


@dataclass(frozen=True)
class ScenarioSettings:
    """The run itself: noise seed, length, and the in-process run's modelling switches."""

    seed: int = setting(0, "int", "noise seed", low=0, flag="--seed")
    duration_s: float | None = setting(
        None, "float", "simulated time (unset: the mission's; amsitl sitl: with --no-mission "
        "only)", unit="s", low=0.0, strict=True, nullable=True, flag="--duration",
    )  # fmt: skip
    wire_float32: bool = setting(
        True, "bool", "model the MAVLink wire's float32 (pose feed, motor commands)",
        commands=IN_PROCESS,
    )  # fmt: skip
    true_velocities: bool = setting(
        False, "bool", "feed the law the true rates instead of the filtered ones",
        commands=IN_PROCESS,
    )  # fmt: skip
    pose_outage_s: tuple[float, float] | None = setting(
        None, "pair", "the pose feed off over [start, end)", unit="s", nullable=True,
        extra=_ordered_window, commands=IN_PROCESS,
    )  # fmt: skip

    def __post_init__(self) -> None:
        _check_section(self, "scenario")


@dataclass(frozen=True)
class RunConfig:
    """One run's settings by section (module notes); the defaults are the paper's Sec. 6."""

    plant: PlantSettings = field(default_factory=PlantSettings)
    controller: ControllerSettings = field(default_factory=ControllerSettings)
    mission: MissionSettings = field(default_factory=MissionSettings)
    scenario: ScenarioSettings = field(default_factory=ScenarioSettings)

    def value(self, name: str) -> Any:
        """A setting by its dotted name or its campaign key."""
        node: Any = self
        for part in entry(name).path:
            node = getattr(node, part)
        return node

    def with_values(self, values: dict[str, Any]) -> RunConfig:
        """A copy with settings replaced (by dotted name or campaign key), each checked."""
        by_path: dict[tuple[str, ...], Any] = {}
        for name, value in values.items():
            e = entry(name)
            by_path[e.path] = coerce(e, value)
        return _replace(self, (), by_path)

    def flat(self) -> dict[str, Any]:
        """The settings a campaign takes, by key (JSON-able: lists); helix.* only if set."""
        out = {}
        for e in entries():
            if "campaign" not in e.meta.commands:
                continue
            v = self.value(e.name)
            if e.key.startswith("helix.") and v is None:
                continue
            out[e.key] = list(v) if isinstance(v, tuple) else v
        return out

    def refused_by(self, command: str) -> list[str]:
        """The settings given a value ``command`` does not take (`Meta.commands`)."""
        return [
            e.name
            for e in entries()
            if command not in e.meta.commands and self.value(e.name) != e.default
        ]

    def check_command(self, command: str) -> None:
        """RunConfigError naming the first setting ``command`` does not take."""
        for name in self.refused_by(command):
            meta = entry(name).meta
            raise RunConfigError(
                f"{name}: amsitl {command} does not take it (only amsitl "
                f"{', amsitl '.join(meta.commands)})"
            )

    def scenario_of(self, *, control_rate_hz: float | None = None, trajectory=None):
        """The in-process run's `deploy.scenario.Scenario`.

        ``control_rate_hz``: the gains' (None: the scenario's default, the paper's gains');
        ``trajectory``: `MissionSettings.trajectory` (built by the caller, who may cache it).
        """
        from deploy.scenario import Scenario
        from plant import disturbances as dist
        from plant.physics import MeasurementNoise

        p, s = self.plant, self.scenario
        nominal = MeasurementNoise()
        k = p.pose_noise_scale
        rate = {} if control_rate_hz is None else {"control_rate_hz": control_rate_hz}
        return Scenario(
            seed=s.seed,
            duration_s=s.duration_s,
            physics_rate_hz=p.physics_rate_hz,
            **rate,
            noise=MeasurementNoise(
                vehicle_position_m=nominal.vehicle_position_m * k,
                vehicle_orientation_rad=nominal.vehicle_orientation_rad * k,
                joint_rad=nominal.joint_rad * k,
            ),
            disturbances=dist.DisturbanceConfig(
                force_gain=dist.AERO_FORCE_GAIN * p.disturbance_gain,
                torque_gain=dist.AERO_TORQUE_GAIN * p.disturbance_gain,
                t_w_s=p.disturbance_start_s,
                joint_friction_gain=dist.JOINT_FRICTION_GAIN * p.friction_gain,
            ),
            true_velocities=s.true_velocities,
            wire_float32=s.wire_float32,
            pose_outage_s=s.pose_outage_s,
            payload_kg=p.payload_kg,
            payload_offset_m=p.payload_offset_m,
            trajectory=trajectory,
            integrator=p.integrator,
        )


def _replace(node: Any, prefix: tuple[str, ...], by_path: dict) -> Any:
    """``node`` (a section) with the settings of ``by_path`` under ``prefix`` replaced."""
    changes = {}
    for f in fields(node):
        path = (*prefix, f.name)
        if path in by_path:
            changes[f.name] = by_path[path]
        elif "meta" not in f.metadata and any(p[: len(path)] == path for p in by_path):
            changes[f.name] = _replace(getattr(node, f.name), path, by_path)
    return dataclasses.replace(node, **changes) if changes else node


# ------------------------------------------------------------------ the entries


def _walk(cls: type, prefix: tuple[str, ...]) -> list[Entry]:
    out = []
    for f in fields(cls):
        if "meta" in f.metadata:
            out.append(Entry((*prefix, f.name), f.default, f.metadata["meta"]))
        else:  # a subsection
            out += _walk(f.default_factory, (*prefix, f.name))
    return out


@functools.cache
def entries() -> tuple[Entry, ...]:
    """Every setting of `RunConfig`, in section order."""
    return tuple(_walk(RunConfig, ()))


@functools.cache
def _by_name() -> dict[str, Entry]:
    out: dict[str, Entry] = {}
    for e in entries():
        out[e.name] = e
        out[e.key] = e
    return out


def entry(name: str) -> Entry:
    """The setting of a dotted name or campaign key; RunConfigError if there is none."""
    try:
        return _by_name()[name]
    except KeyError:
        raise RunConfigError(f"{name}: unknown setting{_near(name)}") from None


def _near(name: str) -> str:
    import difflib

    near = difflib.get_close_matches(name, [e.name for e in entries()], n=1)
    return f" (did you mean {near[0]!r}?)" if near else ""


def _check_section(section: Any, prefix: str) -> None:
    """Each setting of a section checked and typed in place (frozen: object.__setattr__)."""
    for f in fields(section):
        if "meta" not in f.metadata:
            continue
        e = Entry((*prefix.split("."), f.name), f.default, f.metadata["meta"])
        object.__setattr__(section, f.name, coerce(e, getattr(section, f.name)))


# ------------------------------------------------------------------ the file


def from_dict(raw: dict, *, source: str = "run config", base_dir: Path | None = None) -> RunConfig:
    """A `RunConfig` of nested tables (a TOML document); RunConfigError naming the key.

    ``base_dir``: a relative ``mission.waypoints`` is taken from there (made absolute).
    """
    values: dict[str, Any] = {}

    def walk(table: dict, prefix: str) -> None:
        for k, v in table.items():
            name = f"{prefix}{k}"
            if isinstance(v, dict):
                if not any(e.name.startswith(name + ".") for e in entries()):
                    raise RunConfigError(f"{source}: {name}: unknown table{_near(name)}")
                walk(v, name + ".")
            elif name not in {e.name for e in entries()}:
                raise RunConfigError(f"{source}: {name}: unknown setting{_near(name)}")
            else:
                values[name] = v

    walk(raw, "")
    if base_dir is not None and isinstance(values.get("mission.waypoints"), str):
        values["mission.waypoints"] = str((base_dir / values["mission.waypoints"]).absolute())
    try:
        return RunConfig().with_values(values)
    except RunConfigError as exc:
        raise RunConfigError(f"{source}: {exc}") from None


def load_run_config(path: str | Path) -> RunConfig:
    """Read a run-configuration TOML file (module notes); RunConfigError naming the key."""
    import tomllib

    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except OSError as exc:
        raise RunConfigError(f"{path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise RunConfigError(f"{path}: not TOML: {exc}") from None
    return from_dict(raw, source=str(path), base_dir=path.parent)
