"""What flows between the running controller and its vehicle MAVLink endpoint.

Controller -> endpoint: :class:`VehicleState`, a snapshot the controller publishes
whenever it likes (every control step or slower); the endpoint keeps the latest.
Endpoint -> controller: the events below, drained without blocking, and
:class:`CommanderStatus`, the endpoint's commanded state (armed, mode, mission).
The endpoint runs the vehicle's commander (as PX4's ``commander``;
`controller.autopilot.commander`, injected through `bridge.vehicle_autopilot`): it
decides arming and modes from the commands it accepts and tells the controller
through events; the controller reports physics and the mission clock. These types
are the contract of the two sides, so they live with the protocol (`bridge`); a
mission travels as `bridge.mission_items.StoredMission`.

Frames and units are the project's (world ENU z-up, body FLU, SI); the endpoint
converts to NED/FRD through `bridge.frames` when it builds telemetry.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from bridge.mission_items import StoredMission
from bridge.vehicle_modes import FlightMode

Array = np.ndarray


def _nan3() -> Array:
    return np.full(3, np.nan)


def _nan33() -> Array:
    return np.full((3, 3), np.nan)


class LandedState(IntEnum):
    """MAV_LANDED_STATE, as EXTENDED_SYS_STATE carries it."""

    UNDEFINED = mavlink.MAV_LANDED_STATE_UNDEFINED
    ON_GROUND = mavlink.MAV_LANDED_STATE_ON_GROUND
    IN_AIR = mavlink.MAV_LANDED_STATE_IN_AIR
    TAKEOFF = mavlink.MAV_LANDED_STATE_TAKEOFF
    LANDING = mavlink.MAV_LANDED_STATE_LANDING


class MissionState(IntEnum):
    """MISSION_STATE, as MISSION_CURRENT carries it."""

    NO_MISSION = mavlink.MISSION_STATE_NO_MISSION
    NOT_STARTED = mavlink.MISSION_STATE_NOT_STARTED
    ACTIVE = mavlink.MISSION_STATE_ACTIVE
    PAUSED = mavlink.MISSION_STATE_PAUSED
    COMPLETE = mavlink.MISSION_STATE_COMPLETE


@dataclass(frozen=True, kw_only=True, eq=False)
class VehicleState:
    """Snapshot the controller publishes (missing values are NaN).

    Attributes
    ----------
    valid : the state estimate is good enough to fly on (pose feed fresh, filters
        converged); arming and mission start are refused otherwise.
    p_WB_W_m : (3,) vehicle position, world [m].
    R_WB : (3, 3) vehicle attitude, body FLU -> world ENU.
    v_WB_W_m_s : (3,) vehicle velocity, world [m/s].
    omega_B_rad_s : (3,) vehicle angular velocity, body [rad/s].
    landed : landed state (the case study starts in hover: IN_AIR).
    p_WE_W_m : (3,) measured end-effector position, world [m].
    R_WE : (3, 3) measured end-effector orientation, end-effector -> world.
    ee_position_error_W_m : (3,) p_e,d - p_e, world [m] (eq. 18).
    ee_orientation_error_rad : rotation angle of R_e,d R_e^T [rad].
    mission_time_s : the trajectory clock of the running mission [s] (stops while
        the mission is held); NaN when no mission runs.
    """

    valid: bool
    p_WB_W_m: Array
    R_WB: Array
    v_WB_W_m_s: Array
    omega_B_rad_s: Array
    landed: LandedState = LandedState.IN_AIR
    p_WE_W_m: Array = field(default_factory=_nan3)
    R_WE: Array = field(default_factory=_nan33)
    ee_position_error_W_m: Array = field(default_factory=_nan3)
    ee_orientation_error_rad: float = float("nan")
    mission_time_s: float = float("nan")

    def finite(self) -> bool:
        """Position, attitude and velocities are all finite."""
        return bool(
            all(
                np.all(np.isfinite(v))
                for v in (self.p_WB_W_m, self.R_WB, self.v_WB_W_m_s, self.omega_B_rad_s)
            )
        )


@dataclass(frozen=True)
class CommanderStatus:
    """The endpoint's commanded state, for the controller to follow.

    Attributes
    ----------
    armed : motors may spin.
    mode : current flight mode.
    mission : the accepted mission (None if there is none).
    mission_state : where that mission is.
    home_W_m : (3,) home position (set at arming), None before.
    failsafe : why a link-loss failsafe is under way ("" when none is).
    links_lost : link roles whose peers have all gone silent (``("GCS",)``, ``("API",)``).
    """

    armed: bool
    mode: FlightMode
    mission: StoredMission | None
    mission_state: MissionState
    home_W_m: Array | None
    failsafe: str = ""
    links_lost: tuple[str, ...] = ()


# -------------------------------------------------------------------- events


@dataclass(frozen=True)
class ArmEvent:
    """Arm (``armed`` True) or disarm now; ``reason`` says who asked."""

    armed: bool
    forced: bool = False
    reason: str = ""


@dataclass(frozen=True)
class MissionStartEvent:
    """Fly ``mission``: from mission time 0, or from where it was held if ``resume``."""

    mission: StoredMission
    resume: bool


@dataclass(frozen=True)
class HoldEvent:
    """Hold the current pose (a running mission is paused: its clock stops).

    ``reason`` is empty for a commanded hold, else the failsafe's (e.g. "GCS link lost").
    """

    reason: str = ""


@dataclass(frozen=True)
class TakeoffEvent:
    """Climb to ``altitude_W_m`` (world z) and hold."""

    altitude_W_m: float


@dataclass(frozen=True)
class LandEvent:
    """Descend and land where the vehicle is.

    ``reason`` is empty for a commanded land, else the failsafe's.
    """

    reason: str = ""


@dataclass(frozen=True)
class ParamEvent:
    """A parameter was set (validated against its bounds): apply it to the running law.

    ``path`` locates the value in `controller.config.ControllerConfig` (None for
    values the endpoint uses itself, e.g. ``MIS_*``);
    `controller.autopilot.parameters.apply_param`.
    """

    name: str
    value: float
    path: tuple[str | int, ...] | None


@dataclass(frozen=True)
class MissionAcceptedEvent:
    """A new mission was uploaded, validated and stored (it replaces the old one)."""

    mission: StoredMission


@dataclass(frozen=True)
class MissionClearedEvent:
    """The stored mission was cleared."""


VehicleEvent = (
    ArmEvent
    | MissionStartEvent
    | HoldEvent
    | TakeoffEvent
    | LandEvent
    | ParamEvent
    | MissionAcceptedEvent
    | MissionClearedEvent
)


# ---------------------------------------------------------- link-level plumbing


@dataclass(frozen=True)
class Peer:
    """A remote MAVLink component on one of the endpoint's links."""

    link: int
    system_id: int
    component_id: int


@dataclass(frozen=True)
class CommandRequest:
    """A command the endpoint forwards: the controller answers it (`VehicleEndpoint.answer`).

    Attributes
    ----------
    command : MAV_CMD id.
    params : params 1-7 (COMMAND_INT's x, y as floats), as received (NaN possible).
    peer : who sent it (the ACK goes back to it).
    """

    command: int
    params: tuple[float, ...]
    peer: Peer


@dataclass(frozen=True)
class Outgoing:
    """A message to send: to one peer's link, or to every link when ``to`` is None."""

    msg: mavlink.MAVLink_message
    to: Peer | None = None


def item_reached(seq: int) -> Outgoing:
    """MISSION_ITEM_REACHED of item ``seq``, to every link."""
    return Outgoing(mavlink.MAVLink_mission_item_reached_message(seq))


@dataclass(frozen=True)
class Note:
    """A STATUSTEXT to every link; the endpoint splits texts over 50 characters into chunks."""

    text: str
    severity: int = mavlink.MAV_SEVERITY_WARNING


def statustext_messages(note: Note, chunk_id: int) -> list[mavlink.MAVLink_statustext_message]:
    """STATUSTEXT frames of ``note``: one if it fits in 50 characters, else chunks.

    MAVLink 2 chunking: every chunk carries the same non-zero ``id`` and its
    ``chunk_seq``; a chunk shorter than 50 characters (empty if need be) ends it.
    """
    data = note.text.encode("utf-8", "replace")
    if len(data) <= 50:
        return [mavlink.MAVLink_statustext_message(note.severity, data, 0, 0)]
    chunks = [data[i : i + 50] for i in range(0, len(data), 50)]
    if len(chunks[-1]) == 50:
        chunks.append(b"")
    return [
        mavlink.MAVLink_statustext_message(note.severity, c, chunk_id, k)
        for k, c in enumerate(chunks)
    ]
