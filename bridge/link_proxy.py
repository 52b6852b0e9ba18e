"""A UDP proxy for one vehicle MAVLink link on loopback: seeded frame loss, signing.

Topology (the vehicle's ``udpout`` link and a client listening as MAVSDK does)::

    vehicle udpout:127.0.0.1:V --> [ proxy listens on V | sends to C ] --> client udpin://127.0.0.1:C
    vehicle  <------------------------------- (same sockets, back) <------ client

* **Loss**: each MAVLink *frame* (not datagram: the endpoint packs several frames
  into one datagram) is dropped with probability ``drop_to_client`` /
  ``drop_to_vehicle``, from one seeded generator per direction (in the spirit of
  MAVSDK's lossy mission transfer test). Which frames that hits depends on how
  telemetry interleaves with the exchange, i.e. on thread timing, so it is not
  repeatable under load. ``max_drops_per_content`` bounds the loss so that its
  worst case is known whatever the timing: a frame whose content (source ids,
  message id, payload: not the sequence number or the signature) was already
  dropped that often passes, so a retransmission (the same MISSION_ITEM_INT,
  MISSION_REQUEST_INT, PARAM_SET, PARAM_VALUE again) is lost at most that many
  times; ``spare_ids`` are message ids never dropped (a frame no protocol retry
  covers, such as the final MISSION_ACK of an upload to MAVSDK).
* **Signing for a client that cannot sign** (MAVSDK's Python binding has no
  signing API): with ``sign_key``, every unsigned frame from the client is
  re-packed as a signed MAVLink 2 frame (same source ids and sequence number,
  link id ``link_id``), so the client can use a link whose signing is
  ``required``. Frames to the client pass unchanged (MAVSDK accepts signed frames
  without checking them). The proxy holds the key and signs what reaches it from
  the client's address only (``127.0.0.1:C``, the port MAVSDK sends from), so run
  it on the client's machine.

One thread, select-driven; :meth:`LinkProxy.stop` (or leaving the ``with``
block) joins it and closes both sockets. Command line::

    python -m bridge.link_proxy --vehicle-port 14540 --client-port 14541 \\
        [--sign-key vehicle.key] [--link-id 200] [--drop 0.05] [--seed 1]
"""

from __future__ import annotations

import argparse
import random
import select
import signal
import socket
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from bridge.signing import SigningKeyError, is_signed, load_key, timestamp_from_unix

_V2, _V1 = mavlink.PROTOCOL_MARKER_V2, mavlink.PROTOCOL_MARKER_V1
#: Datagrams handled per socket and wake-up, so one direction cannot starve the other.
_BURST = 64


def content_key(frame: bytes) -> bytes:
    """What identifies a frame's content: source ids, message id, payload.

    The sequence number, the CRC and a signature block are left out, so a
    retransmission of the same message has the same key.
    """
    if frame and frame[0] == _V2 and len(frame) >= mavlink.HEADER_LEN_V2:
        return frame[5 : mavlink.HEADER_LEN_V2 + frame[1]]
    if frame and frame[0] == _V1 and len(frame) >= mavlink.HEADER_LEN_V1:
        return frame[3 : mavlink.HEADER_LEN_V1 + frame[1]]
    return frame


def message_id(frame: bytes) -> int | None:
    """The message id of a MAVLink frame (None for bytes that are not one)."""
    if frame and frame[0] == _V2 and len(frame) >= mavlink.HEADER_LEN_V2:
        return int.from_bytes(frame[7:10], "little")
    if frame and frame[0] == _V1 and len(frame) >= mavlink.HEADER_LEN_V1:
        return frame[5]
    return None


def split_frames(data: bytes) -> list[bytes]:
    """The MAVLink frames of one datagram, by their length fields (no CRC check).

    Bytes that do not start a frame end the split: the rest is one piece, so
    garbage passes (or drops) whole rather than being silently cut.
    """
    out: list[bytes] = []
    pos = 0
    while pos < len(data):
        if data[pos] == _V2 and pos + 3 <= len(data):
            signed = data[pos + 2] & mavlink.MAVLINK_IFLAG_SIGNED
            n = mavlink.HEADER_LEN_V2 + data[pos + 1] + 2
            n += mavlink.MAVLINK_SIGNATURE_BLOCK_LEN if signed else 0
        elif data[pos] == _V1 and pos + 2 <= len(data):
            n = mavlink.HEADER_LEN_V1 + data[pos + 1] + 2
        else:
            out.append(data[pos:])
            break
        out.append(data[pos : pos + n])
        pos += n
    return out


@dataclass
class DirectionStats:
    """Counts of one direction."""

    frames: int = 0
    dropped: int = 0
    signed: int = 0
    spared: int = 0  # drawn for dropping, passed by the loss bounds


class _Signer:
    """Re-packs a client's unsigned frames as signed ones (see the module docstring)."""

    def __init__(self, key: bytes, link_id: int, wall_clock: Callable[[], float]) -> None:
        self._parser = mavlink.MAVLink(None)
        self._mav = mavlink.MAVLink(None)
        self._mav.signing.secret_key = key
        self._mav.signing.sign_outgoing = True
        self._mav.signing.link_id = link_id
        self._wall_clock = wall_clock

    def sign(self, frame: bytes) -> bytes | None:
        """The signed frame, or None if ``frame`` cannot be decoded (then it passes as is)."""
        if is_signed(frame):
            return None
        try:
            msg = self._parser.decode(bytearray(frame))
        except (mavlink.MAVError, KeyError, ValueError, IndexError):
            return None  # unknown id, bad CRC, ...: the vehicle decides what to do with it
        mav = self._mav
        mav.srcSystem, mav.srcComponent, mav.seq = (
            msg.get_srcSystem(),
            msg.get_srcComponent(),
            msg.get_seq(),
        )
        # The wall clock, never backwards (pymavlink adds 1 per frame).
        mav.signing.timestamp = max(mav.signing.timestamp, timestamp_from_unix(self._wall_clock()))
        return msg.pack(mav)


class LinkProxy:
    """Forwards one link between a vehicle and a client (see the module docstring).

    Parameters
    ----------
    vehicle_port : the port the vehicle's ``udpout`` link sends to (the proxy binds it).
    client_port : the port the client listens on (``udpin://HOST:client_port``).
    host : loopback address of all three.
    drop_to_client, drop_to_vehicle : probability of dropping a frame, per direction.
    seed : seed of the two drop generators.
    sign_key : re-sign the client's frames with this key (None: pass them unchanged).
    link_id : link id of the signatures the proxy makes. A stream is (link id, source
        system, source component): two proxies signing for clients with the same ids
        (two MAVSDK instances are both 245/190) need different link ids, or the
        vehicle takes one's frames for replays of the other's.
    max_drops_per_content : drop a frame only if fewer frames with its content
        (`content_key`) were dropped before, per direction; None = no bound.
    spare_ids : message ids never dropped.
    """

    def __init__(
        self,
        *,
        vehicle_port: int,
        client_port: int,
        host: str = "127.0.0.1",
        drop_to_client: float = 0.0,
        drop_to_vehicle: float = 0.0,
        seed: int = 0,
        sign_key: bytes | None = None,
        link_id: int = 200,
        wall_clock: Callable[[], float] = time.time,
        max_drops_per_content: int | None = None,
        spare_ids: frozenset[int] = frozenset(),
    ) -> None:
        for p in (drop_to_client, drop_to_vehicle):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"a drop probability must be in [0, 1], got {p}")
        self.drop = {True: drop_to_client, False: drop_to_vehicle}
        self._rng = {True: random.Random(seed), False: random.Random(seed + 1)}
        self.stats = {True: DirectionStats(), False: DirectionStats()}  # key: to_client
        self.max_drops_per_content = max_drops_per_content
        self.spare_ids = frozenset(spare_ids)
        self._dropped: dict[bool, Counter[bytes]] = {True: Counter(), False: Counter()}
        self._signer = _Signer(sign_key, link_id, wall_clock) if sign_key is not None else None
        self._client_addr = (host, client_port)
        self._vehicle_addr: tuple[str, int] | None = None
        self._vehicle_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._client_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._vehicle_sock.bind((host, vehicle_port))
            self._client_sock.bind((host, 0))
        except OSError:
            self.close()
            raise
        for s in (self._vehicle_sock, self._client_sock):
            s.setblocking(False)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def client_port(self) -> int:
        """The port the client listens on."""
        return self._client_addr[1]

    @property
    def to_client(self) -> DirectionStats:
        """Vehicle -> client counts."""
        return self.stats[True]

    @property
    def to_vehicle(self) -> DirectionStats:
        """Client -> vehicle counts."""
        return self.stats[False]

    def start(self) -> None:
        """Forward in a daemon thread until :meth:`stop`."""
        if self._thread is not None:
            raise RuntimeError("the proxy is already running")
        self._thread = threading.Thread(target=self._run, name="link-proxy", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the thread and close the sockets; idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        self.close()

    def close(self) -> None:
        self._vehicle_sock.close()
        self._client_sock.close()

    def __enter__(self) -> LinkProxy:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        socks = [self._vehicle_sock, self._client_sock]
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select(socks, [], [], 0.05)
            except (OSError, ValueError):  # closed under us
                return
            for sock in ready:
                self._drain(sock, to_client=sock is self._vehicle_sock)

    def _drain(self, sock: socket.socket, *, to_client: bool) -> None:
        for _ in range(_BURST):
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP port unreachable while the client is not up yet
                return
            if to_client:
                self._vehicle_addr = addr  # follow the vehicle (a restart changes its port)
                self._forward(data, to_client=True)
            elif addr == self._client_addr:  # only the client's frames get signed
                self._forward(data, to_client=False)

    def _forward(self, data: bytes, *, to_client: bool) -> None:
        stats, rng, p = self.stats[to_client], self._rng[to_client], self.drop[to_client]
        kept = []
        for frame in split_frames(data):
            stats.frames += 1
            if rng.random() < p:
                if self._may_drop(frame, to_client):
                    stats.dropped += 1
                    continue
                stats.spared += 1
            if not to_client and self._signer is not None:
                signed = self._signer.sign(frame)
                if signed is not None:
                    frame, stats.signed = signed, stats.signed + 1
            kept.append(frame)
        if not kept:
            return
        sock, dest = (
            (self._client_sock, self._client_addr)
            if to_client
            else (self._vehicle_sock, self._vehicle_addr)
        )
        if dest is None:
            return  # the vehicle has not spoken yet: nowhere to send to
        try:
            sock.sendto(b"".join(kept), dest)
        except OSError:
            pass  # the peer is not listening (yet): UDP drops it, as the network would

    def _may_drop(self, frame: bytes, to_client: bool) -> bool:
        """The loss bounds allow dropping ``frame`` (and count it if so)."""
        if message_id(frame) in self.spare_ids:
            return False
        if self.max_drops_per_content is None:
            return True
        seen, key = self._dropped[to_client], content_key(frame)
        if seen[key] >= self.max_drops_per_content:
            return False
        seen[key] += 1
        return True


def main(argv: list[str] | None = None) -> int:
    """``python -m bridge.link_proxy``: run a proxy until SIGINT or SIGTERM."""
    ap = argparse.ArgumentParser(
        prog="python -m bridge.link_proxy", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--vehicle-port", type=int, required=True, help="port the vehicle sends to")
    ap.add_argument("--client-port", type=int, required=True, help="port the client listens on")
    ap.add_argument("--host", default="127.0.0.1", help="loopback address (default 127.0.0.1)")
    ap.add_argument("--sign-key", help="key file: sign the client's frames with it")
    ap.add_argument("--drop", type=float, default=0.0, help="frame drop probability, each way")
    ap.add_argument("--seed", type=int, default=0, help="seed of the drops (default 0)")
    ap.add_argument(
        "--link-id",
        type=int,
        default=200,
        help="link id of the signatures (default 200; give each proxy of one vehicle its own)",
    )
    args = ap.parse_args(argv)
    try:
        key = load_key(args.sign_key) if args.sign_key else None
        proxy = LinkProxy(
            vehicle_port=args.vehicle_port,
            client_port=args.client_port,
            host=args.host,
            drop_to_client=args.drop,
            drop_to_vehicle=args.drop,
            seed=args.seed,
            sign_key=key,
            link_id=args.link_id,
        )
    except (SigningKeyError, ValueError, OSError) as exc:
        print(f"link_proxy: {exc}", file=sys.stderr)
        return 2
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    print(
        f"link_proxy: vehicle -> {args.host}:{args.vehicle_port}, client {args.host}:"
        f"{args.client_port}, signing {'on' if key else 'off'}, drop {args.drop:g}",
        flush=True,
    )
    with proxy:
        while not done.wait(0.2):  # a timed wait, so the signal handler gets to run
            pass
    for name, st in (("to client", proxy.to_client), ("to vehicle", proxy.to_vehicle)):
        print(f"link_proxy: {name}: {st.frames} frames, {st.dropped} dropped, {st.signed} signed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
