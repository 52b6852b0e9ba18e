"""System tests of bridge/zenoh_link.py: real Zenoh sessions on 127.0.0.1, no multicast.

Two peer sessions live in this test process on a free loopback port; the
plant end listens, the controller end connects. Every wait is bounded
(polling up to ``TIMEOUT_S``) and every session is closed by a fixture.
"""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from bridge.arm_gate import AnswerPolicy
from bridge.arm_messages import (
    Hello,
    HelloRole,
    JointState,
    MessageKind,
    PayloadReason,
    TorqueCmd,
    encode,
    encode_hello,
    joint_state_key,
    torque_cmd_key,
)
from bridge.zenoh_link import (
    REJECT_REASONS,
    ArmLink,
    LinkConfigError,
    MessageInbox,
    Role,
    build_config,
    config_dict,
    default_endpoint,
    free_local_port,
    open_session,
    wait_for_peers,
)
from tests.support.polling import poll

TIMEOUT_S = 5.0
INSTANCE = 3
Q_RAD = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])


def _poll(predicate: Callable[[], bool], timeout_s: float = TIMEOUT_S) -> bool:
    return poll(predicate, timeout_s)


def _js(seq: int, t_us: int | None = None) -> JointState:
    return JointState(seq=seq, t_us=1000 * seq if t_us is None else t_us, q_rad=Q_RAD)


# ------------------------------------------------------------ configuration


def test_config_dict_is_peer_with_explicit_endpoints_and_no_scouting() -> None:
    d = config_dict(listen=["tcp/127.0.0.1:7450"])
    assert d == {
        "mode": "peer",
        "listen": {"endpoints": ["tcp/127.0.0.1:7450"]},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }


def test_build_config_is_read_back_by_zenoh() -> None:
    cfg = build_config(connect=["tcp/127.0.0.1:7451"])
    assert json.loads(cfg.get_json("mode")) == "peer"
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7451"]
    # Zenoh's own default for a peer would listen on tcp/[::]:0; ours listens nowhere
    assert json.loads(cfg.get_json("listen/endpoints")) == []


def test_default_endpoint_is_base_plus_instance() -> None:
    assert default_endpoint(0) == "tcp/127.0.0.1:7447"
    assert default_endpoint(2, base_port=8000) == "tcp/127.0.0.1:8002"
    with pytest.raises(LinkConfigError, match="no TCP port"):
        default_endpoint(-1)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"mode": "brokerless", "listen": ["tcp/127.0.0.1:1"]}, "mode"),
        ({"listen": ["127.0.0.1:7447"]}, "endpoint"),
        ({"connect": ["tcp/localhost"]}, "endpoint"),
        ({}, "needs a listen or a connect"),
    ],
)
def test_config_refuses(kwargs: dict, match: str) -> None:
    with pytest.raises(LinkConfigError, match=match):
        config_dict(**kwargs)


def test_listening_on_a_busy_port_raises_zerror() -> None:
    endpoint = default_endpoint(0, base_port=free_local_port())
    first = open_session(listen=[endpoint])
    try:
        with pytest.raises(zenoh.ZError, match="Address already in use"):
            open_session(listen=[endpoint])
    finally:
        first.close()


# -------------------------------------------------------------- inbox alone


def test_inbox_drops_the_oldest_when_full_and_keeps_the_latest() -> None:
    inbox = MessageInbox(MessageKind.JOINT_STATE, capacity=2)
    for seq in range(4):
        assert inbox.offer(encode(_js(seq)))
    assert [m.seq for m in inbox.drain()] == [2, 3]
    assert inbox.latest().seq == 3  # latest survives a drain
    s = inbox.stats()
    assert (s.accepted, s.overflowed, s.rejected_total) == (4, 2, 0)


def test_inbox_counts_each_reject_reason_and_delivers_nothing_wrong() -> None:
    inbox = MessageInbox(MessageKind.JOINT_STATE)
    good = encode(_js(5))
    nan_q = bytearray(good)
    struct.pack_into("<d", nan_q, 16, float("nan"))
    offers = [
        good[:-1],  # wrong size
        b"XX" + good[2:],  # bad magic
        good[:2] + b"\x07" + good[3:],  # bad version
        encode(TorqueCmd(seq=1, t_us=0, tau_arm_nm=np.zeros(6))),  # wrong kind
        bytes(nan_q),  # NaN
        good,  # accepted
        good,  # duplicate
        encode(_js(4)),  # out of order
    ]
    assert [inbox.offer(b) for b in offers] == [False] * 5 + [True, False, False]
    s = inbox.stats()
    assert set(s.rejected) == set(REJECT_REASONS)
    assert s.rejected == {
        "wrong_size": 1,
        "bad_magic": 1,
        "bad_version": 1,
        "wrong_kind": 1,
        "non_finite": 1,
        "duplicate": 1,
        "out_of_order": 1,
        "not_put": 0,
        **dict.fromkeys(("bad_field", "wrong_peer", "unidentified", "future", "late", "repeat"), 0),
        **dict.fromkeys(("unknown_frame", "seq_jump"), 0),
    }
    assert [m.seq for m in inbox.drain()] == [5]


def test_inbox_get_times_out_and_close_wakes_a_waiter() -> None:
    inbox = MessageInbox(MessageKind.TORQUE_CMD)
    t0 = time.monotonic()
    assert inbox.get(timeout_s=0.05) is None
    assert 0.04 <= time.monotonic() - t0 < 1.0
    result: list[object] = []
    waiter = threading.Thread(target=lambda: result.append(inbox.get(timeout_s=TIMEOUT_S)))
    waiter.start()
    time.sleep(0.02)
    inbox.close()
    waiter.join(timeout=1.0)
    assert not waiter.is_alive() and result == [None]
    assert not inbox.offer(encode(TorqueCmd(seq=0, t_us=0, tau_arm_nm=np.zeros(6))))


def test_inbox_refuses_zero_capacity() -> None:
    with pytest.raises(LinkConfigError, match="capacity"):
        MessageInbox(MessageKind.TORQUE_CMD, capacity=0)


# ------------------------------------------------------------ over loopback


@pytest.fixture
def endpoint() -> str:
    return default_endpoint(0, base_port=free_local_port())


@pytest.fixture
def links(endpoint: str) -> Iterator[tuple[ArmLink, ArmLink]]:
    """(plant, controller), connected and matched both ways; closed afterwards."""
    plant = ArmLink.open(instance=INSTANCE, role=Role.PLANT, listen=[endpoint])
    controller = None
    try:
        controller = ArmLink.open(instance=INSTANCE, role=Role.CONTROLLER, connect=[endpoint])
        assert wait_for_peers(plant.session, timeout_s=TIMEOUT_S)
        assert plant.wait_ready(TIMEOUT_S) and controller.wait_ready(TIMEOUT_S)
        yield plant, controller
    finally:
        if controller is not None:
            controller.close()
        plant.close()


def test_joint_state_and_torque_cmd_cross_the_link(links: tuple[ArmLink, ArmLink]) -> None:
    plant, controller = links
    # Given the plant publishes frame 1, When the controller answers it
    plant.send(JointState(seq=0, t_us=1000, q_rad=Q_RAD, dq_rad_s=-Q_RAD))
    js = controller.recv(timeout_s=TIMEOUT_S)
    assert isinstance(js, JointState) and js.t_us == 1000
    np.testing.assert_array_equal(js.q_rad, Q_RAD)
    np.testing.assert_array_equal(js.dq_rad_s, -Q_RAD)
    controller.send(TorqueCmd(seq=0, t_us=js.t_us, tau_arm_nm=[1, 2, 3, 4, 5, 6]))
    # Then the plant gets the torques for that frame
    cmd = plant.recv(timeout_s=TIMEOUT_S)
    assert isinstance(cmd, TorqueCmd) and cmd.t_us == 1000
    np.testing.assert_array_equal(cmd.tau_arm_nm, [1, 2, 3, 4, 5, 6])
    assert controller.latest() is js
    assert plant.stats().accepted == 1 and controller.stats().rejected_total == 0


def test_a_burst_arrives_in_order_and_complete(links: tuple[ArmLink, ArmLink]) -> None:
    plant, controller = links
    for seq in range(10):
        plant.send(_js(seq))
    assert _poll(lambda: controller.stats().accepted == 10)
    assert [m.seq for m in controller.subscriber.inbox.drain()] == list(range(10))
    assert controller.stats().lost == 0


def test_bad_payloads_are_counted_and_not_delivered(links: tuple[ArmLink, ArmLink]) -> None:
    plant, controller = links
    good = encode(_js(7))
    nan_q = bytearray(good)
    struct.pack_into("<d", nan_q, 16 + 8 * 2, float("inf"))
    raw = [
        (good[:-3], PayloadReason.WRONG_SIZE),
        (b"\x00\x00" + good[2:], PayloadReason.BAD_MAGIC),
        (good[:2] + b"\x03" + good[3:], PayloadReason.BAD_VERSION),
        (encode(TorqueCmd(seq=7, t_us=7000, tau_arm_nm=np.zeros(6))), PayloadReason.WRONG_KIND),
        (bytes(nan_q), PayloadReason.NON_FINITE),
    ]
    # When garbage, then a valid frame, then a duplicate and an older frame arrive
    for payload, _ in raw:
        plant.publisher.put_raw(payload)
    plant.publisher.put_raw(good)
    plant.publisher.put_raw(good)
    plant.send(_js(6))
    # Then exactly the valid frame is delivered and every other one is counted
    assert _poll(lambda: controller.stats().rejected_total == len(raw) + 2)
    s = controller.stats()
    for _, reason in raw:
        assert s.rejected[reason.value] == 1, reason
    assert s.rejected["duplicate"] == 1 and s.rejected["out_of_order"] == 1
    assert s.accepted == 1
    assert [m.seq for m in controller.subscriber.inbox.drain()] == [7]


def test_a_zenoh_delete_on_the_key_is_counted(links: tuple[ArmLink, ArmLink]) -> None:
    plant, controller = links
    plant.session.delete(joint_state_key(INSTANCE))
    assert _poll(lambda: controller.stats().rejected["not_put"] == 1)
    assert controller.recv() is None


def test_other_instances_keys_are_not_received(links: tuple[ArmLink, ArmLink]) -> None:
    plant, controller = links
    plant.session.put(joint_state_key(INSTANCE + 1), encode(_js(0)))
    plant.session.put(torque_cmd_key(INSTANCE), encode(TorqueCmd(seq=0, t_us=0, tau_arm_nm=Q_RAD)))
    plant.send(_js(1))  # a marker that the earlier puts had their chance to arrive
    assert _poll(lambda: controller.stats().accepted == 1)
    assert controller.recv().seq == 1
    assert controller.stats().rejected_total == 0


def test_send_refuses_the_other_roles_message(links: tuple[ArmLink, ArmLink]) -> None:
    plant, controller = links
    with pytest.raises(TypeError, match="plant sends JointState"):
        plant.send(TorqueCmd(seq=0, t_us=0, tau_arm_nm=Q_RAD))
    with pytest.raises(TypeError, match="controller sends TorqueCmd"):
        controller.send(_js(0))


def test_connecting_before_the_listener_exists_still_links(endpoint: str) -> None:
    # The controller starts first; its connect retries until the plant listens.
    controller = ArmLink.open(instance=INSTANCE, role=Role.CONTROLLER, connect=[endpoint])
    plant = None
    try:
        plant = ArmLink.open(instance=INSTANCE, role=Role.PLANT, listen=[endpoint])
        assert controller.wait_ready(TIMEOUT_S) and plant.wait_ready(TIMEOUT_S)
        plant.send(_js(0, t_us=5))  # the frame the command answers
        controller.send(TorqueCmd(seq=0, t_us=5, tau_arm_nm=Q_RAD))
        cmd = plant.recv(timeout_s=TIMEOUT_S)
        assert cmd is not None and cmd.t_us == 5
    finally:
        controller.close()
        if plant is not None:
            plant.close()


def test_close_is_clean_and_idempotent(endpoint: str) -> None:
    link = ArmLink.open(instance=INSTANCE, role=Role.PLANT, listen=[endpoint])
    link.close()
    assert link.session.is_closed()
    link.close()  # second close is a no-op
    assert link.recv(timeout_s=0.01) is None
    # The port is free again once the session is closed
    with ArmLink.open(instance=INSTANCE, role=Role.PLANT, listen=[endpoint]) as again:
        assert not again.session.is_closed()
    assert again.session.is_closed()


def test_a_borrowed_session_stays_open(endpoint: str) -> None:
    session = open_session(listen=[endpoint])
    try:
        ArmLink(session, instance=INSTANCE, role=Role.CONTROLLER).close()
        assert not session.is_closed()
    finally:
        session.close()


# ------------------------------------------------------------- the handshake


def _hello_bytes(role: HelloRole, *, instance: int = INSTANCE, nonce: int = 99, echo: int = 0):
    return encode_hello(Hello(role=role, instance=instance, nonce=nonce, echo=echo))


def test_a_mere_subscriber_does_not_make_the_plant_ready(endpoint: str) -> None:
    """Before version 2, wait_ready returned as soon as *any* session subscribed."""
    plant = ArmLink.open(instance=INSTANCE, role=Role.PLANT, listen=[endpoint])
    stray = controller = None
    try:
        # Given a stray session subscribed to both arm keys, and nothing else
        stray = open_session(connect=[endpoint])
        for key in (joint_state_key(INSTANCE), torque_cmd_key(INSTANCE)):
            stray.declare_subscriber(key, lambda _sample: None)
        assert _poll(lambda: plant.publisher.matched), "the stray never matched"
        # Then the plant is not ready, however long it waits
        assert not plant.wait_ready(0.3)
        # When the controller joins, Then both ends identify each other
        controller = ArmLink.open(instance=INSTANCE, role=Role.CONTROLLER, connect=[endpoint])
        assert plant.wait_ready(TIMEOUT_S) and controller.wait_ready(TIMEOUT_S)
        assert plant.stats().peers == 1 and controller.stats().peers == 1
    finally:
        for link in (controller, plant):
            if link is not None:
                link.close()
        if stray is not None:
            stray.close()


def test_hellos_of_the_wrong_peer_or_a_replay_do_not_make_an_end_ready(endpoint: str) -> None:
    plant = ArmLink.open(instance=INSTANCE, role=Role.PLANT, listen=[endpoint])
    intruder = None
    try:
        intruder = open_session(connect=[endpoint])
        pub = intruder.declare_publisher(torque_cmd_key(INSTANCE))
        assert _poll(lambda: bool(pub.matching_status.matching))
        nonce = plant._handshake.nonce
        forged = [
            _hello_bytes(HelloRole.PLANT, echo=nonce),  # the wrong role
            _hello_bytes(HelloRole.CONTROLLER, instance=INSTANCE + 1, echo=nonce),  # instance
            _hello_bytes(HelloRole.CONTROLLER, echo=nonce ^ 1),  # echoes another run's nonce
            _hello_bytes(HelloRole.CONTROLLER)[:-1],  # malformed
        ]
        for payload in forged:
            pub.put(payload)
        assert _poll(lambda: plant.stats().rejected_total == 3)
        assert not plant.wait_ready(0.2)
        s = plant.stats().rejected
        assert (s["wrong_peer"], s["wrong_size"], s["unidentified"]) == (2, 1, 0)
        # Positive control: the same session, echoing the nonce, is taken for the controller
        # (the nonce is in clear: without access control anyone who reads it can do this)
        pub.put(_hello_bytes(HelloRole.CONTROLLER, echo=nonce))
        assert plant.wait_ready(TIMEOUT_S)
    finally:
        if intruder is not None:
            intruder.close()
        plant.close()


def test_data_before_the_handshake_is_refused_as_unidentified(endpoint: str) -> None:
    plant = ArmLink.open(instance=INSTANCE, role=Role.PLANT, listen=[endpoint])
    controller = ArmLink.open(instance=INSTANCE, role=Role.CONTROLLER, connect=[endpoint])
    try:
        assert _poll(lambda: controller.publisher.matched)
        plant.subscriber.inbox.frame_sent(0)  # a frame is open: only identity is missing
        controller.send(TorqueCmd(seq=0, t_us=0, tau_arm_nm=Q_RAD))
        assert _poll(lambda: plant.stats().rejected["unidentified"] == 1)
        assert plant.recv() is None
    finally:
        controller.close()
        plant.close()


def test_a_restarted_controller_is_identified_again_and_its_numbers_start_afresh(
    endpoint: str,
) -> None:
    plant = ArmLink.open(instance=INSTANCE, role=Role.PLANT, listen=[endpoint])
    try:
        for run in range(2):
            # Given a controller process that answers frames 0..4 with seq 100*run..
            with ArmLink.open(
                instance=INSTANCE, role=Role.CONTROLLER, connect=[endpoint]
            ) as controller:
                plant.expect_peer()  # what the plant does on a new TCP connection
                assert controller.wait_ready(TIMEOUT_S) and plant.wait_ready(TIMEOUT_S)
                for k in range(5):
                    t_us = 5000 * (5 * run + k)
                    plant.send(_js(5 * run + k, t_us=t_us))
                    controller.send(TorqueCmd(seq=3 - 3 * run + k, t_us=t_us, tau_arm_nm=Q_RAD))
                    cmd = plant.recv(TIMEOUT_S)
                    assert cmd is not None and cmd.t_us == t_us
        # Then the second one's lower numbers were a new stream, not out of order
        s = plant.stats()
        assert (s.peers, s.accepted, s.rejected_total, s.resyncs) == (2, 10, 0, 0)
    finally:
        plant.close()


# ---------------------------------------------------- the plant's answer gate


@pytest.mark.parametrize("policy", list(AnswerPolicy))
def test_the_plant_takes_only_answers_to_frames_it_sent(
    endpoint: str, policy: AnswerPolicy
) -> None:
    plant = ArmLink.open(instance=INSTANCE, role=Role.PLANT, listen=[endpoint], answers=policy)
    controller = ArmLink.open(instance=INSTANCE, role=Role.CONTROLLER, connect=[endpoint])
    try:
        assert controller.wait_ready(TIMEOUT_S) and plant.wait_ready(TIMEOUT_S)
        for k in range(3):
            plant.send(_js(k, t_us=5000 * k))  # frames 0, 5 and 10 ms
        seq = iter(range(100))
        offers = [
            (2**64 - 1, "future"),  # the stamp that used to win for the rest of the run
            (15_000, "future"),  # the next frame, not sent yet
            (10_000, None),  # the frame being answered
            (10_000, "repeat"),  # ... answered twice
            (5_000, "late"),  # an older frame
        ]
        for t_us, _ in offers:
            controller.send(TorqueCmd(seq=next(seq), t_us=t_us, tau_arm_nm=Q_RAD))
        assert _poll(lambda: plant.stats().rejected_total == 4)
        assert [m.t_us for m in plant.subscriber.inbox.drain()] == [10_000]
        s = plant.stats().rejected
        assert (s["future"], s["repeat"], s["late"]) == (2, 1, 1)
        # The refused ones took no sequence number: the next in order is accepted
        plant.send(_js(3, t_us=15_000))
        controller.send(TorqueCmd(seq=next(seq), t_us=15_000, tau_arm_nm=Q_RAD))
        assert plant.recv(TIMEOUT_S).t_us == 15_000
    finally:
        controller.close()
        plant.close()


def test_a_sequence_jump_is_refused_and_takes_nothing_from_the_real_answer(
    links: tuple[ArmLink, ArmLink],
) -> None:
    """Before: a jump was a gap, accepted, and the controller's next numbers looked old."""
    plant, controller = links
    plant.send(_js(0, t_us=0))
    controller.send(TorqueCmd(seq=0, t_us=0, tau_arm_nm=Q_RAD))
    assert plant.recv(TIMEOUT_S).seq == 0
    plant.send(_js(1, t_us=5000))
    # When a forger answers the open frame first, its number far ahead (any publisher on
    # the key would do; the controller's own is used so that it is already matched)
    controller.publisher.put_raw(
        encode(TorqueCmd(seq=1 + 5000, t_us=5000, tau_arm_nm=np.full(6, 9.0)))
    )
    controller.send(TorqueCmd(seq=1, t_us=5000, tau_arm_nm=Q_RAD))
    # Then the jump is refused and the real answer, in order, is the one applied
    cmd = plant.recv(TIMEOUT_S)
    assert cmd is not None and cmd.seq == 1
    np.testing.assert_array_equal(cmd.tau_arm_nm, Q_RAD)
    s = plant.stats()
    assert s.rejected["seq_jump"] == 1 and s.rejected["out_of_order"] == 0 and s.lost == 0


def test_the_round_trip_benchmark_command_runs() -> None:
    # The README's `python -m deploy.bench_zenoh`, shortened: two processes, handshake first
    out = subprocess.run(
        [sys.executable, "-m", "deploy.bench_zenoh", "--exchanges", "30", "--warmup", "5"],
        cwd=Path(__file__).resolve().parents[2],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert "joint_state -> torque_cmd round trip" in out.stdout
    assert "exchanges 30 (after 5 warm-up), lost 0" in out.stdout
