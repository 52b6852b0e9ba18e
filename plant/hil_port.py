"""The plant's HIL TCP port: one autopilot at a time, and nothing a stranger does costs a frame.

PX4's simulator port (TCP 4560+N) has a single slot. `HilPort` owns the
listening socket and the connection in the slot, and keeps every operation
on them non-blocking for the plant's loop:

* a connection arriving while the slot is taken is closed at once and counted
  (``refused``); nothing is read from it;
* the peer's socket is non-blocking: a readiness that a read before already
  consumed returns nothing instead of waiting for the socket's timeout (that
  wait cost ~1 s of frames per refused stranger);
* a connection in the slot must deliver a valid MAVLink frame (any id of
  common.xml with a good CRC, e.g. PX4's greeting HEARTBEAT) within
  ``hello_timeout_s`` of wall time, or it is dropped and counted
  (``silent_dropped``): a client trickling garbage cannot hold the slot.
  The shell says when a frame arrived (:meth:`HilPort.delivered`), because
  its parser, not the port, knows what a valid frame is;
* sends are bounded by ``send_timeout_s`` (a peer that stops reading is
  dropped, not waited for).

What it does not do: tell the autopilot from another process that speaks
MAVLink. On loopback, the first such process to connect has the slot; keep
the port to 127.0.0.1 (the default) unless the network is trusted.
"""

from __future__ import annotations

import math
import select
import socket
import time
from dataclasses import dataclass

#: Wall time a new connection has to deliver its first valid MAVLink frame [s].
HELLO_TIMEOUT_S = 5.0


class HilPortError(ValueError):
    """An impossible HIL port setting."""


@dataclass
class PortCounters:
    """Connection counters of a `HilPort` (monotonic over the process's lifetime)."""

    connections: int = 0  # connections that took the slot
    refused: int = 0  # arrived while the slot was taken: closed unread
    silent_dropped: int = 0  # no valid frame within the hello timeout: dropped
    dropped: int = 0  # peers lost: closed by them, a socket error, a failed send


class HilPort:
    """Listener and single slot of the plant's HIL link (see the module notes).

    Parameters
    ----------
    listener : a bound, listening TCP socket (it is made non-blocking).
    hello_timeout_s : wall time [s] a connection in the slot has to deliver a valid
        frame; ``math.inf`` = no limit.
    send_timeout_s : wall-clock bound [s] of one send to the peer.
    """

    def __init__(
        self, listener: socket.socket, *, hello_timeout_s: float, send_timeout_s: float
    ) -> None:
        if not hello_timeout_s > 0.0:
            raise HilPortError(f"hello timeout must be > 0 s, got {hello_timeout_s}")
        if not (math.isfinite(send_timeout_s) and send_timeout_s > 0.0):
            raise HilPortError(f"send timeout must be finite and > 0 s, got {send_timeout_s}")
        listener.setblocking(False)
        self.listener = listener
        self.hello_timeout_s = hello_timeout_s
        self.send_timeout_s = send_timeout_s
        self.peer: socket.socket | None = None
        self.proven = False  # the peer in the slot delivered a valid frame
        self.counters = PortCounters()
        self._hello_deadline_s = math.inf

    def sockets(self) -> list[socket.socket]:
        """What to select on for reading: the listener and the peer, if any."""
        return [self.listener] + ([self.peer] if self.peer is not None else [])

    def accept(self, now_s: float) -> tuple[str, int] | None:
        """Take one pending connection: its address if it took the slot, None otherwise.

        A connection that finds the slot taken is closed unread and counted;
        with no connection pending (a readiness another call consumed), nothing
        happens.
        """
        try:
            conn, addr = self.listener.accept()
        except (BlockingIOError, InterruptedError, ConnectionAbortedError):
            return None
        if self.peer is not None:
            conn.close()
            self.counters.refused += 1
            return None
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.setblocking(False)  # reads never wait; sends wait at most send_timeout_s
        self.peer, self.proven = conn, False
        self._hello_deadline_s = now_s + self.hello_timeout_s
        self.counters.connections += 1
        return addr[0], addr[1]

    def recv(self) -> bytes | None:
        """What the peer sent, without blocking: b"" when nothing is there, None when it is gone.

        A peer that is gone (EOF or a socket error) is closed and counted.
        """
        if self.peer is None:
            return b""
        try:
            data = self.peer.recv(65536)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            data = b""
        if not data:
            self.drop()
            return None
        return data

    def send(self, data: bytes) -> bool:
        """Send ``data`` to the peer (bounded); False when it failed and the peer was dropped."""
        if self.peer is None:
            return True
        try:
            _send_all(self.peer, data, timeout_s=self.send_timeout_s)
        except OSError:  # timeout or reset: the peer is gone
            self.drop()
            return False
        return True

    def delivered(self) -> bool:
        """The peer delivered a valid frame; True the first time (it holds the slot from now)."""
        first = self.peer is not None and not self.proven
        self.proven = self.proven or self.peer is not None
        return first

    def silent_overdue(self, now_s: float) -> bool:
        """Drop the peer if it is still silent past its hello deadline; True when dropped."""
        if self.peer is None or self.proven or now_s < self._hello_deadline_s:
            return False
        self.counters.silent_dropped += 1
        self._close_peer()
        return True

    @property
    def hello_deadline_s(self) -> float:
        """Wall time [s] by which the peer must have delivered a frame (inf once it did)."""
        return math.inf if self.peer is None or self.proven else self._hello_deadline_s

    def drop(self, *, count: bool = True) -> None:
        """Close the peer (``count``: as a lost peer; False for our own close at exit)."""
        if self.peer is None:
            return
        if count:
            self.counters.dropped += 1
        self._close_peer()

    def close(self) -> None:
        """Close the peer (uncounted) and the listener (idempotent)."""
        self.drop(count=False)
        self.listener.close()

    def _close_peer(self) -> None:
        self.peer.close()
        self.peer, self.proven = None, False
        self._hello_deadline_s = math.inf


def _send_all(sock: socket.socket, data: bytes, *, timeout_s: float) -> None:
    """``sendall`` on a non-blocking socket, bounded by ``timeout_s``; raises TimeoutError."""
    view = memoryview(data)
    deadline = time.monotonic() + timeout_s
    while view:
        try:
            view = view[sock.send(view) :]
        except (BlockingIOError, InterruptedError):
            pass
        if view:
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                raise TimeoutError(f"peer accepted no data for {timeout_s} s")
            select.select([], [sock], [], remaining)
