"""The vehicle side of the MAVLink mission protocol: a pure state machine.

Messages in (with the peer they came from and the time ``now_s``), messages out;
no sockets, no clock. Behaviour, after the MAVLink mission protocol and PX4's
``mavlink_mission.cpp``:

Upload (MISSION_COUNT -> MISSION_REQUEST_INT(seq) / MISSION_ITEM_INT(seq) ... ->
MISSION_ACK). Items are collected in a buffer; the stored mission changes only
when the last item arrived *and* the whole list decoded and validated, so a
half-finished, cancelled, timed-out or refused upload leaves the stored mission
exactly as it was (atomic). In detail:

* ``mission_type`` MISSION (0) only: FENCE and RALLY uploads are answered
  MAV_MISSION_UNSUPPORTED (with that mission_type), except empty ones, which are
  trivially accepted (this vehicle never holds fence or rally items).
* A count of 0 clears the mission; a count over ``max_items`` is MAV_MISSION_NO_SPACE.
* While a mission flies (the commander's ``busy`` reason) uploads and clears are
  MAV_MISSION_DENIED, with a STATUSTEXT saying why.
* A second upload from another peer while one runs is MAV_MISSION_ERROR ("busy");
  a new MISSION_COUNT from the same peer restarts its upload.
* An item already received (a late answer to a re-request of ours) is ignored,
  as PX4 does now (``handle_mission_item_both``: "Item sequence not expected,
  ignore item"): the re-request timer below covers a request that got lost.
  Answering it with a request would echo: MAVSDK answers every request with the
  item again and counts it against its 5 sends per item (``UploadWorkItem::
  process_mission_request_int``), so one late item would make every later item
  travel twice, and each further late one once more, until MAVSDK gives up with
  TIMEOUT. A sequence number ahead of the expected one ends the upload with
  MAV_MISSION_INVALID_SEQUENCE. An item of another mission_type ends it
  with MAV_MISSION_ERROR; a legacy float MISSION_ITEM with MAV_MISSION_UNSUPPORTED
  (the vehicle asks for MISSION_ITEM_INT and advertises MISSION_INT).
* No item within ``item_timeout_s``: the request is repeated, ``retries`` times;
  then the upload ends with MAV_MISSION_OPERATION_CANCELLED.
* A MISSION_ACK from the ground station during the upload cancels it.
* Complete: the validator decodes and checks the items; a failure is answered with
  the MAV_MISSION_RESULT of the field it names (see ``FIELD_RESULTS``: e.g. an
  unknown command is UNSUPPORTED, a bad frame UNSUPPORTED_FRAME, a bad param3
  INVALID_PARAM3, an unreachable pose INVALID) and a STATUSTEXT with the reason;
  success stores the mission and answers MAV_MISSION_ACCEPTED.
* A repeat of the final item after the ACK (the ACK was lost) gets the same ACK
  again (PX4 PR 9547).

Download (MISSION_REQUEST_LIST -> MISSION_COUNT, MISSION_REQUEST_INT(seq) ->
MISSION_ITEM_INT(seq), ground station's MISSION_ACK ends it) is served from a
snapshot taken at MISSION_REQUEST_LIST, so an upload committed meanwhile cannot mix
two missions in one download; a sequence number out of range is answered with
MAV_MISSION_INVALID_SEQUENCE. Legacy MISSION_REQUEST is answered with
MISSION_ITEM_INT too. FENCE and RALLY download as empty lists.

Clear (MISSION_CLEAR_ALL): MISSION or ALL clear the mission, FENCE and RALLY have
nothing to clear; each is acknowledged with its mission_type.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

from bridge.mission_items import MissionItem, MissionRefusedError, StoredMission, Validator
from bridge.vehicle_state import (
    MissionAcceptedEvent,
    MissionClearedEvent,
    Note,
    Outgoing,
    Peer,
    VehicleEvent,
)

Output = Outgoing | Note | VehicleEvent

MISSION = mavlink.MAV_MISSION_TYPE_MISSION
MISSION_TYPE_ALL = mavlink.MAV_MISSION_TYPE_ALL
_TYPE_NAMES = {0: "mission", 1: "fence", 2: "rally", 255: "all"}

#: MAV_MISSION_RESULT for the field a decode or validation error names.
FIELD_RESULTS: dict[str | None, int] = {
    None: mavlink.MAV_MISSION_INVALID,
    "count": mavlink.MAV_MISSION_INVALID,
    "sequence": mavlink.MAV_MISSION_INVALID_SEQUENCE,
    "command": mavlink.MAV_MISSION_UNSUPPORTED,
    "frame": mavlink.MAV_MISSION_UNSUPPORTED_FRAME,
    "mission_type": mavlink.MAV_MISSION_ERROR,
    "param1": mavlink.MAV_MISSION_INVALID_PARAM1,
    "param2": mavlink.MAV_MISSION_INVALID_PARAM2,
    "param3": mavlink.MAV_MISSION_INVALID_PARAM3,
    "param4": mavlink.MAV_MISSION_INVALID_PARAM4,
    "x": mavlink.MAV_MISSION_INVALID_PARAM5_X,
    "y": mavlink.MAV_MISSION_INVALID_PARAM6_Y,
    "z": mavlink.MAV_MISSION_INVALID_PARAM7,
}


def item_from_message(msg: mavlink.MAVLink_mission_item_int_message) -> MissionItem:
    """Our item type from a MISSION_ITEM_INT (values are already float32/int32)."""
    return MissionItem(
        seq=int(msg.seq),
        command=int(msg.command),
        frame=int(msg.frame),
        param1=float(msg.param1),
        param2=float(msg.param2),
        param3=float(msg.param3),
        param4=float(msg.param4),
        x=int(msg.x),
        y=int(msg.y),
        z=float(msg.z),
        current=int(msg.current),
        autocontinue=int(msg.autocontinue),
        mission_type=int(msg.mission_type),
    )


def message_from_item(it: MissionItem, peer: Peer) -> mavlink.MAVLink_mission_item_int_message:
    """MISSION_ITEM_INT carrying ``it`` to ``peer``."""
    return mavlink.MAVLink_mission_item_int_message(
        peer.system_id,
        peer.component_id,
        it.seq,
        it.frame,
        it.command,
        it.current,
        it.autocontinue,
        it.param1,
        it.param2,
        it.param3,
        it.param4,
        it.x,
        it.y,
        it.z,
        it.mission_type,
    )


@dataclass
class _Upload:
    peer: Peer
    count: int
    items: list[MissionItem] = field(default_factory=list)
    deadline_s: float = 0.0
    retries_left: int = 0


@dataclass
class _Ack:
    """The final ACK of an upload, kept to answer a repeated final item."""

    count: int
    result: int
    until_s: float


@dataclass
class _Snapshot:
    mission_type: int
    items: tuple[MissionItem, ...]
    until_s: float


class MissionProtocol:
    """Upload, download and clear of missions (see the module docstring).

    Parameters
    ----------
    validate : decodes and checks a complete item list, returning the decoded
        mission or raising `bridge.mission_items.MissionRefusedError` (the domain's
        decoding and checks, e.g. `mission.validation.mission_validator`).
    item_timeout_s : wait for an item before re-requesting it [s].
    retries : re-requests before an upload is abandoned.
    max_items : the largest mission accepted.
    snapshot_s : how long a download snapshot and a final ACK are kept [s].
    """

    def __init__(
        self,
        *,
        validate: Validator,
        item_timeout_s: float = 1.0,
        retries: int = 5,
        max_items: int = 2000,
        snapshot_s: float = 10.0,
    ) -> None:
        self.validate = validate
        self.item_timeout_s = item_timeout_s
        self.retries = retries
        self.max_items = max_items
        self.snapshot_s = snapshot_s
        self.items: tuple[MissionItem, ...] = ()
        self.mission: StoredMission | None = None
        self._upload: _Upload | None = None
        self._acks: dict[Peer, _Ack] = {}
        self._snapshots: dict[Peer, _Snapshot] = {}

    @property
    def uploading(self) -> bool:
        """An upload is in progress."""
        return self._upload is not None

    # ------------------------------------------------------------------ input

    def handle(
        self, msg: mavlink.MAVLink_message, peer: Peer, now_s: float, *, busy: str | None
    ) -> list[Output]:
        """React to one mission-protocol message from ``peer``.

        Parameters
        ----------
        msg : MISSION_COUNT, MISSION_ITEM_INT, MISSION_ITEM, MISSION_REQUEST_LIST,
            MISSION_REQUEST_INT, MISSION_REQUEST, MISSION_CLEAR_ALL or MISSION_ACK
            (others are ignored). The caller has checked that it targets us.
        peer : who sent it.
        now_s : time [s] (any monotonic clock).
        busy : why the mission may not change now (a mission flies), or None.
        """
        kind = msg.get_type()
        mission_type = int(getattr(msg, "mission_type", MISSION))
        if kind == "MISSION_COUNT":
            return self._on_count(int(msg.count), mission_type, peer, now_s, busy)
        if kind == "MISSION_ITEM_INT":
            return self._on_item(item_from_message(msg), peer, now_s)
        if kind == "MISSION_ITEM":
            return self._on_legacy_item(peer, mission_type)
        if kind == "MISSION_REQUEST_LIST":
            return self._on_request_list(mission_type, peer, now_s)
        if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            return self._on_request(int(msg.seq), mission_type, peer, now_s)
        if kind == "MISSION_CLEAR_ALL":
            return self._on_clear(mission_type, peer, busy)
        if kind == "MISSION_ACK":
            return self._on_ack(peer)
        return []

    def poll(self, now_s: float) -> list[Output]:
        """Timeouts: re-request a missing item, or abandon the upload after the retries."""
        self._acks = {p: a for p, a in self._acks.items() if a.until_s > now_s}
        self._snapshots = {p: s for p, s in self._snapshots.items() if s.until_s > now_s}
        up = self._upload
        if up is None or now_s < up.deadline_s:
            return []
        if up.retries_left > 0:
            up.retries_left -= 1
            up.deadline_s = now_s + self.item_timeout_s
            return [self._request(up)]
        self._upload = None
        return [
            Note(
                f"mission upload timed out at item {len(up.items)} of {up.count}: "
                "kept the stored mission"
            ),
            self._ack(up.peer, mavlink.MAV_MISSION_OPERATION_CANCELLED, MISSION),
        ]

    # --------------------------------------------------------------- upload

    def _on_count(
        self, count: int, mission_type: int, peer: Peer, now_s: float, busy: str | None
    ) -> list[Output]:
        if mission_type != MISSION:
            if count == 0:
                return [self._ack(peer, mavlink.MAV_MISSION_ACCEPTED, mission_type)]
            return [
                Note(
                    f"{_TYPE_NAMES.get(mission_type, mission_type)} upload refused: not supported"
                ),
                self._ack(peer, mavlink.MAV_MISSION_UNSUPPORTED, mission_type),
            ]
        if busy is not None:
            return [
                Note(f"mission upload refused: {busy}"),
                self._ack(peer, mavlink.MAV_MISSION_DENIED, MISSION),
            ]
        if self._upload is not None and self._upload.peer != peer:
            return [
                Note("mission upload refused: another upload is in progress"),
                self._ack(peer, mavlink.MAV_MISSION_ERROR, MISSION),
            ]
        self._upload = None  # the same peer starting over drops its partial upload
        if count > self.max_items:
            return [
                Note(f"mission upload refused: {count} items, at most {self.max_items}"),
                self._ack(peer, mavlink.MAV_MISSION_NO_SPACE, MISSION),
            ]
        if count == 0:
            return [*self._clear(), self._ack(peer, mavlink.MAV_MISSION_ACCEPTED, MISSION)]
        up = _Upload(peer=peer, count=count, retries_left=self.retries)
        up.deadline_s = now_s + self.item_timeout_s
        self._upload = up
        return [self._request(up)]

    def _on_item(self, item: MissionItem, peer: Peer, now_s: float) -> list[Output]:
        up = self._upload
        if up is None or up.peer != peer:
            ack = self._acks.get(peer)
            if ack is not None and item.seq == ack.count - 1:
                return [self._ack(peer, ack.result, MISSION)]  # our final ACK was lost
            return []
        expected = len(up.items)
        if item.mission_type != MISSION:
            self._upload = None
            return [
                Note(f"mission upload ended: item {item.seq} has mission_type {item.mission_type}"),
                self._ack(peer, mavlink.MAV_MISSION_ERROR, MISSION),
            ]
        if item.seq < expected:
            return []  # a late duplicate (module notes): the re-request timer runs on
        if item.seq > expected:
            self._upload = None
            return [
                Note(f"mission upload ended: item {item.seq} sent, {expected} requested"),
                self._ack(peer, mavlink.MAV_MISSION_INVALID_SEQUENCE, MISSION),
            ]
        up.items.append(item)
        if len(up.items) < up.count:
            up.deadline_s = now_s + self.item_timeout_s
            up.retries_left = self.retries
            return [self._request(up)]
        self._upload = None
        return self._finish(up, now_s)

    def _on_legacy_item(self, peer: Peer, mission_type: int) -> list[Output]:
        if self._upload is None or self._upload.peer != peer:
            return []
        self._upload = None
        return [
            Note("mission upload ended: send MISSION_ITEM_INT, not MISSION_ITEM"),
            self._ack(peer, mavlink.MAV_MISSION_UNSUPPORTED, mission_type),
        ]

    def _finish(self, up: _Upload, now_s: float) -> list[Output]:
        items = tuple(up.items)
        try:
            mission = self.validate(items)
        except MissionRefusedError as exc:
            result = FIELD_RESULTS.get(exc.field, mavlink.MAV_MISSION_INVALID)
            self._acks[up.peer] = _Ack(up.count, result, now_s + self.snapshot_s)
            return [
                Note(f"mission rejected: {exc}", mavlink.MAV_SEVERITY_ERROR),
                self._ack(up.peer, result, MISSION),
            ]
        self.items, self.mission = items, mission
        self._acks[up.peer] = _Ack(up.count, mavlink.MAV_MISSION_ACCEPTED, now_s + self.snapshot_s)
        return [
            Note(
                f"mission accepted: {mission.kind.name.lower()}, {len(items)} items, "
                f"{mission.duration_s:.1f} s",
                mavlink.MAV_SEVERITY_INFO,
            ),
            MissionAcceptedEvent(mission),
            self._ack(up.peer, mavlink.MAV_MISSION_ACCEPTED, MISSION),
        ]

    # -------------------------------------------------------- download, clear

    def _on_request_list(self, mission_type: int, peer: Peer, now_s: float) -> list[Output]:
        items = self.items if mission_type == MISSION else ()
        self._snapshots[peer] = _Snapshot(mission_type, items, now_s + self.snapshot_s)
        return [
            Outgoing(
                mavlink.MAVLink_mission_count_message(
                    peer.system_id, peer.component_id, len(items), mission_type
                ),
                peer,
            )
        ]

    def _on_request(self, seq: int, mission_type: int, peer: Peer, now_s: float) -> list[Output]:
        snap = self._snapshots.get(peer)
        if snap is not None and snap.mission_type == mission_type:
            items = snap.items
            snap.until_s = now_s + self.snapshot_s
        else:
            items = self.items if mission_type == MISSION else ()
        if not 0 <= seq < len(items):
            return [self._ack(peer, mavlink.MAV_MISSION_INVALID_SEQUENCE, mission_type)]
        return [Outgoing(message_from_item(items[seq], peer), peer)]

    def _on_clear(self, mission_type: int, peer: Peer, busy: str | None) -> list[Output]:
        if mission_type not in (MISSION, MISSION_TYPE_ALL):
            return [self._ack(peer, mavlink.MAV_MISSION_ACCEPTED, mission_type)]
        if busy is not None:
            return [
                Note(f"mission clear refused: {busy}"),
                self._ack(peer, mavlink.MAV_MISSION_DENIED, mission_type),
            ]
        return [*self._clear(), self._ack(peer, mavlink.MAV_MISSION_ACCEPTED, mission_type)]

    def _on_ack(self, peer: Peer) -> list[Output]:
        self._snapshots.pop(peer, None)  # a download is complete (or given up)
        if self._upload is not None and self._upload.peer == peer:
            up, self._upload = self._upload, None
            return [Note(f"mission upload cancelled at item {len(up.items)} of {up.count}")]
        return []

    def _clear(self) -> list[Output]:
        had = bool(self.items)
        self.items, self.mission = (), None
        return [MissionClearedEvent()] if had else []

    # ---------------------------------------------------------------- output

    def _request(self, up: _Upload) -> Outgoing:
        return Outgoing(
            mavlink.MAVLink_mission_request_int_message(
                up.peer.system_id, up.peer.component_id, len(up.items), MISSION
            ),
            up.peer,
        )

    @staticmethod
    def _ack(peer: Peer, result: int, mission_type: int) -> Outgoing:
        return Outgoing(
            mavlink.MAVLink_mission_ack_message(
                peer.system_id, peer.component_id, result, mission_type
            ),
            peer,
        )


def remembered(validator: Validator, context: Callable[[], object], size: int = 4) -> Validator:
    """``validator`` answering a repeat of one of the last ``size`` missions at once.

    ``context`` returns (hashable) everything else the result depends on (the
    limits); a repeat under another context is validated again.

    The final MISSION_ACK of an upload waits for the validation (0.1-0.3 s of CPU,
    seconds of wall time on a loaded machine) and MAVSDK gives up 2.5 s after its
    last item; a client uploading the same items again under the same limits (a
    retry after such a TIMEOUT, a re-upload) gets the same answer without the wait.
    A refusal is remembered too (the same exception again).
    """
    cache: dict[tuple, tuple[object, BaseException | None]] = {}

    def validate(items):
        key = (tuple(items), context())
        if key not in cache:
            try:
                cache[key] = (validator(items), None)
            except MissionRefusedError as exc:
                cache[key] = (None, exc)
            while len(cache) > size:
                del cache[next(iter(cache))]  # the oldest
        mission, error = cache[key]
        if error is not None:
            raise error
        return mission

    return validate
