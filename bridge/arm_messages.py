"""Arm messages over Zenoh: key names and a versioned binary layout, encoded and checked.

Two messages link the plant and the controller for the 6-DOF arm (there is no
standard MAVLink message for joint torques, see ARCHITECTURE.md):

- ``joint_state`` (plant -> controller) on ``am/<N>/arm/joint_state``: the
  joint positions [rad] and, optionally, velocities [rad/s] at a simulator frame.
- ``torque_cmd`` (controller -> plant) on ``am/<N>/arm/torque_cmd``: the six
  joint torques [N m] answering a frame.

A third, ``hello``, opens the link (`bridge.arm_handshake`): each end sends it
on the key it publishes, so receiving one proves that path works.

The layout is defined once, here, with :mod:`struct` (little-endian, no
padding) so that a C, C++ or Rust client can speak it from the table below::

    offset size type      field       value / meaning
    0      2    u8[2]     magic       0x41 0x4D ("AM")
    2      1    u8        version     2
    3      1    u8        kind        1 = joint_state, 2 = torque_cmd, 3 = hello
    4      4    u32       seq         sequence number of the stream, +1 per message, wraps
    8      8    u64       time_usec   simulator frame time [us] the message belongs to / answers
    16     48   f64[6]    q / tau     joint_state: positions [rad]; torque_cmd: torques [N m]
    64     48   f64[6]    dq          joint_state only: velocities [rad/s]; all six NaN = not provided

    hello (32 bytes; after magic, version, kind):
    4      1    u8        role        1 = plant, 2 = controller (the sender)
    5      1    u8        flags       bit 0 = ready (the sender heard its own nonce echoed)
    6      2    u16       reserved    0
    8      4    u32       instance    the sender's vehicle instance N
    12     4    u32       reserved    0
    16     8    u64       nonce       the sender's per-run nonce, never 0
    24     8    u64       echo        the nonce of the last hello the sender heard, 0 = none

joint_state is 112 bytes and torque_cmd 64 bytes. Joints are ordered
``joint1..joint6`` (the MuJoCo actuator order). A receiver checks, in this
order, and rejects the whole message on the first failure: at least 4 bytes,
magic, version, kind, exact size for that kind, then values (every q and tau
finite; dq either all finite or all NaN; a hello's role known, reserved bits
and bytes zero, nonce not 0). The version is checked before the size so that
a longer future version is reported as a version mismatch, not as garbage.
Version 1 had no hello; a version-1 peer is refused as ``bad_version``.
"""

from __future__ import annotations

import enum
import math
import operator
import struct
from dataclasses import dataclass

import numpy as np

N_JOINTS = 6
MAGIC = b"AM"
VERSION = 2  # 2: the hello handshake (version 1 had none)
SEQ_MODULO = 1 << 32  # seq is a u32 on the wire
_U64_MAX = (1 << 64) - 1

# Header: magic, version, kind, seq, time_usec -> 16 bytes, so the float64
# fields that follow sit on 8-byte boundaries for clients that map a struct.
_HEADER = struct.Struct("<2sBBIQ")
_JOINT_STATE = struct.Struct(f"<2sBBIQ{N_JOINTS}d{N_JOINTS}d")
_TORQUE_CMD = struct.Struct(f"<2sBBIQ{N_JOINTS}d")
_HELLO = struct.Struct("<2sBBBBHIIQQ")
HEADER_SIZE = _HEADER.size
JOINT_STATE_SIZE = _JOINT_STATE.size
TORQUE_CMD_SIZE = _TORQUE_CMD.size
HELLO_SIZE = _HELLO.size
_U32_MAX = (1 << 32) - 1
_HELLO_READY = 0x01  # flags bit 0


class MessageKind(enum.IntEnum):
    """The ``kind`` byte of the header."""

    JOINT_STATE = 1
    TORQUE_CMD = 2
    HELLO = 3


class HelloRole(enum.IntEnum):
    """The ``role`` byte of a hello: which end sent it."""

    PLANT = 1
    CONTROLLER = 2


_SIZE_OF_KIND = {
    MessageKind.JOINT_STATE: JOINT_STATE_SIZE,
    MessageKind.TORQUE_CMD: TORQUE_CMD_SIZE,
    MessageKind.HELLO: HELLO_SIZE,
}


class PayloadReason(enum.StrEnum):
    """Why a payload was refused (decoding) or could not be built (encoding)."""

    WRONG_SIZE = "wrong_size"
    BAD_MAGIC = "bad_magic"
    BAD_VERSION = "bad_version"
    WRONG_KIND = "wrong_kind"
    NON_FINITE = "non_finite"
    BAD_FIELD = "bad_field"  # a hello's role, reserved bits/bytes or nonce
    WRONG_SHAPE = "wrong_shape"  # encoding only: an array that is not (6,)
    OUT_OF_RANGE = "out_of_range"  # encoding only: seq or time_usec outside u32 / u64


class PayloadError(ValueError):
    """A payload that is not a valid arm message; ``reason`` says which check failed."""

    def __init__(self, reason: PayloadReason, detail: str) -> None:
        super().__init__(f"{reason.value}: {detail}")
        self.reason = reason


# ---------------------------------------------------------------------- keys


def _check_instance(instance: int) -> int:
    if isinstance(instance, bool) or not isinstance(instance, int) or instance < 0:
        raise ValueError(f"instance must be a non-negative int, got {instance!r}")
    return instance


def joint_state_key(instance: int) -> str:
    """Zenoh key of the joint state published by plant instance ``instance``."""
    return f"am/{_check_instance(instance)}/arm/joint_state"


def torque_cmd_key(instance: int) -> str:
    """Zenoh key of the torque command the controller sends to plant ``instance``."""
    return f"am/{_check_instance(instance)}/arm/torque_cmd"


def next_seq(seq: int) -> int:
    """The sequence number after ``seq`` (u32, wraps to 0)."""
    return (seq + 1) % SEQ_MODULO


# ------------------------------------------------------------------ messages


def _joint_vector(values: object, name: str) -> np.ndarray:
    a = np.array(values, dtype=np.float64)  # a copy: the message owns its data
    if a.shape != (N_JOINTS,):
        raise PayloadError(PayloadReason.WRONG_SHAPE, f"{name} has shape {a.shape}, expected (6,)")
    a.setflags(write=False)
    return a


def _check_header_fields(msg: JointState | TorqueCmd) -> None:
    # operator.index: integers (numpy ones too) pass, 1.5 raises TypeError
    seq, t_us = operator.index(msg.seq), operator.index(msg.t_us)
    object.__setattr__(msg, "seq", seq)
    object.__setattr__(msg, "t_us", t_us)
    if not 0 <= seq < SEQ_MODULO:
        raise PayloadError(PayloadReason.OUT_OF_RANGE, f"seq {seq} outside u32")
    if not 0 <= t_us <= _U64_MAX:
        raise PayloadError(PayloadReason.OUT_OF_RANGE, f"time_usec {t_us} outside u64")


@dataclass(frozen=True, eq=False)
class JointState:
    """Arm joint state at one simulator frame (plant -> controller).

    Parameters
    ----------
    seq : int
        Sequence number of the joint_state stream, u32.
    t_us : int
        Simulator frame time [us], u64.
    q_rad : array_like, shape (6,)
        Joint positions [rad], joint1..joint6; must be finite.
    dq_rad_s : array_like, shape (6,), optional
        Joint velocities [rad/s]. ``None`` or all six NaN means "not
        provided" (stored as six NaN, the house rule "missing means NaN");
        otherwise all six must be finite.

    Raises
    ------
    PayloadError
        On a wrong shape, a non-finite position, partly-NaN or infinite
        velocities, or seq / t_us out of range. Validation lives here so the
        encoder and the decoder share it.
    """

    seq: int
    t_us: int
    q_rad: np.ndarray
    dq_rad_s: np.ndarray = None  # type: ignore[assignment]  # None -> six NaN

    def __post_init__(self) -> None:
        _check_header_fields(self)
        q = _joint_vector(self.q_rad, "q_rad")
        if not np.all(np.isfinite(q)):
            raise PayloadError(PayloadReason.NON_FINITE, f"q_rad not finite: {q}")
        dq = _joint_vector(
            np.full(N_JOINTS, np.nan) if self.dq_rad_s is None else self.dq_rad_s, "dq_rad_s"
        )
        finite = np.isfinite(dq)
        if not (np.all(finite) or np.all(np.isnan(dq))):
            raise PayloadError(
                PayloadReason.NON_FINITE, f"dq_rad_s must be all finite or all NaN: {dq}"
            )
        object.__setattr__(self, "q_rad", q)
        object.__setattr__(self, "dq_rad_s", dq)

    @property
    def has_velocity(self) -> bool:
        """True when the plant sent joint velocities (they are then all finite)."""
        return not math.isnan(self.dq_rad_s[0])


@dataclass(frozen=True, eq=False)
class TorqueCmd:
    """Arm joint torques answering one simulator frame (controller -> plant).

    Parameters
    ----------
    seq : int
        Sequence number of the torque_cmd stream, u32.
    t_us : int
        Time [us] of the joint_state frame this command answers, u64.
    tau_arm_nm : array_like, shape (6,)
        Joint torques [N m], joint1..joint6; must be finite.

    Raises
    ------
    PayloadError
        On a wrong shape, a non-finite torque, or seq / t_us out of range.
    """

    seq: int
    t_us: int
    tau_arm_nm: np.ndarray

    def __post_init__(self) -> None:
        _check_header_fields(self)
        tau = _joint_vector(self.tau_arm_nm, "tau_arm_nm")
        if not np.all(np.isfinite(tau)):
            raise PayloadError(PayloadReason.NON_FINITE, f"tau_arm_nm not finite: {tau}")
        object.__setattr__(self, "tau_arm_nm", tau)


ArmMessage = JointState | TorqueCmd


@dataclass(frozen=True)
class Hello:
    """One end's handshake message (see `bridge.arm_handshake`).

    Parameters
    ----------
    role : HelloRole
        The sender's end of the link.
    instance : int
        The sender's vehicle instance N, u32.
    nonce : int
        The sender's per-run nonce, u64, not 0.
    echo : int
        The nonce of the last hello the sender heard from its peer; 0 = none yet.
    ready : bool
        The sender has heard its own nonce echoed (its side of the handshake is done).

    Raises
    ------
    PayloadError
        BAD_FIELD on an unknown role or a zero nonce, OUT_OF_RANGE on a field
        outside its integer type.
    """

    role: HelloRole
    instance: int
    nonce: int
    echo: int = 0
    ready: bool = False

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "role", HelloRole(self.role))
        except ValueError:
            raise PayloadError(PayloadReason.BAD_FIELD, f"unknown role {self.role!r}") from None
        for name, top in (("instance", _U32_MAX), ("nonce", _U64_MAX), ("echo", _U64_MAX)):
            value = operator.index(getattr(self, name))
            if not 0 <= value <= top:
                raise PayloadError(PayloadReason.OUT_OF_RANGE, f"{name} {value} out of range")
            object.__setattr__(self, name, value)
        if self.nonce == 0:
            raise PayloadError(PayloadReason.BAD_FIELD, "nonce 0 is reserved for 'none'")
        object.__setattr__(self, "ready", bool(self.ready))


# ------------------------------------------------------------------ encoding


def encode_joint_state(msg: JointState) -> bytes:
    """The 112-byte wire form of ``msg`` (already validated by its constructor)."""
    return _JOINT_STATE.pack(
        MAGIC, VERSION, MessageKind.JOINT_STATE, msg.seq, msg.t_us, *msg.q_rad, *msg.dq_rad_s
    )


def encode_torque_cmd(msg: TorqueCmd) -> bytes:
    """The 64-byte wire form of ``msg`` (already validated by its constructor)."""
    return _TORQUE_CMD.pack(
        MAGIC, VERSION, MessageKind.TORQUE_CMD, msg.seq, msg.t_us, *msg.tau_arm_nm
    )


def encode_hello(msg: Hello) -> bytes:
    """The 32-byte wire form of ``msg`` (already validated by its constructor)."""
    flags = _HELLO_READY if msg.ready else 0
    return _HELLO.pack(
        MAGIC, VERSION, MessageKind.HELLO, msg.role, flags, 0, msg.instance, 0, msg.nonce, msg.echo
    )


def encode(msg: ArmMessage | Hello) -> bytes:
    """The wire form of any of the three messages."""
    if isinstance(msg, JointState):
        return encode_joint_state(msg)
    if isinstance(msg, TorqueCmd):
        return encode_torque_cmd(msg)
    if isinstance(msg, Hello):
        return encode_hello(msg)
    raise TypeError(f"not an arm message: {type(msg).__name__}")


# ------------------------------------------------------------------ decoding


def _check_header(payload: bytes, expected: MessageKind) -> tuple[int, int]:
    """Validate magic, version, kind and size; return (seq, time_usec)."""
    n = len(payload)
    if n < 4:
        raise PayloadError(PayloadReason.WRONG_SIZE, f"{n} bytes, shorter than the 4-byte preamble")
    if payload[0:2] != MAGIC:
        raise PayloadError(
            PayloadReason.BAD_MAGIC, f"magic {bytes(payload[0:2])!r}, expected {MAGIC!r}"
        )
    if payload[2] != VERSION:
        raise PayloadError(PayloadReason.BAD_VERSION, f"version {payload[2]}, expected {VERSION}")
    if payload[3] != expected:
        raise PayloadError(
            PayloadReason.WRONG_KIND,
            f"kind {payload[3]}, expected {int(expected)} ({expected.name})",
        )
    size = _SIZE_OF_KIND[expected]
    if n != size:
        raise PayloadError(PayloadReason.WRONG_SIZE, f"{n} bytes, {expected.name} is {size}")
    _, _, _, seq, t_us = _HEADER.unpack_from(payload, 0)
    return seq, t_us


def decode_joint_state(payload: bytes | bytearray | memoryview) -> JointState:
    """Decode and validate a joint_state payload.

    Raises
    ------
    PayloadError
        With the first failed check (see the module docstring for the order);
        never returns a partly valid message.
    """
    seq, t_us = _check_header(payload, MessageKind.JOINT_STATE)
    values = np.frombuffer(payload, dtype="<f8", count=2 * N_JOINTS, offset=HEADER_SIZE)
    return JointState(seq=seq, t_us=t_us, q_rad=values[:N_JOINTS], dq_rad_s=values[N_JOINTS:])


def decode_torque_cmd(payload: bytes | bytearray | memoryview) -> TorqueCmd:
    """Decode and validate a torque_cmd payload.

    Raises
    ------
    PayloadError
        With the first failed check; never returns a partly valid message.
    """
    seq, t_us = _check_header(payload, MessageKind.TORQUE_CMD)
    values = np.frombuffer(payload, dtype="<f8", count=N_JOINTS, offset=HEADER_SIZE)
    return TorqueCmd(seq=seq, t_us=t_us, tau_arm_nm=values)


def decode_hello(payload: bytes | bytearray | memoryview) -> Hello:
    """Decode and validate a hello payload.

    Raises
    ------
    PayloadError
        With the first failed check; never returns a partly valid message.
    """
    _check_header(payload, MessageKind.HELLO)
    _, _, _, role, flags, pad16, instance, pad32, nonce, echo = _HELLO.unpack_from(payload, 0)
    if flags & ~_HELLO_READY or pad16 or pad32:
        raise PayloadError(PayloadReason.BAD_FIELD, "reserved bits or bytes not zero")
    return Hello(role=role, instance=instance, nonce=nonce, echo=echo, ready=flags & _HELLO_READY)


def is_hello(payload: bytes) -> bool:
    """True when ``payload``'s kind byte says hello (a cheap dispatch, not a validation)."""
    return len(payload) > 3 and payload[3] == MessageKind.HELLO


DECODERS = {MessageKind.JOINT_STATE: decode_joint_state, MessageKind.TORQUE_CMD: decode_torque_cmd}
