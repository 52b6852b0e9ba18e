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


def pytest_ignore_collect(collection_path: Path, config) -> bool | None:
    """With ``-m`` naming one tier alone, the other tiers' folders are not even imported.

    They hold none of its tests (the marker is the folder), and importing them (MAVSDK,
    Zenoh, Ray, ...) is most of what collecting them costs: ``pytest -m unit`` stays fast.
    """
    tier = config.getoption("markexpr")
    if tier in TIERS and collection_path.parent == TESTS and collection_path.name in TIERS:
        return collection_path.name != tier or None
    return None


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
