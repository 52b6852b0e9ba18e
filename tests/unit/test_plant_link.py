"""The controller's joint-state matching (`controller.plant_link.PlantLink._joint_state`):
a frame gets its own state, later frames' states wait for theirs, and a peer stamping
states with future frames cannot make the controller hold more than a bounded few."""

from __future__ import annotations

from collections import deque
from types import SimpleNamespace

import numpy as np

from bridge.arm_messages import JointState
from controller.plant_link import MAX_PENDING_JOINT_STATES, PlantLink


class _Link:
    """The arm link's receive side: the queued messages, then timeouts."""

    def __init__(self, messages) -> None:
        self.inbox = deque(messages)

    def recv(self, timeout_s: float = 0.0):
        return self.inbox.popleft() if self.inbox else None


def _state(t_us: int, seq: int = 0) -> JointState:
    return JointState(seq=seq, t_us=t_us, q_rad=np.zeros(6), dq_rad_s=np.zeros(6))


def _node(messages) -> PlantLink:
    node = PlantLink()
    node.config = SimpleNamespace(joint_state_timeout_s=0.0)
    node._pending = {}
    node._link = _Link(messages)
    return node


def test_each_frame_gets_its_own_state_and_older_ones_are_dropped():
    node = _node([_state(5_000), _state(10_000), _state(15_000)])
    assert node._joint_state(10_000).t_us == 10_000  # frame 5 000's state: already answered
    assert node._joint_state(12_500) is None  # frame 15 000's came instead: kept for it
    assert node._joint_state(15_000).t_us == 15_000
    assert node._pending == {}


def test_states_stamped_with_future_frames_are_bounded_and_pruned():
    # A forged stream: one state per call, each for a frame far ahead of the real one
    node = _node([_state(10**12 + k) for k in range(3 * MAX_PENDING_JOINT_STATES)])
    for k in range(3 * MAX_PENDING_JOINT_STATES):
        assert node._joint_state(5_000 * k) is None
    assert len(node._pending) == MAX_PENDING_JOINT_STATES
    # The real frames catch up: the forged states kept are the earliest, used at their frame
    assert node._joint_state(10**12).t_us == 10**12
    assert len(node._pending) == MAX_PENDING_JOINT_STATES - 1
    assert node._joint_state(10**12 + MAX_PENDING_JOINT_STATES) is None  # it was never kept
    assert node._pending == {}  # every kept one is now a passed frame's
