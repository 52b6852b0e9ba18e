"""The system tests' rigs: processes killed by PID in a finally, the plant process and its
fake autopilot's hover controls. Every wait a rig makes is bounded."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator

import numpy as np
import pytest

from bridge.robot_description import RobotDescription
from deploy.sitl import free_instance
from tests.support.plant_rig import FakeAutopilot, Hover, PlantProcess
from tests.support.processes import REPO, Procs


@pytest.fixture
def procs() -> Iterator[Procs]:
    """`Procs` for one test: whatever it started (and the PIDs it reported) is killed after."""
    p = Procs()
    try:
        yield p
    finally:
        p.cleanup()


@pytest.fixture(scope="module")
def hover() -> Hover:
    """The hover controls of the MJCF ``hover`` keyframe, as the fake autopilot sends them."""
    from plant.mjcf import load_model

    desc = RobotDescription.load()
    ctrl = load_model(desc).key("hover").ctrl
    return Hover(motors=np.sqrt(ctrl[:8] / desc.max_rotor_force_n), tau_nm=ctrl[8:14].copy())


@pytest.fixture
def start_plant() -> Iterator:
    """``start_plant(*args)``: an ``amsitl plant`` on a free instance, SIGKILLed after the test."""
    started: list[PlantProcess] = []

    def start(*args: str) -> PlantProcess:
        n = free_instance()
        cmd = [sys.executable, "-m", "deploy.cli", "plant", "--instance", str(n), *args]
        proc = subprocess.Popen(
            cmd,
            cwd=REPO,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        started.append(PlantProcess(proc, n))
        return started[-1]

    try:
        yield start
    finally:
        for p in started:
            if p.proc.poll() is None:
                os.kill(p.proc.pid, signal.SIGKILL)
                p.proc.wait(5.0)


@pytest.fixture
def peers() -> Iterator[list[FakeAutopilot]]:
    """A list the test appends its fake autopilots to; each is closed after the test."""
    made: list[FakeAutopilot] = []
    try:
        yield made
    finally:
        for p in made:
            p.close()
