"""The plant's HIL port under strangers: ``amsitl plant`` as a subprocess on 127.0.0.1.

Each attack of issue 12 section 2, reproduced against the plant, with the figure
the fix is pinned by: the simulated clock's advance while 25 strangers connect,
and the time a client trickling garbage holds the only slot. The fake autopilot
and the health parsing are `tests.support.plant_rig`'s, the plant fixture is in
`tests/system/conftest.py`; every loop is bounded and every process is killed by
PID in a fixture's finally.
"""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import numpy as np

from tests.support.plant_rig import FakeAutopilot, health_values

INTRUDERS = 25
INTRUDER_GAP_S = 0.1


def _intrude(port: int, held: list[socket.socket]) -> None:
    """25 connections 0.1 s apart, each sending a few bytes and staying open."""
    for _ in range(INTRUDERS):
        try:
            s = socket.create_connection(("127.0.0.1", port), timeout=1.0)
            s.sendall(b"\xfd\x09hello")
            held.append(s)
        except OSError:
            pass  # refused outright: no harm either way
        time.sleep(INTRUDER_GAP_S)


def test_25_strangers_connecting_cost_the_paced_clock_nothing(start_plant, peers, hover) -> None:
    # Given a strict plant paced at real time and a peer answering every frame
    plant = start_plant("--lockstep", "strict", "--speed-factor", "1", "--duration", "60")
    peer = FakeAutopilot(plant, hover)
    peers.append(peer)
    peer.connect()
    peer.run(frames=40)
    # When 25 strangers connect 0.1 s apart while it flies
    held: list[socket.socket] = []
    strangers = threading.Thread(target=_intrude, args=(plant.port, held), daemon=True)
    t0, sim0 = time.monotonic(), peer.sensor_times[-1]
    arrivals = [t0]
    strangers.start()
    try:
        while strangers.is_alive() or time.monotonic() < t0 + INTRUDERS * INTRUDER_GAP_S + 0.5:
            assert time.monotonic() < t0 + 60.0, "strangers never finished"
            peer.run(frames=1)
            arrivals.append(time.monotonic())
        wall_s = time.monotonic() - t0
        sim_s = (peer.sensor_times[-1] - sim0) * 1e-6
        gap_s = float(np.max(np.diff(arrivals)))
    finally:
        strangers.join(5.0)
        for s in held:
            s.close()
    err = plant.stderr()
    # Then no frame waited on a stranger: the longest wait for a frame stays far below the
    # 1 s a refusal cost before the fix (its paced 5 ms plus the machine's load)
    print(
        f"sim advance {sim_s:.3f} s in {wall_s:.3f} s of wall time with {INTRUDERS} strangers; "
        f"longest wait for a frame {gap_s * 1e3:.0f} ms"
    )
    assert gap_s < 0.5, (gap_s, err)
    # and every stranger was refused and counted, the peer never lost its slot
    assert health_values(err, "refused")[-1] == INTRUDERS, err
    assert health_values(err, "connections")[-1] == 1
    assert health_values(err, "timeouts")[-1] == 0


def test_a_trickling_client_loses_the_slot_and_its_garbage_stays_counted(
    start_plant, peers, hover, tmp_path: Path
) -> None:
    # Given a plant that drops a connection sending no valid frame within 1 s
    record = tmp_path / "record.npz"
    plant = start_plant("--lockstep", "strict", "--hello-timeout", "1", "--record", str(record))
    # When a client connects first and sends one garbage byte every 0.2 s
    deadline = time.monotonic() + 15.0
    while True:
        try:
            loris = socket.create_connection(("127.0.0.1", plant.port), timeout=1.0)
            break
        except OSError:
            assert time.monotonic() < deadline and plant.proc.poll() is None, "no plant"
            time.sleep(0.05)
    t0, sent, held_s = time.monotonic(), 0, None
    try:
        loris.settimeout(0.0)
        while time.monotonic() < t0 + 10.0:
            try:
                loris.sendall(b"x")
                sent += 1
                if loris.recv(65536) == b"":  # frame 0 arrives first; then its EOF
                    held_s = time.monotonic() - t0
                    break
            except BlockingIOError:
                pass
            except OSError:  # reset: the plant closed it
                held_s = time.monotonic() - t0
                break
            time.sleep(0.2)
    finally:
        loris.close()
    # Then it is dropped after the hello timeout (before the fix: held the slot for good)
    print(f"trickling client held the slot {held_s} s, sent {sent} bytes")
    assert held_s is not None and 0.8 < held_s < 4.0, held_s
    # and the autopilot then connects and flies
    peer = FakeAutopilot(plant, hover)
    peers.append(peer)
    peer.connect()
    peer.run(frames=100)
    assert np.all(np.diff(peer.sensor_times) == 5000)
    err = plant.stderr()
    assert "sent no valid MAVLink frame within 1.0 s" in err, err
    assert health_values(err, "silent_dropped")[-1] == 1
    assert health_values(err, "connections")[-1] == 2
    # and the garbage of the first connection is still counted after the second one,
    # in the health line and in the record's health (results.json's health.plant)
    garbage = health_values(err, "garbage")[-1]
    assert garbage >= sent - 1, (garbage, sent)  # the byte racing the close may be unread
    with np.load(record) as f:
        import json

        health = json.loads(str(f["health"]))
    assert health["hil_garbage_bytes"] == garbage
    assert health["silent_connections_dropped"] == 1
    assert health["hil_frames"] > 100  # the autopilot's frames, over both connections
