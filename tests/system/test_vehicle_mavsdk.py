"""System tests of the vehicle endpoint with real clients on 127.0.0.1.

The endpoint (bridge/vehicle.py) runs in its own thread on two UDP links, driven
by a fake controller that publishes a vehicle state at 50 Hz, applies the
endpoint's events and runs the mission clock 20 times faster than wall time (no
physics). Two clients talk to it as they would to PX4 SITL:

* MAVSDK (mavsdk 4.1.0, its C++ core in this process; there is no mavsdk_server
  process to leak) on the API link, ``udpin://127.0.0.1:<port>``;
* a raw pymavlink ground station on the GCS link, for what MAVSDK cannot send
  (an unknown command, an upload stopped half-way) and to read STATUSTEXT.

Tests share one endpoint and one connection (connecting costs about 1 s) and
run in file order; each one brings the vehicle into the state it needs. Every
wait is bounded; the fixtures stop the fake, the endpoint and the MAVSDK core
even when a test fails.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pytest
from mavsdk import LogLevel, log_subscribe, log_unsubscribe
from mavsdk.plugins.action import Action, ActionError, ActionResult
from mavsdk.plugins.mission_raw import MissionRaw, MissionRawError
from mavsdk.plugins.param import Param, ParamError, ParamResult
from mavsdk.plugins.telemetry import FlightMode as MavsdkFlightMode
from mavsdk.plugins.telemetry import Telemetry
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from bridge.mission_protocol import message_from_item
from bridge.robot_description import RobotDescription
from bridge.vehicle import VehicleEndpoint, VehicleEndpointConfig, make_vehicle_endpoint
from bridge.vehicle_state import HoldEvent, LandEvent, MissionStartEvent, ParamEvent, Peer
from controller.config import ControllerConfig
from controller.model import RobotModel
from mission.encoding import MissionItem, encode, from_mavsdk, to_mavsdk
from mission.trajectory import HelixTrajectory, PoseWaypointTrajectory
from tests.support.ports import free_udp_ports
from tests.support.vehicle_rig import (
    TIMEOUT_S,
    FakeController,
    gcs_drain,
    gcs_recv,
    mavsdk_ground_station,
    statustext,
    wait_until,
)

MISSION_SPEEDUP = 20.0  # the paper's 60 s helix flies in 3 s
ITEM_TIMEOUT_S = 0.3  # vehicle re-requests a missing item after this, twice, then gives up


# ----------------------------------------------------------------- fixtures


@dataclass
class Rig:
    endpoint: VehicleEndpoint
    fake: FakeController
    gcs: mavutil.mavfile
    mission: MissionRaw
    action: Action
    param: Param
    telemetry: Telemetry
    helix_items: tuple[MissionItem, ...]
    mavsdk_log: list[str]


@pytest.fixture(scope="module")
def rig() -> Iterator[Rig]:
    desc = RobotDescription.load()
    p_e, R_e = RobotModel(desc).end_effector_pose(desc.initial_xi())
    api_port, gcs_port = free_udp_ports(2)
    config = VehicleEndpointConfig(
        links=(f"udpout:127.0.0.1:{api_port}", f"udpout:127.0.0.1:{gcs_port}"),
        link_roles=("api", "gcs"),
        mission_item_timeout_s=ITEM_TIMEOUT_S,
        mission_retries=2,
    )
    endpoint = make_vehicle_endpoint(config, controller_config=ControllerConfig.load(), desc=desc)
    # Link-loss defaults: the raw ground station below sends no HEARTBEAT, so its link
    # is never watched; MAVSDK's API link (1 s) is, and answering the endpoint's PING
    # probes keeps it alive through the flights (see the last test).
    fake = FakeController(endpoint=endpoint, p_WE_W_m=p_e, R_WE=R_e, speedup=MISSION_SPEEDUP)
    log: list[str] = []

    def keep_log(level, message, _file, _line) -> bool:
        if level >= LogLevel.WARN:
            log.append(message)
        return True  # keep the test output clean; warnings are in rig.mavsdk_log

    log_subscribe(keep_log)
    gcs = core = None
    try:
        endpoint.start()
        fake.start()
        gcs = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{gcs_port}", source_system=255, source_component=190, dialect="common"
        )
        assert gcs.wait_heartbeat(timeout=TIMEOUT_S) is not None, "no heartbeat on the GCS link"
        core = mavsdk_ground_station(f"udpin://127.0.0.1:{api_port}")
        system = core.first_autopilot(TIMEOUT_S)
        assert system is not None, "MAVSDK found no autopilot"
        helix = HelixTrajectory(p0_W_m=p_e, R0_WE=R_e)
        yield Rig(
            endpoint=endpoint,
            fake=fake,
            gcs=gcs,
            mission=MissionRaw(system),
            action=Action(system),
            param=Param(system),
            telemetry=Telemetry(system),
            helix_items=encode(helix),
            mavsdk_log=log,
        )
    finally:
        if core is not None:
            core.destroy()
        log_unsubscribe()
        if gcs is not None:
            gcs.close()
        fake.stop()
        endpoint.stop()
        assert endpoint.counters["errors"] == 0, endpoint.last_error


# ------------------------------------------------------------------ helpers


def same_items(a, b) -> bool:
    return len(a) == len(b) and all(x.same_as(y) for x, y in zip(a, b, strict=True))


def ensure_disarmed(rig: Rig) -> None:
    if rig.endpoint.status().armed:
        rig.action.kill()  # forced disarm (the fake vehicle hovers: a plain disarm is refused)
    assert wait_until(lambda: not rig.fake.armed)


def stored_items(rig: Rig):
    return rig.endpoint.missions.items


# -------------------------------------------------------------------- tests


def test_mavsdk_sees_a_px4_vehicle_in_hold_with_telemetry(rig) -> None:
    assert wait_until(lambda: rig.telemetry.flight_mode() == MavsdkFlightMode.HOLD)
    assert rig.telemetry.armed() is False
    assert wait_until(lambda: abs(rig.telemetry.position().absolute_altitude_m - 490.0) < 0.01)
    hb = gcs_recv(rig.gcs, "HEARTBEAT")
    assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_OCTOROTOR, mavlink.MAV_AUTOPILOT_PX4)
    err = gcs_recv(rig.gcs, "NAMED_VALUE_FLOAT", lambda m: m.name == "EE_EPOS")
    assert err.value == pytest.approx(math.sqrt(0.004**2 + 0.002**2 + 0.001**2), rel=1e-6)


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


def test_start_with_no_mission_is_refused(rig) -> None:
    rig.mission.clear_mission()
    assert wait_until(lambda: stored_items(rig) == ())
    gcs_drain(rig.gcs)
    with pytest.raises(MissionRawError):  # MAVSDK reports the DENIED ack as ERROR
        rig.mission.start_mission()
    assert statustext(rig.gcs, "mission refused") == "mission refused: no mission uploaded"


def test_unknown_command_is_unsupported(rig) -> None:
    rig.gcs.mav.command_long_send(1, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0)
    ack = gcs_recv(rig.gcs, "COMMAND_ACK", lambda m: m.command == 31999)
    assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED


@pytest.mark.parametrize("value", [math.nan, 1e9])
def test_bad_parameter_is_refused_and_the_value_stays(rig, value) -> None:
    gcs_drain(rig.gcs)
    with pytest.raises(ParamError) as info:
        rig.param.set_param_float("MB_KPP_X", value)
    assert info.value.result == ParamResult.VALUE_OUT_OF_RANGE
    assert "MB_KPP_X" in statustext(rig.gcs, "refused")
    assert rig.param.get_param_float("MB_KPP_X") == 12.0


def test_good_parameter_reaches_the_controller(rig) -> None:
    try:
        rig.param.set_param_float("MB_KPP_X", 13.5)
        assert rig.param.get_param_float("MB_KPP_X") == 13.5
        assert wait_until(
            lambda: ParamEvent("MB_KPP_X", 13.5, ("model_based", "K_pP", 0)) in rig.fake.events
        )
    finally:
        rig.param.set_param_float("MB_KPP_X", 12.0)


def test_helix_uploads_downloads_identical_and_flies(rig) -> None:
    ensure_disarmed(rig)
    rig.mission.upload_mission(to_mavsdk(rig.helix_items))
    assert same_items(from_mavsdk(rig.mission.download_mission()), rig.helix_items)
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
    assert same_items(stored_items(rig), rig.helix_items)


def test_out_of_workspace_helix_is_refused_and_the_mission_kept(rig) -> None:
    p_e, R_e = rig.fake.p_WE_W_m, rig.fake.R_WE
    low = encode(HelixTrajectory(p0_W_m=p_e - np.array([0.0, 0.0, 1.5]), R0_WE=R_e))
    gcs_drain(rig.gcs)
    with pytest.raises(MissionRawError):
        rig.mission.upload_mission(to_mavsdk(low))
    assert "leaves the workspace" in statustext(rig.gcs, "mission rejected")
    assert same_items(from_mavsdk(rig.mission.download_mission()), rig.helix_items)


def test_upload_stopped_half_way_keeps_the_mission_and_it_flies(rig) -> None:
    p_e = rig.fake.p_WE_W_m
    other = encode(PoseWaypointTrajectory([(1.0 * k, p_e, [0.0, 0.0, 0.0]) for k in range(5)]))
    gcs = rig.gcs
    gcs_drain(gcs)
    gcs.mav.mission_count_send(1, 1, len(other), 0)
    for k in (0, 1):
        gcs_recv(gcs, "MISSION_REQUEST_INT", lambda m, k=k: m.seq == k)
        gcs.mav.send(message_from_item(other[k], Peer(0, 1, 1)))
    # The ground station goes silent: the vehicle asks twice more, then gives up.
    ack = gcs_recv(gcs, "MISSION_ACK", timeout_s=5 * ITEM_TIMEOUT_S + 2.0)
    assert ack.type == mavlink.MAV_MISSION_OPERATION_CANCELLED
    assert same_items(from_mavsdk(rig.mission.download_mission()), rig.helix_items)
    # ... and the intact mission flies again from its start.
    n_starts = sum(isinstance(e, MissionStartEvent) for e in rig.fake.events)
    rig.mission.start_mission()
    assert wait_until(
        lambda: sum(isinstance(e, MissionStartEvent) for e in rig.fake.events) == n_starts + 1
    )
    assert wait_until(lambda: rig.endpoint.commander.reached == len(rig.helix_items))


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


def test_the_api_link_never_counted_as_lost(rig) -> None:
    # MAVSDK heartbeats at 1 Hz only; its answers to the endpoint's PING probes kept
    # the 1 s loss time (COM_OF_LOSS_T) from firing during every flight above.
    assert rig.endpoint.status().links_lost == ()
    assert not [e for e in rig.fake.events if isinstance(e, HoldEvent | LandEvent) and e.reason]
