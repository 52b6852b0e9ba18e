"""Unit tests of bridge/arm_gate.py: which frame a torque command may answer."""

from __future__ import annotations

import itertools

import pytest

from bridge.arm_gate import GATE_REJECTS, AnswerGate, AnswerPolicy, GateVerdict

U64_MAX = (1 << 64) - 1
FRAME_US = 5000


def _gate(policy: AnswerPolicy, frames: int = 3, **kwargs) -> AnswerGate:
    """A gate that saw frames 0, 5, 10 ... ms go out."""
    gate = AnswerGate(policy, **kwargs)
    for k in range(frames):
        gate.frame_sent(FRAME_US * k)
    return gate


def test_before_any_frame_every_answer_is_from_the_future() -> None:
    for policy in AnswerPolicy:
        gate = AnswerGate(policy)
        assert gate.check(0) is GateVerdict.FUTURE
        assert gate.check(U64_MAX) is GateVerdict.FUTURE


@pytest.mark.parametrize(
    ("t_us", "verdict"),
    [
        (U64_MAX, GateVerdict.FUTURE),  # the stamp that once won for the rest of the run
        (15_000, GateVerdict.FUTURE),  # the next frame, not sent yet
        (10_001, GateVerdict.FUTURE),
        (10_000, GateVerdict.ADMIT),  # the frame being answered
        (9_999, GateVerdict.LATE),
        (5_000, GateVerdict.LATE),  # sent, but no longer the one being answered
        (0, GateVerdict.LATE),
    ],
)
def test_exact_admits_only_the_frame_being_answered(t_us: int, verdict: GateVerdict) -> None:
    assert _gate(AnswerPolicy.EXACT).check(t_us) is verdict


def test_exact_admits_it_once_and_a_resent_frame_asks_again() -> None:
    gate = _gate(AnswerPolicy.EXACT)
    assert gate.check(10_000) is GateVerdict.ADMIT
    assert gate.check(10_000) is GateVerdict.ADMIT  # check changes nothing
    gate.commit(10_000)
    assert gate.check(10_000) is GateVerdict.REPEAT
    gate.frame_sent(10_000)  # the same frame sent again (a reconnecting peer)
    assert gate.check(10_000) is GateVerdict.ADMIT
    gate.frame_sent(15_000)
    assert gate.check(15_000) is GateVerdict.ADMIT and gate.check(10_000) is GateVerdict.LATE


@pytest.mark.parametrize(
    ("t_us", "verdict"),
    [
        (U64_MAX, GateVerdict.FUTURE),
        (10_001, GateVerdict.FUTURE),
        (10_000, GateVerdict.ADMIT),
        (5_000, GateVerdict.ADMIT),  # a recent frame, newer than the last answered (0)
        (0, GateVerdict.REPEAT),
        (2_500, GateVerdict.UNKNOWN_FRAME),  # between frames: no frame has that time
    ],
)
def test_latest_admits_a_sent_frame_newer_than_the_last_answer(
    t_us: int, verdict: GateVerdict
) -> None:
    gate = _gate(AnswerPolicy.LATEST)
    gate.commit(0)
    assert gate.check(t_us) is verdict


def test_latest_refuses_what_is_older_than_the_applied_answer_or_the_window() -> None:
    gate = _gate(AnswerPolicy.LATEST, frames=10, window=4)  # frames 0..45 ms, keeps 30..45
    assert gate.check(25_000) is GateVerdict.UNKNOWN_FRAME  # fell out of the window
    assert gate.check(30_000) is GateVerdict.ADMIT
    gate.commit(40_000)
    assert gate.check(30_000) is GateVerdict.LATE
    assert gate.check(40_000) is GateVerdict.REPEAT
    assert gate.check(45_000) is GateVerdict.ADMIT


def test_exhaustively_on_a_small_grid_exact_admits_exactly_one_time() -> None:
    # Every frame count 1..4 and every stamp on a 2.5 ms grid: exactly the last frame
    for frames, t_us in itertools.product(range(1, 5), range(0, 25_000, 2_500)):
        gate = _gate(AnswerPolicy.EXACT, frames=frames)
        admitted = gate.check(t_us) is GateVerdict.ADMIT
        assert admitted == (t_us == FRAME_US * (frames - 1)), (frames, t_us)


def test_reject_names_and_bad_window() -> None:
    assert GATE_REJECTS == ("future", "late", "repeat", "unknown_frame")
    with pytest.raises(ValueError, match="window"):
        AnswerGate(AnswerPolicy.LATEST, window=0)
    with pytest.raises(ValueError):
        AnswerGate("sometimes")  # type: ignore[arg-type]
