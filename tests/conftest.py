"""Shared fixtures (the robot description and both engines' models, built once per session)
and the test tiers: every test is marked by the folder it lives in (pyproject's markers)."""

from __future__ import annotations

from pathlib import Path

import pytest

from bridge.robot_description import RobotDescription
from controller.allocation import Allocation
from controller.model import RobotModel

TESTS = Path(__file__).resolve().parent
#: The folders of tests/ that hold tests, each its tier's marker (`pytest -m unit`, ...).
TIERS = ("unit", "library", "system")


@pytest.hookimpl(tryfirst=True)  # before ``-m`` deselects by marker
def pytest_collection_modifyitems(config, items) -> None:
    for item in items:
        tier = item.path.resolve().relative_to(TESTS).parts[0]
        if tier not in TIERS:
            raise pytest.UsageError(f"{item.nodeid}: a test lives in one of tests/{TIERS}")
        item.add_marker(tier)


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
