"""What the vehicle endpoint asks of the autopilot it serves: a typed interface.

The endpoint (`bridge.vehicle`) moves MAVLink; the decisions are the autopilot's
commander (`controller.autopilot.commander.Commander` implements
:class:`Autopilot`): arming, modes, mission progress and the link-loss failsafe.
The endpoint calls it from its own thread, with its clock, and sends or delivers
whatever it returns (:data:`Output`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Protocol

import numpy as np

from bridge.vehicle_state import (
    CommanderStatus,
    MissionAcceptedEvent,
    MissionClearedEvent,
    MissionState,
    Note,
    Outgoing,
    VehicleEvent,
    VehicleState,
)

#: What a commander's input produces: messages to send, STATUSTEXTs, controller events.
Output = Outgoing | Note | VehicleEvent


class LinkRole(Enum):
    """What a link carries; it decides which loss time applies to it."""

    GCS = "gcs"
    API = "api"


@dataclass(frozen=True)
class CommandReply:
    """What a command produced: the COMMAND_ACK result and what else follows."""

    result: int
    outputs: list[Output] = field(default_factory=list)


class Autopilot(Protocol):
    """The commander as the endpoint drives it (all calls from the endpoint's thread)."""

    armed: bool
    mission_state: MissionState
    reached: int
    home_W_m: np.ndarray | None
    state: VehicleState | None

    @property
    def link_roles(self) -> tuple[LinkRole, ...]:
        """The role of each watched link (empty: no link-loss failsafe)."""
        ...

    def status(self) -> CommanderStatus:
        """Immutable snapshot for the controller."""
        ...

    @property
    def busy(self) -> str | None:
        """Why the stored mission may not change now, or None."""
        ...

    def state_problem(self, now_s: float, *, forced: bool = False) -> str | None:
        """Why the vehicle state does not allow arming or starting, or None."""
        ...

    def on_state(self, state: VehicleState, now_s: float) -> list[Output]:
        """A new vehicle state from the controller."""
        ...

    def on_mission(self, event: MissionAcceptedEvent | MissionClearedEvent) -> None:
        """The mission protocol stored a new mission or cleared it."""
        ...

    def set_current(self, seq: int) -> list[Output]:
        """MISSION_SET_CURRENT."""
        ...

    def command(self, command: int, p: tuple[float, ...], now_s: float) -> CommandReply:
        """One command; ``p`` holds params 1-7."""
        ...

    def link_heard(self, link: int, now_s: float, *, gcs_heartbeat: bool = True) -> list[Output]:
        """An accepted message arrived on ``link``."""
        ...

    def tick(self, now_s: float) -> list[Output]:
        """Timers (every endpoint pass)."""
        ...

    def loss_time_s(self, role: LinkRole) -> float:
        """Loss time of ``role`` [s]; 0 when its links are not watched."""
        ...
