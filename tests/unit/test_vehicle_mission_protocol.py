"""Unit tests of bridge/mission_protocol.py: the vehicle's mission state machine.

Pure: messages in, messages out, a fake clock (plain floats). Each test gives a
conversation with one or two ground stations and checks the replies and, above
all, that the stored mission changes only on a complete, valid upload.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from bridge.geometry import rotation_from_ypr
from bridge.mission_protocol import MissionProtocol, message_from_item, remembered
from bridge.vehicle_state import MissionAcceptedEvent, MissionClearedEvent, Note, Outgoing, Peer
from mission.encoding import encode
from mission.trajectory import HelixTrajectory, PoseWaypointTrajectory
from mission.validation import MissionLimits, MissionRejectedError, mission_validator

GCS = Peer(link=0, system_id=255, component_id=190)
OTHER = Peer(link=1, system_id=245, component_id=190)
HELIX = encode(HelixTrajectory(p0_W_m=[0.2, 0.0, 1.5], R0_WE=rotation_from_ypr([3.0, -0.03, -3.0])))
WAYPOINTS = encode(
    PoseWaypointTrajectory(
        [(float(k), [0.1 * k, 0.0, 1.5], [0.0, 0.0, math.pi]) for k in range(1, 6)]
    )
)
TIMEOUT_S = 1.0


@pytest.fixture
def proto() -> MissionProtocol:
    return MissionProtocol(
        validate=mission_validator(limits=MissionLimits()), item_timeout_s=TIMEOUT_S, retries=2
    )


# ---------------------------------------------------------------------- helpers


def count(n: int, mission_type: int = 0) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_mission_count_message(1, 1, n, mission_type)


def item_msg(item, **changes) -> mavlink.MAVLink_message:
    return message_from_item(dataclasses.replace(item, **changes), Peer(0, 1, 1))


def sent(outputs, kind: str) -> list[mavlink.MAVLink_message]:
    return [o.msg for o in outputs if isinstance(o, Outgoing) and o.msg.get_type() == kind]


def ack_of(outputs) -> int:
    acks = sent(outputs, "MISSION_ACK")
    assert len(acks) == 1, outputs
    return acks[0].type


def notes(outputs) -> list[str]:
    return [o.text for o in outputs if isinstance(o, Note)]


def upload(proto, items, *, peer=GCS, now=0.0, busy=None, stop_after=None):
    """Run an upload conversation; returns the outputs of the last step."""
    out = proto.handle(count(len(items)), peer, now, busy=busy)
    for k, it in enumerate(items):
        if stop_after is not None and k == stop_after:
            return out
        requests = sent(out, "MISSION_REQUEST_INT")
        assert [r.seq for r in requests] == [k], out
        out = proto.handle(message_from_item(it, peer), peer, now, busy=busy)
    return out


def stored_same(proto, items) -> bool:
    return len(proto.items) == len(items) and all(
        a.same_as(b) for a, b in zip(proto.items, items, strict=True)
    )


# ---------------------------------------------------------------------- upload


def test_complete_upload_is_validated_stored_and_accepted(proto) -> None:
    out = upload(proto, HELIX)
    assert ack_of(out) == mavlink.MAV_MISSION_ACCEPTED
    assert stored_same(proto, HELIX) and proto.mission is not None
    assert any(isinstance(o, MissionAcceptedEvent) for o in out)
    assert sent(out, "MISSION_ACK")[0].mission_type == 0


def test_half_finished_upload_times_out_and_keeps_the_stored_mission(proto) -> None:
    upload(proto, HELIX)
    out = upload(proto, WAYPOINTS, now=10.0, stop_after=3)
    assert proto.uploading
    # Given no item for a timeout, the vehicle asks again, `retries` times ...
    for k in (1, 2):
        out = proto.poll(10.0 + k * TIMEOUT_S)
        assert [r.seq for r in sent(out, "MISSION_REQUEST_INT")] == [3]
    # ... then gives up with OPERATION_CANCELLED and the old mission stays.
    out = proto.poll(10.0 + 3 * TIMEOUT_S)
    assert ack_of(out) == mavlink.MAV_MISSION_OPERATION_CANCELLED
    assert "kept the stored mission" in notes(out)[0]
    assert not proto.uploading and stored_same(proto, HELIX)


def test_ground_station_cancel_keeps_the_stored_mission(proto) -> None:
    upload(proto, HELIX)
    upload(proto, WAYPOINTS, stop_after=2)
    out = proto.handle(
        mavlink.MAVLink_mission_ack_message(1, 1, mavlink.MAV_MISSION_OPERATION_CANCELLED, 0),
        GCS,
        0.5,
        busy=None,
    )
    assert "cancelled at item 2 of 6" in notes(out)[0]
    assert not proto.uploading and stored_same(proto, HELIX)


def test_wrong_sequence_ends_the_upload_with_invalid_sequence(proto) -> None:
    upload(proto, HELIX)
    out = upload(proto, WAYPOINTS, stop_after=2)
    out = proto.handle(message_from_item(WAYPOINTS[4], GCS), GCS, 0.1, busy=None)
    assert ack_of(out) == mavlink.MAV_MISSION_INVALID_SEQUENCE
    assert stored_same(proto, HELIX)


def test_an_item_already_received_is_ignored_and_the_timer_runs_on(proto) -> None:
    upload(proto, WAYPOINTS, stop_after=3)
    for late in (WAYPOINTS[2], WAYPOINTS[0]):  # answers to re-requests of ours, late
        assert proto.handle(message_from_item(late, GCS), GCS, 0.1, busy=None) == []
    assert proto.uploading
    # the re-request timer still covers a lost request for item 3
    assert [r.seq for r in sent(proto.poll(TIMEOUT_S), "MISSION_REQUEST_INT")] == [3]


class MavsdkUpload:
    """MAVSDK 4.x's upload retry accounting (``MavlinkMissionTransferClient::UploadWorkItem``).

    Every item sent counts one of ``RETRIES`` (5) sends of that item; a request for
    the next item starts the count again; a request for an item already sent is
    answered with it again, or with TIMEOUT once the 5 sends are spent; 0.5 s
    without a request counts one too (no resend).
    """

    RETRIES, TIMEOUT_S = 5, 0.5

    def __init__(self, items) -> None:
        self.items, self.next_seq, self.sends, self.result = items, 0, 1, ""
        self.deadline_s, self.max_sends = self.TIMEOUT_S, 1

    def on_request(self, seq: int, now_s: float) -> list:
        if seq > self.next_seq:
            return []
        if seq < self.next_seq and self.sends >= self.RETRIES:
            self.result = "timeout"
            return []
        if seq == self.next_seq:
            self.sends = 0
        self.deadline_s, self.next_seq = now_s + self.TIMEOUT_S, seq + 1
        self.sends += 1
        self.max_sends = max(self.max_sends, self.sends)
        return [message_from_item(self.items[seq], GCS)]

    def on_clock(self, now_s: float) -> None:
        if now_s >= self.deadline_s:
            if self.sends >= self.RETRIES:
                self.result = "timeout"
            self.sends, self.deadline_s = self.sends + 1, now_s + self.TIMEOUT_S


def fly_upload(proto, items, stalls: list[float], stall_s: float = 0.3) -> MavsdkUpload:
    """Upload ``items`` from a `MavsdkUpload` whose thread stalls ``stall_s`` at each time
    in ``stalls`` (a loaded machine), 10 ms each way; the vehicle polls every 10 ms."""
    client, dt, now = MavsdkUpload(items), 0.01, 0.0
    to_vehicle = [(dt, count(len(items)))]
    to_client: list = []
    while not client.result and now < 60.0:
        now = round(now + dt, 6)
        for t, msg in [m for m in to_vehicle if m[0] <= now]:
            to_vehicle.remove((t, msg))
            out = proto.handle(msg, GCS, now, busy=None)
            to_client += [(now + dt, o.msg) for o in out if isinstance(o, Outgoing)]
        to_client += [(now + dt, o.msg) for o in proto.poll(now) if isinstance(o, Outgoing)]
        if any(t <= now < t + stall_s for t in stalls):
            continue  # the client's thread is not scheduled: its messages wait
        for t, msg in [m for m in to_client if m[0] <= now]:
            to_client.remove((t, msg))
            if msg.get_type() == "MISSION_REQUEST_INT":
                to_vehicle += [(now + dt, m) for m in client.on_request(msg.seq, now)]
            elif msg.get_type() == "MISSION_ACK":
                client.result = "accepted" if msg.type == 0 else f"refused {msg.type}"
        client.on_clock(now)
    return client


def test_late_items_under_load_cost_mavsdk_one_send_each_and_do_not_echo() -> None:
    # Given a 100-waypoint upload whose client stalls 0.3 s (beyond the vehicle's
    # 0.25 s re-request) six times, as a loaded machine does
    items = encode(
        PoseWaypointTrajectory(
            [(0.5 * k, [0.2 + 0.001 * k, 0.0, 1.5], [0.0, 0.0, math.pi]) for k in range(100)]
        )
    )
    proto = MissionProtocol(
        validate=mission_validator(limits=MissionLimits()), item_timeout_s=0.25, retries=20
    )
    client = fly_upload(proto, items, stalls=[0.2, 0.6, 1.0, 1.4, 1.8, 2.2])
    # Then it is accepted and no item needed more than 2 of MAVSDK's 5 sends (with the
    # old "re-request on a repeat" each stall made every later item travel once more,
    # and the sixth stall hit MAVSDK's limit: TIMEOUT)
    assert client.result == "accepted" and stored_same(proto, items)
    assert client.max_sends == 2


def test_invalid_mission_is_refused_with_the_result_of_its_field(proto) -> None:
    upload(proto, HELIX)
    # Break item 2 (EE_HELIX_TIMING) each way.
    cases = [
        (dict(command=16), mavlink.MAV_MISSION_UNSUPPORTED),
        (dict(frame=mavlink.MAV_FRAME_LOCAL_NED), mavlink.MAV_MISSION_UNSUPPORTED_FRAME),
        (dict(param1=math.nan), mavlink.MAV_MISSION_INVALID_PARAM1),
        (dict(param4=0.5), mavlink.MAV_MISSION_INVALID_PARAM4),  # reserved
    ]
    for changes, result in cases:
        bad = list(HELIX)
        bad[2] = dataclasses.replace(bad[2], **changes)
        out = upload(proto, bad, now=5.0)
        assert ack_of(out) == result, (changes, notes(out))
        assert notes(out)[0].startswith("mission rejected: item 2")
        assert stored_same(proto, HELIX)


def test_too_fast_mission_is_refused_with_the_time_field(proto) -> None:
    fast = encode(
        PoseWaypointTrajectory([(0.0, [0, 0, 2], [0, 0, 0]), (0.5, [2, 0, 2], [0, 0, 0])])
    )
    out = upload(proto, fast)
    assert ack_of(out) == mavlink.MAV_MISSION_INVALID_PARAM1
    assert "peak end-effector speed" in notes(out)[0] and proto.items == ()


def test_upload_while_flying_is_denied(proto) -> None:
    upload(proto, HELIX)
    out = proto.handle(count(len(WAYPOINTS)), GCS, 1.0, busy="a mission is flying")
    assert ack_of(out) == mavlink.MAV_MISSION_DENIED
    assert notes(out) == ["mission upload refused: a mission is flying"]
    assert not proto.uploading and stored_same(proto, HELIX)


def test_second_uploader_is_refused_while_one_uploads(proto) -> None:
    upload(proto, HELIX, stop_after=2)
    out = proto.handle(count(3), OTHER, 0.1, busy=None)
    assert ack_of(out) == mavlink.MAV_MISSION_ERROR and out[-1].to == OTHER
    # The first upload goes on undisturbed.
    for it in HELIX[2:]:
        out = proto.handle(message_from_item(it, GCS), GCS, 0.2, busy=None)
    assert ack_of(out) == mavlink.MAV_MISSION_ACCEPTED


def test_same_peer_restarting_drops_its_partial_upload(proto) -> None:
    upload(proto, WAYPOINTS, stop_after=3)
    out = upload(proto, HELIX, now=0.5)
    assert ack_of(out) == mavlink.MAV_MISSION_ACCEPTED and stored_same(proto, HELIX)


def test_too_many_items_is_no_space(proto) -> None:
    out = proto.handle(count(proto.max_items + 1), GCS, 0.0, busy=None)
    assert ack_of(out) == mavlink.MAV_MISSION_NO_SPACE and not proto.uploading


def test_item_of_another_mission_type_ends_the_upload(proto) -> None:
    upload(proto, HELIX, stop_after=1)
    out = proto.handle(item_msg(HELIX[1], mission_type=1), GCS, 0.1, busy=None)
    assert ack_of(out) == mavlink.MAV_MISSION_ERROR and not proto.uploading


def test_legacy_float_item_is_unsupported(proto) -> None:
    upload(proto, HELIX, stop_after=0)
    legacy = mavlink.MAVLink_mission_item_message(1, 1, 0, 2, 31014, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0)
    out = proto.handle(legacy, GCS, 0.1, busy=None)
    assert ack_of(out) == mavlink.MAV_MISSION_UNSUPPORTED and not proto.uploading


def test_repeated_final_item_gets_the_same_ack_again(proto) -> None:
    upload(proto, HELIX)
    out = proto.handle(message_from_item(HELIX[-1], GCS), GCS, 0.3, busy=None)
    assert ack_of(out) == mavlink.MAV_MISSION_ACCEPTED
    assert not any(isinstance(o, MissionAcceptedEvent) for o in out)  # not stored twice


@pytest.mark.parametrize("mission_type", [1, 2])
def test_fence_and_rally_uploads_are_unsupported_but_empty_ones_accepted(
    proto, mission_type
) -> None:
    out = proto.handle(count(3, mission_type), GCS, 0.0, busy=None)
    assert ack_of(out) == mavlink.MAV_MISSION_UNSUPPORTED
    assert sent(out, "MISSION_ACK")[0].mission_type == mission_type
    out = proto.handle(count(0, mission_type), GCS, 0.0, busy=None)
    assert ack_of(out) == mavlink.MAV_MISSION_ACCEPTED


def test_count_zero_clears(proto) -> None:
    upload(proto, HELIX)
    out = proto.handle(count(0), GCS, 1.0, busy=None)
    assert ack_of(out) == mavlink.MAV_MISSION_ACCEPTED and proto.items == ()
    assert any(isinstance(o, MissionClearedEvent) for o in out)


# -------------------------------------------------------------------- download


def download(proto, peer=GCS, mission_type=0, now=0.0) -> list:
    out = proto.handle(
        mavlink.MAVLink_mission_request_list_message(1, 1, mission_type), peer, now, busy=None
    )
    (c,) = sent(out, "MISSION_COUNT")
    assert c.mission_type == mission_type
    got = []
    for seq in range(c.count):
        out = proto.handle(
            mavlink.MAVLink_mission_request_int_message(1, 1, seq, mission_type),
            peer,
            now,
            busy=None,
        )
        (m,) = sent(out, "MISSION_ITEM_INT")
        got.append(m)
    proto.handle(mavlink.MAVLink_mission_ack_message(1, 1, 0, mission_type), peer, now, busy=None)
    return got


def test_download_returns_the_stored_items_bit_for_bit(proto) -> None:
    upload(proto, HELIX)
    got = download(proto)
    assert [(m.seq, m.command, m.x, m.y, m.current) for m in got] == [
        (it.seq, it.command, it.x, it.y, it.current) for it in HELIX
    ]
    assert all(
        np.float32(m.param2) == np.float32(it.param2) and m.target_system == GCS.system_id
        for m, it in zip(got, HELIX, strict=True)
    )


def test_download_is_served_from_a_snapshot(proto) -> None:
    upload(proto, HELIX)
    proto.handle(mavlink.MAVLink_mission_request_list_message(1, 1, 0), GCS, 0.0, busy=None)
    upload(proto, WAYPOINTS, peer=OTHER)  # committed between COUNT and the item requests
    out = proto.handle(mavlink.MAVLink_mission_request_int_message(1, 1, 4, 0), GCS, 0.1, busy=None)
    assert sent(out, "MISSION_ITEM_INT")[0].command == HELIX[4].command


def test_download_out_of_range_is_invalid_sequence(proto) -> None:
    upload(proto, HELIX)
    out = proto.handle(mavlink.MAVLink_mission_request_int_message(1, 1, 9, 0), GCS, 0.0, busy=None)
    assert ack_of(out) == mavlink.MAV_MISSION_INVALID_SEQUENCE


def test_fence_downloads_empty(proto) -> None:
    upload(proto, HELIX)
    assert download(proto, mission_type=1) == []


# ----------------------------------------------------------------------- clear


def test_clear_honours_mission_type_and_busy(proto) -> None:
    upload(proto, HELIX)
    clear = mavlink.MAVLink_mission_clear_all_message
    out = proto.handle(clear(1, 1, 1), GCS, 0.0, busy=None)  # fence: nothing to clear
    assert ack_of(out) == mavlink.MAV_MISSION_ACCEPTED and stored_same(proto, HELIX)
    out = proto.handle(clear(1, 1, 0), GCS, 0.0, busy="a mission is flying")
    assert ack_of(out) == mavlink.MAV_MISSION_DENIED and stored_same(proto, HELIX)
    out = proto.handle(clear(1, 1, 255), GCS, 0.0, busy=None)
    assert ack_of(out) == mavlink.MAV_MISSION_ACCEPTED and proto.items == ()
    assert sent(out, "MISSION_ACK")[0].mission_type == 255


def test_a_repeated_upload_is_answered_from_memory_unless_the_limits_changed() -> None:
    calls: list[int] = []
    limits = {"v": MissionLimits()}
    inner = mission_validator(limits=lambda: limits["v"])

    def counting(items):
        calls.append(len(items))
        return inner(items)

    validate = remembered(counting, lambda: limits["v"], size=2)
    first = validate(HELIX)
    assert validate(list(HELIX)) is first and calls == [5]  # the same items: no work
    limits["v"] = dataclasses.replace(MissionLimits(), max_speed_m_s=1e-3)
    with pytest.raises(MissionRejectedError):  # other limits: validated again, refused
        validate(HELIX)
    with pytest.raises(MissionRejectedError):  # and the refusal is remembered too
        validate(HELIX)
    assert calls == [5, 5]
    limits["v"] = MissionLimits()
    validate(WAYPOINTS)
    validate((*WAYPOINTS[:-1], dataclasses.replace(WAYPOINTS[-1], z=1.625)))
    validate(HELIX)  # pushed out by the two newer ones (size 2): validated again
    assert calls == [5, 5, 6, 6, 5]
