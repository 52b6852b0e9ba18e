"""The commander's test vehicle: settings, a two-waypoint mission, states and command params.

Shared by the commander, failsafe and endpoint tests (`controller.autopilot.commander`).
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from bridge.command_checks import ARM_FORCE_MAGIC
from bridge.geometry import rotation_from_ypr
from bridge.vehicle_state import VehicleState
from controller.autopilot.commander import Commander
from mission.decoding import decode
from mission.encoding import encode
from mission.trajectory import PoseWaypointTrajectory

NAN7 = (math.nan,) * 7
P_E = np.array([0.2, 0.0, 1.5])
R_E = rotation_from_ypr([3.0, 0.0, -3.0])
SETTINGS = {
    "MIS_TAKEOFF_ALT": 2.5,
    "MIS_MIN_ALT": 0.3,
    "MIS_START_TOL": 0.1,
    "MIS_START_ATOL": 0.35,
}
ORIGIN_ALT_M = 488.0
MISSION = decode(
    encode(
        PoseWaypointTrajectory(
            [(0.0, P_E, [3.0, 0.0, -3.0]), (2.0, P_E + np.array([0.2, 0, 0]), [3.0, 0.0, -3.0])]
        )
    )
)


def params(*p: float) -> tuple[float, ...]:
    """Command params 1..7, NaN where not given (as MAVSDK sends unused ones)."""
    return (*p, *NAN7[len(p) :])


def state(**overrides) -> VehicleState:
    """A hovering vehicle state at 2 m whose end-effector is at (P_E, R_E), ``overrides`` applied."""
    fields = dict(
        valid=True,
        p_WB_W_m=np.array([0.0, 0.0, 2.0]),
        R_WB=np.eye(3),
        v_WB_W_m_s=np.zeros(3),
        omega_B_rad_s=np.zeros(3),
        p_WE_W_m=P_E,
        R_WE=R_E,
    )
    fields.update(overrides)
    return VehicleState(**fields)


def arm(c: Commander, now: float = 0.1, force: bool = False) -> int:
    return c.command(
        mavlink.MAV_CMD_COMPONENT_ARM_DISARM, params(1, ARM_FORCE_MAGIC if force else 0), now
    ).result
