"""The mission layer through the real processes: plant + controller, MAVSDK, MAVProxy, the CLI.

One rig for the module: ``amsitl plant`` (strict lockstep, seed 0, truth record)
and ``amsitl controller`` (adaptive law, vehicle endpoint on four UDP links:
a raw pymavlink ground station, this process's MAVSDK, MAVProxy and the
``amsitl mission fly`` client). The controller's start gate holds the plant
at t = 0 while the tests probe it, so the paper's helix flown by the last test
starts with the plant's clock, and the in-process run of the same law and seed
(started at once in a subprocess, in parallel) is its reference.

Tests run in file order and share the rig; each one restores what it changes
(a parameter set is set back) so that the final flight is the reference run.
Every process is killed by PID in the fixture's finally; every wait is bounded.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from mavsdk import ComponentType, Configuration, Mavsdk, log_subscribe, log_unsubscribe
from mavsdk.plugins.action import Action
from mavsdk.plugins.mission_raw import MissionRaw, MissionRawError
from mavsdk.plugins.param import Param, ParamError, ParamResult
from mavsdk.plugins.telemetry import FlightMode as MavsdkFlightMode
from mavsdk.plugins.telemetry import Telemetry
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from bridge.mission_protocol import message_from_item
from bridge.vehicle_state import Peer
from deploy.scenario import metrics
from deploy.sitl import free_instance, merge_records
from mission.client import case_study_start_pose
from mission.encoding import encode, from_mavsdk, to_mavsdk
from mission.flight import parse_figures
from mission.trajectory import HelixTrajectory, PoseWaypointTrajectory
from tests.support.ports import free_udp_ports, random_port_base
from tests.support.processes import MAVPROXY, REPO, Lines
from tests.support.vehicle_rig import (
    gcs_drain,
    gcs_recv,
    statustext,
    wait_until,
)

TIMEOUT_S = 10.0
MISSION_S = 60.0  # the paper's helix: 55 s of motion, 5 s of hover
REFERENCE = """
import json
import numpy as np
import deploy.scenario as sc
from bridge.geometry import orientation_error
from controller.model import RobotModel
from mission.flight import TrackingAccumulator, figures_text

class Loop(sc.ControlLoop):
    # The vehicle's figures come from the estimate: the same accumulation, in-process.
    acc = TrackingAccumulator()

    def step(self, t_s, xi_meas, **kw):
        out = super().step(t_s, xi_meas, **kw)
        if out is not None and t_s < 60.0:
            if not hasattr(self, "tel"):
                self.tel = RobotModel(self.robot.desc)
            p, R = self.tel.end_effector_pose(self.estimator.xi)
            e_o = float(np.linalg.norm(orientation_error(R, out.ref.R_WE)))
            self.acc.add(t_s, float(np.linalg.norm(out.ref.p_W_m - p)), e_o)
        return out

sc.ControlLoop = Loop
m = sc.metrics(sc.run_in_process("adaptive", sc.Scenario(seed=0)))
print(json.dumps({"truth": m, "estimate": figures_text(Loop.acc.figures())}))
"""


def same_items(a, b) -> bool:
    return len(a) == len(b) and all(x.same_as(y) for x, y in zip(a, b, strict=True))


def _cli(*args: str, stdout=subprocess.DEVNULL) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", *args],
        cwd=REPO,
        stdin=subprocess.DEVNULL,
        stdout=stdout,
        stderr=subprocess.PIPE,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        start_new_session=True,
    )


def _heartbeats(gcs: mavutil.mavfile, stop: threading.Event) -> None:
    while not stop.wait(0.5):
        gcs.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)


def _kill(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(5.0)


@dataclass
class Rig:
    plant: subprocess.Popen
    controller: subprocess.Popen
    controller_lines: Lines
    plant_lines: Lines
    reference: subprocess.Popen
    gcs: mavutil.mavfile
    mission: MissionRaw
    action: Action
    param: Param
    telemetry: Telemetry
    texts: list[str]
    helix_items: tuple
    mavproxy_port: int
    client_port: int
    record: Path


@pytest.fixture(scope="module")
def rig(tmp_path_factory) -> Iterator[Rig]:
    out = tmp_path_factory.mktemp("mission_fly")
    n = free_instance()
    gcs_port, api_port, mavproxy_port, client_port = free_udp_ports(4, start=random_port_base())
    record = out / "plant_record.npz"
    duration = repr(MISSION_S + 0.5)
    procs: list[subprocess.Popen] = []
    # The reference runs beside the rig (the lockstep pair keeps about one core busy).
    reference = subprocess.Popen(
        [sys.executable, "-c", REFERENCE],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    procs.append(reference)
    plant = _cli(
        "plant", "--instance", str(n), "--timeout", "120", "--duration", duration,
        "--seed", "0", "--record", str(record),
    )  # fmt: skip
    procs.append(plant)
    controller = _cli(
        "controller", "--instance", str(n), "--duration", duration,
        "--gcs-link", f"udpout:127.0.0.1:{gcs_port}",
        "--api-link", f"udpout:127.0.0.1:{api_port}",
        "--extra-link", f"udpout:127.0.0.1:{mavproxy_port}",
        "--extra-link", f"udpout:127.0.0.1:{client_port}",
        "--log", str(out / "controller_log.npz"),
    )  # fmt: skip
    procs.append(controller)
    lines = Lines(controller)
    plant_lines = Lines(plant)
    log_subscribe(lambda *_: True)  # keep MAVSDK's console output out of the test log
    gcs = core = beats = None
    try:
        lines.wait_for("holding the plant at its first frame", timeout_s=30.0)
        gcs = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{gcs_port}", source_system=255, source_component=190, dialect="common"
        )
        assert gcs.wait_heartbeat(timeout=TIMEOUT_S) is not None
        # A ground station sends its heartbeat: a silent one is a lost GCS link, and losing
        # it mid-mission is the vehicle's HOLD-then-LAND failsafe (COM_DL_LOSS_T).
        beating = threading.Event()
        beats = threading.Thread(target=_heartbeats, args=(gcs, beating), daemon=True)
        beats.start()
        core = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        core.add_any_connection(f"udpin://127.0.0.1:{api_port}")
        system = core.first_autopilot(TIMEOUT_S)
        assert system is not None, "MAVSDK found no autopilot"
        p0, R0 = case_study_start_pose()
        # The API link's loss time is PX4's 1 s; with other suites on the same 2 cores a 1 s
        # stall of this process is no lost link, and would land the vehicle mid-helix.
        param = Param(system)
        param.set_param_float("COM_OF_LOSS_T", 5.0)
        texts: list[str] = []
        telemetry = Telemetry(system)
        telemetry.subscribe_status_text(lambda st, _ud=None: texts.append(st.text))
        yield Rig(
            plant=plant,
            controller=controller,
            controller_lines=lines,
            plant_lines=plant_lines,
            reference=reference,
            gcs=gcs,
            mission=MissionRaw(system),
            action=Action(system),
            param=param,
            telemetry=telemetry,
            texts=texts,
            helix_items=encode(HelixTrajectory(p0_W_m=p0, R0_WE=R0)),
            mavproxy_port=mavproxy_port,
            client_port=client_port,
            record=record,
        )
    finally:
        if beats is not None:
            beating.set()
            beats.join(2.0)
        if core is not None:
            core.destroy()
        log_unsubscribe()
        if gcs is not None:
            gcs.close()
        for p in procs:
            _kill(p)


# ------------------------------------------------------------------- at the gate


def test_the_vehicle_waits_in_hold_with_a_valid_state(rig) -> None:
    # The plant is held at t = 0 by the start gate; the vehicle reports a state there.
    assert wait_until(lambda: rig.telemetry.flight_mode() == MavsdkFlightMode.HOLD)
    assert wait_until(lambda: rig.telemetry.health().is_armable)
    assert rig.telemetry.armed() is False
    hb = gcs_recv(rig.gcs, "HEARTBEAT")
    assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_OCTOROTOR, mavlink.MAV_AUTOPILOT_PX4)


def test_start_with_no_mission_is_refused(rig) -> None:
    gcs_drain(rig.gcs)
    with pytest.raises(MissionRawError):
        rig.mission.start_mission()
    assert statustext(rig.gcs, "mission refused") == "mission refused: no mission uploaded"


def test_unknown_command_is_unsupported(rig) -> None:
    rig.gcs.mav.command_long_send(1, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0)
    ack = gcs_recv(rig.gcs, "COMMAND_ACK", lambda m: m.command == 31999)
    assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED


@pytest.mark.parametrize("value", [math.nan, 1e9])
def test_bad_parameter_is_refused_and_the_law_keeps_its_gain(rig, value) -> None:
    gcs_drain(rig.gcs)
    mark = len(rig.controller_lines.lines)
    with pytest.raises(ParamError) as info:
        rig.param.set_param_float("MB_KPP_X", value)
    assert info.value.result == ParamResult.VALUE_OUT_OF_RANGE
    assert "MB_KPP_X" in statustext(rig.gcs, "refused")
    assert rig.param.get_param_float("MB_KPP_X") == 12.0
    assert "parameter MB_KPP_X" not in "\n".join(rig.controller_lines.lines[mark:])


def test_the_client_shows_the_vehicles_reason_for_an_out_of_workspace_helix(rig) -> None:
    # Given a helix whose start is 1.5 m below the end-effector (its path crosses the ground)
    p0, _ = case_study_start_pose()
    low = p0 - np.array([0.0, 0.0, 1.5])
    client = _cli(
        "mission", "fly", "helix", "--start", *(f"{v:.6f}" for v in low), "--no-progress",
        "--connect", f"udpin://127.0.0.1:{rig.client_port}",
    )  # fmt: skip
    try:
        code = client.wait(timeout=30.0)
        err = client.stderr.read().decode()
    finally:
        _kill(client)
    # Then it exits 4 with the vehicle's reason, and nothing was stored
    assert code == 4, err
    assert "refused the mission upload" in err and "leaves the workspace" in err, err
    assert rig.mission.download_mission() == []


# ---------------------------------------------------------------- the paper's helix


def test_the_paper_helix_uploads_and_downloads_identical(rig) -> None:
    rig.mission.upload_mission(to_mavsdk(rig.helix_items))
    assert same_items(from_mavsdk(rig.mission.download_mission()), rig.helix_items)
    rig.controller_lines.wait_for("mission accepted: helix, 5 items, 60.0 s")


def test_mavproxy_sees_the_vehicle_sets_a_live_parameter_and_lists_the_mission(rig) -> None:
    # Given MAVProxy, a real ground station, headless with its commands on stdin
    script = [
        (4.0, "param show MB_KPP_X"),
        (1.0, "param set MB_KPP_X 13.5"),
        (1.5, "param show MB_KPP_X"),
        (0.5, "wp list"),
        (2.0, "param set MB_KPP_X 12"),  # back: the flight below is the reference run
        (1.5, "param show MB_KPP_X"),
    ]
    mark = len(rig.controller_lines.lines)
    proc = subprocess.Popen(
        [str(MAVPROXY), f"--master=udpin:127.0.0.1:{rig.mavproxy_port}", "--no-state",
         "--default-modules=param,wp,mode,cmdlong"],
        cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        start_new_session=True,
    )  # fmt: skip
    try:
        for delay, command in script:
            time.sleep(delay)
            proc.stdin.write(f"{command}\n".encode())
            proc.stdin.flush()
        time.sleep(1.0)
        proc.stdin.close()
        text = proc.stdout.read().decode(errors="replace") if proc.wait(10.0) is not None else ""
    finally:
        _kill(proc)
    # Then it saw the heartbeat and the PX4 mode (AUTO.LOITER, our HOLD) and every parameter
    assert "Detected vehicle 1:1" in text, text
    assert "Mode LOITER" in text, text
    assert re.search(r"Received 1\d\d parameters", text), text
    # and the set took effect in the running law, and was undone
    assert re.findall(r"MB_KPP_X\s+(\S+)", text) == ["12.0", "13.5", "12.0"], text
    ctrl = "\n".join(rig.controller_lines.lines[mark:])
    assert "parameter MB_KPP_X = 13.5: live in the adaptive law" in ctrl, ctrl
    assert "parameter MB_KPP_X = 12: live in the adaptive law" in ctrl, ctrl
    # and it downloaded the mission: 5 items, the helix's user-range commands
    assert "Requesting 5 waypoints" in text, text
    assert "31005" in text, text


def test_an_upload_stopped_half_way_keeps_the_helix(rig) -> None:
    # Given another mission (only its first two items will be sent)
    p0, _ = case_study_start_pose()
    other = encode(PoseWaypointTrajectory([(1.0 * k, p0, [0.0, 0.0, 0.0]) for k in range(5)]))
    gcs = rig.gcs
    gcs_drain(gcs)
    gcs.mav.mission_count_send(1, 1, len(other), 0)
    for k in (0, 1):
        gcs_recv(gcs, "MISSION_REQUEST_INT", lambda m, k=k: m.seq == k)
        gcs.mav.send(message_from_item(other[k], Peer(0, 1, 1)))
    # The ground station goes silent: the vehicle re-requests (1 s, 5 times), then gives up.
    ack = gcs_recv(gcs, "MISSION_ACK", timeout_s=10.0)
    assert ack.type == mavlink.MAV_MISSION_OPERATION_CANCELLED
    assert same_items(from_mavsdk(rig.mission.download_mission()), rig.helix_items)


def test_the_paper_helix_flies_and_agrees_with_the_in_process_run(rig, record_property) -> None:
    # Given the helix stored (intact after the cancelled upload), at the gate
    mark = len(rig.texts)
    progress: list[tuple[int, int]] = []
    rig.mission.subscribe_mission_progress(
        lambda p, _ud=None: progress.append((p.current, p.total))
    )
    # When MAVSDK arms and starts it
    t0 = time.monotonic()
    rig.action.arm()
    rig.mission.start_mission()
    assert wait_until(lambda: rig.telemetry.flight_mode() == MavsdkFlightMode.MISSION)
    rig.controller_lines.wait_for(r"start gate open at sim t=0\.000 s")
    # Then it completes, and the controller reports its figures in one STATUSTEXT
    logs = lambda: f"{progress}\n{rig.texts}\n{rig.controller_lines.text()}"  # noqa: E731
    assert wait_until(lambda: (5, 5) in progress, timeout_s=90.0), logs()
    figures = lambda: rig.texts[mark:]  # noqa: E731
    assert wait_until(lambda: any(parse_figures(t) for t in figures()), timeout_s=5.0), logs()
    flight_s = time.monotonic() - t0
    got = next(f for f in map(parse_figures, figures()) if f is not None)
    reference = json.loads(rig.reference.communicate(timeout=120.0)[0])
    ref, same = reference["truth"], parse_figures(reference["estimate"])
    # and they are the in-process run's figures of the same definition (the estimate's),
    # to the STATUSTEXT's rounding: the clocks started with the mission, same noise draws
    for name in ("pos_peak_m", "pos_rms_m", "ori_peak_rad", "ori_rms_rad"):
        a, b = getattr(got, name), getattr(same, name)
        assert a == pytest.approx(b, rel=1e-3, abs=1e-4 if name.startswith("pos") else 1e-3)
    # and, against the in-process truth, the estimate's RMS within 10 % (its peak is
    # reported beside: a maximum of the estimate carries the estimator's error)
    pairs = {
        "peak position": (got.pos_peak_m, ref["ee_pos_err_peak_after_20s_m"]),
        "RMS position": (got.pos_rms_m, ref["ee_pos_err_rms_m"]),
        "peak orientation": (got.ori_peak_rad, ref["ee_ori_err_peak_after_20s_rad"]),
        "RMS orientation": (got.ori_rms_rad, ref["ee_ori_err_rms_rad"]),
    }
    for name, (a, b) in pairs.items():
        record_property(f"{name} vehicle/in-process truth", f"{a:.4g}/{b:.4g}")
    assert pairs["RMS position"][0] == pytest.approx(pairs["RMS position"][1], rel=0.10)
    assert pairs["RMS orientation"][0] == pytest.approx(pairs["RMS orientation"][1], rel=0.10)
    for name in ("peak position", "peak orientation"):
        assert pairs[name][0] == pytest.approx(pairs[name][1], rel=0.25), name
    print(f"paper helix flown in {flight_s:.1f} s; vehicle vs in-process truth: {pairs}")
    # and the plant's truth is the in-process run's (the clocks started with the mission):
    # only the float32 / 0.1 mm rounding of the uploaded helix separates them
    assert rig.plant.wait(30.0) == 0 and rig.controller.wait(30.0) == 0
    from bridge.robot_description import RobotDescription
    from controller.model import RobotModel

    log, _ = merge_records(
        rig.record,
        rig.record.with_name("controller_log.npz"),
        RobotModel(RobotDescription.load()),
        t_end_s=MISSION_S,
    )
    truth = metrics(log)
    assert truth["control_steps"] == ref["control_steps"] == 12000
    for key in ("ee_pos_err_peak_after_20s_m", "ee_pos_err_rms_m", "ee_ori_err_rms_rad"):
        assert truth[key] == pytest.approx(ref[key], rel=1e-3), key


def test_arming_without_a_state_is_refused_and_the_client_says_why() -> None:
    # Given a controller whose plant never comes (so it has no state), and the client
    n = free_instance()
    (api_port,) = free_udp_ports(1, start=random_port_base())
    gcs_port = free_udp_ports(1, start=random_port_base())[0]
    controller = _cli(
        "controller", "--instance", str(n), "--connect-timeout", "60",
        "--api-link", f"udpout:127.0.0.1:{api_port}", "--gcs-link", f"udpout:127.0.0.1:{gcs_port}",
    )  # fmt: skip
    client = None
    try:
        Lines(controller).wait_for("vehicle endpoint", timeout_s=30.0)
        client = _cli(
            "mission", "fly", "helix", "--turns", "0.5", "--duration", "10", "--no-progress",
            "--connect-timeout", "3", "--connect", f"udpin://127.0.0.1:{api_port}",
        )  # fmt: skip
        code = client.wait(timeout=40.0)
        err = client.stderr.read().decode()
    finally:
        for p in (client, controller):
            if p is not None:
                _kill(p)
    # Then the upload passes, the arming is refused (exit 4) with the vehicle's reason
    assert code == 4, err
    assert "downloaded back identical" in err, err
    assert "refused the arming (COMMAND_DENIED): arming refused: no vehicle state yet" in err, err
