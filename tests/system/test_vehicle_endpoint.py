"""Unit tests of the endpoint shell (bridge/vehicle.py) driven by hand with a fake clock.

No thread: the test calls ``step(now)`` itself. The link is a real loopback UDP
socket pair (the shell's job is moving bytes), the clock is a variable, so every
reply is checked deterministically: COMMAND_ACK routing, the parameter protocol
with PARAM_ERROR + PARAM_VALUE on refusal, REQUEST_MESSAGE, SET_MESSAGE_INTERVAL,
and that one STATUSTEXT is sent for a refusal a client retries.
"""

from __future__ import annotations

import math
import socket
from collections.abc import Iterator

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from bridge.mavlink_stream import HilDecoder, HilEncoder
from bridge.signing import LinkEncoder, is_signed, timestamp_from_unix
from bridge.vehicle import VehicleEndpoint
from bridge.vehicle_config import VehicleEndpointConfig
from bridge.vehicle_link import LinkError, UdpLink, VehicleConfigError
from bridge.vehicle_modes import FlightMode
from bridge.vehicle_state import (
    ArmEvent,
    HoldEvent,
    MissionAcceptedEvent,
    ParamEvent,
    VehicleState,
)
from controller.autopilot.endpoint import vehicle_endpoint
from controller.autopilot.parameters import vehicle_param_store
from controller.gains_file import load_gains
from mission.validation import MissionLimits, mission_validator
from tests.support.commander import MISSION, P_E, R_E


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class Gcs:
    """A raw ground station socket: sends frames as system 255, reads what comes back."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(1.0)
        self.port = self.sock.getsockname()[1]
        self.encoder = HilEncoder(system_id=255, component_id=190)
        self.decoder = HilDecoder()
        self.vehicle: tuple[str, int] | None = None

    def recv_all(self) -> list[mavlink.MAVLink_message]:
        out = []
        self.sock.settimeout(0.02)  # loopback: the datagrams are there once step() returned
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except TimeoutError:
                return out
            self.vehicle = addr
            out += self.decoder.feed(data)

    def send(self, msg: mavlink.MAVLink_message) -> None:
        assert self.vehicle is not None
        self.sock.sendto(self.encoder.pack(msg), self.vehicle)


@pytest.fixture
def rig() -> Iterator[tuple[VehicleEndpoint, Gcs, Clock]]:
    gcs, clock = Gcs(), Clock()
    endpoint = vehicle_endpoint(
        VehicleEndpointConfig(links=(f"udpout:127.0.0.1:{gcs.port}",)),
        params=vehicle_param_store(load_gains()),
        validator=mission_validator(limits=MissionLimits()),
        clock=clock,
    )
    endpoint.step()
    gcs.recv_all()  # first telemetry burst: learns the vehicle's address
    yield endpoint, gcs, clock
    endpoint.stop()
    gcs.sock.close()


def exchange(rig, msg) -> list[mavlink.MAVLink_message]:
    endpoint, gcs, clock = rig
    gcs.send(msg)
    clock.t += 0.001
    endpoint.step()
    return [m for m in gcs.recv_all() if m.get_type() not in ("HEARTBEAT",)]


def of(msgs, kind: str) -> list:
    return [m for m in msgs if m.get_type() == kind]


def test_link_urls_are_checked() -> None:
    with pytest.raises(LinkError):
        UdpLink("tcp:127.0.0.1:5760", system_id=1, component_id=1)
    with pytest.raises(LinkError):
        UdpLink("udpout:127.0.0.1", system_id=1, component_id=1)


def _hovering(**end_effector) -> VehicleState:
    """A valid state at rest 2 m up, level (the end-effector pose given or absent)."""
    return VehicleState(
        valid=True,
        p_WB_W_m=np.array([0, 0, 2.0]),
        R_WB=np.eye(3),
        v_WB_W_m_s=np.zeros(3),
        omega_B_rad_s=np.zeros(3),
        **end_effector,
    )


def test_arming_is_refused_then_accepted_with_a_state(rig) -> None:
    endpoint = rig[0]
    cmd = mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, *(math.nan,) * 6)
    (ack,) = of(exchange(rig, cmd), "COMMAND_ACK")
    assert (ack.command, ack.result, ack.target_system) == (400, mavlink.MAV_RESULT_DENIED, 255)
    endpoint.publish(_hovering())
    (ack,) = of(exchange(rig, cmd), "COMMAND_ACK")
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert endpoint.poll_events() == [ArmEvent(True, reason="command")]
    assert endpoint.status().armed


def test_refused_param_set_answers_error_and_current_value_once_noted(rig) -> None:
    endpoint, _, _ = rig
    set_nan = mavlink.MAVLink_param_set_message(1, 1, b"MB_KPP_X", math.nan, 9)
    replies = exchange(rig, set_nan)
    (err,) = of(replies, "PARAM_ERROR")
    assert (err.param_id, err.error) == ("MB_KPP_X", mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE)
    (value,) = of(replies, "PARAM_VALUE")
    assert (value.param_id, value.param_value, value.param_type) == ("MB_KPP_X", 12.0, 9)
    assert value.param_count == len(endpoint.params)
    assert "not a finite number" in of(replies, "STATUSTEXT")[0].text
    # A client retrying the same set gets the answer again, but not a second STATUSTEXT.
    again = exchange(rig, set_nan)
    assert of(again, "PARAM_ERROR") and not of(again, "STATUSTEXT")
    assert endpoint.poll_events() == []


def test_accepted_param_set_echoes_and_emits_an_event(rig) -> None:
    endpoint, _, _ = rig
    replies = exchange(rig, mavlink.MAVLink_param_set_message(1, 1, b"MB_KPP_X", 14.0, 9))
    assert of(replies, "PARAM_VALUE")[0].param_value == 14.0
    assert endpoint.poll_events() == [ParamEvent("MB_KPP_X", 14.0, ("model_based", "K_pP", 0))]


def test_unknown_param_read_is_a_param_error(rig) -> None:
    replies = exchange(rig, mavlink.MAVLink_param_request_read_message(1, 1, b"NO_SUCH", -1))
    assert of(replies, "PARAM_ERROR")[0].error == mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST


def test_param_list_sends_every_parameter(rig) -> None:
    endpoint, _, _ = rig
    replies = exchange(rig, mavlink.MAVLink_param_request_list_message(1, 1))
    values = of(replies, "PARAM_VALUE")
    assert [v.param_index for v in values] == list(range(len(endpoint.params)))


def test_request_message_autopilot_version_acks_then_sends(rig) -> None:
    cmd = mavlink.MAVLink_command_long_message(1, 1, 512, 0, 148, *(math.nan,) * 6)
    replies = exchange(rig, cmd)
    kinds = [m.get_type() for m in replies if m.get_type() in ("COMMAND_ACK", "AUTOPILOT_VERSION")]
    assert kinds == ["COMMAND_ACK", "AUTOPILOT_VERSION"]
    assert of(replies, "COMMAND_ACK")[0].result == mavlink.MAV_RESULT_ACCEPTED
    cmd = mavlink.MAVLink_command_long_message(1, 1, 512, 0, 9999, *(math.nan,) * 6)
    assert of(exchange(rig, cmd), "COMMAND_ACK")[0].result == mavlink.MAV_RESULT_UNSUPPORTED


def test_set_message_interval_then_the_stream_runs(rig) -> None:
    endpoint, gcs, clock = rig
    odometry = mavlink.MAVLINK_MSG_ID_ODOMETRY
    cmd = mavlink.MAVLink_command_long_message(1, 1, 511, 0, odometry, 50_000, *(math.nan,) * 5)
    assert of(exchange(rig, cmd), "COMMAND_ACK")[0].result == mavlink.MAV_RESULT_ACCEPTED
    endpoint.publish(_hovering())
    got = 0
    for _ in range(10):  # 0.5 s of fake time at 50 ms steps: 10 ODOMETRY
        clock.t += 0.05
        endpoint.step()
        got += len(of(gcs.recv_all(), "ODOMETRY"))
    assert got == 10


def test_command_for_another_component_is_ignored(rig) -> None:
    cmd = mavlink.MAVLink_command_long_message(1, 100, 400, 0, 1, *(math.nan,) * 6)
    assert of(exchange(rig, cmd), "COMMAND_ACK") == []


# ------------------------------------------------- PING, probes and link loss


def two_link_rig(tmp_path=None, *, signing=()):
    """Endpoint with a GCS and an API link (each to its own raw socket), fake clocks."""
    gcs, api, clock = Gcs(), Gcs(), Clock()
    key_file = None
    if signing:
        key_file = tmp_path / "vehicle.key"
        key_file.write_text(KEY.hex())
    endpoint = vehicle_endpoint(
        VehicleEndpointConfig(
            links=(f"udpout:127.0.0.1:{gcs.port}", f"udpout:127.0.0.1:{api.port}"),
            signing=signing,
            signing_key_file=None if key_file is None else str(key_file),
        ),
        params=vehicle_param_store(load_gains()),
        validator=mission_validator(limits=MissionLimits()),
        clock=clock,
        wall_clock=lambda: WALL_S + clock.t,
    )
    endpoint.step()
    gcs.recv_all()
    api.recv_all()
    return endpoint, gcs, api, clock


KEY = bytes(range(1, 33))
WALL_S = 1.7e9  # a Unix time in 2023


@pytest.fixture
def links() -> Iterator[tuple[VehicleEndpoint, Gcs, Gcs, Clock]]:
    rig = two_link_rig()
    yield rig
    rig[0].stop()
    rig[1].sock.close()
    rig[2].sock.close()


def test_ping_request_is_answered_to_its_sender(links) -> None:
    endpoint, gcs, _, clock = links
    gcs.send(mavlink.MAVLink_ping_message(123456, 7, 0, 0))
    clock.t += 0.001
    endpoint.step()
    (pong,) = of(gcs.recv_all(), "PING")
    assert (pong.time_usec, pong.seq, pong.target_system, pong.target_component) == (
        123456,
        7,
        255,
        190,
    )


def test_only_links_with_a_short_loss_time_are_probed(links) -> None:
    endpoint, gcs, api, clock = links
    pings = {"gcs": 0, "api": 0}
    for _ in range(8):  # 2 s at 0.25 s
        clock.t += 0.25
        endpoint.step()
        pings["gcs"] += len(of(gcs.recv_all(), "PING"))
        pings["api"] += len(of(api.recv_all(), "PING"))
    assert pings == {"gcs": 0, "api": 8}  # COM_DL_LOSS_T 10 s: the heartbeat is enough


def start_mission(endpoint, gcs, clock) -> None:
    """A fresh state, a stored mission, then arm and start from ``gcs``."""
    endpoint.publish(_hovering(p_WE_W_m=P_E, R_WE=R_E))
    endpoint.step()
    endpoint.commander.on_mission(MissionAcceptedEvent(MISSION))
    for cmd in (
        mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, *(math.nan,) * 6),
        mavlink.MAVLink_command_long_message(1, 1, 300, 0, 0, 0, *(math.nan,) * 5),
    ):
        gcs.send(cmd)
        clock.t += 0.01
        endpoint.step()
    assert endpoint.status().mode is FlightMode.MISSION


def test_a_heartbeat_of_another_type_arms_no_ground_station_failsafe(links) -> None:
    endpoint, gcs, _, clock = links
    # Given one HEARTBEAT of type 18 (onboard controller) from system 77 on the GCS link
    stray = mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 0, 3)
    gcs.sock.sendto(HilEncoder(system_id=77, component_id=1).pack(stray), gcs.vehicle)
    start_mission(endpoint, gcs, clock)
    # When nothing more arrives for longer than COM_DL_LOSS_T (10 s)
    clock.t += 11.0
    endpoint.step()
    # Then nothing is lost: PX4 counts only MAV_TYPE_GCS heartbeats
    assert endpoint.status().mode is FlightMode.MISSION and endpoint.commander.link_losses == 0
    # And a ground station's heartbeat (type 6) does arm it
    gcs.send(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
    clock.t += 0.01
    endpoint.step()
    clock.t += 10.1
    endpoint.step()
    assert HoldEvent("GCS link lost") in endpoint.poll_events()


def test_api_link_loss_during_a_mission_holds_through_the_endpoint(links) -> None:
    endpoint, gcs, api, clock = links
    api.send(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
    start_mission(endpoint, gcs, clock)
    clock.t += 1.2  # the API peer has gone silent for > COM_OF_LOSS_T
    endpoint.step()
    assert HoldEvent("API link lost") in endpoint.poll_events()
    texts = [m.text for m in of(gcs.recv_all(), "STATUSTEXT")]
    assert "failsafe: API link lost: hold, land in 5 s" in texts
    assert endpoint.status().failsafe == "API link lost"


def test_required_link_drops_unsigned_frames_and_warns_once_per_interval(tmp_path) -> None:
    endpoint, gcs, api, clock = two_link_rig(tmp_path, signing=("required", "off"))
    try:
        arm_cmd = mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, *(math.nan,) * 6)
        gcs.send(arm_cmd)
        clock.t += 0.01
        endpoint.step()
        assert of(gcs.recv_all(), "COMMAND_ACK") == []  # not even refused: not read
        assert [m.text for m in of(api.recv_all(), "STATUSTEXT")] == [
            "signing: dropped 1 unsigned on the GCS link"
        ]
        for _ in range(3):  # within the 5 s interval: counted, not announced
            gcs.send(arm_cmd)
            clock.t += 0.5
            endpoint.step()
        assert of(api.recv_all(), "STATUSTEXT") == []
        clock.t += 5.0
        endpoint.step()
        assert [m.text for m in of(api.recv_all(), "STATUSTEXT")] == [
            "signing: dropped 3 unsigned on the GCS link"
        ]
        assert endpoint.counters["signing_unsigned"] == 4 and endpoint.counters["commands"] == 0
        # The same command signed with the key is answered, and the answer is signed.
        gcs.encoder = LinkEncoder(system_id=255, component_id=190, key=KEY)
        gcs.sock.sendto(
            gcs.encoder.pack(arm_cmd, now_ticks=timestamp_from_unix(WALL_S + clock.t)),
            gcs.vehicle,
        )
        clock.t += 0.01
        endpoint.step()
        data, _ = gcs.sock.recvfrom(65535)
        assert is_signed(data)
        (ack,) = of(gcs.decoder.feed(data) + gcs.recv_all(), "COMMAND_ACK")
        assert ack.result == mavlink.MAV_RESULT_DENIED  # read and answered (no state yet)
    finally:
        endpoint.stop()
        gcs.sock.close()
        api.sock.close()


def test_signing_config_is_checked(tmp_path) -> None:
    links2 = ("udpout:127.0.0.1:1", "udpout:127.0.0.1:2")
    with pytest.raises(VehicleConfigError, match="no signing_key_file"):
        VehicleEndpointConfig(links=links2, signing=("required", "off"))
    with pytest.raises(VehicleConfigError, match="1 entries for 2 links"):
        VehicleEndpointConfig(links=links2, signing=("off",))
    with pytest.raises(VehicleConfigError, match="'sometimes'"):
        VehicleEndpointConfig(links=links2, signing=("sometimes", "off"), signing_key_file="k")
    with pytest.raises(VehicleConfigError, match="'radio'"):
        VehicleEndpointConfig(links=links2, link_roles=("gcs", "radio"))
    bad = tmp_path / "bad.key"
    bad.write_bytes(b"short")
    with pytest.raises(VehicleConfigError, match="32 raw bytes"):
        vehicle_endpoint(
            VehicleEndpointConfig(
                links=links2, signing=("required", "off"), signing_key_file=str(bad)
            ),
            params=vehicle_param_store(load_gains()),
            validator=mission_validator(limits=MissionLimits()),
        )
    assert VehicleEndpointConfig.for_instance(2).names() == ("GCS", "API")
    three = VehicleEndpointConfig(links=(*links2, "udpout:127.0.0.1:3"))
    assert three.names() == ("GCS", "API", "GCS2")  # an extra link: the longer loss time
    assert VehicleEndpointConfig(
        links=(*links2, "udpout:127.0.0.1:3"), link_roles=("api",) * 3
    ).names() == ("API", "API2", "API3")


@pytest.mark.parametrize(
    ("command", "params", "why"),
    [
        (193, (math.nan, 0, 0, 0, 0, 0, 0), "DO_PAUSE_CONTINUE refused: param1 (continue) nan"),
        (21, (0, 5, 0, math.nan, 1e9, 0, 0), "NAV_LAND refused: param2 (precision land mode) 5"),
        (22, (0, 0, 0, math.nan, math.nan, math.nan, 3.4e38), "takeoff refused: altitude"),
    ],
    ids=["pause-nan", "land-garbage", "takeoff-3.4e38"],
)
def test_malformed_commands_mid_mission_are_denied_with_a_reason(links, command, params, why):
    endpoint, gcs, _, clock = links
    start_mission(endpoint, gcs, clock)
    gcs.recv_all()
    gcs.send(mavlink.MAVLink_command_long_message(1, 1, command, 0, *params))
    clock.t += 0.01
    endpoint.step()
    got = gcs.recv_all()
    (ack,) = [m for m in of(got, "COMMAND_ACK") if m.command == command]
    assert ack.result == mavlink.MAV_RESULT_DENIED
    assert any(why in m.text for m in of(got, "STATUSTEXT")), [
        m.text for m in of(got, "STATUSTEXT")
    ]
    # and the mission flies on, untouched
    assert endpoint.status().mode is FlightMode.MISSION
