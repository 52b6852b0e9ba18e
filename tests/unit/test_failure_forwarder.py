"""The controller's failure forwarder alone (`controller.autopilot.failures`), no processes.

MAV_CMD_INJECT_FAILURE (420) from a client is forwarded to the plant on the HIL link
before the frame's answer, and the plant's COMMAND_ACK relayed: DENIED when injection
is disabled, FAILED after the ACK timeout, retries not forwarded twice, late ACKs
reported; the motor failures and held thrusts it tells the allocation about. The
same path through real processes is `tests/system/test_failure_injection.py`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from bridge.plant_commands import plant_command
from controller.autopilot.failures import (
    ACK_TIMEOUT_S,
    FailureForwarder,
    motor_failures_after,
)
from tests.support.failure_codes import MOTOR, OFF, OK, STUCK, VIO

NO_THRUST = (0.0,) * 8  # the rotor thrusts of a disarmed answer


@dataclass
class _Wire:
    sent: list = field(default_factory=list)
    answers: list = field(default_factory=list)
    notes: list = field(default_factory=list)
    applied: list = field(default_factory=list)

    def forwarder(self, *, enabled: bool = True) -> FailureForwarder:
        return FailureForwarder(
            enabled=enabled,
            send=self.sent.append,
            answer=lambda req, result: self.answers.append((req, result)),
            notify=lambda text, _sev: self.notes.append(text),
            say=lambda _text: None,
            applied=lambda params, forces_n: self.applied.append((params, forces_n)),
        )


def _req(p1: float = 101.0, p2: float = 1.0, p3: float = 1.0, link: int = 0):
    from bridge.vehicle_state import CommandRequest, Peer

    return CommandRequest(420, (p1, p2, p3, 9.0, 9.0, 9.0, 9.0), Peer(link, 255, 190))


def _plant_ack(result: int) -> mavlink.MAVLink_command_ack_message:
    from bridge.mavlink_stream import HilDecoder, HilEncoder

    data = HilEncoder(component_id=200).pack(
        mavlink.MAVLink_command_ack_message(420, result, 0, 0, 1, 1)
    )
    (msg,) = HilDecoder().feed(data)
    return msg


def test_forwarded_command_copies_params_1_to_3_and_zeroes_the_rest() -> None:
    wire = _Wire()
    fwd = wire.forwarder()
    fwd.request(_req(101.0, 2.0, 3.0), now_s=0.0, t_sim_s=1.0, forces_n=NO_THRUST)
    (cmd,) = wire.sent
    assert (cmd.target_system, cmd.target_component, cmd.command) == (1, 200, 420)
    assert (cmd.param1, cmd.param2, cmd.param3) == (101.0, 2.0, 3.0)
    assert (cmd.param4, cmd.param5, cmd.param6, cmd.param7, cmd.confirmation) == (0, 0, 0, 0, 0)
    assert plant_command((6.0, 1.0, 0.0)).param1 == 6.0
    # and the plant's answer goes to the requester, with a STATUSTEXT
    assert fwd.on_ack(_plant_ack(mavlink.MAV_RESULT_UNSUPPORTED))
    assert wire.answers == [(_req(101.0, 2.0, 3.0), mavlink.MAV_RESULT_UNSUPPORTED)]
    assert wire.notes == ["failure injection unit 101 type 2 instance 3: UNSUPPORTED"]


def test_disabled_injection_is_denied_with_a_reason_and_never_forwarded() -> None:
    wire = _Wire()
    wire.forwarder(enabled=False).request(_req(), now_s=0.0, t_sim_s=0.0, forces_n=NO_THRUST)
    assert wire.sent == [] and wire.answers == [(_req(), mavlink.MAV_RESULT_DENIED)]
    assert "disabled" in wire.notes[0]


def test_no_ack_within_the_timeout_is_failed_and_the_late_ack_is_not_misrouted() -> None:
    wire = _Wire()
    fwd = wire.forwarder()
    fwd.request(_req(p3=1.0), now_s=10.0, t_sim_s=0.0, forces_n=NO_THRUST)
    fwd.poll(10.0 + ACK_TIMEOUT_S - 0.01)
    assert wire.answers == []  # not yet
    fwd.poll(10.0 + ACK_TIMEOUT_S)
    assert wire.answers == [(_req(p3=1.0), mavlink.MAV_RESULT_FAILED)]
    assert fwd.counters.failure_timeouts == 1 and fwd.waiting == 0
    # a second request; the first one's late ACK arrives first and is only consumed
    fwd.request(_req(p3=2.0), now_s=12.0, t_sim_s=0.0, forces_n=NO_THRUST)
    assert fwd.on_ack(_plant_ack(mavlink.MAV_RESULT_ACCEPTED))
    assert len(wire.answers) == 1
    assert fwd.on_ack(_plant_ack(mavlink.MAV_RESULT_DENIED))
    assert wire.answers[-1] == (_req(p3=2.0), mavlink.MAV_RESULT_DENIED)
    # an ACK nobody waits for, or from someone else, is not ours
    assert not fwd.on_ack(_plant_ack(mavlink.MAV_RESULT_ACCEPTED))


def test_a_retry_in_flight_is_not_forwarded_twice() -> None:
    wire = _Wire()
    fwd = wire.forwarder()
    fwd.request(_req(), now_s=0.0, t_sim_s=0.0, forces_n=NO_THRUST)
    fwd.request(_req(), now_s=0.5, t_sim_s=0.0, forces_n=NO_THRUST)  # MAVSDK resends after 0.5 s
    fwd.request(_req(link=1), now_s=0.5, t_sim_s=0.0, forces_n=NO_THRUST)  # another client: its own
    assert len(wire.sent) == 2 and fwd.waiting == 2


def test_accepted_injections_on_time_or_late_are_reported_as_applied() -> None:
    wire = _Wire()
    fwd = wire.forwarder()
    held = tuple(float(i) for i in range(8))
    fwd.request(_req(101.0, 1.0, 1.0), now_s=0.0, t_sim_s=0.0, forces_n=held)
    fwd.on_ack(_plant_ack(mavlink.MAV_RESULT_ACCEPTED))
    fwd.request(_req(101.0, 1.0, 2.0), now_s=0.0, t_sim_s=0.0, forces_n=NO_THRUST)
    fwd.on_ack(_plant_ack(mavlink.MAV_RESULT_DENIED))  # refused: nothing applied
    fwd.request(_req(101.0, 1.0, 3.0), now_s=0.0, t_sim_s=0.0, forces_n=NO_THRUST)
    fwd.poll(ACK_TIMEOUT_S)  # FAILED to the requester...
    fwd.on_ack(_plant_ack(mavlink.MAV_RESULT_ACCEPTED))  # ...but the plant did apply it
    # (each with the rotor forces given when it was forwarded: what a STUCK keeps)
    assert wire.applied == [((101.0, 1.0, 1.0), held), ((101.0, 1.0, 3.0), NO_THRUST)]


def test_motor_failures_follow_off_stuck_and_ok_of_the_motor_unit_only() -> None:
    # the thrusts of the last answer, as the plant produced them (rotor 0 off: 0 N)
    produced = [0.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]
    off = motor_failures_after({}, (MOTOR, OFF, 1), produced)
    assert off == {0: 0.0}  # off: held at 0 N
    assert motor_failures_after(off, (MOTOR, OFF, 6), produced) == {0: 0.0, 5: 0.0}
    # stuck: held at the thrust it produced over the last frame (what the plant's STUCK keeps)
    assert motor_failures_after(off, (MOTOR, STUCK, 2), produced) == {0: 0.0, 1: 2.0}
    assert motor_failures_after(off, (MOTOR, STUCK, 1), produced) == {0: 0.0}  # off stays at 0
    assert motor_failures_after(off, (VIO, OFF, 0), produced) == {0: 0.0}
    assert motor_failures_after({0: 0.0, 5: 6.0}, (MOTOR, OK, 1), produced) == {5: 6.0}
    assert motor_failures_after({}, (MOTOR, OFF, 0), produced) == dict.fromkeys(range(8), 0.0)
    assert motor_failures_after({0: 0.0, 5: 6.0}, (MOTOR, OK, 0), produced) == {}


@pytest.mark.parametrize(
    "sequence",
    [
        [(OFF, 1), (STUCK, 1)],
        [(STUCK, 1), (OK, 1), (STUCK, 1)],
        [(STUCK, 0)],
        [(STUCK, 1), (OFF, 1)],
    ],
)
def test_the_controllers_held_thrusts_are_the_plants(sequence) -> None:
    # Given the plant's failure model and the controller's bookkeeping of the same injections,
    # each applied between two frames (the controller's view: the thrusts of its last answer)
    from plant.failures import FailureState

    plant = FailureState(seed=0)
    held: dict[int, float] = {}
    rng = np.random.default_rng(3)
    for kind, instance in sequence:
        commanded = rng.uniform(1.0, 12.0, size=8)
        produced = plant.rotor_thrusts_n(commanded)  # a frame flown
        assert plant.inject(MOTOR, kind, instance).result.name == "ACCEPTED"
        held = motor_failures_after(held, (MOTOR, kind, instance), produced.tolist())
    # Then the controller holds each failed rotor where the plant does, bit for bit
    flown = plant.rotor_thrusts_n(rng.uniform(1.0, 12.0, size=8))
    assert held, sequence
    assert {i: flown[i] for i in held} == held
