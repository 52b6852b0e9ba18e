"""The arm link's receive side without Zenoh: validation, gate and sequence, counted.

:class:`MessageInbox` takes raw payloads from a subscriber callback (any
thread), keeps the valid ones in a bounded queue for the process loop, and
counts every refused one by reason (:data:`REJECT_REASONS`); :class:`LinkStats`
is a snapshot of those counters, as the health lines and ``results.json``
show them. The order of the checks is the README's ("Arm messages over
Zenoh"): decoding (`bridge.arm_messages`), identity (the handshake's
verdict, given by :meth:`MessageInbox.peer_identified`), the answer gate
(`bridge.arm_gate`, the plant's torque_cmd only), the sequence number.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
import time
from dataclasses import dataclass

from bridge.arm_gate import GATE_REJECTS, AnswerGate, GateVerdict
from bridge.arm_messages import (
    DECODERS,
    ArmMessage,
    MessageKind,
    PayloadError,
    PayloadReason,
)
from bridge.arm_sequence import SequenceTracker, SeqVerdict
from bridge.zenoh_config import LinkConfigError  # the link's one configuration error

#: Reasons a received payload is refused, as counted in :attr:`LinkStats.rejected`.
REJECT_REASONS: tuple[str, ...] = (
    PayloadReason.WRONG_SIZE.value,
    PayloadReason.BAD_MAGIC.value,
    PayloadReason.BAD_VERSION.value,
    PayloadReason.WRONG_KIND.value,
    PayloadReason.NON_FINITE.value,
    PayloadReason.BAD_FIELD.value,  # a malformed hello
    "wrong_peer",  # a hello from another role or instance
    "unidentified",  # a data message before any peer completed the handshake
    *GATE_REJECTS,  # plant: a torque_cmd answering no frame waiting for it
    SeqVerdict.JUMP.value,
    SeqVerdict.DUPLICATE.value,
    SeqVerdict.OUT_OF_ORDER.value,
    "not_put",  # a Zenoh DELETE sample on the key: carries no message
)
#: Most messages a sequence gap may skip before it is a jump (a second at 1 kHz).
DEFAULT_MAX_GAP = 1000


@dataclass(frozen=True)
class LinkStats:
    """Counters of one receiving stream (a snapshot).

    Attributes
    ----------
    accepted : int
        Valid messages put in the inbox.
    rejected : dict of str to int
        Refused payloads by reason, every key of :data:`REJECT_REASONS` present.
    lost : int
        Messages the sequence numbers say were skipped (never received).
    overflowed : int
        Accepted messages dropped from a full inbox (the oldest goes first).
    resyncs : int
        Sender restarts detected by the sequence tracker.
    peers : int
        Peers the handshake identified (more than 1: the peer restarted).
    """

    accepted: int
    rejected: dict[str, int]
    lost: int
    overflowed: int
    resyncs: int
    peers: int = 0

    @classmethod
    def empty(cls) -> LinkStats:
        """All counters zero (a stream not opened yet)."""
        return cls(
            accepted=0, rejected=dict.fromkeys(REJECT_REASONS, 0), lost=0, overflowed=0, resyncs=0
        )

    @property
    def rejected_total(self) -> int:
        """Sum of :attr:`rejected`."""
        return sum(self.rejected.values())

    def as_dict(self) -> dict:
        """The counters as JSON-able dict (health records, results.json)."""
        return {**dataclasses.asdict(self), "rejected_total": self.rejected_total}

    def summary(self, prefix: str = "arm_") -> str:
        """Counters for a health line: totals, then each reason that occurred."""
        reasons = " ".join(f"{prefix}{k}={v}" for k, v in self.rejected.items() if v)
        return (
            f"{prefix}rx={self.accepted} {prefix}rejected={self.rejected_total} "
            f"{prefix}lost={self.lost} {prefix}peers={self.peers}"
            + (f" {reasons}" if reasons else "")
        )


class MessageInbox:
    """Bounded, thread-safe inbox of decoded messages of one kind (no Zenoh inside).

    The Zenoh callback thread calls :meth:`offer`; the process loop takes
    messages in order with :meth:`get` (strict lockstep) or reads the newest
    with :meth:`latest` (free running).

    Parameters
    ----------
    kind : MessageKind
        The only message kind accepted.
    capacity : int
        Messages kept; when full the oldest is dropped (fresh data matters
        more to a control loop than old data) and counted as overflowed.
    resync_after, max_gap : int
        See :class:`bridge.arm_sequence.SequenceTracker`.
    gate : AnswerGate, optional
        Judge of each message's ``time_usec`` (the plant's torque_cmd inbox).
    require_peer : bool
        Refuse data (``unidentified``) until :meth:`peer_identified`.
    """

    def __init__(
        self,
        kind: MessageKind,
        *,
        capacity: int = 16,
        resync_after: int = 10,
        max_gap: int | None = DEFAULT_MAX_GAP,
        gate: AnswerGate | None = None,
        require_peer: bool = False,
    ) -> None:
        if capacity < 1:
            raise LinkConfigError(f"capacity must be >= 1, got {capacity}")
        self.kind = MessageKind(kind)
        self._decode = DECODERS[self.kind]
        self._queue: collections.deque[ArmMessage] = collections.deque(maxlen=capacity)
        self._cond = threading.Condition()
        self._tracker = SequenceTracker(resync_after=resync_after, max_gap=max_gap)
        self._gate = gate
        self._peer_ok = not require_peer
        self._peers = 0
        self._rejected = dict.fromkeys(REJECT_REASONS, 0)
        self._overflowed = 0
        self._latest: ArmMessage | None = None
        self._closed = False

    def offer(self, payload: bytes) -> bool:
        """Decode, validate, gate and sequence-check ``payload``; True if queued.

        Never raises for a bad payload: it is counted in :meth:`stats`. The
        gate is asked first and told last, so a message the sequence check
        refuses takes no frame from the legitimate answer.
        """
        try:
            msg = self._decode(payload)
        except PayloadError as exc:
            self.reject(exc.reason.value)
            return False
        with self._cond:
            if self._closed:
                return False
            if not self._peer_ok:
                self._rejected["unidentified"] += 1
                return False
            gate = self._gate
            if gate is not None:
                verdict = gate.check(msg.t_us)
                if verdict is not GateVerdict.ADMIT:
                    self._rejected[verdict.value] += 1
                    return False
            seq = self._tracker.classify(msg.seq)
            if not seq.accepted:
                self._rejected[seq.value] += 1
                return False
            if gate is not None:
                gate.commit(msg.t_us)
            if len(self._queue) == self._queue.maxlen:
                self._overflowed += 1  # deque(maxlen) drops the oldest on append
            self._queue.append(msg)
            self._latest = msg
            self._cond.notify()
        return True

    def reject(self, reason: str) -> None:
        """Count a payload refused outside :meth:`offer` (``reason`` in REJECT_REASONS)."""
        with self._cond:
            self._rejected[reason] += 1

    def frame_sent(self, t_us: int) -> None:
        """Tell the gate (if any) that the frame of time ``t_us`` [us] goes out."""
        if self._gate is not None:
            with self._cond:
                self._gate.frame_sent(t_us)

    def peer_identified(self) -> None:
        """A peer completed the handshake: take its data, its sequence numbers afresh."""
        with self._cond:
            self._peer_ok = True
            self._peers += 1
            self._tracker.restart()

    def get(self, timeout_s: float = 0.0) -> ArmMessage | None:
        """The oldest queued message, waiting up to ``timeout_s`` [s]; None on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not self._queue:
                remaining = deadline - time.monotonic()
                if self._closed or remaining <= 0.0:
                    return None
                self._cond.wait(remaining)
            return self._queue.popleft()

    def drain(self) -> list[ArmMessage]:
        """All queued messages, oldest first (the inbox is then empty)."""
        with self._cond:
            out = list(self._queue)
            self._queue.clear()
            return out

    def latest(self) -> ArmMessage | None:
        """The newest accepted message, consumed or not; None before the first."""
        with self._cond:
            return self._latest

    def stats(self) -> LinkStats:
        """A consistent snapshot of the counters."""
        with self._cond:
            t = self._tracker
            return LinkStats(
                accepted=t.accepted,
                rejected=dict(self._rejected),
                lost=t.lost,
                overflowed=self._overflowed,
                resyncs=t.resyncs,
                peers=self._peers,
            )

    def close(self) -> None:
        """Refuse further messages and wake any :meth:`get` waiter."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
