"""System tests of MAVLink 2 signing on the vehicle endpoint, real clients on 127.0.0.1.

One endpoint (its own thread) with three links and a key file:

====  ========  ==========================================================
link  signing   client
====  ========  ==========================================================
GCS   required  a pymavlink ground station that signs (``setup_signing``),
                plus hand-made frames: wrong key, unsigned, replayed
API   optional  MAVSDK directly (its Python binding cannot sign): the
                README's recipe for loopback
API2  required  MAVSDK through ``python -m bridge.link_proxy --sign-key``
                (a subprocess, the README's command): the recipe for a
                link that must stay signed; it uploads and flies the helix
====  ========  ==========================================================

A fake controller publishes a hovering vehicle so that arming works. Tests run
in file order and share the endpoint; SETUP_SIGNING changes the key half-way, so
later tests use the new one. Every wait is bounded; the fixture stops the fake,
the endpoint, MAVSDK and the proxy process even when a test fails.
"""

from __future__ import annotations

import json
import math
import re
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from mavsdk import LogLevel, log_subscribe, log_unsubscribe
from mavsdk.plugins.mission_raw import MissionRaw
from mavsdk.plugins.param import Param
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from bridge.mission_protocol import message_from_item
from bridge.signing import load_key, timestamp_from_unix
from bridge.vehicle import VehicleEndpoint
from bridge.vehicle_config import VehicleEndpointConfig
from bridge.vehicle_state import Peer
from controller.autopilot.endpoint import make_vehicle_endpoint
from controller.gains_file import load_gains
from mission.client import from_mavsdk, to_mavsdk
from mission.encoding import encode
from mission.trajectory import HelixTrajectory, PoseWaypointTrajectory
from tests.support.ports import free_udp_ports
from tests.support.vehicle_rig import (
    TIMEOUT_S,
    FakeController,
    gcs_collect,
    gcs_drain,
    gcs_recv,
    mavsdk_ground_station,
    statustext,
    wait_until,
)

KEY = bytes(range(1, 33))
NEW_KEY = bytes(range(64, 96))
WRONG_KEY = bytes(range(200, 232))
ARM = 400
FORCE = 21196


@dataclass
class Rig:
    endpoint: VehicleEndpoint
    fake: FakeController
    gcs: mavutil.mavfile
    key_file: Path
    api_port: int
    api2_port: int
    client_port: int
    p_e: np.ndarray
    R_e: np.ndarray
    link_ids: list[int] = field(default_factory=lambda: [10])


@pytest.fixture(scope="module")
def rig(tmp_path_factory, robot, desc) -> Iterator[Rig]:
    key_file = tmp_path_factory.mktemp("signing") / "vehicle.key"
    key_file.write_text(KEY.hex() + "\n")
    gcs_port, api_port, api2_port, client_port = free_udp_ports(4, start=14740)
    config = VehicleEndpointConfig(
        links=tuple(f"udpout:127.0.0.1:{p}" for p in (gcs_port, api_port, api2_port)),
        signing=("required", "optional", "required"),
        signing_key_file=str(key_file),
        signing_warn_interval_s=1.0,
    )
    endpoint = make_vehicle_endpoint(config, controller_config=load_gains())
    p_e, R_e = robot.end_effector_pose(desc.initial_xi())
    fake = FakeController(endpoint=endpoint, p_WE_W_m=p_e, R_WE=R_e)
    gcs = None
    try:
        endpoint.start()
        fake.start()
        with pytest.MonkeyPatch.context() as mp:
            mp.setenv("MAVLINK20", "1")  # mavutil speaks MAVLink 1 (unsignable) without it
            gcs = mavutil.mavlink_connection(
                f"udpin:127.0.0.1:{gcs_port}",
                source_system=255,
                source_component=190,
                dialect="common",
            )
        assert gcs.WIRE_PROTOCOL_VERSION == "2.0"
        # Without allow_unsigned_callback pymavlink refuses unsigned or badly signed
        # frames: a heartbeat here proves the vehicle signs with the key.
        gcs.setup_signing(KEY, sign_outgoing=True, link_id=0)
        assert gcs.wait_heartbeat(timeout=TIMEOUT_S) is not None, "no signed heartbeat"
        yield Rig(endpoint, fake, gcs, key_file, api_port, api2_port, client_port, p_e, R_e)
    finally:
        if gcs is not None:
            gcs.close()
        fake.stop()
        endpoint.stop()
        assert endpoint.counters["errors"] == 0, endpoint.last_error


# ------------------------------------------------------------------ helpers


def signer(rig: Rig, key: bytes | None) -> mavlink.MAVLink:
    """A ground-station packer signing with ``key`` on a fresh stream (None: unsigned)."""
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    if key is not None:
        rig.link_ids[0] += 1  # a new link id: its own stream, so its timestamps are fresh
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = rig.link_ids[0]
        mav.signing.timestamp = timestamp_from_unix(time.time())
    return mav


def arm_cmd(p1: float, p2: float = 0.0) -> mavlink.MAVLink_command_long_message:
    return mavlink.MAVLink_command_long_message(1, 1, ARM, 0, p1, p2, *(math.nan,) * 5)


def state_changing_messages(rig: Rig) -> list[mavlink.MAVLink_message]:
    """One of each kind that must never act unsigned: commands, mission, params, mode."""
    item = encode(PoseWaypointTrajectory([(0.0, rig.p_e, [0.0, 0.0, 0.0])]))[0]
    return [
        arm_cmd(1),
        mavlink.MAVLink_command_int_message(1, 1, 0, ARM, 0, 0, 1, 0, 0, 0, 0, 0, 0),
        mavlink.MAVLink_command_long_message(1, 1, 176, 0, 129, 4, 4, 0, 0, 0, 0),
        mavlink.MAVLink_set_mode_message(1, 129, 4 << 16 | 4 << 24),
        mavlink.MAVLink_mission_count_message(1, 1, 3, 0),
        message_from_item(item, Peer(0, 1, 1)),
        mavlink.MAVLink_mission_clear_all_message(1, 1, 0),
        mavlink.MAVLink_param_set_message(1, 1, b"MB_KPP_X", 99.0, 9),
        mavlink.MAVLink_setup_signing_message(1, 1, list(WRONG_KEY), 0),
    ]


def send_frames(gcs, mav: mavlink.MAVLink, msgs) -> list[bytes]:
    frames = [m.pack(mav) for m in msgs]
    for f in frames:
        gcs.write(f)
    return frames


def api_socket(rig: Rig) -> tuple[socket.socket, tuple[str, int]]:
    """A raw client on the API link (before MAVSDK takes it): the socket, the vehicle's address."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", rig.api_port))
    sock.settimeout(TIMEOUT_S)
    _, vehicle = sock.recvfrom(65535)
    return sock, vehicle


def param(rig: Rig, name: str) -> float:
    return rig.endpoint.params.get(name)


def ensure_disarmed(rig: Rig) -> None:
    if rig.endpoint.status().armed:
        rig.gcs.mav.send(arm_cmd(0, FORCE))
        assert wait_until(lambda: not rig.endpoint.status().armed)


# -------------------------------------------------------------------- tests


def test_signed_ground_station_is_answered_with_signed_frames(rig) -> None:
    rig.gcs.mav.command_long_send(1, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0)
    ack = gcs_recv(rig.gcs, "COMMAND_ACK", lambda m: m.command == 31999)
    assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED and ack._signed
    rig.gcs.mav.param_set_send(1, 1, b"MB_KPP_X", 13.0, 9)
    assert gcs_recv(rig.gcs, "PARAM_VALUE", lambda m: m.param_id == "MB_KPP_X").param_value == 13
    rig.gcs.mav.param_set_send(1, 1, b"MB_KPP_X", 12.0, 9)
    assert wait_until(lambda: param(rig, "MB_KPP_X") == 12.0)


@pytest.mark.parametrize(
    ("key", "counter"), [(None, "unsigned"), (WRONG_KEY, "bad")], ids=["unsigned", "wrong-key"]
)
def test_unsigned_or_wrongly_signed_messages_are_dropped_unread(rig, key, counter) -> None:
    ensure_disarmed(rig)
    before = dict(rig.endpoint.counters)
    items = rig.endpoint.missions.items
    gcs_drain(rig.gcs)
    msgs = state_changing_messages(rig)
    send_frames(rig.gcs, signer(rig, key), msgs)
    got = gcs_collect(rig.gcs, within_s=1.5)  # > signing_warn_interval_s: both warnings
    kinds = {m.get_type() for m in got}
    assert not kinds & {"COMMAND_ACK", "MISSION_REQUEST_INT", "MISSION_ACK", "PARAM_VALUE"}
    warnings = [m.text for m in got if m.get_type() == "STATUSTEXT"]
    what = "unsigned" if key is None else "bad signature"
    # One STATUSTEXT at the first drop, the rest summed up once the interval is over
    # (how the frames split between them depends on the endpoint's step timing).
    counts = []
    for text in warnings:
        m = re.fullmatch(rf"signing: dropped (\d+) {what} on the GCS link", text)
        assert m is not None, warnings
        counts.append(int(m.group(1)))
    assert sum(counts) == len(msgs) and len(counts) <= 2, warnings
    c = rig.endpoint.counters
    assert c[f"signing_{counter}"] - before[f"signing_{counter}"] == len(msgs)
    assert c["commands"] == before["commands"]
    assert not rig.endpoint.status().armed and param(rig, "MB_KPP_X") == 12.0
    assert not rig.endpoint.missions.uploading and rig.endpoint.missions.items == items
    assert load_key(rig.key_file) == KEY  # the SETUP_SIGNING among them changed nothing


def test_replayed_frame_is_dropped_on_its_link_and_on_another(rig) -> None:
    mav = signer(rig, KEY)
    (first,) = send_frames(
        rig.gcs, mav, [mavlink.MAVLink_param_set_message(1, 1, b"MB_KPP_X", 14.0, 9)]
    )
    assert wait_until(lambda: param(rig, "MB_KPP_X") == 14.0)
    send_frames(rig.gcs, mav, [mavlink.MAVLink_param_set_message(1, 1, b"MB_KPP_X", 12.0, 9)])
    assert wait_until(lambda: param(rig, "MB_KPP_X") == 12.0)
    replays = rig.endpoint.counters["signing_replay"]
    rig.gcs.write(first)  # the captured frame, byte for byte
    assert wait_until(lambda: rig.endpoint.counters["signing_replay"] == replays + 1)
    # The same bytes on the API link (signing optional: signed frames must still be fresh).
    sock, vehicle = api_socket(rig)
    try:
        sock.sendto(first, vehicle)
        assert wait_until(lambda: rig.endpoint.counters["signing_replay"] == replays + 2)
    finally:
        sock.close()
    time.sleep(0.1)
    assert param(rig, "MB_KPP_X") == 12.0


def test_setup_signing_needs_the_current_key_and_disarmed(rig) -> None:
    refused = rig.endpoint.counters["setup_signing_refused"]
    setup = mavlink.MAVLink_setup_signing_message(1, 1, list(NEW_KEY), 0)
    # Unsigned over the optional API link: read, but not a trusted path.
    sock, vehicle = api_socket(rig)
    try:
        sock.sendto(setup.pack(signer(rig, None)), vehicle)
        assert "not signed with the current key" in statustext(rig.gcs, "setup signing refused")
    finally:
        sock.close()
    # Signed, but armed.
    rig.gcs.mav.send(arm_cmd(1))
    assert gcs_recv(rig.gcs, "COMMAND_ACK", lambda m: m.command == ARM).result == 0
    rig.gcs.mav.send(setup)
    assert statustext(rig.gcs, "setup signing refused") == "setup signing refused: armed"
    assert rig.endpoint.counters["setup_signing_refused"] == refused + 2
    assert load_key(rig.key_file) == KEY
    # Disarmed and signed: the new key is used at once and saved.
    ensure_disarmed(rig)
    rig.gcs.mav.send(setup)
    rig.gcs.setup_signing(NEW_KEY, sign_outgoing=True, link_id=0)
    assert statustext(rig.gcs, "signing key") == "signing key changed"  # signed: new key
    assert load_key(rig.key_file) == NEW_KEY
    rig.gcs.mav.command_long_send(1, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0)
    assert gcs_recv(rig.gcs, "COMMAND_ACK", lambda m: m.command == 31999)._signed
    bad = rig.endpoint.counters["signing_bad"]
    send_frames(rig.gcs, signer(rig, KEY), [arm_cmd(1)])  # the old key no longer works
    assert wait_until(lambda: rig.endpoint.counters["signing_bad"] == bad + 1)
    assert not rig.endpoint.status().armed


def mavsdk_system(url: str, log: list[str]):
    core = mavsdk_ground_station(url)
    return core, core.first_autopilot(TIMEOUT_S)


@pytest.fixture
def mavsdk_log() -> Iterator[list[str]]:
    log: list[str] = []

    def keep(level, message, _file, _line) -> bool:
        if level >= LogLevel.WARN:
            log.append(message)
        return True

    log_subscribe(keep)
    yield log
    log_unsubscribe()


def exercise_mavsdk(rig: Rig, system) -> None:
    """Set and read a parameter, upload the helix and download it identical."""
    p = Param(system)
    p.set_param_float("MB_KPP_X", 13.0)
    assert p.get_param_float("MB_KPP_X") == 13.0
    p.set_param_float("MB_KPP_X", 12.0)
    items = encode(HelixTrajectory(p0_W_m=rig.p_e, R0_WE=rig.R_e))
    mission = MissionRaw(system)
    mission.upload_mission(to_mavsdk(items))
    back = from_mavsdk(mission.download_mission())
    assert len(back) == len(items) and all(a.same_as(b) for a, b in zip(back, items, strict=True))


def test_mavsdk_works_on_the_optional_api_link(rig, mavsdk_log) -> None:
    unsigned = rig.endpoint.counters["signing_unsigned"]
    core, system = mavsdk_system(f"udpin://127.0.0.1:{rig.api_port}", mavsdk_log)
    try:
        assert system is not None, "MAVSDK found no autopilot on the optional link"
        exercise_mavsdk(rig, system)
    finally:
        core.destroy()
    # Optional: MAVSDK's unsigned frames were read, not counted as drops.
    assert rig.endpoint.counters["signing_unsigned"] == unsigned


def fly_mission(rig: Rig, system) -> None:
    """Arm, start the uploaded helix, wait until every item is reached, then kill."""
    from mavsdk.plugins.action import Action

    action = Action(system)
    action.arm()
    MissionRaw(system).start_mission()
    n = len(rig.endpoint.missions.items)
    # status() is the snapshot taken at the end of the endpoint's step, one step after
    # the commander counts the last item: wait for both, not for one and then read the other.
    assert wait_until(
        lambda: (
            rig.endpoint.commander.reached == n
            and rig.endpoint.status().mission_state.name == "COMPLETE"
        ),
        timeout_s=20.0,
    )
    action.kill()  # forced disarm: the fake vehicle hovers
    assert wait_until(lambda: not rig.endpoint.status().armed)


def test_mavsdk_flies_the_mission_on_a_required_link_through_the_signing_proxy(
    rig, mavsdk_log
) -> None:
    unsigned = rig.endpoint.counters["signing_unsigned"]
    cmd = [
        sys.executable,
        "-m",
        "bridge.link_proxy",
        "--vehicle-port",
        str(rig.api2_port),
        "--client-port",
        str(rig.client_port),
        "--sign-key",
        str(rig.key_file),
    ]
    proxy = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=Path.cwd()
    )
    core = None
    try:
        assert "signing on" in proxy.stdout.readline()
        core, system = mavsdk_system(f"udpin://127.0.0.1:{rig.client_port}", mavsdk_log)
        assert system is not None, "MAVSDK found no autopilot through the proxy"
        exercise_mavsdk(rig, system)
        fly_mission(rig, system)  # arm, start, every item reached: all over the signed link
    finally:
        if core is not None:
            core.destroy()
        proxy.terminate()
        out, _ = proxy.communicate(timeout=5.0)
    assert proxy.returncode == 0, out
    assert "to vehicle" in out and " 0 signed" not in out.split("to vehicle")[1], out
    assert rig.endpoint.counters["signing_unsigned"] == unsigned  # the proxy signed all
    # and the endpoint's own per-link counters say so
    c = rig.endpoint.link_counters()
    assert (
        c["vehicle_GCS2_rx"] > 0 and c["vehicle_GCS2_signing_unsigned"] == 0
    )  # API2: GCS2 by role
    assert c["vehicle_GCS_signing_unsigned"] > 0 and c["vehicle_GCS_signing_bad"] > 0


# ------------------------------------------------- the main job, signed end to end


def test_sitl_flies_the_mission_with_the_api_link_required_through_the_proxy(
    procs, tmp_path
) -> None:
    # Given the whole chain (`amsitl sitl`) with the API link required: MAVSDK, the
    # mission client, cannot sign, so the launcher re-signs it through its proxy
    from deploy.sitl import free_instance
    from tests.support.processes import Lines

    key_file = tmp_path / "vehicle.key"
    key_file.write_text(KEY.hex() + "\n")
    n = free_instance()
    (gcs_port,) = free_udp_ports(1, start=20000 + (n * 13) % 12000)
    launcher = procs.start(
        "sitl", "--instance", str(n), "--gcs-port", str(gcs_port), "--out", str(tmp_path),
        "--turns", "0.25", "--helix-duration", "4", "--hover", "1", "--no-rerun",
        "--signing-key", str(key_file), "--signing", "off,required",
    )  # fmt: skip
    lines = Lines(launcher)
    m = lines.wait_for(r"started the plant \(pid (\d+)\) and the controller \(pid (\d+)\) "
                       r"and the mission client \(pid (\d+)\)")  # fmt: skip
    procs.pids += [int(g) for g in m.groups()]
    # When it runs to the end
    code = launcher.wait(timeout=90.0)
    # Then the mission was flown and completed over the signed link
    assert code == 0, lines.text()
    assert "API link signed: the mission client listens on" in lines.text()
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["run"]["complete"] is True
    assert results["mission"]["figures_from_vehicle"] is not None
    # and results.json holds the endpoint's counters: every frame MAVSDK sent was
    # signed by the proxy and verified (no unsigned, bad or replayed one on the link)
    c = results["health"]["controller"]
    # at least the mission's own exchanges reached the vehicle signed: the upload
    # (MISSION_COUNT + 5 items), the download (REQUEST_LIST + 5 requests + ACK) and the
    # two commands (arm, start) = 15; the rest (heartbeats, telemetry requests) scales
    # with the wall time of the run, which a faster machine shortens (46 seen on one)
    assert c["vehicle_API_rx"] >= 15, c
    assert c["vehicle_API_signing_unsigned"] == c["vehicle_API_signing_bad"] == 0, c
    assert c["vehicle_API_signing_replay"] == 0 and c["vehicle_API_bad_crc"] == 0, c
    assert c["vehicle_commands"] >= 2 and c["vehicle_commands_malformed"] == 0, c
