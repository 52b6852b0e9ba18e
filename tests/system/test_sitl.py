"""System tests of ``amsitl sitl``: plant and controller as real processes on 127.0.0.1.

* The whole chain: ``amsitl sitl`` with the mission client flies a short helix
  end to end, prints the vehicle's figures and writes them with the truth's.
* Equivalence (``--no-mission``): the scenario through the two processes in strict lockstep gives
  the in-process run's series (same seed) to 1e-9 — in fact bit for bit — and
  two SITL runs are identical.
* Supervision: killing the controller mid-run makes the launcher exit non-zero
  within a few seconds naming it, and no process of the run survives.
* Restart: a plant whose controller died accepts a new controller.

Every process is started by a fixture that kills it by PID (or process group)
in a finally; every wait has a wall-clock bound; Zenoh runs in peer mode on
loopback with scouting off (`bridge.zenoh_link`).
"""

from __future__ import annotations

import json
import os
import random
import re
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from controller.plant_link import EXIT_PLANT_GONE
from deploy.run_config import RunConfig
from deploy.scenario import Scenario, metrics, run_in_process
from deploy.sitl import Launcher, free_instance
from deploy.sitl_config import SitlConfig
from tests.support.ports import free_udp_ports
from tests.support.processes import REPO, Lines, alive

SIM_S = 2.5  # simulated seconds of the equivalence runs


# --------------------------------------------------------------- equivalence


def _launch(tmp_path: Path, name: str, seed: int, **settings) -> tuple[dict, dict]:
    """One SITL run through `Launcher` (children killed in its finally); (results, log arrays)."""
    import io

    out = tmp_path / name
    config = SitlConfig(
        run=RunConfig().with_values({"duration_s": SIM_S, "seed": seed, **settings}),
        out_dir=out,
        instance=free_instance(),
        lockstep_timeout_s=10.0,  # a loaded CI machine must not turn a slow frame into a failure
        mode="autostart",  # --no-mission: the controller --autostarts the helix at t = 0
        rerun="",
    )
    sink = io.StringIO()
    outcome = Launcher(config, log=sink).launch()
    assert outcome.code == 0, sink.getvalue()
    assert not any(alive(pid) for pid in outcome.pids)
    assert json.loads((out / "results.json").read_text()) == json.loads(json.dumps(outcome.results))
    return outcome.results, outcome.log.arrays()


def test_sitl_equals_the_in_process_run_and_repeats_itself(tmp_path) -> None:
    # Given the same law, seed and duration
    seed = 3
    # When the scenario runs in-process and twice through the processes
    reference = run_in_process("adaptive", Scenario(seed=seed, duration_s=SIM_S))
    first, a = _launch(tmp_path, "first", seed)
    second, b = _launch(tmp_path, "second", seed)
    ref = reference.arrays()
    # Then the end-effector error series agree with the in-process run to 1e-9
    assert a["ee_pos_err_m"].shape == ref["ee_pos_err_m"].shape == (500,)
    np.testing.assert_allclose(a["ee_pos_err_m"], ref["ee_pos_err_m"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(a["ee_ori_err_rad"], ref["ee_ori_err_rad"], rtol=0, atol=1e-9)
    # (bit for bit, in fact, in every series: the runs share their code and their bits)
    for key in ref:
        assert np.array_equal(a[key], ref[key]), key
    # and the two SITL runs are identical
    for key in a:
        assert np.array_equal(a[key], b[key]), key
    # and results.json carries reproduce's layout for the law plus the health of both processes
    expected = metrics(reference)
    assert {k: first["adaptive"][k] for k in expected} == expected
    assert first["scenario"] == {"seed": seed, "duration_s": SIM_S}
    plant = first["health"]["plant"]
    assert plant["frames"] == 501 and plant["timeouts"] == 0 and plant["stale_arm"] == 0
    assert first["health"]["controller"]["invalid_pose"] == 0
    assert second["health"]["plant"]["answers"] == plant["answers"]


def test_sitl_with_a_payload_equals_the_in_process_run(tmp_path) -> None:
    # An unmodelled 0.1 kg 5 cm beyond the end-effector, in the plant process only
    payload = {"payload_kg": 0.1, "payload_offset_m": (0.0, 0.0, 0.05)}
    reference = run_in_process("adaptive", Scenario(seed=1, duration_s=SIM_S, **payload)).arrays()
    _, a = _launch(tmp_path, "payload", 1, **payload)
    for key in reference:
        assert np.array_equal(a[key], reference[key]), key
    bare = run_in_process("adaptive", Scenario(seed=1, duration_s=SIM_S)).arrays()
    assert not np.array_equal(a["ee_pos_err_m"], bare["ee_pos_err_m"])  # and it does weigh


# ------------------------------------------------------------------ the chain


def test_sitl_flies_a_short_helix_end_to_end_and_prints_its_figures(procs, tmp_path) -> None:
    # Given the whole chain with a short helix (half a turn in 10 s, 2 s of hover): the
    # example run configuration's, its seed and payload overridden on the command line
    # (tests/unit/test_run_config.py: --turns 0.5 --helix-duration 10 --hover 2 is the same)
    n = free_instance()
    (gcs_port,) = free_udp_ports(1, start=random.randrange(20000, 32000))
    t0 = time.monotonic()
    launcher = procs.start(
        "sitl", "--instance", str(n), "--gcs-port", str(gcs_port), "--out", str(tmp_path),
        "--run-config", str(REPO / "docs" / "run.example.toml"), "--seed", "0",
        "--payload-kg", "0",
        stdout=True,
    )  # fmt: skip
    lines = Lines(launcher)
    m = lines.wait_for(r"started the plant \(pid (\d+)\) and the controller \(pid (\d+)\) "
                       r"and the mission client \(pid (\d+)\)")  # fmt: skip
    procs.pids += [int(g) for g in m.groups()]
    stdout: list[bytes] = []
    reader = threading.Thread(target=lambda: stdout.append(launcher.stdout.read()), daemon=True)
    reader.start()
    # When it runs to the end
    code = launcher.wait(timeout=80.0)
    wall_s = time.monotonic() - t0
    reader.join(5.0)
    # Then it exits 0, the mission client printed the vehicle's figures on stdout
    assert code == 0, lines.text()
    text = b"".join(stdout).decode()
    assert "mission complete: 5/5 items" in text, text
    assert re.search(r"end-effector position error: peak \d+\.\d+ cm, RMS \d+\.\d+ cm", text)
    # and results.json holds them beside the truth over the 12 s mission
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["run"] == {
        "complete": True, "exit_code": 0, "error": None, "flown_s": pytest.approx(11.995)
    }  # fmt: skip
    assert results["scenario"]["duration_s"] == 12.0 and results["scenario"]["seed"] == 0
    assert results["scenario"]["mission"] == ["helix", "--turns", "0.5", "--duration", "10.0",
                                              "--hover", "2.0"]  # fmt: skip
    assert results["adaptive"]["control_steps"] == 2400
    vehicle = results["mission"]["figures_from_vehicle"]
    truth = results["adaptive"]
    # The vehicle's figure is its estimate's error, rounded to 0.01 cm: the estimate's noise
    # adds in quadrature (measured 2.7 mm against the truth's 2.35 mm; 2.4 mm with the
    # observer's wrist poles at 15 rad/s), so it reads high, never far below.
    assert 0.9 * truth["ee_pos_err_rms_m"] <= vehicle["pos_rms_m"]
    assert vehicle["pos_rms_m"] <= 1.3 * truth["ee_pos_err_rms_m"] + 5e-5
    assert results["mission"]["wall_s_to_completion"] < wall_s
    # and the children are gone, and the Rerun recording was written: one file, the
    # processes' shares merged into it
    assert not any(alive(pid) for pid in procs.pids)
    assert sorted(p.name for p in tmp_path.glob("*.rrd")) == ["run.rrd"]
    # with one sample per simulated frame from each process (Rerun's own reader)
    from bridge import rerun_scene as scene
    from tests.support.rerun_rows import rows_per_entity

    rows = rows_per_entity(tmp_path / "run.rrd")
    simulated = round(results["health"]["plant"]["sim_time_s"] / 0.005)  # frames simulated
    assert rows[f"/{scene.SCALAR_SERIES['rotor_forces_n'][0]}"] == simulated  # the plant's
    assert rows[f"/{scene.SCALAR_SERIES['ee_pos_err_m'][0]}"] == simulated  # the controller's
    assert rows[f"/{scene.VEHICLE}"] == simulated // 4  # 3D decimated by 4


# --------------------------------------------------------------- supervision


def test_killing_the_controller_stops_the_launcher_with_no_orphan(procs, tmp_path) -> None:
    # Given a long SITL run that has started flying
    n = free_instance()
    launcher = procs.start(
        "sitl", "--no-mission", "--no-rerun", "--duration", "60", "--instance", str(n),
        "--out", str(tmp_path),
    )  # fmt: skip
    lines = Lines(launcher)
    m = lines.wait_for(r"started the plant \(pid (\d+)\) and the controller \(pid (\d+)\)")
    plant_pid, ctrl_pid = int(m.group(1)), int(m.group(2))
    procs.pids += [plant_pid, ctrl_pid]
    lines.wait_for(r"plant and controller connected")
    time.sleep(0.5)  # let it fly a little
    # When the controller is killed
    t_kill = time.monotonic()
    os.kill(ctrl_pid, signal.SIGKILL)
    # Then the launcher exits non-zero within a few seconds, naming the controller
    code = launcher.wait(timeout=10.0)
    assert time.monotonic() - t_kill < 5.0
    assert code != 0
    assert re.search(r"the controller \(pid \d+\) exited with code -9", lines.text()), lines.text()
    # and neither child is left behind
    assert not alive(plant_pid) and not alive(ctrl_pid)
    # and results.json, if the records hold a flown step, says the run is incomplete
    if (tmp_path / "results.json").exists():
        run = json.loads((tmp_path / "results.json").read_text())["run"]
        assert run["complete"] is False and "the controller (pid" in run["error"]


def test_ctrl_c_stops_the_launcher_and_both_children(procs, tmp_path) -> None:
    # Given a SITL run that has started flying
    n = free_instance()
    launcher = procs.start(
        "sitl", "--no-mission", "--no-rerun", "--duration", "60", "--instance", str(n),
        "--out", str(tmp_path),
    )  # fmt: skip
    lines = Lines(launcher)
    m = lines.wait_for(r"started the plant \(pid (\d+)\) and the controller \(pid (\d+)\)")
    pids = [int(m.group(1)), int(m.group(2))]
    procs.pids += pids
    lines.wait_for(r"plant and controller connected")
    # When it gets Ctrl-C
    launcher.send_signal(signal.SIGINT)
    # Then it exits 128 + SIGINT within a few seconds, and its children are gone
    assert launcher.wait(timeout=10.0) == 128 + signal.SIGINT
    assert "SIGINT: stopping the plant and the controller" in lines.text()
    assert not any(alive(pid) for pid in pids)


def _health(lines: Lines, key: str) -> list[int]:
    return [int(v) for v in re.findall(rf"\b{key}=(\d+)", lines.text())]


def test_a_restarted_controller_is_accepted(procs) -> None:
    # Given a strict plant that waits up to 20 s for a lost controller, and a controller
    n = free_instance()
    plant = procs.start("plant", "--instance", str(n), "--timeout", "20", "--health-period", "0.2")
    plant_lines = Lines(plant)
    first = procs.start("controller", "--instance", str(n), "--autostart")
    plant_lines.wait_for(r"autopilot connected")
    plant_lines.wait_for(r"health .*frames=([1-9]\d{2,})")  # >= 100 frames flown
    # When the controller dies and a new one starts
    mark = len(plant_lines.lines)
    os.kill(first.pid, signal.SIGKILL)
    first.wait(5.0)
    plant_lines.wait_for(r"autopilot disconnected", start=mark)
    frames_at_loss = max(_health(plant_lines, "frames"))
    second = procs.start("controller", "--instance", str(n), "--autostart")
    second_lines = Lines(second)
    plant_lines.wait_for(r"autopilot connected", start=mark)
    # Then the plant runs on with it: frames advance and it counts two connections
    deadline = time.monotonic() + 15.0
    while max(_health(plant_lines, "frames")) < frames_at_loss + 100:
        assert time.monotonic() < deadline, plant_lines.text()
        assert plant.poll() is None, plant_lines.text()
        time.sleep(0.1)
    assert max(_health(plant_lines, "connections")) == 2
    assert max(_health(plant_lines, "timeouts")) == 0
    # and the plant still flies (its health line), then stops cleanly
    plant.send_signal(signal.SIGTERM)
    assert plant.wait(5.0) == 0
    # and the controller, losing its plant (a close or a reset, whichever it meets), says so
    assert second.wait(10.0) == EXIT_PLANT_GONE, second_lines.text()
    assert re.search(r"error: .* at sim t=\d+\.\d+ s; exiting", second_lines.text())
