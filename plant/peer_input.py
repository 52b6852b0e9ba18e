"""The plant's MAVLink receive path without the socket: bytes in, validated effects out.

Failure injection: MAV_CMD_INJECT_FAILURE (420) arrives as COMMAND_LONG on the
HIL link addressed to the plant (target system 1, component 200, or 0 for
either); every such command is answered with COMMAND_ACK (command 420, the
MAV_RESULT, target = the sender) on the same link, right away. Other
COMMAND_LONGs (PX4's SET_MESSAGE_INTERVAL) need no reply and get none. The
unit mapping and the effects are in `plant.failures`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

from bridge.hil import SIM_COMPONENT_ID, SIM_SYSTEM_ID, ActuatorCommand, Rejection
from bridge.mavlink_stream import HilDecoder, HilEncoder
from plant.failures import FailureState


@dataclass
class InputCounters:
    """Counters of the plant's receive path (monotonic over the process's lifetime)."""

    actuators: int = 0  # HIL_ACTUATOR_CONTROLS received, valid or not
    rejected_actuators: int = 0  # of which not applied (bad values, or from the future)
    future_actuators: int = 0  # of the rejected: strict mode, time_usec after the last frame
    failure_commands: int = 0  # MAV_CMD_INJECT_FAILURE to the plant (each one ACKed)
    ignored_commands: int = 0  # other COMMAND_LONGs, or addressed to someone else


@dataclass
class Inbound:
    """What one chunk of the autopilot's stream asks of the shell.

    Attributes
    ----------
    actuator_times_us : one entry per HIL_ACTUATOR_CONTROLS, valid or not, in
        order: the ``time_usec`` it answers, or -1 when it must not count as an
        answer (it still resets the px4 brake: every path that receives one does).
    command : the newest valid actuator command, None if none.
    replies : frames (COMMAND_ACK) to send back on the link now.
    log : sentences for the log (each failure command and its result).
    """

    actuator_times_us: list[int] = field(default_factory=list)
    command: ActuatorCommand | None = None
    replies: bytes = b""
    log: list[str] = field(default_factory=list)


class PeerInput:
    """The plant's MAVLink receive path without the socket: bytes in, validated effects out.

    Framing and CRC (`bridge.mavlink_stream.HilDecoder`), actuator validation
    (`bridge.hil.decode_hil_actuator_controls`: finite, in [0, 1]) and failure
    commands (answered with COMMAND_ACK). Nothing invalid leaves it: a
    rejected actuator message only counts, a refused command only changes the
    ACK. In strict mode an actuator message stamped after the last frame sent
    answers a frame that does not exist yet and is rejected too (its stamp
    would otherwise mark every later frame answered); px4 mode does not check
    stamps (a PX4 without lockstep stamps with its own clock).

    Parameters
    ----------
    failures : where MAV_CMD_INJECT_FAILURE goes.
    encoder : the plant's encoder (ACKs share the frames' sequence numbers).
    strict : strict lockstep (stamps checked).
    """

    def __init__(self, failures: FailureState, *, encoder: HilEncoder, strict: bool) -> None:
        self.failures = failures
        self.encoder = encoder
        self.strict = strict
        self.decoder = HilDecoder()
        self.counters = InputCounters()

    def new_stream(self) -> None:
        """A new connection: the parser drops any half frame and keeps its counters."""
        self.decoder.restart()

    def feed(self, data: bytes, *, last_frame_t_us: int) -> Inbound:
        """Parse ``data``; ``last_frame_t_us`` is the time of the last frame sent [us]."""
        out = Inbound()
        replies: list[bytes] = []
        c = self.counters
        for msg in self.decoder.feed(data):
            kind = msg.get_type()
            if kind == "HIL_ACTUATOR_CONTROLS":
                c.actuators += 1
                t_us = int(msg.time_usec)
                if self.strict and t_us > last_frame_t_us:
                    c.rejected_actuators += 1
                    c.future_actuators += 1
                    out.actuator_times_us.append(-1)
                    continue
                out.actuator_times_us.append(t_us)
                cmd = self.decoder.decode_actuator_controls(msg)
                if isinstance(cmd, Rejection):
                    c.rejected_actuators += 1
                    continue
                out.command = cmd
            elif kind == "COMMAND_LONG":
                ack = self._command(msg, out.log)
                if ack is not None:
                    replies.append(self.encoder.pack(ack))
            # HEARTBEAT, anything else: nothing to do
        out.replies = b"".join(replies)
        return out

    def _command(
        self, msg: mavlink.MAVLink_command_long_message, log: list[str]
    ) -> mavlink.MAVLink_command_ack_message | None:
        """The ACK of a command to the plant; None for commands that need no reply."""
        ours = msg.target_system in (0, SIM_SYSTEM_ID) and msg.target_component in (
            0,
            SIM_COMPONENT_ID,
        )
        if msg.command != mavlink.MAV_CMD_INJECT_FAILURE or not ours:
            self.counters.ignored_commands += 1  # PX4's SET_MESSAGE_INTERVAL needs no reply
            return None
        self.counters.failure_commands += 1
        outcome = self.failures.inject(msg.param1, msg.param2, msg.param3)
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        log.append(
            f"failure injection from {src[0]}:{src[1]}: {outcome.text} -> {outcome.result.name}"
        )
        return mavlink.MAVLink_command_ack_message(
            mavlink.MAV_CMD_INJECT_FAILURE, int(outcome.result), 0, 0, *src
        )
