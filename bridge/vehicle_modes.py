"""Flight modes of the vehicle and their PX4 encoding in HEARTBEAT and DO_SET_MODE.

The vehicle reports itself as a PX4 autopilot (``MAV_AUTOPILOT_PX4``) so that
MAVSDK and QGroundControl apply their PX4 mode logic. PX4 packs its mode into
HEARTBEAT ``custom_mode`` as ``main_mode << 16 | sub_mode << 24``
(``px4_custom_mode.h``), and a ground station asks for a mode with
MAV_CMD_DO_SET_MODE (176): p1 base mode with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
p2 main mode, p3 sub mode (MAVSDK's ``start_mission()`` sends 129, 4, 4).
The modes this vehicle has (all PX4 AUTO sub modes, since it has no RC):

=========  =========  ========  ==========================================
mode       main (p2)  sub (p3)  meaning here
=========  =========  ========  ==========================================
HOLD       4 AUTO     3 LOITER  hold the current pose (MAVSDK "Hold"); boot mode
MISSION    4 AUTO     4 MISSION fly the accepted end-effector mission
TAKEOFF    4 AUTO     2 TAKEOFF climb to the takeoff height, then HOLD
LAND       4 AUTO     6 LAND    descend; disarms once landed
=========  =========  ========  ==========================================

Any other (main, sub) is refused with MAV_RESULT_DENIED and a STATUSTEXT.
HEARTBEAT ``base_mode`` = CUSTOM_MODE_ENABLED | STABILIZE | GUIDED | AUTO (what
PX4 reports in its AUTO modes) | SAFETY_ARMED when armed.
"""

from __future__ import annotations

from enum import Enum

from pymavlink.dialects.v20 import common as mavlink

PX4_MAIN_AUTO = 4
PX4_SUB_AUTO_TAKEOFF = 2
PX4_SUB_AUTO_LOITER = 3
PX4_SUB_AUTO_MISSION = 4
PX4_SUB_AUTO_LAND = 6


class FlightMode(Enum):
    """The vehicle's modes; the value is PX4's (main mode, sub mode)."""

    HOLD = (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)
    MISSION = (PX4_MAIN_AUTO, PX4_SUB_AUTO_MISSION)
    TAKEOFF = (PX4_MAIN_AUTO, PX4_SUB_AUTO_TAKEOFF)
    LAND = (PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND)


def custom_mode(mode: FlightMode) -> int:
    """HEARTBEAT ``custom_mode`` of ``mode``: main << 16 | sub << 24 (PX4)."""
    main, sub = mode.value
    return (main << 16) | (sub << 24)


def mode_from_custom(custom: int) -> FlightMode | None:
    """Inverse of :func:`custom_mode`; None for a mode this vehicle does not have."""
    return mode_from_px4((custom >> 16) & 0xFF, (custom >> 24) & 0xFF)


def mode_from_px4(main: int, sub: int) -> FlightMode | None:
    """The mode of a PX4 (main, sub) pair as DO_SET_MODE p2, p3 carry it, or None."""
    for mode in FlightMode:
        if mode.value == (main, sub):
            return mode
    return None


def base_mode(*, armed: bool) -> int:
    """HEARTBEAT ``base_mode`` flags (the same in every mode: all of them are AUTO)."""
    flags = (
        mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        | mavlink.MAV_MODE_FLAG_AUTO_ENABLED
    )
    return flags | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
