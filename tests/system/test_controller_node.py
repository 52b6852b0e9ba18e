"""Tests of the controller process (``amsitl controller``) and of the loop it shares.

The process tests run the real ``amsitl controller`` as a subprocess against a
fake plant written here: a TCP server on 127.0.0.1:4560+N whose frames are
the plant's own (`plant.node.FrameBuilder`) and the plant end of the Zenoh arm
link. Every process is killed by PID in a fixture's finally; every wait is
bounded. The pure tests pin the two wire claims the SITL equivalence rests on.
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

from bridge.hil import (
    ActuatorCommand,
    HilDecoder,
    HilEncoder,
    encode_hil_actuator_controls,
)
from bridge.robot_description import RobotDescription
from bridge.zenoh_link import ArmLink, Role, default_endpoint
from controller.config import ControllerConfig
from controller.loop import ControlLoop, float32_motor_channel
from controller.node import EXIT_NO_PLANT, EXIT_PLANT_GONE
from deploy.scenario import PoseWire
from deploy.sitl import free_instance
from plant.motor import RotorMotors
from plant.node import FrameBuilder, PlantNodeConfig, pose_feed_message
from plant.physics import MeasurementNoise, Plant

REPO = Path(__file__).resolve().parents[2]


# ------------------------------------------------------------------ pure


def test_float32_motor_channel_is_what_the_plant_applies(desc, allocation) -> None:
    # Given rotor forces across the range (and beyond it)
    rng = np.random.default_rng(1)
    forces = rng.uniform(-1.0, 1.1 * desc.max_rotor_force_n, size=(50, 8))
    motors = RotorMotors(desc)
    enc, dec = HilEncoder(component_id=1), HilDecoder()
    for f in forces:
        # When they go through the loop's channel and through the real wire
        u, f_loop = float32_motor_channel(allocation, f)
        data = enc.pack(encode_hil_actuator_controls(time_usec=0, motors=u, armed=True))
        (msg,) = dec.feed(data)
        cmd = dec.decode_actuator_controls(msg)
        assert isinstance(cmd, ActuatorCommand)
        # Then the plant applies exactly the forces the loop told its estimator
        assert np.array_equal(motors.forces_n(cmd.motors, armed=True), f_loop)


def test_the_pose_wire_rounds_only_the_vehicle_pose(desc) -> None:
    rng = np.random.default_rng(2)
    wire = PoseWire(MeasurementNoise())
    for _ in range(20):
        xi = desc.initial_xi() + rng.normal(scale=0.3, size=12)
        xi_w = wire(0, xi)
        np.testing.assert_allclose(xi_w[0:6], xi[0:6], atol=1e-6)  # float32 of ~2 m, of angles
        assert np.array_equal(xi_w[6:12], xi[6:12])  # joints: float64 on Zenoh
        assert xi_w.tobytes() == wire.through_codec(0, xi).tobytes()  # the processes' bits


def test_the_loop_starts_on_its_first_finite_sample(robot) -> None:
    loop = ControlLoop("adaptive", robot=robot, config=ControllerConfig.load())
    assert loop.step(0.0, np.full(12, math.nan)) is None
    assert not loop.started
    xi0 = robot.desc.initial_xi() + 1e-3
    out = loop.step(0.005, xi0)
    assert loop.started and out is not None and out.applied
    # at rest at the sample, under the input balancing gravity there: estimate = sample
    assert np.array_equal(loop.estimator.xi, xi0)
    assert np.array_equal(loop.estimator.xi_dot, np.zeros(12))


@pytest.mark.parametrize(("invalid", "reanchored"), [(19, False), (20, True)])
def test_the_loop_reanchors_at_the_pose_after_a_tenth_of_a_second_without_it(
    robot, invalid, reanchored
) -> None:
    # Given a loop flying (a hover: the estimate settles near rest)
    loop = ControlLoop("adaptive", robot=robot, config=ControllerConfig.load())
    xi0 = robot.desc.initial_xi()
    for k in range(10):
        loop.step(0.005 * k, xi0)
    # When the pose is NaN for `invalid` steps (the joints still measured)
    blind = xi0.copy()
    blind[0:6] = math.nan
    for k in range(10, 10 + invalid):
        loop.step(0.005 * k, blind)
    assert loop.invalid_samples == invalid
    # and comes back 2 cm away (the drift the prediction could not see)
    back = xi0 + np.r_[0.02, 0.0, 0.0, np.zeros(9)]
    predicted_rates = loop.estimator.xi_dot.copy()
    est = loop.estimator
    corrected = est.xi + est.dt_s * predicted_rates  # what update alone would start from
    loop.step(0.005 * (10 + invalid), back)
    assert loop.invalid_samples == 0 and loop.reanchors == int(reanchored)
    if reanchored:
        # Then from 0.1 s on the estimate restarts at the pose, its predicted rates kept:
        # the whole 2 cm are taken at once (to one step of those rates)
        np.testing.assert_allclose(est.xi[0], back[0] + est.dt_s * predicted_rates[0], atol=1e-4)
    else:
        # Shorter gaps are corrected as usual: the estimate moves by a fraction L0 of 2 cm
        assert abs(est.xi[0] - corrected[0]) < 0.5 * 0.02


def test_a_restarted_loop_is_not_a_return_from_an_outage(robot) -> None:
    # Given a loop that lost the pose for 0.15 s and is then restarted (re-armed by the node)
    loop = ControlLoop("adaptive", robot=robot, config=ControllerConfig.load())
    xi0 = robot.desc.initial_xi()
    blind = xi0.copy()
    blind[0:6] = math.nan
    loop.step(0.0, xi0)
    for k in range(1, 31):
        loop.step(0.005 * k, blind)
    loop.started = False
    # When the pose comes back: a fresh start at it, no re-anchor counted
    loop.step(0.16, xi0)
    assert loop.started and loop.reanchors == 0 and loop.invalid_samples == 0


@pytest.mark.parametrize(
    ("law", "path", "value"),
    [
        ("adaptive", ("model_based", "K_pP", 0), 24.0),
        ("adaptive", ("model_based", "clik", "K_p", 0), 18.0),
        ("adaptive", ("adaptive", "beta", ), 2.5),
        ("pid", ("pid", "K_pP", 0), 30.0),
    ],
)  # fmt: skip
def test_a_live_parameter_changes_the_running_law_and_setting_it_back_restores_it(
    robot, law, path, value
) -> None:
    from bridge.params import apply_param
    from controller.node import refresh_law

    config = ControllerConfig.load()
    xi0 = robot.desc.initial_xi()
    xi1 = xi0 + np.r_[0.02, -0.01, 0.03, 0.0, 0.01, 0.0, 0.02, 0.0, 0.0, 0.0, 0.0, 0.0]

    def forces(change: bool, restore: bool) -> np.ndarray:
        loop = ControlLoop(law, robot=robot, config=config)
        loop.step(0.0, xi0)
        loop.step(0.005, xi1)  # some state in the integrators, filters and the estimate
        if change:
            refresh_law(loop.law, apply_param(config, path, value))
        if restore:
            refresh_law(loop.law, apply_param(config, path, float(_value_at(config, path))))
        for k in range(2, 6):
            out = loop.step(0.005 * k, xi1)
        return out.rotor_forces_n

    base = forces(False, False)
    # the new value is used at the next step, and the old one again once restored
    assert not np.array_equal(forces(True, False), base)
    np.testing.assert_array_equal(forces(True, True), base)


def _value_at(config, path):
    obj = config
    for key in path:
        obj = obj[key] if isinstance(key, int) else getattr(obj, key)
    return obj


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
    proc, plant, _ = run("--autostart", "--log", str(log))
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


def test_a_stuck_motor_is_held_at_what_the_plant_produced_for_the_last_answer(desc) -> None:
    # Given a flying controller whose last answer the plant turned into thrusts
    from bridge.hil import HilDecoder
    from bridge.vehicle import CommandRequest
    from bridge.vehicle_state import ArmEvent, Peer
    from controller.node import ControllerNode, ControllerNodeConfig
    from plant.failures import FailureState

    class _Sink:  # the plant's links: what is sent, kept
        def __init__(self) -> None:
            self.data = b""

        def send(self, msg) -> None:
            pass

        def sendall(self, data: bytes) -> None:
            self.data += data

    class _Forwarder:  # FailureForwarder.request: what the node hands over
        def __init__(self) -> None:
            self.forces_n: list = []

        def request(self, request, *, now_s, t_sim_s, forces_n) -> None:
            self.forces_n.append(np.array(forces_n))

    node = ControllerNode(ControllerNodeConfig(vehicle=False, start_gate=False))
    node._link, node._sock, node._seq = _Sink(), _Sink(), 0
    node.failures = forward = _Forwarder()
    node.armed, node.loop.started = True, True
    node._motors = np.random.default_rng(4).uniform(0.3, 0.9, size=8)
    node._answer(5000)
    (msg,) = HilDecoder().feed(node._sock.data)
    command = HilDecoder().decode_actuator_controls(msg)
    plant = FailureState(seed=0)
    produced = plant.rotor_thrusts_n(RotorMotors(desc).forces_n(command.motors, armed=True))
    # When one poll brings a disarm and then the injection of a stuck motor 1 (rotor 0)
    node._apply(ArmEvent(False, forced=True), 0.005)
    node._apply(
        CommandRequest(420, (101.0, 2.0, 1.0, 0.0, 0.0, 0.0, 0.0), Peer(0, 255, 190)), 0.005
    )
    # Then the thrusts handed on are the ones the plant holds a stuck rotor at, bit for bit
    # (the answer's, not the disarmed controller's zeros)
    (forces_n,) = forward.forces_n
    assert np.array_equal(forces_n, produced) and forces_n[0] > 0.0
