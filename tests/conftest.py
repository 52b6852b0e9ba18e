"""Shared fixtures: the robot description and both engines' models (built once per session)."""

from __future__ import annotations

import numpy as np
import pytest

from bridge.robot_description import RobotDescription
from controller.allocation import Allocation
from controller.model import RobotModel


@pytest.fixture(scope="session")
def desc() -> RobotDescription:
    return RobotDescription.load()


@pytest.fixture(scope="session")
def robot(desc) -> RobotModel:
    return RobotModel(desc)


@pytest.fixture(scope="session")
def mj_model(desc):
    from plant.mjcf import load_model

    return load_model(desc)


@pytest.fixture(scope="session")
def allocation(desc) -> Allocation:
    return Allocation(desc)


def random_state(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A random configuration xi (|pitch| < 1.2 rad, clear of T's singularity) and rates."""
    xi = np.concatenate(
        (
            rng.uniform(-2.0, 2.0, 3),
            [rng.uniform(-np.pi, np.pi), rng.uniform(-1.2, 1.2), rng.uniform(-np.pi, np.pi)],
            rng.uniform(-2.0, 2.0, 6),
        )
    )
    return xi, rng.normal(scale=1.0, size=12)
