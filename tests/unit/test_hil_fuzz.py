"""Fuzzing the plant's MAVLink receive path: `bridge.mavlink_stream.HilDecoder` + `plant.peer_input.PeerInput`.

Property-based (hypothesis) inputs: random bytes, truncated and oversized
frames, bad CRCs, unknown ids, valid frames carrying NaN / infinite /
out-of-range actuator values or garbage COMMAND_LONG params, all cut into
arbitrary chunks, plus a flood of 10k frames in one feed. Properties:

* nothing raises, and the parser's buffer stays bounded;
* framing recovers: a valid frame after any of it is decoded;
* nothing invalid leaves `PeerInput`: an applied command has eight finite
  motor values in [0, 1], and the rotor thrusts it makes (through
  `plant.motor.RotorMotors` and `plant.failures.FailureState`) are finite and
  within [0, f_max]; every rejected message is counted instead;
* every MAV_CMD_INJECT_FAILURE to the plant gets exactly one COMMAND_ACK
  with a documented result, and only an ACCEPTED one changes the failures.

The number of inputs tried is printed at the end of the module. Examples are
derandomized (the same inputs every run, so CI is stable); set
``AMSITL_FUZZ_SCALE=N`` to try N times as many, freshly random.
"""

from __future__ import annotations

import math
import os
import struct
from collections import Counter

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from bridge.hil import MOTOR_RANGE_TOLERANCE
from bridge.mavlink_stream import HilDecoder, HilEncoder
from bridge.robot_description import RobotDescription
from plant.failures import FailureState, MavResult
from plant.motor import RotorMotors
from plant.peer_input import PeerInput

SCALE = int(os.environ.get("AMSITL_FUZZ_SCALE", "1"))


def _fuzz(examples: int) -> settings:
    """Hypothesis settings: ``examples`` x SCALE inputs (the file runs in ~8 s at SCALE 1)."""
    return settings(
        max_examples=examples * SCALE,
        deadline=None,
        derandomize=SCALE == 1,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )


LAST_FRAME_US = 1_000_000  # the plant's last frame sent, for the strict stamp check
MAX_BUFFER = 2 * 280  # HilDecoder's bound: an unknown-id frame and a candidate inside it
TRIED: Counter[str] = Counter()


@pytest.fixture(scope="module", autouse=True)
def _report_inputs(request):
    yield
    total = sum(TRIED.values())
    detail = ", ".join(f"{k} {v}" for k, v in sorted(TRIED.items()))
    line = f"\ntest_hil_fuzz: {total} inputs tried ({detail})"
    capture = request.config.pluginmanager.getplugin("capturemanager")
    if capture is None:
        print(line)
        return
    with capture.global_and_fixture_disabled():  # shown without -s too
        print(line)


@pytest.fixture(scope="module")
def motors() -> RotorMotors:
    return RotorMotors(RobotDescription.load())


@pytest.fixture(scope="module")
def f_max_n() -> float:
    return RobotDescription.load().max_rotor_force_n


# ------------------------------------------------------------------ strategies

_f32 = st.floats(width=32, allow_nan=True, allow_infinity=True)
_near_unit = st.one_of(
    st.floats(0.0, 1.0, width=32),
    st.floats(-1e-3, 1.0 + 1e-3).map(lambda u: float(np.float32(u))),
    st.sampled_from([math.nan, math.inf, -math.inf, -0.0, 1.0 + 1e-5, -1e-5, 3.4e38]),
)
_actuators = st.builds(
    lambda t, controls, mode, flags: mavlink.MAVLink_hil_actuator_controls_message(
        t, controls, mode, flags
    ),
    st.one_of(st.integers(0, LAST_FRAME_US), st.integers(0, 2**64 - 1)),
    st.lists(st.one_of(_near_unit, _f32), min_size=16, max_size=16),
    st.integers(0, 255),
    st.integers(0, 2**64 - 1),
)
_targets = st.tuples(st.sampled_from([0, 1, 2, 255]), st.sampled_from([0, 1, 200, 201]))
_param = st.one_of(_f32, st.integers(-3, 110).map(float), st.sampled_from([0.0, 1.0, 101.0]))
_commands = st.builds(
    lambda tgt, cmd, conf, p: mavlink.MAVLink_command_long_message(*tgt, cmd, conf, *p),
    _targets,
    st.one_of(st.just(420), st.integers(0, 65535), st.just(511)),
    st.integers(0, 255),
    st.lists(_param, min_size=7, max_size=7),
)
_others = st.sampled_from(
    [
        mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3),
        mavlink.MAVLink_command_long_message(1, 200, 511, 0, 115, 5000, 0, 0, 0, 0, 0),
        mavlink.MAVLink_hil_sensor_message(0, *[0.0] * 13, 0, 0),
    ]
)
_messages = st.one_of(_actuators, _actuators, _commands, _others)


def _pack(msg, *, v1: bool, seq: int = 0) -> bytes:
    mav = mavlink.MAVLink(None, 1, 1)
    mav.seq = seq
    return bytes(msg.pack(mav, force_mavlink1=v1))


def _v2_with_payload(frame: bytes, payload: bytes, crc_extra: int) -> bytes:
    """A v2 frame with another payload and a *valid* CRC (oversized or trimmed frames)."""
    header = bytearray(frame[:10])
    header[1] = len(payload)
    body = bytes(header[1:]) + payload
    crc = mavlink.x25crc(body)
    crc.accumulate(bytes([crc_extra]))
    return bytes(header) + payload + struct.pack("<H", crc.crc)


@st.composite
def _segment(draw) -> tuple[str, bytes, object]:
    """One piece of the stream: (kind, bytes, the message if it is sent intact)."""
    kind = draw(
        st.sampled_from(
            ["valid", "valid", "random", "truncated", "bad_crc", "oversized", "trimmed", "unknown"]
        )
    )
    TRIED[kind] += 1
    if kind == "random":
        return kind, draw(st.binary(max_size=300)), None
    msg = draw(_messages)
    v1 = draw(st.booleans()) and kind in ("valid", "truncated", "bad_crc")
    frame = _pack(msg, v1=v1, seq=draw(st.integers(0, 255)))
    if kind == "valid":
        return kind, frame, msg
    if kind == "truncated":
        return kind, frame[: draw(st.integers(1, len(frame) - 1))], None
    if kind == "bad_crc":
        i = draw(st.integers(1, len(frame) - 1))
        bad = bytearray(frame)
        bad[i] ^= draw(st.integers(1, 255))
        return kind, bytes(bad), None
    extra = mavlink.mavlink_map[msg.id].crc_extra
    if kind == "oversized":  # longer than the message can be, yet a valid CRC
        size = mavlink.mavlink_map[msg.id].unpacker.size
        n = draw(st.integers(size + 1, 255)) if size < 255 else 255
        return kind, _v2_with_payload(frame, draw(st.binary(min_size=n, max_size=n)), extra), None
    if kind == "trimmed":  # MAVLink 2 may trim a payload; the rest reads as zeros
        payload = frame[10:-2]
        cut = payload[: draw(st.integers(1, max(1, len(payload))))]
        return kind, _v2_with_payload(frame, cut, extra), "trimmed"
    unknown = bytearray(frame)
    unknown[7:10] = draw(st.sampled_from([60000, 12345, 2**24 - 1])).to_bytes(3, "little")
    return kind, bytes(unknown), None


_streams = st.lists(_segment(), min_size=1, max_size=24)
_cuts = st.lists(st.integers(1, 300), max_size=30)


def _recovery_probe() -> tuple[bytes, mavlink.MAVLink_message]:
    """A valid actuator frame behind a padding of heartbeats longer than any frame."""
    probe = mavlink.MAVLink_hil_actuator_controls_message(
        LAST_FRAME_US, [0.5] * 8 + [0.0] * 8, 128 | 1, 1
    )
    hb = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)
    padding = b"".join(_pack(hb, v1=False) for _ in range(16))
    return padding + _pack(probe, v1=False), probe


# ------------------------------------------------------------------ checks


def _check_inbound(inbound, failures: FailureState, motors: RotorMotors, f_max_n: float) -> None:
    """What leaves the receive path is valid: the properties of the module notes."""
    cmd = inbound.command
    if cmd is not None:
        assert cmd.motors.shape == (8,)
        assert np.all(np.isfinite(cmd.motors))
        assert np.all((cmd.motors >= 0.0) & (cmd.motors <= 1.0))
        forces = failures.rotor_thrusts_n(motors.forces_n(cmd.motors, armed=cmd.armed))
        assert np.all(np.isfinite(forces)) and np.all((forces >= 0.0) & (forces <= f_max_n))
    for t in inbound.actuator_times_us:
        assert t == -1 or 0 <= t <= LAST_FRAME_US  # never a future frame marked answered
    if inbound.replies:
        acks = HilDecoder().feed(inbound.replies)
        assert acks and all(m.get_type() == "COMMAND_ACK" for m in acks)
        assert all(m.command == 420 and m.result in (0, 2, 3) for m in acks)


def _applicable(msg) -> bool:
    """Independent statement of which actuator messages the plant must apply."""
    if msg.time_usec > LAST_FRAME_US:
        return False
    u = np.array(msg.controls[:8], dtype=np.float32).astype(float)
    tol = MOTOR_RANGE_TOLERANCE
    return bool(np.all(np.isfinite(u)) and np.all((u >= -tol) & (u <= 1.0 + tol)))


# --------------------------------------------------------------- properties


@_fuzz(600)
@given(stream=_streams, cuts=_cuts)
def test_any_stream_is_survived_and_nothing_invalid_leaks(stream, cuts, motors, f_max_n) -> None:
    # Given a stream of valid, mutated and random segments and a plant receive path
    TRIED["streams"] += 1
    failures = FailureState()
    rx = PeerInput(failures, encoder=HilEncoder(), strict=True)
    tail, probe = _recovery_probe()
    data = b"".join(seg for _, seg, _ in stream) + tail
    # When it arrives in arbitrary chunks
    pos, last = 0, None
    for n in [*cuts, len(data)]:
        inbound = rx.feed(data[pos : pos + n], last_frame_t_us=LAST_FRAME_US)
        pos += n
        # Then every chunk's effects are valid, and the parser holds little
        _check_inbound(inbound, failures, motors, f_max_n)
        assert len(rx.decoder._buf) <= MAX_BUFFER
        last = inbound.command or last
        if pos >= len(data):
            break
    # and framing recovered: the frame after everything is the last command applied
    assert last is not None and np.allclose(last.motors, probe.controls[:8])
    # and every intact, applicable actuator frame was applied; the rest counted as rejected
    c = rx.counters
    intact = [m for kind, _, m in stream if kind == "valid"]
    intact_act = [m for m in intact if m.get_type() == "HIL_ACTUATOR_CONTROLS"]
    applied = c.actuators - c.rejected_actuators
    assert applied >= sum(map(_applicable, intact_act)) + 1  # + the probe
    assert c.rejected_actuators >= sum(not _applicable(m) for m in intact_act)
    assert rx.decoder.stats.bytes_in == len(data)


@_fuzz(500)
@given(msg=_actuators)
def test_actuator_values_reach_the_rotors_only_when_valid(msg, motors, f_max_n) -> None:
    TRIED["actuators"] += 1
    failures = FailureState()
    rx = PeerInput(failures, encoder=HilEncoder(), strict=True)
    inbound = rx.feed(_pack(msg, v1=False), last_frame_t_us=LAST_FRAME_US)
    _check_inbound(inbound, failures, motors, f_max_n)
    assert (inbound.command is not None) == _applicable(msg)
    assert rx.counters.rejected_actuators == int(not _applicable(msg))
    assert len(inbound.actuator_times_us) == 1  # the px4 brake is reset either way


@_fuzz(500)
@given(msg=_commands, before=st.sampled_from([None, (101, 1, 0), (6, 3, 1)]))
def test_every_command_to_the_plant_is_acked_once_and_only_accepted_ones_act(msg, before) -> None:
    TRIED["commands"] += 1
    failures = FailureState()
    if before is not None:
        failures.inject(*before)
    active = failures.active()
    rx = PeerInput(failures, encoder=HilEncoder(), strict=True)
    inbound = rx.feed(_pack(msg, v1=False), last_frame_t_us=LAST_FRAME_US)
    ours = msg.target_system in (0, 1) and msg.target_component in (0, 200)
    if msg.command != 420 or not ours:
        assert inbound.replies == b"" and rx.counters.ignored_commands == 1
        assert failures.active() == active
        return
    (ack,) = HilDecoder().feed(inbound.replies)
    assert ack.command == 420 and (ack.target_system, ack.target_component) == (1, 1)
    assert ack.result in (MavResult.ACCEPTED, MavResult.DENIED, MavResult.UNSUPPORTED)
    if ack.result != MavResult.ACCEPTED:
        assert failures.active() == active
    assert len(inbound.log) == 1 and rx.counters.failure_commands == 1


def test_a_flood_of_ten_thousand_frames_in_one_feed(motors, f_max_n) -> None:
    # Given 10k frames, every fourth one invalid (NaN motor) and junk between some
    TRIED["flood frames"] += 10_000
    rng = np.random.default_rng(0)
    frames = []
    for i in range(10_000):
        u = [0.4] * 16
        if i % 4 == 3:
            u[i % 8] = math.nan
        msg = mavlink.MAVLink_hil_actuator_controls_message(i, u, 129, 1)
        frames.append(_pack(msg, v1=False, seq=i % 256))
        if i % 10 == 0:
            frames.append(bytes(rng.integers(0, 256, size=13, dtype=np.uint8)))
    data = b"".join(frames)
    failures = FailureState()
    rx = PeerInput(failures, encoder=HilEncoder(), strict=True)
    # When they arrive in one feed
    inbound = rx.feed(data, last_frame_t_us=10_000)
    # Then all are seen, the invalid quarter rejected, the last valid one applied
    _check_inbound(inbound, failures, motors, f_max_n)
    assert rx.counters.actuators == 10_000
    assert rx.counters.rejected_actuators == 2_500
    assert inbound.command.time_usec == 9_998
    assert len(inbound.actuator_times_us) == 10_000


def test_strict_mode_rejects_an_answer_from_the_future_px4_mode_does_not() -> None:
    msg = mavlink.MAVLink_hil_actuator_controls_message(2**63, [0.5] * 16, 129, 1)
    for strict, applied in ((True, False), (False, True)):
        rx = PeerInput(FailureState(), encoder=HilEncoder(), strict=strict)
        inbound = rx.feed(_pack(msg, v1=False), last_frame_t_us=5000)
        assert (inbound.command is not None) is applied
        assert inbound.actuator_times_us == ([-1] if strict else [2**63])
        assert rx.counters.future_actuators == int(strict)


def test_regression_truncated_frame_before_a_valid_one_is_not_read_as_an_unknown_id() -> None:
    # Found by the interleaving property of test_hil.py: a 4-byte cut v2 header followed by a
    # v1 frame reads as an unknown id whose length ends exactly on the next marker
    hb = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)
    v2, v1 = _pack(hb, v1=False), _pack(hb, v1=True)
    data = v2 + v2[:4] + v1 + v2
    out = HilDecoder().feed(data)
    assert [bytes(m.get_msgbuf()) for m in out] == [v2, v1, v2]
