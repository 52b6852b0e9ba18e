"""MAVLink 2 frames on a byte stream: the packer that counts ``seq`` and a resynchronising parser.

Used on the simulator link (`bridge.hil`) and the vehicle's links alike; no
sockets or clocks (bytes in, messages out).

`HilDecoder` is an incremental parser for the TCP byte stream. Unlike
pymavlink's own parser, which after a bad frame drops everything the bad header
claimed, it rescans from the byte after a rejected start marker, so a stray
0xFD/0xFE in garbage never swallows the valid frame behind it. Frames with an
unknown id cannot be CRC-checked (no CRC_EXTRA); they are skipped whole only if
a start marker (or the end of the data) follows them and no frame of a known id
with a valid CRC starts inside them, otherwise their marker is treated as
garbage (a truncated frame followed by a valid one can otherwise read as an
unknown id whose length ends exactly at the next marker). Likewise an
incomplete candidate is given up as soon as a complete valid frame has arrived
inside the length it claims: a truncated frame must not hold back the valid
frame behind it (in strict lockstep that would stall the link until the
timeout). The price: a frame whose payload tunnels a whole MAVLink frame, and
that arrives in pieces, is lost, its inner frame decoded instead; nothing on
the HIL link does that. Signed frames are accepted without checking the signature
(this link is local, unsigned by PX4).
"""

from __future__ import annotations

from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from bridge.hil import (
    SIM_COMPONENT_ID,
    SIM_SYSTEM_ID,
    ActuatorCommand,
    Rejection,
    decode_hil_actuator_controls,
)

Message = mavlink.MAVLink_message


@dataclass
class DecoderStats:
    """Counters of a `HilDecoder` (monotonic over its lifetime, across `HilDecoder.restart`)."""

    bytes_in: int = 0
    frames: int = 0  # frames decoded and returned
    garbage_bytes: int = 0  # bytes that started no valid frame
    bad_crc: int = 0  # frames of a known id whose checksum failed
    bad_frames: int = 0  # frames of a known id that pymavlink could not decode
    unknown_id: int = 0  # well-framed messages of ids not in common.xml, skipped
    actuator_rejected: int = 0
    last_rejection: str = ""


class HilEncoder:
    """Packs messages into MAVLink 2 frames from one system/component, counting ``seq``."""

    def __init__(
        self, *, system_id: int = SIM_SYSTEM_ID, component_id: int = SIM_COMPONENT_ID
    ) -> None:
        self._mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)

    def pack(self, msg: Message) -> bytes:
        """One frame (bytes) of ``msg``; the sequence number advances by one."""
        frame = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        return frame


_V1 = mavlink.PROTOCOL_MARKER_V1  # 0xFE
_V2 = mavlink.PROTOCOL_MARKER_V2  # 0xFD
_MARKERS = (_V1, _V2)
_NEED_MORE, _SKIP_BYTE, _UNKNOWN, _FRAME = range(4)


class HilDecoder:
    """Incremental MAVLink parser: ``feed(bytes) -> [messages]``, never losing framing.

    Returns every frame of a message id known to ``common.xml`` whose CRC
    checks (HEARTBEAT, COMMAND_LONG, HIL_ACTUATOR_CONTROLS, ...); everything
    else is skipped and counted in `stats`. The internal buffer holds at most
    an incomplete frame, or an unknown-id frame and the incomplete candidate
    starting inside it (< 2 x 280 bytes).
    """

    def __init__(self) -> None:
        self._mav = mavlink.MAVLink(None)
        self._buf = bytearray()
        self.stats = DecoderStats()

    def restart(self) -> None:
        """A new stream (a reconnection): drop any half frame; `stats` keep counting."""
        self._buf.clear()

    def feed(self, data: bytes) -> list[Message]:
        """Append stream bytes; return the messages completed by them, in order."""
        self.stats.bytes_in += len(data)
        buf = self._buf
        buf.extend(data)
        out: list[Message] = []
        pos = 0
        while pos < len(buf):
            if buf[pos] not in _MARKERS:
                nxt = self._next_marker(buf, pos + 1)
                self.stats.garbage_bytes += nxt - pos
                pos = nxt
                continue
            status, length, msg = self._frame_at(buf, pos)
            if status == _NEED_MORE:
                break
            if status == _SKIP_BYTE:  # a false start marker: rescan from the next byte
                self.stats.garbage_bytes += 1
                pos += 1
            elif status == _UNKNOWN:
                self.stats.unknown_id += 1
                pos += length
            else:
                self.stats.frames += 1
                out.append(msg)
                pos += length
        del buf[:pos]
        return out

    def decode_actuator_controls(
        self, msg: mavlink.MAVLink_hil_actuator_controls_message
    ) -> ActuatorCommand | Rejection:
        """`decode_hil_actuator_controls`, counting rejections in `stats`."""
        result = decode_hil_actuator_controls(msg)
        if isinstance(result, Rejection):
            self.stats.actuator_rejected += 1
            self.stats.last_rejection = result.reason
        return result

    @staticmethod
    def _next_marker(buf: bytearray, start: int) -> int:
        hits = [i for i in (buf.find(_V1, start), buf.find(_V2, start)) if i >= 0]
        return min(hits) if hits else len(buf)

    def _complete_frame_after(self, buf: bytearray, pos: int) -> bool:
        """True if a complete, CRC-valid frame of a known id starts after ``buf[pos]``.

        The candidate at ``pos`` is incomplete; if its claimed length covers a
        whole valid frame that has already arrived, the candidate is a truncated
        frame or garbage. Waiting for it would hold that frame back (in strict
        lockstep: a stall until the timeout), so its marker is skipped instead.
        """
        inner = self._next_marker(buf, pos + 1)
        while inner < len(buf):
            if self._frame_at(buf, inner, probe=True)[0] == _FRAME:
                return True
            inner = self._next_marker(buf, inner + 1)
        return False

    def _frame_at(
        self, buf: bytearray, pos: int, *, probe: bool = False
    ) -> tuple[int, int, Message | None]:
        """Classify the candidate frame starting at ``buf[pos]`` (a start marker).

        ``probe``: only ask whether a CRC-valid frame of a known id starts here
        (no counting, no decoding, unknown ids are not frames).
        """
        avail = len(buf) - pos
        if buf[pos] == _V2:
            if avail >= 3 and buf[pos + 2] & ~mavlink.MAVLINK_IFLAG_SIGNED:
                return _SKIP_BYTE, 0, None  # incompatibility flags we cannot parse
            if avail < mavlink.HEADER_LEN_V2:
                return _NEED_MORE, 0, None
            header_len = mavlink.HEADER_LEN_V2
            msg_id = buf[pos + 7] | buf[pos + 8] << 8 | buf[pos + 9] << 16
            signed = buf[pos + 2] & mavlink.MAVLINK_IFLAG_SIGNED
            tail = 2 + (mavlink.MAVLINK_SIGNATURE_BLOCK_LEN if signed else 0)
        else:
            if avail < mavlink.HEADER_LEN_V1:
                return _NEED_MORE, 0, None
            header_len = mavlink.HEADER_LEN_V1
            msg_id = buf[pos + 5]
            tail = 2
        payload_len = buf[pos + 1]
        length = header_len + payload_len + tail
        msg_type = mavlink.mavlink_map.get(msg_id)
        if msg_type is not None and payload_len > msg_type.unpacker.size:
            return _SKIP_BYTE, 0, None  # longer than the message can be: not a frame
        if avail < length:
            if not probe and self._complete_frame_after(buf, pos):
                return _SKIP_BYTE, 0, None
            return _NEED_MORE, 0, None
        if msg_type is None:
            if probe:
                return _SKIP_BYTE, 0, None
            end = pos + length
            if not (end == len(buf) or buf[end] in _MARKERS):
                return _SKIP_BYTE, 0, None
            inner = self._next_marker(buf, pos + 1)
            while inner < end:  # a valid frame inside wins: this marker was garbage
                status, _, _ = self._frame_at(buf, inner, probe=True)
                if status == _FRAME:
                    return _SKIP_BYTE, 0, None
                if status == _NEED_MORE:
                    return _NEED_MORE, 0, None
                inner = self._next_marker(buf, inner + 1)
            return _UNKNOWN, length, None
        crc_at = pos + header_len + payload_len
        crc = mavlink.x25crc(buf[pos + 1 : crc_at])
        crc.accumulate(bytes([msg_type.crc_extra]))
        if crc.crc != buf[crc_at] | buf[crc_at + 1] << 8:
            if not probe:
                self.stats.bad_crc += 1
            return _SKIP_BYTE, 0, None
        if probe:
            return _FRAME, length, None
        try:
            msg = self._mav.decode(bytearray(buf[pos : pos + length]))
        except mavlink.MAVError:
            self.stats.bad_frames += 1
            return _SKIP_BYTE, 0, None
        return _FRAME, length, msg
