"""One UDP link of the vehicle endpoint: socket, MAVLink framing, signing, batching.

`bridge.vehicle` owns one per link; it only moves bytes (no protocol logic).
"""

from __future__ import annotations

import socket
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink

from bridge.mavlink_stream import HilDecoder
from bridge.signing import LinkEncoder

MAX_DATAGRAMS_PER_STEP = 256
#: Frames are batched into datagrams no larger than this (no IP fragmentation on Ethernet).
MAX_DATAGRAM_BYTES = 1400


class VehicleConfigError(ValueError):
    """The endpoint's configuration is inconsistent (raised at construction)."""


class LinkError(VehicleConfigError):
    """A link URL is malformed."""


class UdpLink:
    """One UDP link with its own MAVLink framing (sequence numbers, parser, signing).

    ``key`` signs every frame sent, with ``link_id`` in the signature block and the
    timestamp ``ticks()`` (`bridge.signing.timestamp_from_unix` of the wall clock).
    """

    def __init__(
        self,
        url: str,
        *,
        system_id: int,
        component_id: int,
        key: bytes | None = None,
        link_id: int = 0,
        ticks: Callable[[], int] = lambda: 0,
    ) -> None:
        try:
            kind, host, port_text = url.split(":")
            port = int(port_text)
        except ValueError as exc:
            raise LinkError(f"link {url!r} is not udpout:HOST:PORT or udpin:HOST:PORT") from exc
        if kind not in ("udpout", "udpin"):
            raise LinkError(f"link {url!r}: kind must be udpout or udpin")
        self.url = url
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        if kind == "udpout":
            # Bound to the remote's interface (loopback stays loopback), any port.
            self.sock.bind((host, 0))
            self.remote: tuple[str, int] | None = (host, port)
            self._follow_sender = False
        else:
            self.sock.bind((host, port))
            self.remote = None
            self._follow_sender = True
        self.encoder = LinkEncoder(
            system_id=system_id, component_id=component_id, key=key, link_id=link_id
        )
        self._ticks = ticks
        self.decoder = HilDecoder()
        self.tx_errors = 0

    def receive(self) -> list[mavlink.MAVLink_message]:
        """Every message waiting on the socket (never blocks)."""
        out: list[mavlink.MAVLink_message] = []
        for _ in range(MAX_DATAGRAMS_PER_STEP):  # a flood must not starve the timers
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:  # e.g. ICMP port unreachable surfacing on Linux
                return out
            if self._follow_sender:
                self.remote = addr
            out += self.decoder.feed(data)
        return out

    def send(self, msgs: list[mavlink.MAVLink_message]) -> None:
        """Pack and send ``msgs``, several frames per datagram up to an Ethernet MTU.

        Dropped while a ``udpin`` link has heard nobody yet.
        """
        if self.remote is None or not msgs:
            return
        datagram = b""
        now_ticks = self._ticks() if self.encoder.signs else 0
        for m in msgs:
            frame = self.encoder.pack(m, now_ticks=now_ticks)
            if datagram and len(datagram) + len(frame) > MAX_DATAGRAM_BYTES:
                self._sendto(datagram)
                datagram = b""
            datagram += frame
        self._sendto(datagram)

    def _sendto(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.remote)
        except OSError:
            self.tx_errors += 1

    def close(self) -> None:
        self.sock.close()
