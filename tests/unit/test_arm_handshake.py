"""Unit tests of bridge/arm_handshake.py: the hello exchange as a pure state machine."""

from __future__ import annotations

from bridge.arm_handshake import Handshake, new_nonce
from bridge.arm_messages import Hello, HelloRole, decode_hello, encode_hello

N = 4


def _pair() -> tuple[Handshake, Handshake]:
    return (
        Handshake(HelloRole.PLANT, instance=N, nonce=0xA),
        Handshake(HelloRole.CONTROLLER, instance=N, nonce=0xB),
    )


def _deliver(src: Handshake, dst: Handshake) -> bool:
    """src's hello through the wire to dst; True if dst answers (and delivers its answer)."""
    outcome = dst.on_hello(decode_hello(encode_hello(src.hello())))
    if outcome.reply:
        src.on_hello(decode_hello(encode_hello(dst.hello())))
    return outcome.reply


def test_three_hellos_make_both_ends_ready_whoever_starts() -> None:
    for plant_first in (True, False):
        plant, ctrl = _pair()
        a, b = (plant, ctrl) if plant_first else (ctrl, plant)
        # 1. A's periodic hello (echo 0); B answers with echo A, A is then ready ...
        assert _deliver(a, b)
        assert a.ready and not b.ready
        # 2. ... and A answers B's not-ready hello: B is ready
        assert a.hello().ready and a.hello().echo == b.nonce
        out = b.on_hello(a.hello())
        assert out.identified and not out.reply  # a ready hello is never answered
        assert plant.ready and ctrl.ready and plant.identified and ctrl.identified
        assert (plant.peer_nonce, ctrl.peer_nonce) == (0xB, 0xA)


def test_a_lost_answer_is_made_up_by_the_next_periodic_hello() -> None:
    plant, ctrl = _pair()
    plant.on_hello(ctrl.hello())  # ctrl's hello(echo 0) arrives; the plant's answer is lost
    assert not plant.ready and not ctrl.ready
    assert _deliver(ctrl, plant)  # ctrl's next periodic hello: still echo 0, answered
    assert ctrl.ready and not plant.ready
    # ctrl answers the plant's not-ready hello (the one _deliver gave it) with a ready one
    assert not plant.on_hello(ctrl.hello()).reply and plant.ready


def test_the_wrong_role_or_instance_is_refused_and_counted() -> None:
    plant, _ = _pair()
    for msg in (
        Hello(role=HelloRole.PLANT, instance=N, nonce=7, echo=0xA),
        Hello(role=HelloRole.CONTROLLER, instance=N + 1, nonce=7, echo=0xA),
    ):
        out = plant.on_hello(msg)
        assert not out.accepted and not out.reply
    assert (plant.wrong_peer, plant.peer_nonce, plant.ready) == (2, 0, False)


def test_an_echo_of_another_nonce_does_not_make_an_end_ready() -> None:
    plant, _ = _pair()
    out = plant.on_hello(Hello(role=HelloRole.CONTROLLER, instance=N, nonce=7, echo=0xA + 1))
    assert out.accepted and out.reply and not plant.ready and not plant.identified


def test_a_new_nonce_is_a_new_peer_identified_once() -> None:
    plant, ctrl = _pair()
    _deliver(ctrl, plant)
    plant.on_hello(ctrl.hello())
    assert plant.peers_identified == 1
    # The same peer saying hello again changes nothing
    assert not plant.on_hello(ctrl.hello()).identified
    # A restarted controller: not ready until it echoes, then identified as a second peer
    ctrl2 = Handshake(HelloRole.CONTROLLER, instance=N, nonce=0xC)
    assert plant.on_hello(ctrl2.hello()).reply and not plant.ready
    ctrl2.on_hello(plant.hello())
    out = plant.on_hello(ctrl2.hello())
    assert out.identified and plant.ready and plant.peers_identified == 2


def test_nonces_are_random_non_zero_u64() -> None:
    nonces = {new_nonce() for _ in range(100)}
    assert len(nonces) == 100 and all(0 < n < 2**64 for n in nonces)
