"""The control loop both runners execute, and the controller node's answer, without processes.

The two wire claims the SITL equivalence rests on (the loop's float32 motor channel is
what the plant applies; the pose wire rounds only the vehicle pose), the loop's start,
re-anchoring and restart on the pose feed, and the thrusts the node
hands on when a motor is stuck (`controller.loop`, `controller.node`).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridge.hil import ActuatorCommand, encode_hil_actuator_controls
from bridge.mavlink_stream import HilDecoder, HilEncoder
from controller.gains_file import load_gains
from controller.loop import ControlLoop, float32_motor_channel
from deploy.scenario import PoseWire, case_study_helix
from plant.motor import RotorMotors
from plant.physics import MeasurementNoise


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
    loop = ControlLoop(
        "adaptive", robot=robot, config=load_gains(), trajectory=case_study_helix(robot)
    )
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
    loop = ControlLoop(
        "adaptive", robot=robot, config=load_gains(), trajectory=case_study_helix(robot)
    )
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
    loop = ControlLoop(
        "adaptive", robot=robot, config=load_gains(), trajectory=case_study_helix(robot)
    )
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


def test_a_stuck_motor_is_held_at_what_the_plant_produced_for_the_last_answer(desc) -> None:
    # Given a flying controller whose last answer the plant turned into thrusts
    from bridge.mavlink_stream import HilDecoder
    from bridge.vehicle_state import ArmEvent, CommandRequest, Peer
    from controller.node import ControllerNode
    from controller.node_config import ControllerNodeConfig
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
