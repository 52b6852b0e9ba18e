"""Reading a gains TOML file into a `controller.config.ControllerConfig`.

The one place the controller's gains come from a file: ``controller/gains.toml`` by default
(Tables III-IV and the documented departures, docs/assumptions.md), or a file of the same
layout (``amsitl controller --config``, the run configuration's ``controller.gains``).
"""

from __future__ import annotations

import tomllib
from pathlib import Path

from controller.config import ControllerConfig

DEFAULT_PATH = Path(__file__).with_name("gains.toml")


def load_gains(path: str | Path = DEFAULT_PATH) -> ControllerConfig:
    """Read and validate the gains TOML file ``path``.

    Raises
    ------
    controller.config.GainsError : a value is missing or malformed (the message names it).
    OSError, tomllib.TOMLDecodeError : the file cannot be read or is not TOML.
    """
    with open(path, "rb") as f:
        return ControllerConfig.from_dict(tomllib.load(f), source=str(path))
