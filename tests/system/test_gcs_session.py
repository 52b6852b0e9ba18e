"""An operator's session: ``amsitl sitl --gcs`` flown from a real MAVProxy console on a pty.

The operator's steps of the README's "Fly it from a ground station", typed into
MAVProxy through a pseudo-terminal: connect, ``wp load`` the helix written by
``amsitl mission export``, ``arm throttle``, ``long MISSION_START``, wait for the
vehicle's completion STATUSTEXT, Ctrl-C the launcher. The plant's truth record
over the mission must give the figures ``amsitl sitl`` gives for the same
mission, flown beside it as the reference (strict lockstep: bit for bit).

A short helix (a quarter turn in 4 s, 1 s of hover), paced at 4x real time.
Every wait is bounded; every process is killed by PID / process group.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time

import pytest

from deploy.scenario import metrics
from deploy.sitl import free_instance
from deploy.sitl_results import merge_records
from mission.figures import parse_figures
from tests.support.ports import free_udp_ports, random_port_base
from tests.support.processes import MAVPROXY, REPO, Lines
from tests.support.pty_console import PtyConsole

HELIX = ("--turns", "0.25", "--duration", "4", "--hover", "1")
MISSION_S = 5.0


def _export(path) -> str:
    out = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "mission", "export", "helix", *HELIX,
         "--out", str(path)],
        cwd=REPO, capture_output=True, text=True, timeout=60, check=True,
    )  # fmt: skip
    return out.stdout


def test_an_operator_flies_the_exported_helix_from_mavproxy(procs, tmp_path) -> None:
    # Given the reference: `amsitl sitl` flying the same helix with its own mission client
    ref_n, n = free_instance(), free_instance()
    ref_gcs, gcs_port = free_udp_ports(2, start=random_port_base())
    sitl_helix = ["--turns", HELIX[1], "--helix-duration", HELIX[3], "--hover", HELIX[5]]
    reference = procs.start(
        "sitl", "--instance", str(ref_n), "--gcs-port", str(ref_gcs), "--no-rerun",
        "--out", str(tmp_path / "ref"), *sitl_helix,
    )  # fmt: skip
    ref_lines = Lines(reference)
    # and the helix exported for the station, and the ground-station run
    exported = _export(tmp_path / "helix.waypoints")
    assert "wrote 5 items (helix, 5.0 s)" in exported, exported
    launcher = procs.start(
        "sitl", "--gcs", "--instance", str(n), "--gcs-port", str(gcs_port), "--no-rerun",
        "--speed-factor", "4", "--out", str(tmp_path / "gcs"),
    )  # fmt: skip
    lines = Lines(launcher)
    m = lines.wait_for(r"started the plant \(pid (\d+)\) and the controller \(pid (\d+)\)", 60)
    procs.pids += [int(g) for g in m.groups()]
    lines.wait_for(r"the vehicle waits disarmed in HOLD", 60)
    # MAVProxy as an operator starts it: its default modules (fence included), a console
    mavproxy = PtyConsole([str(MAVPROXY), f"--master=udpin:127.0.0.1:{gcs_port}"], cwd=tmp_path)
    try:
        # When the operator connects, loads the helix, arms and starts the mission
        mavproxy.expect(r"Detected vehicle 1:1", 30)
        mavproxy.expect(r"Mode LOITER", 30)
        mavproxy.expect(r"Received \d+ parameters", 60)
        mavproxy.send("wp load helix.waypoints")
        mavproxy.expect(r"Got MISSION_ACK: TYPE_MISSION: ACCEPTED", 30)
        mavproxy.send("arm throttle")
        mavproxy.expect(r"COMPONENT_ARM_DISARM: ACCEPTED", 30)
        mavproxy.send("long MISSION_START")
        mavproxy.expect(r"MISSION_START: ACCEPTED", 30)
        # Then the vehicle flies it and reports completion and its figures
        mavproxy.expect(r"AP: mission complete", 120)
        figures_text = mavproxy.expect(r"AP: (EE pk [^\r\n]+)", 10)[1]
        mavproxy.send("long NAV_LAND")  # and lands after it
        mavproxy.expect(r"NAV_LAND: ACCEPTED", 30)
        mavproxy.expect(r"Mode LAND", 30)
        mavproxy.settle(1.0)
        t_stop = time.monotonic()
        launcher.send_signal(signal.SIGINT)  # the operator's Ctrl-C
        code = launcher.wait(60.0)
    finally:
        mavproxy.close()
        print("\n--- MAVProxy session ---\n" + mavproxy.text())
    stop_s = time.monotonic() - t_stop
    # and Ctrl-C ended the run cleanly, with results over what was flown
    assert code == 0, lines.text()
    print(f"Ctrl-C to exit: {stop_s:.1f} s")
    text = mavproxy.text()
    assert "fence breach" not in text and "fence present" not in text, text
    results = json.loads((tmp_path / "gcs" / "results.json").read_text())
    assert results["run"]["complete"] and results["run"]["stopped_by"] == "SIGINT"
    assert results["sitl"]["speed_factor"] == 4.0
    (flown,) = results["missions"]
    assert (flown["kind"], flown["items"], flown["duration_s"]) == ("helix", 5, MISSION_S)
    assert flown["complete_sim_t_s"] == pytest.approx(MISSION_S)
    assert flown["figures_from_vehicle"] == vars(parse_figures(figures_text))
    assert results["run"]["flown_s"] >= MISSION_S
    # and over the mission the plant's truth is `amsitl sitl`'s for the same mission
    assert reference.wait(180.0) == 0, ref_lines.text()
    ref = json.loads((tmp_path / "ref" / "results.json").read_text())["adaptive"]
    from bridge.robot_description import RobotDescription
    from controller.model import RobotModel

    out = tmp_path / "gcs"
    log, _ = merge_records(
        out / "plant_record.npz",
        out / "controller_log.npz",
        RobotModel(RobotDescription.load()),
        t_end_s=MISSION_S,
    )
    truth = metrics(log)
    print(
        f"truth over the {MISSION_S} s mission: EE RMS {truth['ee_pos_err_rms_m'] * 100:.3f} cm "
        f"(amsitl sitl {ref['ee_pos_err_rms_m'] * 100:.3f} cm), max "
        f"{truth['ee_pos_err_max_m'] * 100:.3f} cm, ori RMS {truth['ee_ori_err_rms_rad']:.4f} rad; "
        f"vehicle: {figures_text}"
    )
    assert truth["control_steps"] == ref["control_steps"] == round(MISSION_S / 0.005)
    for key in ("ee_pos_err_rms_m", "ee_pos_err_max_m", "ee_ori_err_rms_rad", "thrust_max_n"):
        assert truth[key] == ref[key], key
    assert re.search(r"Loaded 5 waypoints", text)


def test_a_hand_started_plant_waits_for_a_gated_controller(procs) -> None:
    # Given `amsitl plant` with its defaults and a controller holding frame 0 at its gate
    n = free_instance()
    (gcs_port,) = free_udp_ports(1, start=random_port_base())
    plant = procs.start("plant", "--instance", str(n), "--health-period", "0.5")
    plant_lines = Lines(plant)
    controller = procs.start(
        "controller", "--instance", str(n), "--gcs-link", f"udpout:127.0.0.1:{gcs_port}"
    )
    Lines(controller).wait_for("holding the plant at its first frame", 60)
    plant_lines.wait_for("autopilot connected", 30)
    # When the operator takes longer than the lockstep timeout (1 s) to arm: 3 s here
    time.sleep(3.0)
    # Then the plant is still there, at frame 0 (before: exit 3 one second after connecting)
    assert plant.poll() is None, plant_lines.text()
    assert "strict lockstep timeout" not in plant_lines.text()
    # and it stops cleanly when asked, never having timed out
    plant.send_signal(signal.SIGTERM)
    assert plant.wait(10.0) == 0
    plant_lines.wait_for(r"final health sim=0\.000s .*timeouts=0", 10)
