"""`plant.hil_port.HilPort` on real loopback sockets, with the clock passed in."""

from __future__ import annotations

import math
import socket
from collections.abc import Iterator

import pytest

from bridge.mavlink_stream import HilDecoder, HilEncoder
from plant.failures import FailureState
from plant.hil_port import HilPort, HilPortError
from plant.peer_input import PeerInput


@pytest.fixture
def port() -> Iterator[HilPort]:
    p = HilPort(
        socket.create_server(("127.0.0.1", 0), backlog=4), hello_timeout_s=5.0, send_timeout_s=1.0
    )
    try:
        yield p
    finally:
        p.close()


def _client(port: HilPort) -> socket.socket:
    s = socket.create_connection(port.listener.getsockname(), timeout=2.0)
    return s


def _accept(port: HilPort, now_s: float) -> tuple[str, int] | None:
    """accept() once the connection is in the backlog (bounded by select)."""
    import select

    assert select.select([port.listener], [], [], 2.0)[0], "nothing to accept"
    return port.accept(now_s)


def test_the_first_connection_takes_the_slot_and_a_second_is_refused_unread(port) -> None:
    a = _client(port)
    assert _accept(port, 0.0) is not None
    b = _client(port)
    assert _accept(port, 0.1) is None
    assert b.recv(16) == b""  # closed by the plant, nothing read
    assert port.peer is not None and port.counters.connections == 1
    assert port.counters.refused == 1
    a.close()
    b.close()


def test_reading_a_peer_with_nothing_to_say_returns_at_once(port) -> None:
    a = _client(port)
    _accept(port, 0.0)
    # non-blocking: no wait for data that is not there (the wait cost a frame per stranger)
    assert port.recv() == b""
    a.sendall(b"abc")
    import select

    assert select.select([port.peer], [], [], 2.0)[0]
    assert port.recv() == b"abc"
    a.close()
    assert select.select([port.peer], [], [], 2.0)[0]
    assert port.recv() is None  # EOF: dropped and counted
    assert port.peer is None and port.counters.dropped == 1


def test_an_accept_with_nothing_pending_does_nothing(port) -> None:
    assert port.accept(0.0) is None
    assert port.counters.connections == port.counters.refused == 0


def test_a_silent_peer_is_dropped_at_its_hello_deadline_and_a_talking_one_is_not(port) -> None:
    a = _client(port)
    _accept(port, 100.0)
    assert port.hello_deadline_s == 105.0
    assert not port.silent_overdue(104.999)
    assert port.silent_overdue(105.0)
    assert port.peer is None and port.counters.silent_dropped == 1
    assert a.recv(16) == b""
    # the slot is free again; a peer that delivered a frame keeps it past the deadline
    b = _client(port)
    _accept(port, 200.0)
    assert port.delivered() is True and port.delivered() is False
    assert port.hello_deadline_s == math.inf
    assert not port.silent_overdue(1e9)
    assert port.peer is not None
    a.close()
    b.close()


def test_impossible_settings_are_refused() -> None:
    with socket.create_server(("127.0.0.1", 0)) as s:
        with pytest.raises(HilPortError, match="hello timeout"):
            HilPort(s, hello_timeout_s=0.0, send_timeout_s=1.0)
        with pytest.raises(HilPortError, match="send timeout"):
            HilPort(s, hello_timeout_s=1.0, send_timeout_s=math.inf)


def test_parser_counters_survive_a_new_stream() -> None:
    # Given garbage and half a frame on the first connection
    peer = PeerInput(FailureState(seed=0), encoder=HilEncoder(), strict=True)
    from pymavlink.dialects.v20 import common as mavlink

    hb = HilEncoder(component_id=1).pack(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3))
    peer.feed(b"garbage" + hb + hb[:5], last_frame_t_us=0)
    # When the next connection starts
    peer.new_stream()
    peer.feed(hb, last_frame_t_us=0)
    # Then the half frame was dropped (the new heartbeat decodes) and the counts add up
    s = peer.decoder.stats
    assert (s.garbage_bytes, s.frames) == (7, 2)
    fresh = HilDecoder()
    fresh.feed(hb[:5])
    fresh.restart()
    assert fresh.feed(hb) and fresh.stats.garbage_bytes == 0
