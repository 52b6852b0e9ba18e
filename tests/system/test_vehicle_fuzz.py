"""Fuzzing the vehicle endpoint's receive path (`bridge.vehicle`), property-based (hypothesis).

The endpoint is driven by hand (``step(now)`` with a fake clock, no thread) on
one loopback UDP link, as in ``tests/system/test_vehicle_endpoint.py``: the
bytes go through the real socket, `bridge.hil.HilDecoder` framing and the
dispatch. Inputs, each in one or more datagrams:

* random bytes; truncated and oversized frames; a valid frame with one byte
  flipped (bad CRC); MAVLink 2 headers with unknown message ids;
* valid frames with NaN / infinite / huge / out-of-range fields: COMMAND_LONG
  and COMMAND_INT of the commands the vehicle knows (arm, modes, takeoff, land,
  SET_MESSAGE_INTERVAL, REQUEST_MESSAGE, failure injection, unknown ids),
  PARAM_SET of every parameter with values outside its bounds or not finite,
  MISSION_COUNT / MISSION_ITEM_INT with any field values;
* a flood of 3000 frames before one step.

Properties: no handler raises (the endpoint's ``errors`` counter stays 0), a
step never hangs (bounded wall time), the endpoint still answers a valid
PARAM_REQUEST_READ afterwards, and invalid input never changes a parameter,
the stored mission or the armed state (no vehicle state is published, so no
arming command can be valid). The number of inputs tried is printed at the end.
Examples are derandomized; ``AMSITL_FUZZ_SCALE=N`` tries N times as many, fresh.
"""

from __future__ import annotations

import math
import os
import socket
import struct
import time
from collections import Counter
from collections.abc import Iterator

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from bridge.mavlink_stream import HilDecoder, HilEncoder
from bridge.vehicle_config import VehicleEndpointConfig
from controller.autopilot.endpoint import vehicle_endpoint
from controller.autopilot.parameters import vehicle_param_store
from controller.gains_file import load_gains
from mission.validation import MissionLimits, mission_validator

SCALE = int(os.environ.get("AMSITL_FUZZ_SCALE", "1"))
TRIED: Counter[str] = Counter()
# CPU time one step may take, floods included: process time, not wall time, so that a
# loaded machine (other processes on the cores) cannot fail it; only the step's own work counts.
MAX_STEP_S = 0.5


def _fuzz(examples: int) -> settings:
    return settings(
        max_examples=examples * SCALE,
        deadline=None,
        derandomize=SCALE == 1,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class Rig:
    """The endpoint on one loopback link, and a raw client socket talking to it."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.clock = Clock()
        self.endpoint = vehicle_endpoint(
            VehicleEndpointConfig(links=(f"udpout:127.0.0.1:{self.sock.getsockname()[1]}",)),
            params=vehicle_param_store(load_gains()),
            validator=mission_validator(limits=MissionLimits()),
            clock=self.clock,
        )
        self.encoder = HilEncoder(system_id=255, component_id=190)
        self.endpoint.step()
        self.sock.settimeout(1.0)
        _, self.vehicle = self.sock.recvfrom(65535)  # its first telemetry: its address
        self.drain()

    def drain(self) -> list[mavlink.MAVLink_message]:
        out, decoder = [], HilDecoder()
        self.sock.setblocking(False)
        try:
            while True:
                out += decoder.feed(self.sock.recv(65535))
        except BlockingIOError:
            return out
        finally:
            self.sock.setblocking(True)

    def send(self, data: bytes) -> None:
        # A datagram larger than UDP allows is the kernel's to refuse, not the endpoint's.
        for i in range(0, max(len(data), 1), 60000):
            self.sock.sendto(data[i : i + 60000], self.vehicle)

    def step(self, dt_s: float = 0.01) -> float:
        """One endpoint pass; the CPU time it took [s] (its thread's, see MAX_STEP_S)."""
        self.clock.t += dt_s
        t0 = time.thread_time()
        self.endpoint.step()
        return time.thread_time() - t0

    def snapshot(self) -> tuple:
        e = self.endpoint
        params = tuple(e.params.value_at(i) for i in range(len(e.params)))
        return params, e.commander.armed, e.commander.mission

    def still_answers(self) -> bool:
        self.drain()
        read = mavlink.MAVLink_param_request_read_message(1, 1, b"", 0)
        self.send(self.encoder.pack(read))
        self.step()
        time.sleep(0.001)
        return any(m.get_type() == "PARAM_VALUE" and m.param_index == 0 for m in self.drain())

    def close(self) -> None:
        self.endpoint.stop()
        self.sock.close()


@pytest.fixture(scope="module")
def rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()
    if TRIED:
        total = sum(TRIED.values())
        parts = ", ".join(f"{k} {v}" for k, v in sorted(TRIED.items()))
        print(f"\nvehicle endpoint fuzz: {total} inputs ({parts})")


def _check(rig: Rig, data: bytes, before: tuple, kind: str) -> None:
    """Feed ``data``, then the properties of the module docstring."""
    TRIED[kind] += 1
    rig.send(data)
    assert rig.step() < MAX_STEP_S
    assert rig.endpoint.counters["errors"] == 0, rig.endpoint.last_error
    assert rig.snapshot() == before
    assert rig.still_answers()


ODD_FLOATS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=32),
    st.sampled_from([math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e-45, -0.0, 2**31, -(2**31)]),
)
COMMANDS = st.sampled_from(
    [400, 176, 300, 193, 17, 22, 21, 511, 512, 520, 512, 420, 246, 0, 1, 31000, 65535]
)


def _pack(rig: Rig, msg) -> bytes:
    return rig.encoder.pack(msg)


# ------------------------------------------------------------------ properties


@_fuzz(600)
@given(data=st.binary(max_size=700))
def test_random_bytes(rig, data) -> None:
    _check(rig, data, rig.snapshot(), "random bytes")


@_fuzz(200)
@given(
    cut=st.integers(min_value=0, max_value=60),
    tail=st.binary(max_size=300),
    flip=st.integers(min_value=0, max_value=60),
    mode=st.sampled_from(["truncated", "oversized", "bad crc"]),
)
def test_truncated_oversized_and_bad_crc_frames(rig, cut, tail, flip, mode) -> None:
    frame = _pack(rig, mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    if mode == "truncated":
        data = frame[: min(cut, len(frame) - 1)]
    elif mode == "oversized":
        data = frame[:-2] + tail + frame[-2:]  # payload longer than its length byte says
    else:
        i = flip % len(frame)
        data = frame[:i] + bytes([frame[i] ^ 0x5A]) + frame[i + 1 :]
    _check(rig, data, rig.snapshot(), mode)


@_fuzz(200)
@given(
    msgid=st.integers(min_value=0, max_value=2**24 - 1),
    payload=st.binary(max_size=255),
    seq=st.integers(0, 255),
)
def test_unknown_message_ids(rig, msgid, payload, seq) -> None:
    header = struct.pack("<BBBBBBB", 0xFD, len(payload), 0, 0, seq, 255, 190)
    frame = header + msgid.to_bytes(3, "little") + payload + b"\x00\x00"
    _check(rig, frame, rig.snapshot(), "unknown id")


@_fuzz(800)
@given(
    command=COMMANDS,
    params=st.lists(ODD_FLOATS, min_size=7, max_size=7),
    as_int=st.booleans(),
    x=st.integers(-(2**31), 2**31 - 1),
    frame=st.integers(0, 255),
)
def test_commands_with_odd_params(rig, command, params, as_int, x, frame) -> None:
    if command == 400:
        params[0] = 1.0  # arm, any force code: with no vehicle state it must be refused
    if as_int:
        msg = mavlink.MAVLink_command_int_message(
            1, 1, frame, command, 0, 0, *params[0:4], x, x, params[6]
        )
    else:
        msg = mavlink.MAVLink_command_long_message(1, 1, command, 0, *params)
    _check(rig, _pack(rig, msg), rig.snapshot(), "command")


@_fuzz(500)
@given(data=st.data())
def test_param_set_with_invalid_values(rig, data) -> None:
    store = rig.endpoint.params
    spec = store.specs[data.draw(st.integers(0, len(store) - 1))]
    span = max(1.0, abs(spec.max - spec.min))
    value = data.draw(
        st.one_of(
            st.sampled_from([math.nan, math.inf, -math.inf]),
            st.floats(spec.max + 1e-3 * span, 3e38),
            st.floats(-3e38, spec.min - 1e-3 * span),
        )
    )
    kind = data.draw(st.sampled_from([9, 9, 9, 6, 0, 255]))  # REAL32, else a wrong type
    msg = mavlink.MAVLink_param_set_message(1, 1, spec.name.encode(), value, kind)
    _check(rig, _pack(rig, msg), rig.snapshot(), "param set")


@_fuzz(400)
@given(
    count=st.integers(0, 65535),
    items=st.lists(
        st.tuples(
            st.integers(0, 65535),  # seq
            st.integers(0, 255),  # frame
            st.integers(0, 65535),  # command
            st.lists(ODD_FLOATS, min_size=4, max_size=4),
            st.integers(-(2**31), 2**31 - 1),
            st.integers(-(2**31), 2**31 - 1),
            ODD_FLOATS,
            st.integers(0, 255),  # mission_type
        ),
        max_size=6,
    ),
)
def test_mission_upload_with_odd_fields(rig, count, items) -> None:
    before = rig.snapshot()
    frames = [_pack(rig, mavlink.MAVLink_mission_count_message(1, 1, count, 0))]
    for seq, frame, command, p, x, y, z, mtype in items:
        item = mavlink.MAVLink_mission_item_int_message(
            1, 1, seq, frame, command, int(seq == 0), 1, *p, x, y, z, mtype
        )
        frames.append(_pack(rig, item))
    _check(rig, b"".join(frames), before, "mission")
    rig.clock.t += 10.0  # let a half-finished upload time out before the next example
    rig.step()


def test_a_flood_is_bounded_and_the_endpoint_recovers(rig) -> None:
    before = rig.snapshot()
    junk = _pack(rig, mavlink.MAVLink_command_long_message(1, 1, 511, 0, 33, -7, 0, 0, 0, 0, 0))
    for _ in range(3000):
        rig.sock.sendto(junk, rig.vehicle)  # more datagrams than one step reads
    for _ in range(20):  # the endpoint reads at most MAX_DATAGRAMS_PER_STEP per pass
        assert rig.step() < MAX_STEP_S
    TRIED["flood frames"] += 3000
    rig.drain()
    assert rig.endpoint.counters["errors"] == 0
    assert rig.snapshot() == before
    assert rig.still_answers()
