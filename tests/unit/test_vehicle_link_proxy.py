"""Unit tests of bridge/link_proxy.py's loss model: the bound on drops per content."""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

from bridge.link_proxy import LinkProxy, content_key, message_id
from tests.support.ports import free_udp_ports


def frames(msg: mavlink.MAVLink_message, n: int) -> list[bytes]:
    """``n`` transmissions of ``msg``: same content, sequence numbers 0, 1, ..."""
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    out = []
    for k in range(n):
        mav.seq = k
        out.append(msg.pack(mav))
    return out


def test_content_key_ignores_the_sequence_number_and_names_the_message() -> None:
    a, b = frames(mavlink.MAVLink_mission_request_int_message(245, 190, 7, 0), 2)
    assert a != b and a[4] != b[4]  # two transmissions differ in their sequence number
    assert content_key(a) == content_key(b)
    (c,) = frames(mavlink.MAVLink_mission_request_int_message(245, 190, 8, 0), 1)
    assert content_key(c) != content_key(a)
    assert message_id(a) == mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_INT


def test_each_content_is_dropped_at_most_the_bound_and_spared_ids_never() -> None:
    vehicle_port, client_port = free_udp_ports(2, start=15200)
    proxy = LinkProxy(
        vehicle_port=vehicle_port,
        client_port=client_port,
        drop_to_client=1.0,  # every frame would be dropped without the bound
        max_drops_per_content=1,
        spare_ids=frozenset({mavlink.MAVLINK_MSG_ID_MISSION_ACK}),
    )
    try:
        request = frames(mavlink.MAVLink_mission_request_int_message(245, 190, 7, 0), 3)
        for f in request:  # the first try and two re-requests
            proxy._forward(f, to_client=True)
        assert proxy.to_client.dropped == 1  # only the first transmission was lost
        for f in frames(mavlink.MAVLink_mission_ack_message(245, 190, 0, 0), 2):
            proxy._forward(f, to_client=True)
        assert proxy.to_client.dropped == 1 and proxy.to_client.frames == 5
        proxy._forward(request[0], to_client=False)  # the other direction has its own count
        assert proxy.to_vehicle.dropped == 0  # drop_to_vehicle is 0
    finally:
        proxy.close()
