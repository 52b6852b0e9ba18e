"""A fake controller for the vehicle endpoint and helpers for raw pymavlink clients.

The fake publishes a hovering vehicle at 50 Hz, applies the endpoint's events and
runs the mission clock ``speedup`` times faster than wall time (no physics), so
system tests can drive the real endpoint with real clients on 127.0.0.1. Every
helper's wait is bounded and a timeout is an explicit test failure.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pytest

from bridge.vehicle import VehicleEndpoint
from bridge.vehicle_state import ArmEvent, HoldEvent, LandEvent, MissionStartEvent, VehicleState

TIMEOUT_S = 10.0
MISSION_S = 60.0  # the paper's helix: 55 s of motion, 5 s of hover
#: MAVSDK's message timeout in these tests [s]; its default is 0.5 s (module notes).
MAVSDK_TIMEOUT_S = 1.0


def mavsdk_ground_station(url: str, *, timeout_s: float = MAVSDK_TIMEOUT_S):
    """A MAVSDK core as a ground station on ``url`` whose timeout is ``timeout_s``.

    MAVSDK waits 5 timeouts for the final MISSION_ACK of an upload, and the vehicle
    sends it after validating the mission (`bridge.mission_protocol`): 0.1 s of CPU,
    measured at up to 2.3 s of wall time on this 2-core VM at load 14, against the
    default 2.5 s. ``Mavsdk::set_timeout_s`` (in the C library; mavsdk 4.1.0 does not
    wrap it) at 1 s gives a 5 s window; retries then come every 1 s.
    """
    import ctypes

    from mavsdk import ComponentType, Configuration, Mavsdk

    core = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    fn = core._lib.mavsdk_set_timeout_s
    fn.argtypes, fn.restype = [ctypes.c_void_p, ctypes.c_double], None
    fn(core._handle, timeout_s)
    core.add_any_connection(url)
    return core


@dataclass
class FakeController:
    """Publishes a hovering vehicle, applies the endpoint's events, runs the mission clock."""

    endpoint: VehicleEndpoint
    p_WE_W_m: np.ndarray
    R_WE: np.ndarray
    speedup: float = 20.0
    valid: bool = True
    armed: bool = False
    mission_time_s: float = math.nan
    running: bool = False
    events: list = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self.run, name="fake-controller", daemon=True)
        self._thread.start()

    def run(self) -> None:
        last = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            for e in self.endpoint.poll_events():
                self.events.append(e)
                if isinstance(e, ArmEvent):
                    self.armed = e.armed
                elif isinstance(e, MissionStartEvent):
                    self.running = True
                    if not e.resume:
                        self.mission_time_s = 0.0
                elif isinstance(e, HoldEvent | LandEvent):
                    self.running = False
            if self.running:
                self.mission_time_s += self.speedup * (now - last)
            last = now
            self.endpoint.publish(
                VehicleState(
                    valid=self.valid,
                    p_WB_W_m=np.array([0.0, 0.0, 2.0]),
                    R_WB=np.eye(3),
                    v_WB_W_m_s=np.zeros(3),
                    omega_B_rad_s=np.zeros(3),
                    p_WE_W_m=self.p_WE_W_m,
                    R_WE=self.R_WE,
                    ee_position_error_W_m=np.array([0.004, -0.002, 0.001]),
                    ee_orientation_error_rad=0.003,
                    mission_time_s=self.mission_time_s,
                )
            )
            self._stop.wait(0.02)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)


def wait_until(predicate: Callable[[], bool], timeout_s: float = TIMEOUT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def gcs_recv(gcs, kind: str, predicate=lambda m: True, timeout_s: float = TIMEOUT_S):
    """The next ``kind`` message on a raw pymavlink link matching ``predicate``; fails on timeout."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = gcs.recv_match(type=kind, blocking=True, timeout=0.1)
        if msg is not None and predicate(msg):
            return msg
    pytest.fail(f"no {kind} within {timeout_s} s")


def gcs_none(gcs, kind: str, predicate=lambda m: True, within_s: float = 0.5) -> bool:
    """True if no ``kind`` message matching ``predicate`` arrives within ``within_s``."""
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        msg = gcs.recv_match(type=kind, blocking=True, timeout=0.05)
        if msg is not None and predicate(msg):
            return False
    return True


def gcs_collect(gcs, within_s: float) -> list:
    """Every message arriving within ``within_s`` (BAD_DATA left out)."""
    out = []
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        msg = gcs.recv_match(blocking=True, timeout=0.05)
        if msg is not None and msg.get_type() != "BAD_DATA":
            out.append(msg)
    return out


def gcs_drain(gcs) -> None:
    while gcs.recv_match(blocking=False) is not None:
        pass


def statustext(gcs, contains: str, timeout_s: float = TIMEOUT_S) -> str:
    """The next STATUSTEXT containing ``contains``, its MAVLink 2 chunks joined."""
    deadline = time.monotonic() + timeout_s
    chunks: dict[int, list[str]] = {}
    while time.monotonic() < deadline:
        m = gcs.recv_match(type="STATUSTEXT", blocking=True, timeout=0.1)
        if m is None:
            continue
        text = m.text
        if m.id != 0:  # a chunk: collect until the short one that ends the text
            chunks.setdefault(m.id, []).append(text)
            if len(text.encode()) == 50:
                continue
            text = "".join(chunks.pop(m.id))
        if contains in text:
            return text
    pytest.fail(f"no STATUSTEXT containing {contains!r} within {timeout_s} s")
