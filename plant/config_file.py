"""`amsitl plant --config FILE`: the plant's settings from a TOML file.

Top-level keys are the long options of ``amsitl plant`` without the leading
dashes (``lockstep = "px4"``, ``frame-period-ms = 4``, ``stale-action = "limp"``):
they replace the options' defaults, and options given on the command line still
win. Four tables set what has no option:

``[pose_noise]``     `plant.physics.MeasurementNoise` (the ODOMETRY feed, paper Sec. 6)
``[sensor_noise]``   `plant.sensors.SensorNoise` (IMU, magnetometer, barometer, GPS)
``[disturbances]``   `plant.disturbances.DisturbanceConfig` (eq. 73-74)
``[motor]``          `plant.motor.MotorCurve`: the rotors' thrust and drag coefficients and
                     top speed, each defaulting to ``bridge/robot.toml``'s (which the
                     controller keeps believing: a mismatched motor)

Unknown keys, wrong types and out-of-range values are errors naming the key.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from bridge.robot_description import RobotDescription
from plant.disturbances import DisturbanceConfig, DisturbanceConfigError
from plant.motor import MotorCurve
from plant.physics import MeasurementNoise
from plant.sensors import SensorConfigError, SensorNoise

#: Table name -> the defaults its keys replace (the motor's: the robot description's rotors).
TABLES = {
    "pose_noise": MeasurementNoise,
    "sensor_noise": SensorNoise,
    "disturbances": DisturbanceConfig,
    "motor": lambda: MotorCurve.from_description(RobotDescription.load()),
}


class PlantFileError(ValueError):
    """The plant's config file cannot be used (the message names the key)."""


@dataclass(frozen=True)
class PlantFile:
    """A parsed plant config file.

    Attributes
    ----------
    option_defaults : {argparse dest: value} for the plant parser's options.
    pose_noise, sensor_noise, disturbances, motor : the tables' settings, None when absent.
    """

    option_defaults: dict[str, Any]
    pose_noise: MeasurementNoise | None = None
    sensor_noise: SensorNoise | None = None
    disturbances: DisturbanceConfig | None = None
    motor: MotorCurve | None = None


def _table(name: str, raw: Any) -> Any:
    if not isinstance(raw, dict):
        raise PlantFileError(f"[{name}] must be a table")
    defaults = TABLES[name]()
    known = [f.name for f in fields(defaults)]
    for key, value in raw.items():
        if key not in known:
            raise PlantFileError(f"[{name}] {key}: unknown (known: {', '.join(known)})")
        if isinstance(getattr(defaults, key), bool):
            ok, what = isinstance(value, bool), "true or false"
        else:
            ok, what = isinstance(value, int | float) and not isinstance(value, bool), "a number"
        if not ok:
            raise PlantFileError(f"[{name}] {key}: expected {what}, got {value!r}")
    try:
        return dataclasses.replace(defaults, **raw)
    except (DisturbanceConfigError, SensorConfigError, ValueError, TypeError) as exc:
        raise PlantFileError(f"[{name}]: {exc}") from None


def load_plant_file(path: str | Path, *, option_types: dict[str, type | None]) -> PlantFile:
    """Read and check a plant config file.

    Parameters
    ----------
    path : the TOML file.
    option_types : {argparse dest: type} of the plant parser's options (None: a flag
        or a string option), so that values are checked before argparse sees them.
    """
    try:
        with open(path, "rb") as f:
            raw = tomllib.load(f)
    except OSError as exc:
        raise PlantFileError(f"cannot read {path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise PlantFileError(f"{path}: {exc}") from None
    tables: dict[str, Any] = {}
    options: dict[str, Any] = {}
    for key, value in raw.items():
        if key in TABLES:
            tables[key] = _table(key, value)
            continue
        dest = key.replace("-", "_")
        if dest not in option_types or dest == "config":
            raise PlantFileError(f"{key}: not an option of amsitl plant (see amsitl plant --help)")
        kind = option_types[dest]
        if kind in (int, float) and (isinstance(value, bool) or not isinstance(value, int | float)):
            raise PlantFileError(f"{key}: expected a number, got {value!r}")
        if kind is int and not isinstance(value, int):
            raise PlantFileError(f"{key}: expected an integer, got {value!r}")
        options[dest] = float(value) if kind is float else value
    return PlantFile(option_defaults=options, **tables)
