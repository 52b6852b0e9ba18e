"""`amsitl sitl` names the plant when its physics diverged, not the controller that lost it."""

from __future__ import annotations

import io
import sys
import threading
import time

import pytest

from deploy import sitl
from deploy.run_config import RunConfig, RunConfigError
from deploy.sitl import Launcher, SitlOutcome, start_child
from deploy.sitl_config import SitlConfig


def _child(name: str, lines: list[str], *, after_s: float, code: int, cwd):
    script = (
        "import sys, time\n"
        f"for line in {lines!r}: print(line, file=sys.stderr, flush=True)\n"
        f"time.sleep({after_s})\n"
        f"sys.exit({code})\n"
    )
    return start_child(name, [sys.executable, "-c", script], cwd=cwd)


def _supervise(tmp_path, *, plant: tuple, controller: tuple) -> SitlOutcome:
    launcher = Launcher(SitlConfig(out_dir=tmp_path, mode="autostart"), log=io.StringIO())
    (p_lines, p_after, p_code), (c_lines, c_after, c_code) = plant, controller
    launcher.children = [
        _child("plant", p_lines, after_s=p_after, code=p_code, cwd=tmp_path),
        _child("controller", c_lines, after_s=c_after, code=c_code, cwd=tmp_path),
    ]
    connected = threading.Event()
    connected.set()
    threads = [
        threading.Thread(target=sitl._forward, args=(c, io.StringIO(), connected), daemon=True)
        for c in launcher.children
    ]
    for t in threads:
        t.start()
    outcome = SitlOutcome(code=sitl.EXIT_CHILD_FAILED)
    try:
        outcome.code = launcher._supervise(connected, time.monotonic(), outcome)
    finally:
        for c in launcher.children:
            c.stop()
    return outcome


DIVERGED = "amsitl plant: error: physics diverged in the frame ending at t=1.205 s: MuJoCo warning"


def test_a_diverged_plant_is_named_though_the_controller_failed_first(tmp_path) -> None:
    # Given a plant that says it diverged and exits 6 after writing its record (0.5 s),
    # and a controller that loses it and exits 1 at once
    outcome = _supervise(
        tmp_path,
        plant=([DIVERGED, "amsitl plant: stopping: physics diverged"], 0.5, 6),
        controller=(["amsitl controller: error: the plant is gone"], 0.0, 1),
    )
    # Then run.error names the plant, its code and its error line
    assert outcome.code == sitl.EXIT_CHILD_FAILED
    assert outcome.error.startswith("the plant (pid ")
    assert "exited with code 6 (physics diverged); its last message: " + DIVERGED in outcome.error


def test_a_controller_failure_is_still_the_controllers(tmp_path) -> None:
    # Given a controller that fails and a plant that then times out waiting for it (exit 3)
    outcome = _supervise(
        tmp_path,
        plant=(["amsitl plant: error: lockstep timeout"], 0.3, 3),
        controller=(["amsitl controller: error: boom"], 0.0, 1),
    )
    assert outcome.error.startswith("the controller (pid ")
    assert "exited with code 1; its last message: amsitl controller: error: boom" in outcome.error


def test_the_plants_fault_codes_and_the_default_integrator_are_the_plants() -> None:
    from plant.mjcf import DEFAULT_INTEGRATOR
    from plant.node import EXIT_CRASHED, EXIT_DIVERGED

    assert sitl._PLANT_FAULTS == {EXIT_DIVERGED: "physics diverged", EXIT_CRASHED: "crashed"}
    assert SitlConfig().run.plant.integrator == DEFAULT_INTEGRATOR
    rk4 = RunConfig().with_values({"integrator": "RK4"})
    assert "--integrator" in (cmd := SitlConfig(run=rk4).plant_command())
    assert cmd[cmd.index("--integrator") + 1] == "RK4"
    with pytest.raises(
        RunConfigError, match=r"plant\.integrator: integrator must be one of implicit"
    ):
        RunConfig().with_values({"integrator": "rk4"})
