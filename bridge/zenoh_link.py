"""Zenoh link for the arm: session set-up on loopback, typed publish/subscribe.

The plant and the controller find each other with no multicast: peer mode,
multicast and gossip scouting off, one side *listens* on an explicit endpoint
(by default ``tcp/127.0.0.1:<7447 + instance>``) and the other *connects* to
it. Which side starts first does not matter: a connecting peer whose listener
is not up yet keeps retrying in the background. ``zenoh.open`` on the
connecting side then returns after Zenoh's 500 ms scouting delay; with the
listener up it usually returns within a few ms, but eclipse-zenoh 1.10.2
sometimes misses its own start condition and also waits the 500 ms (log:
"Scouting delay elapsed before start conditions are met"). Neither matters
for correctness: wait for :meth:`ArmLink.wait_ready` before the first
message, since a put made before the other side's subscription is known is
dropped, not queued.

:class:`ArmLink` is one process's end: the plant publishes ``joint_state``
and receives ``torque_cmd``, the controller the reverse. Received payloads are
decoded and validated in the Zenoh callback thread (:mod:`bridge.arm_messages`);
only valid, in-sequence messages reach the bounded inbox, every other payload
is counted by reason and dropped.

Security (authentication, TLS, access control) comes from a Zenoh
configuration file, JSON5, given to :func:`open_session` (``config_file``);
``deploy/zenoh/`` ships one per role. The file is merged with the defaults
above (see :func:`build_config`): scouting stays off whatever it says, and its
relative file paths are read relative to the file's own folder.
"""

from __future__ import annotations

import collections
import enum
import json
import random
import socket
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Self

import zenoh
import zenoh.handlers

from bridge.arm_messages import (
    DECODERS,
    ArmMessage,
    JointState,
    MessageKind,
    PayloadError,
    PayloadReason,
    SequenceTracker,
    SeqVerdict,
    TorqueCmd,
    encode,
    joint_state_key,
    torque_cmd_key,
)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_BASE_PORT = 7447  # Zenoh's usual port; instance N listens on base + N
MODES = ("peer", "client", "router")

#: Keys of a Zenoh configuration that hold file paths (eclipse-zenoh 1.10): a
#: relative one in a configuration file is resolved against that file's folder.
PATH_KEYS: tuple[str, ...] = (
    "transport/auth/usrpwd/dictionary_file",
    "transport/auth/pubkey/public_key_file",
    "transport/auth/pubkey/private_key_file",
    "transport/auth/pubkey/known_keys_file",
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/listen_private_key",
    "transport/link/tls/listen_certificate",
    "transport/link/tls/connect_private_key",
    "transport/link/tls/connect_certificate",
)
# Never discover anyone: forced on every configuration, from a file or not.
_NO_SCOUTING = {"scouting/multicast/enabled": False, "scouting/gossip/enabled": False}

#: Reasons a received payload is refused, as counted in :attr:`LinkStats.rejected`.
REJECT_REASONS: tuple[str, ...] = (
    PayloadReason.WRONG_SIZE.value,
    PayloadReason.BAD_MAGIC.value,
    PayloadReason.BAD_VERSION.value,
    PayloadReason.WRONG_KIND.value,
    PayloadReason.NON_FINITE.value,
    SeqVerdict.DUPLICATE.value,
    SeqVerdict.OUT_OF_ORDER.value,
    "not_put",  # a Zenoh DELETE sample on the key: carries no message
)


class LinkConfigError(ValueError):
    """An impossible link configuration (bad mode, endpoint, instance or capacity)."""


# -------------------------------------------------------------------- config


def default_endpoint(
    instance: int, *, host: str = DEFAULT_HOST, base_port: int = DEFAULT_BASE_PORT
) -> str:
    """The TCP endpoint of arm instance ``instance``: ``tcp/<host>:<base_port + instance>``."""
    if instance < 0 or not 0 < base_port + instance < 65536:
        raise LinkConfigError(f"no TCP port for instance {instance} with base {base_port}")
    return f"tcp/{host}:{base_port + instance}"


def config_dict(
    *, mode: str = "peer", listen: Sequence[str] = (), connect: Sequence[str] = ()
) -> dict:
    """The Zenoh configuration (as JSON-able dict) for explicit endpoints, no scouting.

    Parameters
    ----------
    mode : {"peer", "client", "router"}
        Zenoh node mode; the arm link uses ``"peer"``.
    listen, connect : sequence of str
        Zenoh locators such as ``"tcp/127.0.0.1:7447"``. Both are written even
        when empty: Zenoh's default for a peer is to listen on ``tcp/[::]:0``
        (every interface, a random port), which we do not want.

    Raises
    ------
    LinkConfigError
        On an unknown mode, a malformed endpoint, or a peer with neither
        listen nor connect endpoints (with scouting off it could find no one).
    """
    if mode not in MODES:
        raise LinkConfigError(f"mode must be one of {MODES}, got {mode!r}")
    for endpoint in (*listen, *connect):
        proto, sep, address = str(endpoint).partition("/")
        if not sep or not proto or ":" not in address:
            raise LinkConfigError(f"endpoint {endpoint!r} is not '<proto>/<host>:<port>'")
    if mode == "peer" and not listen and not connect:
        raise LinkConfigError("a peer with scouting off needs a listen or a connect endpoint")
    return {
        "mode": mode,
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect)},
        # No discovery of any kind: two processes meet only through the
        # endpoints above, so parallel instances (and CI jobs) never cross.
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }


def read_credentials(path: str | Path) -> tuple[str, str]:
    """The ``(user, password)`` of a credentials file: one line ``user:password``.

    The format is a line of Zenoh's ``usrpwd`` dictionary file, so the line the
    listening side holds for a user can be copied as is. The password goes
    through a file rather than a configuration or a command line so that it
    shows neither in a committed file nor in ``ps``.

    Raises
    ------
    LinkConfigError
        When the file cannot be read or is not one ``user:password`` line
        (the message never contains the password).
    """
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise LinkConfigError(f"cannot read credentials file {path}: {exc.strerror}") from exc
    lines = [line for line in lines if line.strip()]
    user, sep, password = lines[0].partition(":") if len(lines) == 1 else ("", "", "")
    if not (sep and user and password):
        raise LinkConfigError(f"credentials file {path} must hold one line 'user:password'")
    return user, password


def build_config(
    *,
    mode: str = "peer",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    config_file: str | Path | None = None,
    credentials_file: str | Path | None = None,
    overrides: Mapping[str, object] | None = None,
) -> zenoh.Config:
    """A :class:`zenoh.Config`: :func:`config_dict`, or a file merged with it.

    Without ``config_file`` this is exactly :func:`config_dict`. With one, the
    file (JSON5, any Zenoh 1.10 key) is the base and the defaults fill in
    what it leaves open:

    - ``mode``: the file's when it sets one, else the ``mode`` argument;
    - endpoints: a file that names listen or connect endpoints owns them (it
      describes a deployment, e.g. a client of a remote router) and the
      ``listen``/``connect`` arguments are ignored; a file that names none
      takes the arguments, checked as by :func:`config_dict`;
    - multicast and gossip scouting are switched off whatever the file says
      (access control is only as good as the control of who meets whom).

    Then, with or without a file, ``credentials_file`` sets
    ``transport/auth/usrpwd/user`` and ``password`` (:func:`read_credentials`),
    and ``overrides`` (Zenoh key path to JSON-able value, e.g.
    ``{"access_control/enabled": False}``) are written over the result, like
    zenohd's ``--cfg KEY:VALUE``. Finally every path under :data:`PATH_KEYS`
    is made absolute, a relative one against the file's folder (the working
    directory without a file), and must name an existing file.

    Parameters
    ----------
    mode : {"peer", "client", "router"}
        Zenoh node mode when the file sets none.
    listen, connect : sequence of str
        Zenoh locators such as ``"tcp/127.0.0.1:7447"``.
    config_file : str or Path, optional
        A Zenoh configuration file (JSON5).
    credentials_file : str or Path, optional
        One ``user:password`` line, for user/password authentication.
    overrides : mapping of str to object, optional
        Values written over everything else, by Zenoh key path.

    Raises
    ------
    LinkConfigError
        On an unknown mode, a malformed endpoint, a peer that could meet no
        one, an unreadable or invalid file, a missing file it refers to, bad
        credentials or an override Zenoh refuses.
    """
    if config_file is None:
        cfg = zenoh.Config.from_json5(
            json.dumps(config_dict(mode=mode, listen=listen, connect=connect))
        )
    else:
        cfg = _config_from_file(Path(config_file), mode=mode, listen=listen, connect=connect)
    if credentials_file is not None:
        user, password = read_credentials(credentials_file)
        _insert(cfg, "transport/auth/usrpwd/user", user)
        _insert(cfg, "transport/auth/usrpwd/password", password)
    for key, value in (overrides or {}).items():
        _insert(cfg, key, value)
    # Last, so that a path given in overrides is checked like the file's.
    _resolve_paths(cfg, Path(config_file).resolve().parent if config_file else Path.cwd())
    return cfg


def _config_from_file(
    path: Path, *, mode: str, listen: Sequence[str], connect: Sequence[str]
) -> zenoh.Config:
    """The file's configuration with the merge rules of :func:`build_config`."""
    if mode not in MODES:
        raise LinkConfigError(f"mode must be one of {MODES}, got {mode!r}")
    try:
        cfg = zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:
        raise LinkConfigError(f"cannot load Zenoh configuration {path}: {exc}") from exc
    file_mode = json.loads(cfg.get_json("mode"))
    effective_mode = file_mode or mode
    # Zenoh fills unset keys with its defaults, so "the file names endpoints"
    # reads as "they differ from a default configuration's".
    default = zenoh.Config()
    names_endpoints = any(
        cfg.get_json(f"{section}/endpoints") != default.get_json(f"{section}/endpoints")
        for section in ("listen", "connect")
    )
    _insert(cfg, "mode", effective_mode)
    if not names_endpoints:
        d = config_dict(mode=effective_mode, listen=listen, connect=connect)
        _insert(cfg, "listen/endpoints", d["listen"]["endpoints"])
        _insert(cfg, "connect/endpoints", d["connect"]["endpoints"])
    for key, value in _NO_SCOUTING.items():
        _insert(cfg, key, value)
    return cfg


def _resolve_paths(cfg: zenoh.Config, folder: Path) -> None:
    """Make every :data:`PATH_KEYS` value absolute (relative to ``folder``) and check it."""
    for key in PATH_KEYS:
        value = json.loads(cfg.get_json(key))
        if value is None:
            continue
        resolved = folder / value  # an absolute value replaces the folder
        if not resolved.is_file():
            # Zenoh would only say so when the session opens, if at all.
            raise LinkConfigError(
                f"{key} names {resolved}, which is not a file "
                "(deploy/zenoh/make-secrets.sh writes the shipped configurations' secrets)"
            )
        _insert(cfg, key, str(resolved))


def _insert(cfg: zenoh.Config, key: str, value: object) -> None:
    """Write ``value`` (JSON-able) at Zenoh key path ``key``; LinkConfigError if refused."""
    try:
        cfg.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        # The value stays out of the message: it may be a password.
        raise LinkConfigError(f"Zenoh refuses the value given for {key}: {exc}") from exc


def open_session(
    *,
    mode: str = "peer",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    config_file: str | Path | None = None,
    credentials_file: str | Path | None = None,
    overrides: Mapping[str, object] | None = None,
) -> zenoh.Session:
    """Open a Zenoh session with :func:`build_config` (same parameters).

    A peer whose credentials or certificate the other side refuses still
    opens (it keeps retrying in the background) but meets no one; a client
    that cannot reach or is refused by its router raises.

    Raises
    ------
    LinkConfigError
        On a bad configuration.
    zenoh.ZError
        When a listen endpoint cannot be bound (e.g. the port is in use), or
        a client finds no router that accepts it.
    """
    return zenoh.open(
        build_config(
            mode=mode,
            listen=listen,
            connect=connect,
            config_file=config_file,
            credentials_file=credentials_file,
            overrides=overrides,
        )
    )


def free_local_port(host: str = DEFAULT_HOST) -> int:
    """A TCP port on ``host`` that was free a moment ago (for tests and benchmarks).

    Drawn below the kernel's ephemeral range (Linux: 32768-60999), so that an
    outgoing connection made between this check and the bind cannot take it.
    """
    rng = random.Random()
    for _ in range(200):
        port = rng.randrange(20000, 32000)
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind((host, port))
            except OSError:
                continue
            return port
    raise OSError("no free TCP port in 20000-31999")


def wait_for_peers(session: zenoh.Session, *, count: int = 1, timeout_s: float = 5.0) -> bool:
    """Poll until ``session`` has ``count`` peers; False on timeout (never raises)."""
    deadline = time.monotonic() + timeout_s
    while len(session.info.peers_zid()) < count:
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.005)
    return True


# --------------------------------------------------------------------- inbox


@dataclass(frozen=True)
class LinkStats:
    """Counters of one receiving stream (a snapshot).

    Attributes
    ----------
    accepted : int
        Valid, in-sequence messages put in the inbox.
    rejected : dict of str to int
        Refused payloads by reason, every key of :data:`REJECT_REASONS` present.
    lost : int
        Messages the sequence numbers say were skipped (never received).
    overflowed : int
        Accepted messages dropped from a full inbox (the oldest goes first).
    resyncs : int
        Sender restarts detected by the sequence tracker.
    """

    accepted: int
    rejected: dict[str, int]
    lost: int
    overflowed: int
    resyncs: int

    @property
    def rejected_total(self) -> int:
        """Sum of :attr:`rejected`."""
        return sum(self.rejected.values())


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
    resync_after : int
        See :class:`bridge.arm_messages.SequenceTracker`.
    """

    def __init__(self, kind: MessageKind, *, capacity: int = 16, resync_after: int = 10) -> None:
        if capacity < 1:
            raise LinkConfigError(f"capacity must be >= 1, got {capacity}")
        self.kind = MessageKind(kind)
        self._decode = DECODERS[self.kind]
        self._queue: collections.deque[ArmMessage] = collections.deque(maxlen=capacity)
        self._cond = threading.Condition()
        self._tracker = SequenceTracker(resync_after=resync_after)
        self._rejected = dict.fromkeys(REJECT_REASONS, 0)
        self._overflowed = 0
        self._latest: ArmMessage | None = None
        self._closed = False

    def offer(self, payload: bytes) -> bool:
        """Decode, validate and sequence-check ``payload``; True if queued.

        Never raises for a bad payload: it is counted in :meth:`stats`.
        """
        try:
            msg = self._decode(payload)
        except PayloadError as exc:
            self.reject(exc.reason.value)
            return False
        with self._cond:
            if self._closed:
                return False
            verdict = self._tracker.classify(msg.seq)
            if not verdict.accepted:
                self._rejected[verdict.value] += 1
                return False
            if len(self._queue) == self._queue.maxlen:
                self._overflowed += 1  # deque(maxlen) drops the oldest on append
            self._queue.append(msg)
            self._latest = msg
            self._cond.notify()
        return True

    def reject(self, reason: str) -> None:
        """Count a payload refused before decoding (``reason`` in REJECT_REASONS)."""
        with self._cond:
            self._rejected[reason] += 1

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
            )

    def close(self) -> None:
        """Refuse further messages and wake any :meth:`get` waiter."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()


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
        """Publish ``payload`` as is (tests, foreign clients' fixtures)."""
        self._pub.put(payload)

    @property
    def matched(self) -> bool:
        """True when a subscriber on the key is known to this session."""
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
    thread would add latency for nothing.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        *,
        kind: MessageKind,
        capacity: int = 16,
        resync_after: int = 10,
    ) -> None:
        self.key = key
        self.inbox = MessageInbox(kind, capacity=capacity, resync_after=resync_after)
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
        self.inbox.offer(sample.payload.to_bytes())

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
        owns_session: bool = False,
    ) -> None:
        self.role = Role(role)
        self.instance = instance
        self.session = session
        self._owns_session = owns_session
        if self.role is Role.PLANT:
            tx_key, rx_key, rx_kind = (
                joint_state_key(instance),
                torque_cmd_key(instance),
                MessageKind.TORQUE_CMD,
            )
            self._tx_type: type = JointState
        else:
            tx_key, rx_key, rx_kind = (
                torque_cmd_key(instance),
                joint_state_key(instance),
                MessageKind.JOINT_STATE,
            )
            self._tx_type = TorqueCmd
        self.subscriber = ArmSubscriber(session, rx_key, kind=rx_kind, capacity=capacity)
        try:
            self.publisher = ArmPublisher(session, tx_key)
        except BaseException:
            self.subscriber.close()
            raise
        self._closed = False

    @classmethod
    def open(
        cls,
        *,
        instance: int,
        role: Role,
        listen: Sequence[str] = (),
        connect: Sequence[str] = (),
        capacity: int = 16,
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
            return cls(session, instance=instance, role=role, capacity=capacity, owns_session=True)
        except BaseException:
            session.close()
            raise

    def send(self, msg: ArmMessage) -> None:
        """Publish ``msg``; it must be the kind this role sends."""
        if not isinstance(msg, self._tx_type):
            raise TypeError(
                f"the {self.role} sends {self._tx_type.__name__}, not {type(msg).__name__}"
            )
        self.publisher.put(msg)

    def recv(self, timeout_s: float = 0.0) -> ArmMessage | None:
        """The oldest received message, waiting up to ``timeout_s`` [s]; None on timeout."""
        return self.subscriber.inbox.get(timeout_s)

    def latest(self) -> ArmMessage | None:
        """The newest received message (see :meth:`MessageInbox.latest`)."""
        return self.subscriber.inbox.latest()

    def stats(self) -> LinkStats:
        """Counters of the receiving stream."""
        return self.subscriber.inbox.stats()

    def wait_ready(self, timeout_s: float = 5.0) -> bool:
        """Wait until the other end subscribes to what we publish; False on timeout."""
        return self.publisher.wait_matched(timeout_s)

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
