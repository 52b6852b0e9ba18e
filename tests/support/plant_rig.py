"""The plant process's test rig: ``amsitl plant`` started from the repository under test,
and a fake autopilot (socket + `bridge.hil` codec + an `ArmLink` CONTROLLER) that reads
its frames and answers them with the hover controls (the MJCF ``hover`` keyframe: rotor
thrusts as commands u = sqrt(f / f_max), arm gravity torques). Every loop is bounded by
a wall deadline; the fixtures of `tests/system/conftest.py` stop what they started.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import socket
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from bridge.arm_messages import TorqueCmd
from bridge.hil import decode_hil_state_quaternion, encode_hil_actuator_controls
from bridge.mavlink_stream import HilDecoder, HilEncoder
from bridge.zenoh_link import ArmLink, Role, default_endpoint
from deploy.sitl import free_instance

DEADLINE_S = 30.0


@dataclass(frozen=True)
class Hover:
    """The controls that balance gravity at the initial pose."""

    motors: np.ndarray  # (8,) in [0, 1]
    tau_nm: np.ndarray  # (6,)


@dataclass
class PlantProcess:
    """A running ``amsitl plant`` and its instance."""

    proc: subprocess.Popen
    instance: int

    @property
    def port(self) -> int:
        return 4560 + self.instance

    @property
    def zenoh(self) -> str:
        return default_endpoint(self.instance)

    def stderr(self) -> str:
        self.stop()
        return self.proc.stderr.read().decode(errors="replace")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)


@contextlib.contextmanager
def plant_processes(
    command: list[str], *, cwd: Path, env: dict[str, str] | None = None
) -> Iterator[Callable[..., PlantProcess]]:
    """``start(*args)``: ``command + ["--instance", n, *args]`` on a free instance n.

    Every process started is SIGKILLed on exit (the fixtures' teardown, even when the
    test failed). ``env`` adds to this process's environment.
    """
    started: list[PlantProcess] = []

    def start(*args: str) -> PlantProcess:
        n = free_instance()
        proc = subprocess.Popen(
            [*command, "--instance", str(n), *args],
            cwd=cwd,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
        )
        started.append(PlantProcess(proc, n))
        return started[-1]

    try:
        yield start
    finally:
        for p in started:
            if p.proc.poll() is None:
                os.kill(p.proc.pid, signal.SIGKILL)
                p.proc.wait(5.0)


@dataclass
class FakeAutopilot:
    """A PX4-like peer: TCP client with retry, HIL codec, the controller end of the arm link."""

    plant: PlantProcess
    hover: Hover
    arm: bool = True
    torques_until_us: float = math.inf  # stop sending arm torques after this frame time
    sock: socket.socket = None  # type: ignore[assignment]
    link: ArmLink | None = None
    decoder: HilDecoder = field(default_factory=HilDecoder)
    encoder: HilEncoder = field(default_factory=lambda: HilEncoder(component_id=1))
    sensor_times: list[int] = field(default_factory=list)
    truth_z_m: list[float] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    _tau_seq: int = 0

    def connect(self, timeout_s: float = 15.0) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self.sock = socket.create_connection(("127.0.0.1", self.plant.port), timeout=1.0)
                break
            except OSError:
                assert time.monotonic() < deadline, "plant never listened"
                assert self.plant.proc.poll() is None, "plant died before listening"
                time.sleep(0.05)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        # PX4 greets with a HEARTBEAT and SET_MESSAGE_INTERVAL; neither needs a reply
        greet = [
            mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3),
            mavlink.MAVLink_command_long_message(1, 200, 511, 0, 115, 5000, 0, 0, 0, 0, 0),
        ]
        self.sock.sendall(b"".join(self.encoder.pack(m) for m in greet))
        if self.arm:
            self.link = ArmLink.open(
                instance=self.plant.instance, role=Role.CONTROLLER, connect=[self.plant.zenoh]
            )
            assert self.link.wait_ready(10.0), "plant never subscribed to torque_cmd"

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
        if self.link is not None:
            self.link.close()

    def read(self, timeout_s: float = 1.0) -> list:
        """Messages that arrived within ``timeout_s`` (one recv), counted by type."""
        self.sock.settimeout(timeout_s)
        try:
            data = self.sock.recv(65536)
        except TimeoutError:
            return []
        if not data:
            raise ConnectionError("plant closed the connection")
        msgs = self.decoder.feed(data)
        for m in msgs:
            self.counts[m.get_type()] = self.counts.get(m.get_type(), 0) + 1
            if m.get_type() == "HIL_SENSOR":
                self.sensor_times.append(int(m.time_usec))
            elif m.get_type() == "HIL_STATE_QUATERNION":
                self.truth_z_m.append(float(decode_hil_state_quaternion(m)[1].p_WB_W_m[2]))
        return msgs

    def answer(self, t_us: int, *, extra: bytes = b"") -> None:
        """HIL_ACTUATOR_CONTROLS (armed, lockstep) and the arm torques answering ``t_us``.

        The torques go out once the plant's joint state of that frame has arrived, as the
        real controller's do: the plant's arm gate opens a frame for an answer with that
        joint state, so an answer racing ahead of it (e.g. to the frame a reconnecting
        peer is sent again, whose joint state follows the handshake) would be refused.
        """
        msg = encode_hil_actuator_controls(time_usec=t_us, motors=self.hover.motors, armed=True)
        self.sock.sendall(extra + self.encoder.pack(msg))
        if self.link is not None and t_us <= self.torques_until_us:
            self._await_joint_state(t_us)
            self.link.send(TorqueCmd(seq=self._tau_seq, t_us=t_us, tau_arm_nm=self.hover.tau_nm))
            self._tau_seq += 1

    def _await_joint_state(self, t_us: int, timeout_s: float = 5.0) -> bool:
        """Read the arm link up to the joint state stamped ``t_us`` (False: none within the
        timeout, and the torques go out anyway, as before this wait)."""
        deadline = time.monotonic() + timeout_s
        while (msg := self.link.recv(max(0.0, deadline - time.monotonic()))) is not None:
            if msg.t_us >= t_us:
                return True
        return False

    def run(self, *, frames: int, answer_from_us: int = 0, extra=None) -> None:
        """Read and answer ``frames`` HIL_SENSOR frames (bounded by DEADLINE_S)."""
        deadline = time.monotonic() + DEADLINE_S
        target = len(self.sensor_times) + frames
        while len(self.sensor_times) < target:
            assert time.monotonic() < deadline, f"only {len(self.sensor_times)} frames"
            before = len(self.sensor_times)
            self.read()
            for t in self.sensor_times[before:]:
                if t >= answer_from_us:
                    self.answer(t, extra=extra(t) if extra else b"")


def health_values(stderr: str, key: str) -> list[float]:
    """Every ``key=value`` of the health lines in ``stderr``, as floats (units x, s dropped)."""
    out = []
    for line in stderr.splitlines():
        for tok in line.split():
            if tok.startswith(key + "="):
                out.append(float(tok.split("=")[1].rstrip("xs")))
    return out
