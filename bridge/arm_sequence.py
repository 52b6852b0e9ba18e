"""Sequence numbers of an arm message stream (`bridge.arm_messages`): in order, lost, stale.

Pure (no clock, no I/O): the receiving end (`bridge.arm_inbox`) classifies each
message's u32 ``seq`` and drops duplicates, old messages and forged jumps.
"""

from __future__ import annotations

import enum

from bridge.arm_messages import SEQ_MODULO


class SeqVerdict(enum.StrEnum):
    """Classification of an incoming sequence number by :class:`SequenceTracker`."""

    FIRST = "first"  # the first message seen: accepted
    IN_ORDER = "in_order"  # last + 1: accepted
    GAP = "gap"  # ahead by at most max_gap + 1: accepted, the skipped ones counted as lost
    JUMP = "seq_jump"  # ahead by more than that: rejected (not a loss a link makes)
    DUPLICATE = "duplicate"  # equal to the last accepted: rejected
    OUT_OF_ORDER = "out_of_order"  # older than the last accepted: rejected
    RESYNC = "resync"  # any reject, after too many rejects in a row: the sender restarted

    @property
    def accepted(self) -> bool:
        """True when the message should be used."""
        return self not in _REJECTED_VERDICTS


_REJECTED_VERDICTS = frozenset((SeqVerdict.JUMP, SeqVerdict.DUPLICATE, SeqVerdict.OUT_OF_ORDER))


class SequenceTracker:
    """Classify the sequence numbers of one stream (pure: no clock, no I/O).

    Numbers are compared modulo 2**32 (serial-number arithmetic, RFC 1982), so
    the u32 wrap is an in-order step: ``d = (seq - last) mod 2**32`` is 0 for a
    duplicate, in [1, 2**31) for a message ahead (``d - 1`` lost) and in
    [2**31, 2**32) for an older one.

    Parameters
    ----------
    resync_after : int
        A restarted sender begins again at a low number, which would read as
        "older" forever. After this many rejected messages in a row the next
        rejected one is accepted instead, as a restart
        (:attr:`SeqVerdict.RESYNC`). At 1 kHz the default loses 10 ms after a
        restart.
    max_gap : int, optional
        Most messages a gap may skip; a message further ahead is a
        :attr:`SeqVerdict.JUMP`, rejected without moving the stream, so that
        one forged number cannot make the sender's next ones look old. None =
        any gap below 2**31 (RFC 1982).
    """

    def __init__(self, *, resync_after: int = 10, max_gap: int | None = None) -> None:
        if resync_after < 1:
            raise ValueError(f"resync_after must be >= 1, got {resync_after}")
        if max_gap is not None and not 0 <= max_gap < SEQ_MODULO // 2 - 1:
            raise ValueError(f"max_gap must be in [0, 2**31 - 1), got {max_gap}")
        self.resync_after = resync_after
        self._ahead_limit = SEQ_MODULO // 2 if max_gap is None else max_gap + 2
        self.reset()

    def reset(self) -> None:
        """Forget the stream: the next number is FIRST and all counters are 0."""
        self.last: int | None = None
        self.accepted = 0
        self.duplicates = 0
        self.out_of_order = 0
        self.jumps = 0
        self.gaps = 0  # GAP events
        self.lost = 0  # messages skipped over by the GAP events
        self.resyncs = 0
        self._rejects_in_row = 0

    def restart(self) -> None:
        """A new sender (a new peer): its first number is FIRST; the counters go on."""
        self.last = None
        self._rejects_in_row = 0

    def classify(self, seq: int) -> SeqVerdict:
        """Classify ``seq`` (u32), update the counters, and return the verdict."""
        if not 0 <= seq < SEQ_MODULO:
            raise ValueError(f"seq {seq} outside u32")
        if self.last is None:
            verdict = SeqVerdict.FIRST
        else:
            d = (seq - self.last) % SEQ_MODULO
            if d == 1:
                verdict = SeqVerdict.IN_ORDER
            elif 1 < d < self._ahead_limit:
                verdict = SeqVerdict.GAP
                self.gaps += 1
                self.lost += d - 1
            elif self._rejects_in_row >= self.resync_after:
                verdict = SeqVerdict.RESYNC
                self.resyncs += 1
            elif d == 0:
                verdict = SeqVerdict.DUPLICATE
            elif d < SEQ_MODULO // 2:
                verdict = SeqVerdict.JUMP
            else:
                verdict = SeqVerdict.OUT_OF_ORDER
        if verdict.accepted:
            self.last = seq
            self.accepted += 1
            self._rejects_in_row = 0
        else:
            self._rejects_in_row += 1
            if verdict is SeqVerdict.DUPLICATE:
                self.duplicates += 1
            elif verdict is SeqVerdict.JUMP:
                self.jumps += 1
            else:
                self.out_of_order += 1
        return verdict
