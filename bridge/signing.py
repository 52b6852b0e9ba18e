"""MAVLink 2 message signing: the key, checking incoming frames, signing outgoing ones.

Pure apart from :func:`load_key` / :func:`save_key` (the key file): times come in
as arguments. After the MAVLink signing specification
(https://mavlink.io/en/guide/message_signing.html): a signed frame has bit 0 of
``incompat_flags`` set and ends in a 13-byte block ``link_id`` (u8),
``timestamp`` (u48, 10 us units since 2015-01-01 00:00 UTC) and ``signature``,
the first 6 bytes of SHA-256(key + the frame up to and including the timestamp).

:class:`SignatureChecker` verifies frames itself instead of through pymavlink's
parser, for two reasons. pymavlink asks its ``allow_unsigned_callback`` about
frames whose signature is *wrong* too, so a whitelist there accepts forged
signatures. And pymavlink records a stream's timestamp before it checks the
signature, so one forged frame with a timestamp far ahead makes every later
genuine frame of that stream look replayed; here only a frame whose signature
verifies moves a stream's timestamp.

Freshness (replay protection), as the specification says: a stream is
``(link_id, system id, component id)``; a frame is accepted only if its timestamp
is above the last accepted one of its stream, and a new stream only if its
timestamp is at most one minute behind our timestamp (the larger of our wall
clock and the newest timestamp accepted). One checker serves all links of a
vehicle, so a frame captured on one link and replayed on another is rejected
as well.

Key file: exactly 32 raw bytes, or 64 hexadecimal characters (surrounding
whitespace, e.g. a final newline, ignored). The all-zero key is refused: in
SETUP_SIGNING it means "signing off". MAVProxy and QGroundControl derive the key
from a passphrase as SHA-256(passphrase); write that digest in hex to use one::

    printf %s "$PASSPHRASE" | sha256sum | cut -c1-64 > vehicle.key
"""

from __future__ import annotations

import hashlib
import hmac
import os
import tempfile
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

KEY_BYTES = 32
SIGNATURE_BLOCK_BYTES = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN  # 13
#: 2015-01-01 00:00:00 UTC, the signing epoch, as a Unix time [s].
SIGNING_EPOCH_UNIX_S = 1_420_070_400
TICKS_PER_S = 100_000  # timestamp unit: 10 us
#: A new stream may lag our timestamp by one minute (the specification's window).
NEW_STREAM_WINDOW_TICKS = 60 * TICKS_PER_S


class SigningKeyError(ValueError):
    """A signing key (file) is malformed."""


class SigningMode(Enum):
    """Signing policy of one link.

    OFF: nothing signed, nothing checked. OPTIONAL: outgoing frames signed;
    incoming unsigned frames accepted, signed ones must verify and be fresh (for
    clients that cannot sign, e.g. MAVSDK's Python binding, on loopback).
    REQUIRED: outgoing signed; every incoming frame must be signed, verify and be
    fresh, otherwise it is dropped unread.
    """

    OFF = "off"
    OPTIONAL = "optional"
    REQUIRED = "required"


def link_modes(text: str, n_links: int) -> tuple[str, ...]:
    """The per-link signing modes of a command-line value (``--signing``).

    ``text`` is one mode for every link (``required``) or one per link, comma
    separated, in the links' order (``off,required``: the GCS link off, the API
    link required).

    Raises
    ------
    ValueError
        For an unknown mode or a count other than 1 or ``n_links``.
    """
    modes = tuple(m.strip() for m in text.split(","))
    for m in modes:
        SigningMode(m)  # ValueError names the bad one
    if len(modes) == 1:
        return modes * n_links
    if len(modes) != n_links:
        raise ValueError(f"--signing has {len(modes)} modes for {n_links} links")
    return modes


class Verdict(Enum):
    """What :meth:`SignatureChecker.check` found."""

    UNSIGNED = "unsigned"
    GOOD = "good"
    BAD_SIGNATURE = "bad signature"
    REPLAY = "replayed"


def parse_key(data: bytes) -> bytes:
    """The 32-byte key in ``data``: 32 raw bytes, or 64 hex characters.

    Raises
    ------
    SigningKeyError
        For any other length, non-hex text, or the all-zero key.
    """
    if len(data) == KEY_BYTES:
        key = bytes(data)
    else:
        text = data.strip()
        if len(text) != 2 * KEY_BYTES:
            raise SigningKeyError(
                f"a signing key is {KEY_BYTES} raw bytes or {2 * KEY_BYTES} hex characters, "
                f"got {len(data)} bytes"
            )
        try:
            key = bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            raise SigningKeyError("a 64-character signing key must be hexadecimal") from None
    if not any(key):
        raise SigningKeyError("the all-zero signing key means 'signing off'; use another key")
    return key


def load_key(path: str | os.PathLike) -> bytes:
    """Read the key file at ``path`` (see :func:`parse_key`)."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise SigningKeyError(f"cannot read signing key {path}: {exc.strerror}") from None
    return parse_key(data)


def save_key(path: str | os.PathLike, key: bytes) -> None:
    """Write ``key`` as 64 hex characters, atomically, readable by the owner only."""
    target = Path(path)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.")
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, key.hex().encode() + b"\n")
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, target)  # a reader never sees half a key


def timestamp_from_unix(t_s: float) -> int:
    """Signing timestamp (10 us ticks since 2015-01-01 UTC) of Unix time ``t_s`` [s]."""
    return max(0, int((t_s - SIGNING_EPOCH_UNIX_S) * TICKS_PER_S))


def is_signed(frame: bytes | bytearray) -> bool:
    """The frame is MAVLink 2 with the signed flag (MAVLink 1 cannot be signed)."""
    return (
        len(frame) > SIGNATURE_BLOCK_BYTES
        and frame[0] == mavlink.PROTOCOL_MARKER_V2
        and bool(frame[2] & mavlink.MAVLINK_IFLAG_SIGNED)
    )


def signature(key: bytes, signed_part: bytes | bytearray) -> bytes:
    """The 6-byte signature of a frame whose bytes up to the timestamp are ``signed_part``."""
    return hashlib.sha256(key + bytes(signed_part)).digest()[:6]


class SignatureChecker:
    """Verifies signed frames and rejects replays (see the module docstring).

    Parameters
    ----------
    key : the 32-byte secret key.
    """

    def __init__(self, key: bytes) -> None:
        self.key = key
        self.timestamp = 0  # newest timestamp accepted [10 us ticks]
        self._streams: dict[tuple[int, int, int], int] = {}

    def check(self, frame: bytes | bytearray, *, now_ticks: int) -> Verdict:
        """Classify one whole frame (header to signature block).

        Parameters
        ----------
        frame : the frame's bytes, as received.
        now_ticks : our wall clock as a signing timestamp (`timestamp_from_unix`).
        """
        if not is_signed(frame):
            return Verdict.UNSIGNED
        block = frame[-SIGNATURE_BLOCK_BYTES:]
        if not hmac.compare_digest(signature(self.key, frame[:-6]), bytes(block[7:])):
            return Verdict.BAD_SIGNATURE  # before freshness: a forgery changes no state
        link_id = block[0]
        ts = int.from_bytes(block[1:7], "little")
        stream = (link_id, frame[5], frame[6])  # link id, source system, source component
        last = self._streams.get(stream)
        if last is not None:
            if ts <= last:
                return Verdict.REPLAY
        elif ts + NEW_STREAM_WINDOW_TICKS < max(self.timestamp, now_ticks):
            return Verdict.REPLAY  # a "new" stream more than a minute old: a recording
        self._streams[stream] = ts
        self.timestamp = max(self.timestamp, ts)
        return Verdict.GOOD

    def rekey(self, key: bytes, *, initial_timestamp: int = 0) -> None:
        """Use ``key`` from now on (SETUP_SIGNING); streams keep their timestamps."""
        self.key = key
        self.timestamp = max(self.timestamp, initial_timestamp)


class LinkEncoder:
    """Packs messages into MAVLink 2 frames of one link, signed when it has a key.

    pymavlink does the packing and the signature; this class keeps the link's
    sequence number and makes the timestamp follow the wall clock (pymavlink only
    adds 1 per frame, so a quiet link would fall behind real time and, after a
    minute, look like a recording to a peer that starts listening).

    Parameters
    ----------
    system_id, component_id : our address.
    key : the secret key; None sends unsigned frames.
    link_id : the signature block's link id (one per link).
    """

    def __init__(
        self, *, system_id: int, component_id: int, key: bytes | None = None, link_id: int = 0
    ) -> None:
        self._mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._mav.signing.link_id = link_id
        self.set_key(key)

    @property
    def signs(self) -> bool:
        """Outgoing frames are signed."""
        return bool(self._mav.signing.sign_outgoing)

    def set_key(self, key: bytes | None) -> None:
        """Sign with ``key`` from the next frame on (None: stop signing)."""
        self._mav.signing.secret_key = key
        self._mav.signing.sign_outgoing = key is not None

    def pack(self, msg: mavlink.MAVLink_message, *, now_ticks: int = 0) -> bytes:
        """One frame of ``msg``; the sequence number (and the timestamp) advance."""
        s = self._mav.signing
        s.timestamp = max(s.timestamp, now_ticks)
        frame = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        return frame


#: The verdicts that drop a frame on a link that checks.
DROP_VERDICTS = (Verdict.UNSIGNED, Verdict.BAD_SIGNATURE, Verdict.REPLAY)


@dataclass(frozen=True)
class Admission:
    """What :meth:`SigningGate.admit` decided: let the frame in, and what its signature was.

    ``verdict`` is None on an ``off`` link (nothing was checked).
    """

    accepted: bool
    verdict: Verdict | None


class SigningGate:
    """The signing policy of a vehicle's links (pure: times come in as ticks).

    =========  ===============================================================
    mode       incoming frame accepted when
    =========  ===============================================================
    off        always (nothing checked); nothing sent is signed
    optional   unsigned, or signed with the key and fresh; sent frames signed
    required   signed with the key and fresh; sent frames signed
    =========  ===============================================================

    SETUP_SIGNING is accepted only when the vehicle has a key, the request is
    itself signed with that key and fresh (on any link: on an ``off`` link it is
    checked when it arrives), the vehicle is disarmed, and the new key is not
    all zeros (turning signing off is a configuration change, not a message).

    Parameters
    ----------
    key : the vehicle's key, or None (then every link must be ``off``).
    modes : the mode of each link, by link index.
    """

    def __init__(self, key: bytes | None, modes: Sequence[SigningMode]) -> None:
        self.modes = tuple(modes)
        if key is None and any(m is not SigningMode.OFF for m in self.modes):
            raise SigningKeyError("a link signs, but there is no key")
        self.checker = SignatureChecker(key) if key is not None else None
        self.dropped = [Counter[Verdict]() for _ in self.modes]  # since the last report
        self.dropped_total = Counter[Verdict]()
        # per link, since the start; every key present, so another thread may read it
        self.dropped_by_link = [Counter(dict.fromkeys(DROP_VERDICTS, 0)) for _ in self.modes]

    @property
    def key(self) -> bytes | None:
        """The current key."""
        return None if self.checker is None else self.checker.key

    @property
    def timestamp(self) -> int:
        """Newest timestamp accepted [ticks] (0 without a key)."""
        return 0 if self.checker is None else self.checker.timestamp

    def signs(self, link: int) -> bool:
        """Frames sent on ``link`` are signed."""
        return self.checker is not None and self.modes[link] is not SigningMode.OFF

    def admit(self, frame: bytes | bytearray, link: int, *, now_ticks: int) -> Admission:
        """Whether ``frame`` (as received on ``link``) may be read; drops are counted."""
        mode = self.modes[link]
        if mode is SigningMode.OFF or self.checker is None:
            return Admission(True, None)
        verdict = self.checker.check(frame, now_ticks=now_ticks)
        if verdict is Verdict.GOOD or (
            verdict is Verdict.UNSIGNED and mode is SigningMode.OPTIONAL
        ):
            return Admission(True, verdict)
        self.dropped[link][verdict] += 1
        self.dropped_total[verdict] += 1
        self.dropped_by_link[link][verdict] += 1
        return Admission(False, verdict)

    def take_dropped(self, link: int) -> dict[Verdict, int]:
        """Drops on ``link`` since the last call (for a rate-limited report)."""
        out = dict(self.dropped[link])
        self.dropped[link].clear()
        return out

    def setup_refusal(
        self,
        frame: bytes | bytearray,
        verdict: Verdict | None,
        *,
        new_key: bytes,
        armed: bool,
        now_ticks: int,
    ) -> str:
        """Why a SETUP_SIGNING (``frame``, its admission verdict) is refused; "" if not."""
        if self.checker is None:
            return "the vehicle has no key (set signing_key_file)"
        if verdict is None:  # arrived on an ``off`` link: check it now
            verdict = self.checker.check(frame, now_ticks=now_ticks)
        if verdict is not Verdict.GOOD:
            return f"not signed with the current key ({verdict.value})"
        if armed:
            return "armed"
        if not any(new_key):
            return "an all-zero key turns signing off: change the configuration instead"
        return ""

    def rekey(self, key: bytes, *, initial_timestamp: int = 0) -> None:
        """Check with ``key`` from now on (the caller re-keys its encoders)."""
        if self.checker is None:
            raise SigningKeyError("no key to replace")
        self.checker.rekey(key, initial_timestamp=initial_timestamp)
