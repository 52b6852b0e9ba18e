"""Zenoh link for the arm: typed publish/subscribe, the readiness handshake, the answer gate.

:class:`ArmLink` is one process's end: the plant publishes ``joint_state``
and receives ``torque_cmd``, the controller the reverse. Sessions come from
:mod:`bridge.zenoh_config` (loopback peers, no scouting, optional security
files); its names are re-exported here.

Received payloads are decoded and validated in the Zenoh callback thread
(:mod:`bridge.arm_messages`); only valid messages reach the bounded inbox,
every other payload is counted by reason (:data:`REJECT_REASONS`) and dropped:

- before the handshake (:mod:`bridge.arm_handshake`) has identified a peer,
  no data message is taken (``unidentified``); :meth:`ArmLink.wait_ready`
  runs it, and a ``hello`` is answered at any time;
- at the plant, a ``torque_cmd`` must answer a frame the plant has sent and
  that still waits for an answer (:mod:`bridge.arm_gate`);
- its sequence number must be in order, or ahead by at most ``max_gap``.

A put made before the other side's subscription is known is dropped, not
queued: wait for :meth:`ArmLink.wait_ready` before the first message.
"""

from __future__ import annotations

import enum
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Self

import zenoh
import zenoh.handlers

from bridge.arm_gate import AnswerGate, AnswerPolicy
from bridge.arm_handshake import Handshake
from bridge.arm_inbox import (  # noqa: F401  (re-exported)
    DEFAULT_MAX_GAP,
    REJECT_REASONS,
    LinkStats,
    MessageInbox,
)
from bridge.arm_messages import (
    ArmMessage,
    HelloRole,
    JointState,
    MessageKind,
    PayloadError,
    TorqueCmd,
    decode_hello,
    encode,
    encode_hello,
    is_hello,
    joint_state_key,
    torque_cmd_key,
)
from bridge.zenoh_config import (  # noqa: F401  (re-exported: the link's public names)
    DEFAULT_BASE_PORT,
    DEFAULT_HOST,
    MODES,
    PATH_KEYS,
    LinkConfigError,
    build_config,
    config_dict,
    default_endpoint,
    free_local_port,
    open_session,
    read_credentials,
    wait_for_peers,
)

#: Period of the hellos :meth:`ArmLink.wait_ready` sends while it waits [s].
HELLO_PERIOD_S = 0.01


# ------------------------------------------------------------- pub / sub


class ArmPublisher:
    """Publisher of arm messages on one key.

    ``express`` sends each message at once instead of batching it (Zenoh
    would otherwise hold small messages up to its batching time limit), the
    REAL_TIME priority puts the arm ahead of any other traffic sharing the
    link, and congestion control is Zenoh's default for puts, DROP: a stale
    torque is worse than a missing one, which the sequence numbers reveal.
    """

    def __init__(self, session: zenoh.Session, key: str, *, express: bool = True) -> None:
        self.key = key
        self._pub = session.declare_publisher(
            key,
            express=express,
            priority=zenoh.Priority.REAL_TIME,
            congestion_control=zenoh.CongestionControl.DROP,
        )
        self._closed = False

    def put(self, msg: ArmMessage) -> None:
        """Encode and publish ``msg``."""
        self._pub.put(encode(msg))

    def put_raw(self, payload: bytes) -> None:
        """Publish ``payload`` as is (hellos, tests, foreign clients' fixtures)."""
        self._pub.put(payload)

    @property
    def matched(self) -> bool:
        """True when a subscriber on the key is known to this session (any subscriber)."""
        # matching_status is a MatchingStatus object, always truthy: read .matching
        return bool(self._pub.matching_status.matching)

    def wait_matched(self, timeout_s: float = 5.0) -> bool:
        """Poll until a subscriber matches; False on timeout. A put before that is lost."""
        deadline = time.monotonic() + timeout_s
        while not self.matched:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.002)
        return True

    def close(self) -> None:
        """Undeclare the publisher (idempotent)."""
        if not self._closed:
            self._closed = True
            self._pub.undeclare()


class ArmSubscriber:
    """Subscriber that feeds a :class:`MessageInbox` of one message kind.

    The Zenoh callback runs on Zenoh's own receive thread (``indirect=False``):
    it only decodes and appends under a lock, so a hop to another Python
    thread would add latency for nothing. A hello on the key goes to
    ``on_hello`` instead (one byte tells them apart).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        *,
        inbox: MessageInbox,
        on_hello: Callable[[bytes], None] | None = None,
    ) -> None:
        self.key = key
        self.inbox = inbox
        self._on_hello = on_hello
        try:
            handler = zenoh.handlers.Callback(self._on_sample, indirect=False)
        except TypeError:  # a Zenoh without the (unstable) ``indirect`` flag
            handler = self._on_sample
        self._sub = session.declare_subscriber(key, handler)
        self._closed = False

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Must not raise: Zenoh would print the traceback and carry on.
        if sample.kind != zenoh.SampleKind.PUT:
            self.inbox.reject("not_put")
            return
        payload = sample.payload.to_bytes()
        if self._on_hello is not None and is_hello(payload):
            self._on_hello(payload)
            return
        self.inbox.offer(payload)

    def close(self) -> None:
        """Undeclare the subscriber and close the inbox (idempotent)."""
        if not self._closed:
            self._closed = True
            self._sub.undeclare()
            self.inbox.close()


# ---------------------------------------------------------------------- link


class Role(enum.StrEnum):
    """Which end of the arm link a process is."""

    PLANT = "plant"  # publishes joint_state, receives torque_cmd
    CONTROLLER = "controller"  # publishes torque_cmd, receives joint_state


_HELLO_ROLE = {Role.PLANT: HelloRole.PLANT, Role.CONTROLLER: HelloRole.CONTROLLER}


class ArmLink:
    """One process's end of the arm link over an open Zenoh session.

    Parameters
    ----------
    session : zenoh.Session
        An open session (see :func:`open_session`).
    instance : int
        Vehicle instance N of the keys ``am/<N>/arm/...``.
    role : Role
        :attr:`Role.PLANT` or :attr:`Role.CONTROLLER`.
    capacity : int
        Inbox size (see :class:`MessageInbox`).
    answers : AnswerPolicy
        The plant's gate on the frame a torque_cmd answers (`bridge.arm_gate`):
        ``exact`` for strict lockstep with the arm, ``latest`` otherwise.
        Ignored by the controller.
    nonce : int, optional
        This end's handshake nonce (tests); default a random one.
    owns_session : bool
        Close the session in :meth:`close` (set by :meth:`open`).
    """

    def __init__(
        self,
        session: zenoh.Session,
        *,
        instance: int,
        role: Role,
        capacity: int = 16,
        answers: AnswerPolicy = AnswerPolicy.EXACT,
        nonce: int | None = None,
        owns_session: bool = False,
    ) -> None:
        self.role = Role(role)
        self.instance = instance
        self.session = session
        self._owns_session = owns_session
        self._handshake = Handshake(_HELLO_ROLE[self.role], instance=instance, nonce=nonce)
        self._hs_cond = threading.Condition()
        self._closed = False
        self.publisher: ArmPublisher | None = None
        if self.role is Role.PLANT:
            tx_key, rx_key, rx_kind = (
                joint_state_key(instance),
                torque_cmd_key(instance),
                MessageKind.TORQUE_CMD,
            )
            self._tx_type: type = JointState
            gate = AnswerGate(answers)
        else:
            tx_key, rx_key, rx_kind = (
                torque_cmd_key(instance),
                joint_state_key(instance),
                MessageKind.JOINT_STATE,
            )
            self._tx_type = TorqueCmd
            gate = None
        # Set before the subscriber exists: its callback may run before the constructor returns.
        self._inbox = MessageInbox(rx_kind, capacity=capacity, gate=gate, require_peer=True)
        self.subscriber = ArmSubscriber(session, rx_key, inbox=self._inbox, on_hello=self._on_hello)
        try:
            self.publisher = ArmPublisher(session, tx_key)
        except BaseException:
            self.subscriber.close()
            raise

    @classmethod
    def open(
        cls,
        *,
        instance: int,
        role: Role,
        listen: Sequence[str] = (),
        connect: Sequence[str] = (),
        capacity: int = 16,
        answers: AnswerPolicy = AnswerPolicy.EXACT,
        config_file: str | Path | None = None,
        credentials_file: str | Path | None = None,
        overrides: Mapping[str, object] | None = None,
    ) -> ArmLink:
        """Open a session and a link that owns it.

        A peer on the given endpoints, unless ``config_file`` says otherwise
        (see :func:`build_config` for that and the other parameters).
        """
        session = open_session(
            mode="peer",
            listen=listen,
            connect=connect,
            config_file=config_file,
            credentials_file=credentials_file,
            overrides=overrides,
        )
        try:
            return cls(
                session,
                instance=instance,
                role=role,
                capacity=capacity,
                answers=answers,
                owns_session=True,
            )
        except BaseException:
            session.close()
            raise

    # ------------------------------------------------------------ handshake
    def _on_hello(self, payload: bytes) -> None:
        """A hello on the receive key (Zenoh's thread): update the handshake, answer it."""
        try:
            msg = decode_hello(payload)
        except PayloadError as exc:
            self._inbox.reject(exc.reason.value)
            return
        with self._hs_cond:
            outcome = self._handshake.on_hello(msg)
            if not outcome.accepted:
                self._inbox.reject("wrong_peer")
                return
            if outcome.identified:
                self._inbox.peer_identified()
            reply = encode_hello(self._handshake.hello()) if outcome.reply else None
            self._hs_cond.notify_all()
        if reply is not None:
            self._put_hello(reply)

    def _put_hello(self, payload: bytes) -> None:
        pub = self.publisher
        if pub is None or self._closed:
            return  # mid-construction or closing: the peer's next hello asks again
        try:
            pub.put_raw(payload)
        except zenoh.ZError:
            pass  # undeclared meanwhile (closing)

    def expect_peer(self) -> None:
        """Forget that the peer echoed us (a new connection): :meth:`wait_ready` asks again."""
        with self._hs_cond:
            self._handshake.ready = False

    @property
    def ready(self) -> bool:
        """True when the current peer has echoed this end's nonce (see :meth:`wait_ready`)."""
        with self._hs_cond:
            return self._handshake.ready

    def wait_ready(self, timeout_s: float = 5.0) -> bool:
        """Run the handshake until the expected peer is identified; False on timeout.

        Sends a hello every :data:`HELLO_PERIOD_S` and returns once the peer
        (the other role, the same instance) has echoed this end's nonce: then
        both directions are known to work (`bridge.arm_handshake`). A mere
        subscriber on the key, a peer of another role or instance, or a
        replayed hello does not make it return True.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            with self._hs_cond:
                if self._handshake.ready:
                    return True
                payload = encode_hello(self._handshake.hello())
            self._put_hello(payload)
            remaining = deadline - time.monotonic()
            with self._hs_cond:
                if remaining <= 0.0 or self._hs_cond.wait_for(
                    lambda: self._handshake.ready, timeout=min(HELLO_PERIOD_S, remaining)
                ):
                    return self._handshake.ready

    # ------------------------------------------------------------------ data
    def send(self, msg: ArmMessage) -> None:
        """Publish ``msg``; it must be the kind this role sends.

        At the plant a joint state also opens its frame for an answer, before
        it goes out, so that no answer can overtake it.
        """
        if not isinstance(msg, self._tx_type):
            raise TypeError(
                f"the {self.role} sends {self._tx_type.__name__}, not {type(msg).__name__}"
            )
        self._inbox.frame_sent(msg.t_us)
        self.publisher.put(msg)

    def recv(self, timeout_s: float = 0.0) -> ArmMessage | None:
        """The oldest received message, waiting up to ``timeout_s`` [s]; None on timeout."""
        return self._inbox.get(timeout_s)

    def latest(self) -> ArmMessage | None:
        """The newest received message (see :meth:`MessageInbox.latest`)."""
        return self._inbox.latest()

    def stats(self) -> LinkStats:
        """Counters of the receiving stream (readable after :meth:`close` too)."""
        return self._inbox.stats()

    def close(self) -> None:
        """Undeclare subscriber then publisher, then close the session if owned (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self.subscriber.close()  # first: no callback runs into a half-closed link
            self.publisher.close()
        finally:
            if self._owns_session:
                self.session.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def link_stats(link: ArmLink | None) -> LinkStats:
    """``link``'s counters (it may be closed), all zero when there is no link yet."""
    return LinkStats.empty() if link is None else link.stats()
