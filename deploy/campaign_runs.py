"""The runs of a campaign: the settings a spec can give, and what a run's settings build.

`SETTINGS` are the keys besides ``helix.<parameter>`` and ``gains.<table>.<name>``
(`deploy.campaign_spec`). `Inputs.build` turns a run's flat settings into the law,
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
import math
import subprocess
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bridge.robot_description import DEFAULT_PATH as ROBOT_PATH
from controller.config import DEFAULT_PATH as GAINS_PATH
from controller.config import ControllerConfig, GainsError
from controller.laws import LAW_NAMES
from deploy.scenario import Scenario
from plant import disturbances as dist
from plant.mjcf import DEFAULT_INTEGRATOR, INTEGRATORS
from plant.physics import MeasurementNoise

ROOT = Path(__file__).resolve().parent.parent
HELIX_PARAMETERS = (
    "radius_m", "rise_per_turn_m", "turns", "duration_s", "hover_s", "t_start_s",
    "start_angle_rad", "yaw_change_rad", "roll_change_rad",
)  # fmt: skip


class SpecError(ValueError):
    """A campaign spec that cannot run as written; the message names the key."""


def is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class Setting:
    """One settable key: its type (``int float bool str vec3 pair``), default and range check."""

    kind: str
    default: Any
    check: Callable[[Any], str] = lambda v: ""  # returns what is wrong, "" if nothing
    nullable: bool = False  # default None allowed (TOML has no null: never written)


def _at_least(lo: float, strict: bool = False) -> Callable[[Any], str]:
    def check(v: float) -> str:
        ok = v > lo if strict else v >= lo
        return "" if ok else f"must be {'>' if strict else '>='} {lo:g}, got {v!r}"

    return check


def _one_of(options: tuple[str, ...]) -> Callable[[Any], str]:
    return lambda v: "" if v in options else f"must be one of {', '.join(options)}; got {v!r}"


def _outage(v: list) -> str:
    return "" if 0 <= v[0] < v[1] else f"must be [start, end] with 0 <= start < end, got {v!r}"


SETTINGS: dict[str, Setting] = {
    "seed": Setting("int", 0, _at_least(0)),
    "law": Setting("str", "adaptive", _one_of(LAW_NAMES)),
    "duration_s": Setting("float", None, _at_least(0.0, strict=True), nullable=True),
    "physics_rate_hz": Setting("float", 1000.0, _at_least(0.0, strict=True)),
    "wire_float32": Setting("bool", True),
    "true_velocities": Setting("bool", False),
    "pose_outage_s": Setting("pair", None, _outage, nullable=True),
    "payload_kg": Setting("float", 0.0, _at_least(0.0)),
    "payload_offset_m": Setting("vec3", [0.0, 0.0, 0.0]),
    "disturbance_gain": Setting("float", 1.0, _at_least(0.0)),  # scales K_w of eq. (73)
    "disturbance_start_s": Setting("float", dist.AERO_ONSET_S, _at_least(0.0)),  # t_w
    "pose_noise_scale": Setting("float", 1.0, _at_least(0.0)),  # scales the Sec. 6 stds
    "friction_gain": Setting("float", 1.0, _at_least(0.0)),  # scales F of eq. (74)
    "waypoints": Setting("str", None, nullable=True),  # a pose-waypoint CSV file
    "integrator": Setting("str", DEFAULT_INTEGRATOR, _one_of(INTEGRATORS)),  # MuJoCo's
}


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
        helix = {k[6:]: v for k, v in settings.items() if k.startswith("helix.")}
        path = settings.get("waypoints")
        if not helix and not path:
            return None
        ident = json.dumps([helix, path], sort_keys=True)
        if ident not in self._trajectories:
            from deploy.scenario import case_study_start_pose
            from mission.client import MissionFileError, read_waypoint_file
            from mission.trajectory import HelixTrajectory, TrajectoryError

            try:
                if path:
                    traj = read_waypoint_file(self.spec_dir / path)
                else:
                    p0, R0 = case_study_start_pose()
                    traj = HelixTrajectory(p0_W_m=p0, R0_WE=R0, **helix)
            except MissionFileError as exc:
                raise SpecError(f"waypoints: {exc}") from None
            except TrajectoryError as exc:
                raise SpecError(f"helix: {exc}") from None
            self._trajectories[ident] = traj
        return self._trajectories[ident]

    def build(self, settings: dict) -> tuple[str, Scenario, ControllerConfig]:
        """(law, scenario, controller config) of one run's settings; SpecError if they do not build."""
        s = settings
        config = self.config(s)
        nominal = MeasurementNoise()
        k = s["pose_noise_scale"]
        scenario = Scenario(
            seed=s["seed"],
            duration_s=s["duration_s"],
            physics_rate_hz=s["physics_rate_hz"],
            control_rate_hz=config.control_rate_hz,
            noise=MeasurementNoise(
                vehicle_position_m=nominal.vehicle_position_m * k,
                vehicle_orientation_rad=nominal.vehicle_orientation_rad * k,
                joint_rad=nominal.joint_rad * k,
            ),
            disturbances=dist.DisturbanceConfig(
                force_gain=dist.AERO_FORCE_GAIN * s["disturbance_gain"],
                torque_gain=dist.AERO_TORQUE_GAIN * s["disturbance_gain"],
                t_w_s=s["disturbance_start_s"],
                joint_friction_gain=dist.JOINT_FRICTION_GAIN * s["friction_gain"],
            ),
            true_velocities=s["true_velocities"],
            wire_float32=s["wire_float32"],
            pose_outage_s=None if s["pose_outage_s"] is None else tuple(s["pose_outage_s"]),
            payload_kg=s["payload_kg"],
            payload_offset_m=tuple(s["payload_offset_m"]),
            trajectory=self.trajectory(s),
            integrator=s["integrator"],
        )
        ratio = scenario.physics_rate_hz / scenario.control_rate_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise SpecError(
                f"physics_rate_hz: {scenario.physics_rate_hz:g} Hz is not a whole multiple "
                f"of the control rate {scenario.control_rate_hz:g} Hz"
            )
        return s["law"], scenario, config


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
