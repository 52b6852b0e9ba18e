"""Unit tests of bridge/arm_messages.py: byte layout, validation, sequence tracking."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from bridge.arm_messages import (
    HELLO_SIZE,
    JOINT_STATE_SIZE,
    SEQ_MODULO,
    TORQUE_CMD_SIZE,
    Hello,
    HelloRole,
    JointState,
    PayloadError,
    PayloadReason,
    TorqueCmd,
    decode_hello,
    decode_joint_state,
    decode_torque_cmd,
    encode,
    encode_joint_state,
    encode_torque_cmd,
    is_hello,
    joint_state_key,
    next_seq,
    torque_cmd_key,
)
from bridge.arm_sequence import SequenceTracker, SeqVerdict

Q_RAD = np.array([0.1, -0.2, 0.3, -0.4, 0.5, -0.6])
DQ_RAD_S = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
TAU_NM = np.array([-1.5, 0.0, 2.25, 3.0, -4.0, 0.125])


def _joint_state_bytes() -> bytes:
    return encode_joint_state(JointState(seq=7, t_us=1_000, q_rad=Q_RAD, dq_rad_s=DQ_RAD_S))


def _torque_cmd_bytes() -> bytes:
    return encode_torque_cmd(TorqueCmd(seq=7, t_us=1_000, tau_arm_nm=TAU_NM))


def _with_float(payload: bytes, index: int, value: float) -> bytes:
    """``payload`` with float64 number ``index`` (0 = first after the header) set to ``value``."""
    b = bytearray(payload)
    struct.pack_into("<d", b, 16 + 8 * index, value)
    return bytes(b)


def _reason(exc: pytest.ExceptionInfo[PayloadError]) -> PayloadReason:
    return exc.value.reason


# ---------------------------------------------------------------------- keys


def test_keys_follow_the_architecture() -> None:
    assert joint_state_key(0) == "am/0/arm/joint_state"
    assert torque_cmd_key(12) == "am/12/arm/torque_cmd"


@pytest.mark.parametrize("bad", [-1, True, 1.0, "0"])
def test_keys_refuse_a_bad_instance(bad: object) -> None:
    with pytest.raises(ValueError, match="instance"):
        joint_state_key(bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="instance"):
        torque_cmd_key(bad)  # type: ignore[arg-type]


def test_next_seq_wraps_at_u32() -> None:
    assert next_seq(0) == 1
    assert next_seq(SEQ_MODULO - 1) == 0


# ---------------------------------------------------------------- byte layout


def test_sizes_are_the_documented_ones() -> None:
    assert JOINT_STATE_SIZE == 16 + 48 + 48 == 112
    assert TORQUE_CMD_SIZE == 16 + 48 == 64
    assert len(_joint_state_bytes()) == 112
    assert len(_torque_cmd_bytes()) == 64


def test_torque_cmd_bytes_match_a_hand_written_frame() -> None:
    # Given the frame a C client would write from the layout table
    msg = TorqueCmd(seq=0x01020304, t_us=0x1122334455667788, tau_arm_nm=[1.0, -2.0, 0, 0, 0, 0.5])
    expected = (
        b"AM\x02\x02"  # magic, version 2, kind 2 = torque_cmd
        + bytes.fromhex("04030201")  # seq, u32 little-endian
        + bytes.fromhex("8877665544332211")  # time_usec, u64 little-endian
        + bytes.fromhex("000000000000f03f")  # +1.0 (IEEE 754 0x3FF0000000000000)
        + bytes.fromhex("00000000000000c0")  # -2.0 (0xC000000000000000)
        + bytes(8 * 3)  # three +0.0
        + bytes.fromhex("000000000000e03f")  # 0.5 (0x3FE0000000000000)
    )
    # Then encode writes exactly those bytes and decode reads them back
    assert encode_torque_cmd(msg) == expected
    back = decode_torque_cmd(expected)
    assert (back.seq, back.t_us) == (0x01020304, 0x1122334455667788)
    np.testing.assert_array_equal(back.tau_arm_nm, [1.0, -2.0, 0, 0, 0, 0.5])


def test_joint_state_header_and_field_offsets() -> None:
    b = _joint_state_bytes()
    assert b[:4] == b"AM\x02\x01"  # version 2, kind 1 = joint_state
    assert struct.unpack_from("<IQ", b, 4) == (7, 1_000)
    np.testing.assert_array_equal(struct.unpack_from("<6d", b, 16), Q_RAD)
    np.testing.assert_array_equal(struct.unpack_from("<6d", b, 64), DQ_RAD_S)


# ---------------------------------------------------------------- round trips


def test_joint_state_round_trip_with_velocity() -> None:
    back = decode_joint_state(_joint_state_bytes())
    assert (back.seq, back.t_us, back.has_velocity) == (7, 1_000, True)
    np.testing.assert_array_equal(back.q_rad, Q_RAD)
    np.testing.assert_array_equal(back.dq_rad_s, DQ_RAD_S)


def test_joint_state_without_velocity_is_six_nan_on_the_wire_and_back() -> None:
    msg = JointState(seq=1, t_us=2, q_rad=Q_RAD)
    assert not msg.has_velocity
    b = encode(msg)
    assert all(math.isnan(v) for v in struct.unpack_from("<6d", b, 64))
    back = decode_joint_state(b)
    assert not back.has_velocity
    assert np.all(np.isnan(back.dq_rad_s))


def test_torque_cmd_round_trip_and_input_types() -> None:
    # bytes, bytearray and memoryview all decode (Zenoh hands out bytes)
    b = _torque_cmd_bytes()
    for buf in (b, bytearray(b), memoryview(b)):
        back = decode_torque_cmd(buf)
        np.testing.assert_array_equal(back.tau_arm_nm, TAU_NM)


def test_extreme_header_values_round_trip() -> None:
    msg = TorqueCmd(seq=SEQ_MODULO - 1, t_us=2**64 - 1, tau_arm_nm=np.full(6, -1e308))
    back = decode_torque_cmd(encode(msg))
    assert (back.seq, back.t_us) == (SEQ_MODULO - 1, 2**64 - 1)


def test_messages_own_read_only_copies() -> None:
    q = Q_RAD.copy()
    msg = JointState(seq=0, t_us=0, q_rad=q)
    q[0] = 99.0  # the caller's array changes later...
    assert msg.q_rad[0] == Q_RAD[0]  # ...the message does not
    with pytest.raises(ValueError, match="read-only"):
        msg.q_rad[0] = 1.0
    with pytest.raises(ValueError, match="read-only"):
        decode_torque_cmd(_torque_cmd_bytes()).tau_arm_nm[0] = 1.0


def test_numpy_integers_are_accepted_and_floats_refused() -> None:
    msg = TorqueCmd(seq=np.uint32(5), t_us=np.int64(9), tau_arm_nm=TAU_NM)
    assert type(msg.seq) is int and decode_torque_cmd(encode(msg)).seq == 5
    with pytest.raises(TypeError):
        TorqueCmd(seq=1.5, t_us=0, tau_arm_nm=TAU_NM)  # type: ignore[arg-type]


def test_encode_refuses_a_non_message() -> None:
    with pytest.raises(TypeError, match="not an arm message"):
        encode(b"AM")  # type: ignore[arg-type]


# ------------------------------------------------------------- construction


@pytest.mark.parametrize(
    ("kwargs", "reason"),
    [
        ({"q_rad": np.zeros(5)}, PayloadReason.WRONG_SHAPE),
        ({"q_rad": np.zeros((2, 3))}, PayloadReason.WRONG_SHAPE),
        ({"dq_rad_s": np.zeros(7)}, PayloadReason.WRONG_SHAPE),
        ({"q_rad": [np.nan, 0, 0, 0, 0, 0]}, PayloadReason.NON_FINITE),
        ({"q_rad": [0, 0, 0, 0, 0, np.inf]}, PayloadReason.NON_FINITE),
        ({"dq_rad_s": [np.nan, 0, 0, 0, 0, 0]}, PayloadReason.NON_FINITE),
        ({"dq_rad_s": [-np.inf, 0, 0, 0, 0, 0]}, PayloadReason.NON_FINITE),
        ({"seq": -1}, PayloadReason.OUT_OF_RANGE),
        ({"seq": SEQ_MODULO}, PayloadReason.OUT_OF_RANGE),
        ({"t_us": -1}, PayloadReason.OUT_OF_RANGE),
        ({"t_us": 2**64}, PayloadReason.OUT_OF_RANGE),
    ],
)
def test_joint_state_constructor_refuses(kwargs: dict, reason: PayloadReason) -> None:
    args = {"seq": 0, "t_us": 0, "q_rad": Q_RAD, "dq_rad_s": DQ_RAD_S} | kwargs
    with pytest.raises(PayloadError, match=reason.value) as exc:
        JointState(**args)
    assert _reason(exc) is reason


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_torque_cmd_constructor_refuses_non_finite(bad: float) -> None:
    tau = TAU_NM.copy()
    tau[3] = bad
    with pytest.raises(PayloadError, match="non_finite") as exc:
        TorqueCmd(seq=0, t_us=0, tau_arm_nm=tau)
    assert _reason(exc) is PayloadReason.NON_FINITE


def test_payload_error_is_a_value_error() -> None:
    assert issubclass(PayloadError, ValueError)


# ----------------------------------------------------------------- decoding


def _v3(payload: bytes) -> bytes:
    return payload[:2] + b"\x03" + payload[3:] + bytes(8)  # a longer "version 3"


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"", PayloadReason.WRONG_SIZE),
        (b"AM\x01", PayloadReason.WRONG_SIZE),
        (_joint_state_bytes()[:-1], PayloadReason.WRONG_SIZE),
        (_joint_state_bytes() + b"\x00", PayloadReason.WRONG_SIZE),
        (_joint_state_bytes()[:64], PayloadReason.WRONG_SIZE),  # a torque_cmd's length
        (b"MA" + _joint_state_bytes()[2:], PayloadReason.BAD_MAGIC),
        (b"\x00" * JOINT_STATE_SIZE, PayloadReason.BAD_MAGIC),
        (b"AM\x00" + _joint_state_bytes()[3:], PayloadReason.BAD_VERSION),
        (_v3(_joint_state_bytes()), PayloadReason.BAD_VERSION),  # version checked before size
        (b"AM\x01" + _joint_state_bytes()[3:], PayloadReason.BAD_VERSION),  # a version-1 peer
        (_torque_cmd_bytes(), PayloadReason.WRONG_KIND),
        (b"AM\x02\x09" + _joint_state_bytes()[4:], PayloadReason.WRONG_KIND),
        (_with_float(_joint_state_bytes(), 0, math.nan), PayloadReason.NON_FINITE),
        (_with_float(_joint_state_bytes(), 5, math.inf), PayloadReason.NON_FINITE),
        (_with_float(_joint_state_bytes(), 6, -math.inf), PayloadReason.NON_FINITE),
        (_with_float(_joint_state_bytes(), 11, math.nan), PayloadReason.NON_FINITE),  # 1 of 6 dq
    ],
)
def test_decode_joint_state_rejects(payload: bytes, reason: PayloadReason) -> None:
    with pytest.raises(PayloadError, match=reason.value) as exc:
        decode_joint_state(payload)
    assert _reason(exc) is reason


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"A", PayloadReason.WRONG_SIZE),
        (_torque_cmd_bytes()[:-8], PayloadReason.WRONG_SIZE),
        (_torque_cmd_bytes() + bytes(48), PayloadReason.WRONG_SIZE),
        (b"am" + _torque_cmd_bytes()[2:], PayloadReason.BAD_MAGIC),
        (b"AM\xff" + _torque_cmd_bytes()[3:], PayloadReason.BAD_VERSION),
        (_joint_state_bytes(), PayloadReason.WRONG_KIND),
        (_with_float(_torque_cmd_bytes(), 0, math.nan), PayloadReason.NON_FINITE),
        (_with_float(_torque_cmd_bytes(), 5, -math.inf), PayloadReason.NON_FINITE),
    ],
)
def test_decode_torque_cmd_rejects(payload: bytes, reason: PayloadReason) -> None:
    with pytest.raises(PayloadError, match=reason.value) as exc:
        decode_torque_cmd(payload)
    assert _reason(exc) is reason


def test_any_nan_bit_pattern_in_all_six_dq_means_not_provided() -> None:
    # A C client may write a signalling or negative NaN: still "not provided".
    b = bytearray(_joint_state_bytes())
    for i in range(6):
        struct.pack_into("<Q", b, 64 + 8 * i, 0xFFF0_0000_0000_0001 + i)
    assert not decode_joint_state(bytes(b)).has_velocity


# ------------------------------------------------------------------ property

finite = st.floats(allow_nan=False, allow_infinity=False)
header = st.sampled_from(
    [b"AM\x02\x01", b"AM\x02\x02", b"AM\x02\x03", b"AM\x01\x01", b"XM\x02\x01"]
)


@given(st.binary(max_size=200))
def test_random_bytes_raise_only_payload_error(payload: bytes) -> None:
    for decode in (decode_joint_state, decode_torque_cmd):
        try:
            decode(payload)
        except PayloadError:
            pass


# Bodies of any length, and of exactly the two valid lengths (112 - 4, 64 - 4).
bodies = (
    st.binary(max_size=120)
    | st.binary(min_size=108, max_size=108)
    | st.binary(min_size=60, max_size=60)
)


@given(header, bodies)
def test_random_bodies_behind_real_headers_raise_only_payload_error(
    head: bytes, body: bytes
) -> None:
    # Random bytes rarely pass the magic check: put real headers in front so
    # the size and value checks are exercised too.
    for decode in (decode_joint_state, decode_torque_cmd):
        try:
            msg = decode(head + body)
        except PayloadError:
            continue
        values = msg.q_rad if isinstance(msg, JointState) else msg.tau_arm_nm
        assert np.all(np.isfinite(values))  # never a silently wrong value


@given(
    st.integers(0, SEQ_MODULO - 1),
    st.integers(0, 2**64 - 1),
    st.lists(finite, min_size=6, max_size=6),
    st.none() | st.lists(finite, min_size=6, max_size=6),
)
def test_joint_state_round_trip_is_bit_exact(seq: int, t_us: int, q: list, dq: list | None) -> None:
    back = decode_joint_state(encode(JointState(seq=seq, t_us=t_us, q_rad=q, dq_rad_s=dq)))
    assert (back.seq, back.t_us) == (seq, t_us)
    assert back.q_rad.tobytes() == np.array(q, dtype="<f8").tobytes()  # -0.0 survives too
    assert back.has_velocity == (dq is not None)


# --------------------------------------------------------- sequence tracker


def _classify_all(tracker: SequenceTracker, seqs: list[int]) -> list[SeqVerdict]:
    return [tracker.classify(s) for s in seqs]


def test_tracker_in_order_stream() -> None:
    t = SequenceTracker()
    assert _classify_all(t, [5, 6, 7]) == [
        SeqVerdict.FIRST,
        SeqVerdict.IN_ORDER,
        SeqVerdict.IN_ORDER,
    ]
    assert (t.accepted, t.lost, t.duplicates, t.out_of_order) == (3, 0, 0, 0)


def test_tracker_duplicate_and_older_are_rejected() -> None:
    # Given 10 then 11 accepted
    t = SequenceTracker()
    _classify_all(t, [10, 11])
    # When 11 comes again and then 9, Then both are rejected and counted
    assert t.classify(11) is SeqVerdict.DUPLICATE
    assert t.classify(9) is SeqVerdict.OUT_OF_ORDER
    assert not SeqVerdict.DUPLICATE.accepted and not SeqVerdict.OUT_OF_ORDER.accepted
    # And the stream continues from 11, not from 9
    assert t.classify(12) is SeqVerdict.IN_ORDER
    assert (t.accepted, t.duplicates, t.out_of_order, t.last) == (3, 1, 1, 12)


def test_tracker_gap_counts_lost_messages() -> None:
    t = SequenceTracker()
    assert _classify_all(t, [0, 1, 5, 6, 10]) == [
        SeqVerdict.FIRST,
        SeqVerdict.IN_ORDER,
        SeqVerdict.GAP,
        SeqVerdict.IN_ORDER,
        SeqVerdict.GAP,
    ]
    assert (t.gaps, t.lost, t.accepted) == (2, 3 + 3, 5)


def test_tracker_wraps_at_u32() -> None:
    t = SequenceTracker()
    top = SEQ_MODULO - 1
    assert _classify_all(t, [top - 1, top, 0, 1]) == [
        SeqVerdict.FIRST,
        SeqVerdict.IN_ORDER,
        SeqVerdict.IN_ORDER,
        SeqVerdict.IN_ORDER,
    ]
    assert t.classify(top) is SeqVerdict.OUT_OF_ORDER  # older, across the wrap
    assert t.classify(4) is SeqVerdict.GAP and t.lost == 2  # 2, 3 lost


def test_tracker_half_range_boundary() -> None:
    # d in [1, 2**31) is ahead, d = 2**31 is older (RFC 1982 leaves it undefined; we reject)
    half = SEQ_MODULO // 2
    t = SequenceTracker()
    t.classify(0)
    assert t.classify(half - 1) is SeqVerdict.GAP
    t.reset()
    t.classify(0)
    assert t.classify(half) is SeqVerdict.OUT_OF_ORDER


def test_tracker_resyncs_after_a_sender_restart() -> None:
    # Given a stream at 1000 and a sender that restarts from 0
    t = SequenceTracker(resync_after=3)
    t.classify(1000)
    # Then the first 3 old-looking numbers are rejected, the 4th is a restart
    assert _classify_all(t, [0, 1, 2, 3, 4]) == [
        SeqVerdict.OUT_OF_ORDER,
        SeqVerdict.OUT_OF_ORDER,
        SeqVerdict.OUT_OF_ORDER,
        SeqVerdict.RESYNC,
        SeqVerdict.IN_ORDER,
    ]
    assert (t.resyncs, t.out_of_order, t.last) == (1, 3, 4)


def test_tracker_accepted_message_resets_the_reject_run() -> None:
    t = SequenceTracker(resync_after=2)
    _classify_all(t, [10, 9, 11, 8])  # reject, accept, reject: never 2 in a row
    assert t.classify(7) is SeqVerdict.OUT_OF_ORDER
    assert t.classify(6) is SeqVerdict.RESYNC


def test_tracker_reset_and_bad_input() -> None:
    t = SequenceTracker()
    _classify_all(t, [1, 3, 3])
    t.reset()
    assert (t.last, t.accepted, t.lost, t.duplicates) == (None, 0, 0, 0)
    assert t.classify(3) is SeqVerdict.FIRST
    with pytest.raises(ValueError, match="u32"):
        t.classify(SEQ_MODULO)
    with pytest.raises(ValueError, match="resync_after"):
        SequenceTracker(resync_after=0)


def test_tracker_refuses_a_jump_beyond_max_gap_without_moving_the_stream() -> None:
    # Given a stream at 10 that tolerates gaps of up to 3 lost messages
    t = SequenceTracker(max_gap=3, resync_after=3)
    t.classify(10)
    # Then 4 lost is a jump, refused, and the sender's next number is still in order
    assert t.classify(15) is SeqVerdict.JUMP and not SeqVerdict.JUMP.accepted
    assert t.classify(11) is SeqVerdict.IN_ORDER
    assert t.classify(15) is SeqVerdict.GAP and t.lost == 3  # 3 lost: a gap
    assert (t.jumps, t.last) == (1, 15)
    # and a sender that really jumped is taken after resync_after refusals in a row
    assert _classify_all(t, [1000, 1001, 1002, 1003]) == [SeqVerdict.JUMP] * 3 + [SeqVerdict.RESYNC]
    with pytest.raises(ValueError, match="max_gap"):
        SequenceTracker(max_gap=-1)


def test_tracker_restart_forgets_the_sender_but_keeps_the_counters() -> None:
    t = SequenceTracker()
    _classify_all(t, [100, 101, 103])
    t.restart()
    assert t.classify(0) is SeqVerdict.FIRST
    assert (t.accepted, t.lost, t.last) == (4, 1, 0)


# -------------------------------------------------------------------- hello


def test_hello_bytes_match_a_hand_written_frame() -> None:
    msg = Hello(
        role=HelloRole.CONTROLLER,
        instance=0x0A0B0C0D,
        nonce=0x1122334455667788,
        echo=0x0102030405060708,
        ready=True,
    )
    expected = (
        b"AM\x02\x03"  # magic, version 2, kind 3 = hello
        + b"\x02\x01"  # role 2 = controller, flags bit 0 = ready
        + bytes(2)  # reserved
        + bytes.fromhex("0d0c0b0a")  # instance, u32 little-endian
        + bytes(4)  # reserved
        + bytes.fromhex("8877665544332211")  # nonce, u64
        + bytes.fromhex("0807060504030201")  # echo, u64
    )
    assert encode(msg) == expected and len(expected) == HELLO_SIZE == 32
    assert decode_hello(expected) == msg
    assert is_hello(expected) and not is_hello(_torque_cmd_bytes()) and not is_hello(b"AM\x02")


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (lambda b: b[:4] + b"\x00" + b[5:], PayloadReason.BAD_FIELD),  # role 0
        (lambda b: b[:4] + b"\x03" + b[5:], PayloadReason.BAD_FIELD),  # role 3
        (lambda b: b[:5] + b"\x02" + b[6:], PayloadReason.BAD_FIELD),  # unknown flag
        (lambda b: b[:6] + b"\x01" + b[7:], PayloadReason.BAD_FIELD),  # reserved u16
        (lambda b: b[:12] + b"\x01" + b[13:], PayloadReason.BAD_FIELD),  # reserved u32
        (lambda b: b[:16] + bytes(8) + b[24:], PayloadReason.BAD_FIELD),  # nonce 0
        (lambda b: b[:-1], PayloadReason.WRONG_SIZE),
        (lambda b: b[:2] + b"\x01" + b[3:], PayloadReason.BAD_VERSION),
    ],
)
def test_decode_hello_rejects(mutate, reason: PayloadReason) -> None:
    good = encode(Hello(role=HelloRole.PLANT, instance=1, nonce=5))
    with pytest.raises(PayloadError, match=reason.value) as exc:
        decode_hello(mutate(good))
    assert _reason(exc) is reason


def test_hello_fields_are_checked_at_construction() -> None:
    with pytest.raises(PayloadError, match="out_of_range"):
        Hello(role=HelloRole.PLANT, instance=2**32, nonce=1)
    with pytest.raises(PayloadError, match="out_of_range"):
        Hello(role=HelloRole.PLANT, instance=0, nonce=2**64)
    with pytest.raises(PayloadError, match="bad_field"):
        Hello(role=HelloRole.PLANT, instance=0, nonce=0)
