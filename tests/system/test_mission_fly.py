"""The vehicle through its clients: MAVSDK, a raw ground station, MAVProxy, the CLI.

Two rigs (`tests/system/conftest.py`), each shared by the module's tests that name it;
they run in file order, one rig after the other:

* ``endpoint``: the vehicle endpoint (`bridge.vehicle`) in its own thread on two UDP
  links, driven by a fake controller that publishes a vehicle state at 50 Hz, applies
  the endpoint's events and runs the mission clock 20 times faster than wall time (no
  physics). MAVSDK (mavsdk 4.1.0, its C++ core in this process: no mavsdk_server to
  leak) is on the API link, ``udpin://127.0.0.1:<port>``; a raw pymavlink ground
  station on the GCS link, for what MAVSDK cannot send (an unknown command, an upload
  stopped half-way) and to read STATUSTEXT.
* ``processes``: ``amsitl plant`` (strict lockstep, seed 0, truth record) and ``amsitl
  controller`` (adaptive law, vehicle endpoint on four UDP links: the raw ground
  station, MAVSDK, MAVProxy and the ``amsitl mission fly`` client). The controller's
  start gate holds the plant at t = 0 while the tests probe it, so the paper's helix
  flown by its last test starts with the plant's clock, and the in-process run of the
  same law and seed (started at once in a subprocess, in parallel) is its reference.

What both must do alike is one test run on both rigs. Each test brings the vehicle
into the state it needs and restores what it changes (a parameter set is set back),
so that the processes' final flight is the reference run. Every process is killed by
PID in a finally; every wait is bounded.
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import time

import numpy as np
import pytest
from mavsdk.plugins.action import ActionError, ActionResult
from mavsdk.plugins.mission_raw import MissionRawError
from mavsdk.plugins.param import ParamError, ParamResult
from mavsdk.plugins.telemetry import FlightMode as MavsdkFlightMode
from pymavlink.dialects.v20 import common as mavlink

from bridge.mission_protocol import message_from_item
from bridge.vehicle_state import HoldEvent, LandEvent, MissionStartEvent, ParamEvent, Peer
from deploy.scenario import case_study_start_pose, metrics
from deploy.sitl import free_instance
from deploy.sitl_results import merge_records
from mission.client import from_mavsdk, to_mavsdk
from mission.encoding import encode
from mission.figures import parse_figures
from mission.trajectory import HelixTrajectory, PoseWaypointTrajectory
from tests.support.ports import free_udp_ports, random_port_base
from tests.support.processes import MAVPROXY, REPO, Lines, start_cli, stop
from tests.support.vehicle_rig import MISSION_S, gcs_drain, gcs_recv, statustext, wait_until

BOTH = pytest.mark.parametrize("rig", ["endpoint", "processes"], indirect=True)
ENDPOINT = pytest.mark.parametrize("rig", ["endpoint"], indirect=True)
PROCESSES = pytest.mark.parametrize("rig", ["processes"], indirect=True)


def same_items(a, b) -> bool:
    return len(a) == len(b) and all(x.same_as(y) for x, y in zip(a, b, strict=True))


def ensure_disarmed(rig) -> None:
    """Disarm the endpoint rig's vehicle if armed."""
    if rig.endpoint.status().armed:
        rig.action.kill()  # forced disarm (the fake vehicle hovers: a plain disarm is refused)
    assert wait_until(lambda: not rig.fake.armed)


# ------------------------------------------------------------------- at rest, disarmed


@BOTH
def test_the_vehicle_waits_in_hold_with_a_valid_state(rig) -> None:
    # (processes: the plant is held at t = 0 by the start gate; the vehicle reports a state there)
    assert wait_until(lambda: rig.telemetry.flight_mode() == MavsdkFlightMode.HOLD)
    assert wait_until(lambda: rig.telemetry.health().is_armable)
    assert rig.telemetry.armed() is False
    hb = gcs_recv(rig.gcs, "HEARTBEAT")
    assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_OCTOROTOR, mavlink.MAV_AUTOPILOT_PX4)


@ENDPOINT
def test_mavsdk_and_the_ground_station_see_the_fake_vehicles_telemetry(rig) -> None:
    assert wait_until(lambda: abs(rig.telemetry.position().absolute_altitude_m - 490.0) < 0.01)
    err = gcs_recv(rig.gcs, "NAMED_VALUE_FLOAT", lambda m: m.name == "EE_EPOS")
    assert err.value == pytest.approx(math.sqrt(0.004**2 + 0.002**2 + 0.001**2), rel=1e-6)


@ENDPOINT
def test_arming_is_refused_without_a_valid_state(rig) -> None:
    ensure_disarmed(rig)
    rig.fake.valid = False
    try:
        time.sleep(0.1)
        gcs_drain(rig.gcs)
        with pytest.raises(ActionError) as info:
            rig.action.arm()
        assert info.value.result == ActionResult.COMMAND_DENIED
        assert "state estimate not valid" in statustext(rig.gcs, "arming refused")
        assert not rig.endpoint.status().armed
    finally:
        rig.fake.valid = True


@BOTH
def test_start_with_no_mission_is_refused(rig) -> None:
    rig.mission.clear_mission()
    assert wait_until(lambda: rig.stored() == ())
    gcs_drain(rig.gcs)
    with pytest.raises(MissionRawError):  # MAVSDK reports the DENIED ack as ERROR
        rig.mission.start_mission()
    assert statustext(rig.gcs, "mission refused") == "mission refused: no mission uploaded"


@BOTH
def test_unknown_command_is_unsupported(rig) -> None:
    rig.gcs.mav.command_long_send(1, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0)
    ack = gcs_recv(rig.gcs, "COMMAND_ACK", lambda m: m.command == 31999)
    assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED


@BOTH
@pytest.mark.parametrize("value", [math.nan, 1e9])
def test_bad_parameter_is_refused_and_the_law_keeps_its_gain(rig, value) -> None:
    gcs_drain(rig.gcs)
    mark = len(rig.law_log())
    with pytest.raises(ParamError) as info:
        rig.param.set_param_float("MB_KPP_X", value)
    assert info.value.result == ParamResult.VALUE_OUT_OF_RANGE
    assert "MB_KPP_X" in statustext(rig.gcs, "refused")
    assert rig.param.get_param_float("MB_KPP_X") == 12.0
    assert "MB_KPP_X" not in "\n".join(rig.law_log()[mark:])


@ENDPOINT
def test_good_parameter_reaches_the_controller(rig) -> None:
    try:
        rig.param.set_param_float("MB_KPP_X", 13.5)
        assert rig.param.get_param_float("MB_KPP_X") == 13.5
        assert wait_until(
            lambda: ParamEvent("MB_KPP_X", 13.5, ("model_based", "K_pP", 0)) in rig.fake.events
        )
    finally:
        rig.param.set_param_float("MB_KPP_X", 12.0)


@PROCESSES
def test_the_client_shows_the_vehicles_reason_for_an_out_of_workspace_helix(rig) -> None:
    # Given a helix whose start is 1.5 m below the end-effector (its path crosses the ground)
    p0, _ = case_study_start_pose()
    low = p0 - np.array([0.0, 0.0, 1.5])
    client = start_cli(
        "mission", "fly", "helix", "--start", *(f"{v:.6f}" for v in low), "--no-progress",
        "--connect", f"udpin://127.0.0.1:{rig.client_port}",
    )  # fmt: skip
    try:
        code = client.wait(timeout=30.0)
        err = client.stderr.read().decode()
    finally:
        stop(client)
    # Then it exits 4 with the vehicle's reason, and nothing was stored
    assert code == 4, err
    assert "refused the mission upload" in err and "leaves the workspace" in err, err
    assert rig.mission.download_mission() == []


# ---------------------------------------------------------------- the paper's helix


# ---------------------------------------------------------------- the paper's helix


@BOTH
def test_the_paper_helix_uploads_and_downloads_identical(rig) -> None:
    rig.mission.upload_mission(to_mavsdk(rig.helix_items))
    assert same_items(from_mavsdk(rig.mission.download_mission()), rig.helix_items)


@PROCESSES
def test_the_controller_accepts_the_uploaded_helix(rig) -> None:
    rig.controller_lines.wait_for("mission accepted: helix, 5 items, 60.0 s")


@ENDPOINT
def test_the_uploaded_helix_flies_and_a_new_upload_is_refused_meanwhile(rig) -> None:
    ensure_disarmed(rig)
    progress: list[tuple[int, int]] = []
    rig.mission.subscribe_mission_progress(
        lambda p, _ud=None: progress.append((p.current, p.total))
    )
    rig.action.arm()
    assert wait_until(lambda: rig.telemetry.armed())
    rig.mission.start_mission()
    assert wait_until(lambda: rig.telemetry.flight_mode() == MavsdkFlightMode.MISSION)
    # While it flies, a new upload is refused (raw GCS: MAVSDK would reset its progress
    # total to the refused mission's count) and the stored mission stays.
    rig.gcs.mav.mission_count_send(1, 1, 3, 0)
    ack = gcs_recv(rig.gcs, "MISSION_ACK")
    assert ack.type == mavlink.MAV_MISSION_DENIED
    assert wait_until(lambda: (5, 5) in progress), progress
    assert [c for c, _ in progress] == sorted(c for c, _ in progress)  # never backwards
    assert same_items(rig.stored(), rig.helix_items)


@ENDPOINT
def test_out_of_workspace_helix_is_refused_and_the_mission_kept(rig) -> None:
    p_e, R_e = rig.fake.p_WE_W_m, rig.fake.R_WE
    low = encode(HelixTrajectory(p0_W_m=p_e - np.array([0.0, 0.0, 1.5]), R0_WE=R_e))
    gcs_drain(rig.gcs)
    with pytest.raises(MissionRawError):
        rig.mission.upload_mission(to_mavsdk(low))
    assert "leaves the workspace" in statustext(rig.gcs, "mission rejected")
    assert same_items(from_mavsdk(rig.mission.download_mission()), rig.helix_items)


@PROCESSES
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
        stop(proc)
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


@BOTH
def test_an_upload_stopped_half_way_keeps_the_helix(rig) -> None:
    # Given another mission (only its first two items will be sent)
    p0 = rig.p0_WE_W_m
    other = encode(PoseWaypointTrajectory([(1.0 * k, p0, [0.0, 0.0, 0.0]) for k in range(5)]))
    gcs = rig.gcs
    gcs_drain(gcs)
    gcs.mav.mission_count_send(1, 1, len(other), 0)
    for k in (0, 1):
        gcs_recv(gcs, "MISSION_REQUEST_INT", lambda m, k=k: m.seq == k)
        gcs.mav.send(message_from_item(other[k], Peer(0, 1, 1)))
    # The ground station goes silent: the vehicle re-requests, then gives up.
    ack = gcs_recv(gcs, "MISSION_ACK", timeout_s=rig.cancel_timeout_s)
    assert ack.type == mavlink.MAV_MISSION_OPERATION_CANCELLED
    assert same_items(from_mavsdk(rig.mission.download_mission()), rig.helix_items)


@ENDPOINT
def test_the_intact_mission_flies_again_from_its_start(rig) -> None:
    # Given the helix kept through the upload stopped half-way above
    n_starts = sum(isinstance(e, MissionStartEvent) for e in rig.fake.events)
    rig.mission.start_mission()
    assert wait_until(
        lambda: sum(isinstance(e, MissionStartEvent) for e in rig.fake.events) == n_starts + 1
    )
    assert wait_until(lambda: rig.endpoint.commander.reached == len(rig.helix_items))


@ENDPOINT
def test_500_waypoint_mission_upload_time(rig, record_property) -> None:
    ensure_disarmed(rig)
    p_e = rig.fake.p_WE_W_m
    ypr = np.array([math.pi, -0.0292, -math.pi])
    waypoints = [
        (0.5 * k, p_e + 0.1 * np.array([math.cos(k / 20), math.sin(k / 20), k / 500]), ypr)
        for k in range(500)
    ]
    items = encode(PoseWaypointTrajectory(waypoints))
    t0 = time.monotonic()
    rig.mission.upload_mission(to_mavsdk(items))
    upload_s = time.monotonic() - t0
    t0 = time.monotonic()
    back = from_mavsdk(rig.mission.download_mission())
    download_s = time.monotonic() - t0
    record_property("upload_501_items_s", round(upload_s, 3))
    record_property("download_501_items_s", round(download_s, 3))
    print(f"501-item mission: upload {upload_s:.2f} s, download {download_s:.2f} s")
    assert same_items(back, items)
    assert upload_s < 20.0
    assert rig.endpoint.commander.mission is not None
    assert len(rig.endpoint.commander.mission.items) == 501


@ENDPOINT
def test_the_api_link_never_counted_as_lost(rig) -> None:
    # MAVSDK heartbeats at 1 Hz only; its answers to the endpoint's PING probes kept
    # the 1 s loss time (COM_OF_LOSS_T) from firing during every flight above.
    assert rig.endpoint.status().links_lost == ()
    assert not [e for e in rig.fake.events if isinstance(e, HoldEvent | LandEvent) and e.reason]


@PROCESSES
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
    controller = start_cli(
        "controller", "--instance", str(n), "--connect-timeout", "60",
        "--api-link", f"udpout:127.0.0.1:{api_port}", "--gcs-link", f"udpout:127.0.0.1:{gcs_port}",
    )  # fmt: skip
    client = None
    try:
        Lines(controller).wait_for("vehicle endpoint", timeout_s=30.0)
        client = start_cli(
            "mission", "fly", "helix", "--turns", "0.5", "--duration", "10", "--no-progress",
            "--connect-timeout", "3", "--connect", f"udpin://127.0.0.1:{api_port}",
        )  # fmt: skip
        code = client.wait(timeout=40.0)
        err = client.stderr.read().decode()
    finally:
        for p in (client, controller):
            if p is not None:
                stop(p)
    # Then the upload passes, the arming is refused (exit 4) with the vehicle's reason
    assert code == 4, err
    assert "downloaded back identical" in err, err
    assert "refused the arming (COMMAND_DENIED): arming refused: no vehicle state yet" in err, err
