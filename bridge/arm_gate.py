"""Which frame a torque command may answer: the plant's gate on ``time_usec`` (pure).

A ``torque_cmd`` says which joint_state frame it answers (``time_usec``). The
plant applies it only if that is a frame it has sent, and one still waiting
for an answer; everything else is refused by reason (README, "Arm messages
over Zenoh"). Without this, one command stamped 2^64 - 1 "answered" every
later frame: the watchdog saw a fresh command forever and the lockstep stopped
waiting for the arm.

Two policies, chosen by the plant from its lockstep settings:

``exact`` (strict lockstep waiting for the arm torques)
    Only the frame being answered, the last one sent, and only once: a
    second answer to it (a replay, another publisher) is a ``repeat``.
``latest`` (px4 mode, or strict with ``--no-arm-lockstep``)
    Any of the last ``window`` frames sent that is newer than the frame the
    last admitted command answered; not newer than the latest frame sent.

No clock and no I/O: :meth:`AnswerGate.frame_sent` is called as each frame
goes out, :meth:`AnswerGate.check` judges a command's ``time_usec`` without
changing anything, and :meth:`AnswerGate.commit` records one admitted; the
caller runs its other checks (the sequence number) in between, so a command
refused for another reason takes nothing from the legitimate one.
"""

from __future__ import annotations

import collections
import enum


class AnswerPolicy(enum.StrEnum):
    """Which frames a torque command may answer (see the module notes)."""

    EXACT = "exact"
    LATEST = "latest"


class GateVerdict(enum.StrEnum):
    """The gate's judgement of a command's ``time_usec``; every one but ADMIT refuses it."""

    ADMIT = "admit"
    FUTURE = "future"  # newer than the latest frame sent (or none sent yet)
    LATE = "late"  # older than the frame being answered / than the last admitted answer
    REPEAT = "repeat"  # the frame was answered already
    UNKNOWN_FRAME = "unknown_frame"  # latest: not a frame time sent (in the window)


#: The refusing verdicts, as counted by the link.
GATE_REJECTS: tuple[str, ...] = tuple(v.value for v in GateVerdict if v is not GateVerdict.ADMIT)


class AnswerGate:
    """The frames a torque command may answer, fed with the frames sent.

    Parameters
    ----------
    policy : AnswerPolicy
        ``exact`` or ``latest``.
    window : int
        ``latest``: how many of the last frames sent may still be answered
        (older ones are ``unknown_frame``; the arm watchdog sees them stale
        anyway). At 200 Hz the default is 0.32 s.
    """

    def __init__(self, policy: AnswerPolicy = AnswerPolicy.EXACT, *, window: int = 64) -> None:
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self.policy = AnswerPolicy(policy)
        self._exact = self.policy is AnswerPolicy.EXACT
        self._recent: collections.deque[int] = collections.deque(maxlen=window)
        self._recent_set: set[int] = set()
        self.frame_t_us = -1  # the latest frame sent [us]; -1 = none
        self.answered_t_us = -1  # the frame the last admitted command answered [us]

    def frame_sent(self, t_us: int) -> None:
        """The frame of time ``t_us`` [us] went out; sending it again asks again."""
        if t_us != self.frame_t_us:
            if len(self._recent) == self._recent.maxlen:
                self._recent_set.discard(self._recent[0])
            self._recent.append(t_us)
            self._recent_set.add(t_us)
        self.frame_t_us = t_us
        if self._exact:
            self.answered_t_us = -1  # a (re)sent frame waits for its answer

    def check(self, t_us: int) -> GateVerdict:
        """May a command answering frame ``t_us`` [us] be applied? Changes nothing."""
        if t_us > self.frame_t_us:
            return GateVerdict.FUTURE
        if self._exact:
            if t_us < self.frame_t_us:
                return GateVerdict.LATE
            return GateVerdict.REPEAT if t_us == self.answered_t_us else GateVerdict.ADMIT
        if t_us == self.answered_t_us:
            return GateVerdict.REPEAT
        if t_us < self.answered_t_us:
            return GateVerdict.LATE
        return GateVerdict.ADMIT if t_us in self._recent_set else GateVerdict.UNKNOWN_FRAME

    def commit(self, t_us: int) -> None:
        """A command answering frame ``t_us`` (checked ADMIT) was accepted."""
        self.answered_t_us = t_us
