"""Tests of the controller process (``amsitl controller``).

The real ``amsitl controller`` runs as a subprocess against a fake plant written
here: a TCP server on 127.0.0.1:4560+N whose frames are the plant's own
(`plant.node.FrameBuilder`) and the plant end of the Zenoh arm link. Every process
is killed by PID in a fixture's finally; every wait is bounded. The loop it shares
with the in-process runner is tested without processes in `tests/unit/test_control_loop.py`.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from bridge.mavlink_stream import HilDecoder, HilEncoder
from bridge.pose_feed import pose_feed_message
from bridge.robot_description import RobotDescription
from bridge.zenoh_link import ArmLink, Role, default_endpoint
from controller.plant_link import EXIT_NO_PLANT, EXIT_PLANT_GONE
from deploy.sitl import free_instance
from plant.frame_builder import FrameBuilder
from plant.node import PlantNodeConfig
from plant.physics import Plant

REPO = Path(__file__).resolve().parents[2]


def test_the_shared_loop_imports_no_protocol_library() -> None:
    # The core both runners share stays a pure library (STYLE.md, "Boundaries you can check").
    code = (
        "import sys, controller.loop\n"
        "bad = [m for m in ('pymavlink', 'zenoh', 'rerun', 'mujoco', 'socket') if m in sys.modules]\n"
        "print(', '.join(bad), file=sys.stderr)\n"
        "sys.exit(1 if bad else 0)"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, timeout=60)
    assert done.returncode == 0, done.stderr.decode()


# ------------------------------------------------------------- fake plant


class FakePlant:
    """The plant's side of the link, driven by the test: frames out, answers in."""

    def __init__(self, instance: int) -> None:
        self.instance = instance
        self.server = socket.create_server(("127.0.0.1", 4560 + instance))
        self.link = ArmLink.open(
            instance=instance, role=Role.PLANT, listen=[default_endpoint(instance)]
        )
        self.frames = FrameBuilder(
            Plant(RobotDescription.load()), PlantNodeConfig(instance=instance)
        )
        self.decoder = HilDecoder()
        self.conn: socket.socket | None = None
        self.others: list = []  # what else the controller sent (e.g. COMMAND_LONG)

    def accept(self, timeout_s: float = 20.0) -> None:
        self.server.settimeout(timeout_s)
        self.conn, _ = self.server.accept()
        self.conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        assert self.link.wait_ready(10.0), "the controller never subscribed to joint_state"

    def send_frame(self, k: int, *, pose: bytes | None = None) -> int:
        """Frame k (its pose replaced by ``pose`` bytes if given); its time [us]."""
        pose_bytes, joint_state = self.frames.pose(k)
        self.link.send(joint_state)
        self.conn.sendall((pose if pose is not None else pose_bytes) + self.frames.sensors(k))
        return joint_state.t_us

    def answer(self, t_us: int, timeout_s: float = 10.0):
        """The (actuator message, torque command) answering frame ``t_us``."""
        deadline = time.monotonic() + timeout_s
        act = None
        while act is None:
            assert time.monotonic() < deadline, "no HIL_ACTUATOR_CONTROLS"
            self.conn.settimeout(max(0.01, deadline - time.monotonic()))
            data = self.conn.recv(65536)
            assert data, "the controller closed the link"
            for msg in self.decoder.feed(data):
                if msg.get_type() == "HIL_ACTUATOR_CONTROLS":
                    act = msg
                else:
                    self.others.append(msg)
        tau = self.link.recv(max(0.0, deadline - time.monotonic()))
        assert tau is not None, "no torque_cmd"
        assert act.time_usec == t_us and tau.t_us == t_us
        return self.decoder.decode_actuator_controls(act), tau

    def close(self) -> None:
        if self.conn is not None:
            self.conn.close()
        self.server.close()
        self.link.close()


@pytest.fixture
def run() -> Iterator:
    """Start ``amsitl controller`` and fake plants; all stopped in the finally."""
    procs: list[subprocess.Popen] = []
    plants: list[FakePlant] = []

    def start(*args: str, plant: bool = True) -> tuple[subprocess.Popen, FakePlant | None, int]:
        n = free_instance()
        fake = FakePlant(n) if plant else None
        if fake is not None:
            plants.append(fake)
        proc = subprocess.Popen(
            [sys.executable, "-m", "deploy.cli", "controller", "--instance", str(n), *args],
            cwd=REPO,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        procs.append(proc)
        return proc, fake, n

    try:
        yield start
    finally:
        for p in procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(p.pid, signal.SIGKILL)
            p.wait(5.0)
        for f in plants:
            f.close()


# --------------------------------------------------------------- process


def test_controller_flies_frames_skips_bad_poses_and_reports_a_dead_plant(run, tmp_path) -> None:
    # Given a controller armed at start, logging, connected to the fake plant
    log = tmp_path / "controller.npz"
    # (a 10 s joint-state wait: the first sample on a fresh Zenoh session can take over the
    # default 1 s on a loaded machine, and the loop then starts a frame late, unarmed)
    proc, plant, _ = run("--autostart", "--log", str(log), "--joint-timeout", "10")
    plant.accept()
    # When 20 frames are sent
    for k in range(20):
        t_us = plant.send_frame(k)
        cmd, tau = plant.answer(t_us)
        # Then each is answered, armed, in lockstep, near hover, torques stamped with it
        assert cmd.armed and cmd.lockstep and cmd.time_usec == t_us
        assert np.all((cmd.motors > 0.5) & (cmd.motors < 0.9)), cmd.motors
        assert tau.seq == k and np.all(np.isfinite(tau.tau_arm_nm))
    # When a NaN pose and a pose in an unsupported frame arrive
    enc = HilEncoder()
    xi_nan = np.full(12, math.nan)
    bad = [
        enc.pack(pose_feed_message(20 * 5000, xi_nan, None)),
        enc.pack(
            mavlink.MAVLink_odometry_message(
                21 * 5000,
                mavlink.MAV_FRAME_BODY_FRD,
                mavlink.MAV_FRAME_BODY_FRD,
                0,
                0,
                0,
                [1, 0, 0, 0],
                0,
                0,
                0,
                0,
                0,
                0,
                [math.nan] * 21,
                [math.nan] * 21,
                0,
                0,
                100,
            )
        ),
    ]
    for k, pose in zip((20, 21), bad, strict=True):
        t_us = plant.send_frame(k, pose=pose)
        # Then they are still answered (the sample is skipped, the estimate predicted)
        cmd, _ = plant.answer(t_us)
        assert cmd.armed and np.all(np.isfinite(cmd.motors))
    t_us = plant.send_frame(22)
    plant.answer(t_us)
    # When the plant closes the link mid-run
    plant.conn.close()
    plant.conn = None
    # Then the controller exits non-zero at once, saying so
    code = proc.wait(timeout=5.0)
    err = proc.stderr.read().decode()
    assert code == EXIT_PLANT_GONE, err
    assert "the plant closed the connection at sim t=0.110 s" in err
    counters = json.loads(str(np.load(log)["counters"]))
    assert counters["invalid_pose"] == 2 and counters["answers"] == 23
    assert counters["missing_joint_state"] == 0


def test_a_plant_that_stalls_is_reported_within_the_frame_timeout(run) -> None:
    # Given a flying controller with its default frame timeout (1 s, the plant's lockstep one)
    proc, plant, _ = run("--autostart")
    plant.accept()
    for k in range(5):
        plant.answer(plant.send_frame(k))
    # When the plant goes silent with the link open (a stalled process)
    t_stall = time.monotonic()
    # Then the controller gives up after the timeout, saying so
    code = proc.wait(timeout=10.0)
    detect_s = time.monotonic() - t_stall
    err = proc.stderr.read().decode()
    assert code == EXIT_PLANT_GONE, err
    assert "no data from the plant for 1.0 s at sim t=0.020 s" in err
    assert 0.9 <= detect_s < 3.0, detect_s  # the timeout (from its last byte), a slice, exit


def test_a_disarmed_controller_answers_with_motors_off(run) -> None:
    _proc, plant, _ = run("--no-start-gate")
    plant.accept()
    for k in range(3):
        cmd, tau = plant.answer(plant.send_frame(k))
        assert not cmd.armed and np.all(cmd.motors == 0.0)
        assert np.all(tau.tau_arm_nm == 0.0)


def test_the_start_gate_holds_frame_0_until_armed_and_told_to_fly(run) -> None:
    # Given a controller (gate on, the default) with its GCS link on a port we listen on
    from pymavlink import mavutil

    from tests.support.ports import free_udp_ports
    from tests.support.vehicle_rig import gcs_recv

    (port,) = free_udp_ports(1, start=random.randrange(20000, 32000))
    gcs = mavutil.mavlink_connection(
        f"udpin:127.0.0.1:{port}", source_system=255, source_component=190, dialect="common"
    )
    try:
        _proc, plant, _ = run("--gcs-link", f"udpout:127.0.0.1:{port}")
        plant.accept()
        t0 = plant.send_frame(0)
        # When frame 0 arrives, it is not answered: the plant's world waits at t = 0
        with pytest.raises(TimeoutError):
            plant.answer(t0, timeout_s=0.5)
        # and the vehicle reports the state of that frame: arming is accepted
        assert gcs.wait_heartbeat(timeout=10.0) is not None  # (we answer its sender)
        gcs.mav.command_long_send(
            1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
        )
        ack = gcs_recv(gcs, "COMMAND_ACK", lambda m: m.command == 400)
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED
        with pytest.raises(TimeoutError):  # armed alone does not fly
            plant.answer(t0, timeout_s=0.3)
        # When it is told to hold (AUTO.LOITER)
        gcs.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 129, 4, 3, 0, 0, 0, 0)
        # Then frame 0 is answered, armed, and the next frames follow
        cmd, _ = plant.answer(t0)
        assert cmd.armed and np.all((cmd.motors > 0.5) & (cmd.motors < 0.9)), cmd.motors
        cmd, _ = plant.answer(plant.send_frame(1))
        assert cmd.armed
    finally:
        gcs.close()


def test_sys_failure_en_gates_injection_at_run_time(run) -> None:
    # Given a flying controller (autostart) with its GCS link on a port we listen on
    from pymavlink import mavutil

    from tests.support.ports import free_udp_ports
    from tests.support.vehicle_rig import gcs_recv

    (port,) = free_udp_ports(1, start=random.randrange(20000, 32000))
    gcs = mavutil.mavlink_connection(
        f"udpin:127.0.0.1:{port}", source_system=255, source_component=190, dialect="common"
    )
    try:
        _proc, plant, _ = run("--autostart", "--gcs-link", f"udpout:127.0.0.1:{port}")
        plant.accept()
        k = 0
        plant.answer(plant.send_frame(k))
        assert gcs.wait_heartbeat(timeout=10.0) is not None

        def set_param(value: float) -> None:
            gcs.mav.param_set_send(1, 1, b"SYS_FAILURE_EN", value, 9)
            echo = gcs_recv(gcs, "PARAM_VALUE", lambda m: m.param_id == "SYS_FAILURE_EN")
            assert echo.param_value == value

        def inject() -> tuple[int | None, list]:
            """Motor 3 OFF, frames flowing until an ACK or a forwarded command (5 s at most)."""
            nonlocal k
            gcs.mav.command_long_send(1, 1, 420, 0, 101, 1, 3, 0, 0, 0, 0)
            plant.others.clear()
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:  # the controller forwards before it answers
                k += 1
                plant.answer(plant.send_frame(k))
                m = gcs.recv_match(type="COMMAND_ACK", blocking=False)
                if m is not None and m.command == 420:
                    return int(m.result), list(plant.others)
                if any(m.get_type() == "COMMAND_LONG" for m in plant.others):
                    return None, list(plant.others)
            return None, list(plant.others)

        # When a failure is injected with nothing enabling it (PX4's default SYS_FAILURE_EN 0)
        result, got = inject()
        # Then it is DENIED and never reaches the plant
        assert result == mavlink.MAV_RESULT_DENIED
        assert not [m for m in got if m.get_type() == "COMMAND_LONG"]
        # When SYS_FAILURE_EN is set to 1, the same injection is forwarded to the plant
        set_param(1.0)
        result, got = inject()
        forwarded = [m for m in got if m.get_type() == "COMMAND_LONG" and m.command == 420]
        assert result is None and len(forwarded) == 1  # (its ACK would come from the plant)
        assert (forwarded[0].param1, forwarded[0].param2, forwarded[0].param3) == (101, 1, 3)
        # (the fake plant never answers: after 1 s the requester gets FAILED; frames flow)
        late, deadline = None, time.monotonic() + 5.0
        while late is None and time.monotonic() < deadline:
            k += 1
            plant.answer(plant.send_frame(k))
            m = gcs.recv_match(type="COMMAND_ACK", blocking=False)
            late = m if m is not None and m.command == 420 else None
        assert late is not None and late.result == mavlink.MAV_RESULT_FAILED
        # When it is set back to 0, injections are DENIED again
        set_param(0.0)
        result, got = inject()
        assert result == mavlink.MAV_RESULT_DENIED
        assert not [m for m in got if m.get_type() == "COMMAND_LONG"]
    finally:
        gcs.close()


def test_no_plant_is_a_clear_error(run) -> None:
    t0 = time.monotonic()
    proc, _, n = run("--autostart", "--connect-timeout", "1", plant=False)
    code = proc.wait(timeout=20.0)
    err = proc.stderr.read().decode()
    assert code == EXIT_NO_PLANT, err
    assert f"no plant on 127.0.0.1:{4560 + n} within 1.0 s" in err
    assert time.monotonic() - t0 < 15.0
