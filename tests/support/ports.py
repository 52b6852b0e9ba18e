"""Free loopback UDP ports for the tests' MAVLink links.

The product has the other two kinds: `deploy.sitl.free_instance` (an instance N whose
TCP 4560+N and Zenoh 7447+N are free) and `bridge.zenoh_link.free_local_port` (one TCP
port); tests use those.
"""

from __future__ import annotations

import random
import socket


def free_udp_ports(n: int, start: int = 14640) -> list[int]:
    """``n`` free loopback UDP ports from ``start`` up (within 400 of it)."""
    ports: list[int] = []
    port = start
    while len(ports) < n and port < start + 400:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("127.0.0.1", port))
                ports.append(port)
            except OSError:
                pass
        port += 1
    assert len(ports) == n, f"no {n} free UDP ports in {start}..{start + 399}"
    return ports


def random_port_base() -> int:
    """A random start for `free_udp_ports` in 20000..31999.

    Another run of this suite may be on the machine: a random range keeps the two
    apart (a port is only seen as taken once its receiver binds it, some bind late).
    """
    return random.randrange(20000, 32000)
