"""Mission items as the MAVLink mission protocol carries them, and how a list is refused.

The wire-level vocabulary the vehicle's mission protocol (`bridge.mission_protocol`)
and the mission encoding (`mission.encoding`, `mission.validation`) share: the item
type, the error a refused item list raises (naming the field that decides the
MISSION_ACK result) and what a stored mission must offer the protocol. What the
items *mean* is the mission package's business; the protocol never decodes them.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Protocol

MISSION_TYPE_MISSION = 0


@dataclass(frozen=True, slots=True)
class MissionItem:
    """One MISSION_ITEM_INT, field for field (values already in their wire types).

    Attributes
    ----------
    seq : index in the mission.
    command : MAV_CMD id.
    frame : MAV_FRAME id.
    param1, param2, param3, param4 : float32 values (held as Python floats).
    x, y : int32.
    z : float32 value.
    current : 1 for the item the mission starts at (item 0), else 0.
    autocontinue : 1 to continue to the next item automatically.
    mission_type : MAV_MISSION_TYPE (0 = MISSION).
    """

    seq: int
    command: int
    frame: int
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    current: int = 0
    autocontinue: int = 1
    mission_type: int = MISSION_TYPE_MISSION

    def same_as(self, other: MissionItem) -> bool:
        """Field-for-field equality where NaN equals NaN (``==`` says NaN != NaN)."""
        for name in self.__slots__:
            a, b = getattr(self, name), getattr(other, name)
            if a != b and not (isinstance(a, float) and math.isnan(a) and math.isnan(b)):
                return False
        return True


class MissionRefusedError(ValueError):
    """An uploaded item list is refused (it does not decode, or fails a check).

    Attributes
    ----------
    seq : index of the item to blame, or None for the list as a whole.
    field : the item field that decides it (``"count"``, ``"sequence"``, ``"command"``,
        ``"frame"``, ``"mission_type"``, ``"param1"`` .. ``"param4"``, ``"x"``, ``"y"``,
        ``"z"``) or None when no single field does; the MISSION_ACK result is chosen
        from it (`bridge.mission_protocol.FIELD_RESULTS`).
    """

    def __init__(self, message: str, *, seq: int | None, field: str | None = None) -> None:
        super().__init__(message)
        self.seq = seq
        self.field = field


class StoredMission(Protocol):
    """What the protocol needs of an accepted mission (`mission.encoding.EndEffectorMission`)."""

    @property
    def items(self) -> tuple[MissionItem, ...]:
        """The items it was decoded from (stored and served back)."""
        ...

    @property
    def kind(self) -> Enum:
        """What it flies (its name is announced)."""
        ...

    @property
    def duration_s(self) -> float:
        """Mission time [s] at which it is complete."""
        ...

    def reached_count(self, t_s: float) -> int:
        """Items reached at mission time ``t_s`` [s]."""
        ...


#: Decodes and checks a complete item list; raises `MissionRefusedError`.
Validator = Callable[[Sequence[MissionItem]], StoredMission]
