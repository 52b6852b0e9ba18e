"""Unit tests of bridge/command_checks.py: each command's parameters against common.xml.

Each row is a command with its params 1-7 and whether the spec (and PX4, where
it gives NaN a meaning) allows them; the refusal names the parameter. NaN in
the "ok" rows is what MAVSDK sends for a parameter it does not set.
"""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink

from bridge.command_checks import check_command, command_name

N = math.nan
INF = math.inf
C = mavlink

CASES = [
    # (command, params 1-7, the refusal names this parameter, or None if accepted)
    (C.MAV_CMD_COMPONENT_ARM_DISARM, (1, N, N, N, N, N, N), None),  # MAVSDK arm()
    (C.MAV_CMD_COMPONENT_ARM_DISARM, (0, 21196, 0, 0, 0, 0, 0), None),  # kill()
    (C.MAV_CMD_COMPONENT_ARM_DISARM, (1, 0, 5, 5, 5, 5, 5), None),  # reserved: ignored
    (C.MAV_CMD_COMPONENT_ARM_DISARM, (N, 0, 0, 0, 0, 0, 0), "param1"),
    (C.MAV_CMD_COMPONENT_ARM_DISARM, (0.5, 0, 0, 0, 0, 0, 0), "param1"),
    (C.MAV_CMD_COMPONENT_ARM_DISARM, (1, 7, 0, 0, 0, 0, 0), "param2"),
    (C.MAV_CMD_DO_SET_MODE, (129, 4, 4, N, N, N, N), None),  # MAVSDK start_mission()
    (C.MAV_CMD_DO_SET_MODE, (129.5, 4, 4, 0, 0, 0, 0), "param1"),
    (C.MAV_CMD_DO_SET_MODE, (129, N, 4, 0, 0, 0, 0), "param2"),
    (C.MAV_CMD_DO_SET_MODE, (129, 4, INF, 0, 0, 0, 0), "param3"),
    (C.MAV_CMD_MISSION_START, (0, 0, 0, 0, 0, 0, 0), None),
    (C.MAV_CMD_MISSION_START, (0, N, N, N, N, N, N), None),
    (C.MAV_CMD_MISSION_START, (N, 0, 0, 0, 0, 0, 0), "param1"),
    (C.MAV_CMD_MISSION_START, (0, -1, 0, 0, 0, 0, 0), "param2"),
    (C.MAV_CMD_DO_PAUSE_CONTINUE, (0, N, N, N, N, N, N), None),
    (C.MAV_CMD_DO_PAUSE_CONTINUE, (1, 0, 0, 0, 0, 0, 0), None),
    (C.MAV_CMD_DO_PAUSE_CONTINUE, (N, 0, 0, 0, 0, 0, 0), "param1"),  # the pause
    (C.MAV_CMD_DO_PAUSE_CONTINUE, (2, 0, 0, 0, 0, 0, 0), "param1"),
    (C.MAV_CMD_NAV_LOITER_UNLIM, (0, 0, 0, N, N, N, N), None),
    (C.MAV_CMD_NAV_LOITER_UNLIM, (0, 0, 0, 90, 0, 0, 0), None),
    (C.MAV_CMD_NAV_LOITER_UNLIM, (0, 0, 0, N, 47.4, 8.5, N), "param5"),
    (C.MAV_CMD_NAV_LOITER_UNLIM, (0, 0, 0, INF, N, N, N), "param4"),
    (C.MAV_CMD_NAV_TAKEOFF, (N, N, N, N, N, N, N), None),  # MAVSDK takeoff(): MIS_TAKEOFF_ALT
    (C.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, N, N, N, 490.0), None),
    (C.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, N, N, N, INF), "param7"),
    (C.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, N, 47.4, 8.5, 490.0), "param5"),
    (C.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, N, N, -INF, 490.0), "param6"),
    (C.MAV_CMD_NAV_TAKEOFF, (INF, 0, 0, N, N, N, N), "param1"),
    (C.MAV_CMD_NAV_LAND, (N, N, N, N, N, N, N), None),  # MAVSDK land()
    (C.MAV_CMD_NAV_LAND, (0, 0, 0, 0, 0, 0, 0), None),  # MAVProxy "land"
    (C.MAV_CMD_NAV_LAND, (-5, 0, 0, N, N, N, N), "param1"),
    (C.MAV_CMD_NAV_LAND, (0, 2, 0, N, N, N, N), "param2"),  # precision landing: none
    (C.MAV_CMD_NAV_LAND, (0, 0, 0, N, 1e9, N, N), "param5"),
    (C.MAV_CMD_NAV_LAND, (0, 0, 0, N, N, N, INF), "param7"),
    (C.MAV_CMD_SET_MESSAGE_INTERVAL, (33, 1e5, 0, 0, 0, 0, 0), None),
    (C.MAV_CMD_SET_MESSAGE_INTERVAL, (33, -1, N, N, N, N, N), None),
    (C.MAV_CMD_SET_MESSAGE_INTERVAL, (33, 0, 0, 0, 0, 0, 1), None),
    (C.MAV_CMD_SET_MESSAGE_INTERVAL, (33, -5, 0, 0, 0, 0, 0), "param2"),
    (C.MAV_CMD_SET_MESSAGE_INTERVAL, (33, N, 0, 0, 0, 0, 0), "param2"),
    (C.MAV_CMD_SET_MESSAGE_INTERVAL, (33.5, 1e5, 0, 0, 0, 0, 0), "param1"),
    (C.MAV_CMD_SET_MESSAGE_INTERVAL, (2**24, 1e5, 0, 0, 0, 0, 0), "param1"),
    (C.MAV_CMD_SET_MESSAGE_INTERVAL, (33, 1e5, 0, 0, 0, 0, 3), "param7"),
    (C.MAV_CMD_GET_MESSAGE_INTERVAL, (33, 0, 0, 0, 0, 0, 0), None),
    (C.MAV_CMD_GET_MESSAGE_INTERVAL, (N, 0, 0, 0, 0, 0, 0), "param1"),
    (C.MAV_CMD_REQUEST_MESSAGE, (148, 0, 0, 0, 0, 0, 0), None),
    (C.MAV_CMD_REQUEST_MESSAGE, (148, N, N, N, N, N, N), None),
    (C.MAV_CMD_REQUEST_MESSAGE, (-1, 0, 0, 0, 0, 0, 0), "param1"),
    (C.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, (1, N, N, N, N, N, N), None),
    (C.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, (N, 0, 0, 0, 0, 0, 0), "param1"),
    (C.MAV_CMD_INJECT_FAILURE, (101, 1, 3, N, N, N, N), None),  # MAVSDK failure.inject
    (C.MAV_CMD_INJECT_FAILURE, (6, 0, 0, 0, 0, 0, 0), None),
    (C.MAV_CMD_INJECT_FAILURE, (N, 1, 3, 0, 0, 0, 0), "param1"),
    (C.MAV_CMD_INJECT_FAILURE, (99, 1, 3, 0, 0, 0, 0), "param1"),
    (C.MAV_CMD_INJECT_FAILURE, (101, 8, 3, 0, 0, 0, 0), "param2"),  # FAILURE_TYPE_ENUM_END
    (C.MAV_CMD_INJECT_FAILURE, (101, 1, -1, 0, 0, 0, 0), "param3"),
    (C.MAV_CMD_INJECT_FAILURE, (101, 1, 1.5, 0, 0, 0, 0), "param3"),
]


@pytest.mark.parametrize(
    ("command", "params", "names"),
    CASES,
    ids=[f"{command_name(c[0])}-{i}" for i, c in enumerate(CASES)],
)
def test_params_as_common_xml_defines_them(command, params, names) -> None:
    why = check_command(command, tuple(float(x) for x in params))
    if names is None:
        assert why is None, why
    else:
        assert why is not None and why.startswith(names), why


def test_commands_without_a_rule_are_not_checked_and_names_read_well() -> None:
    assert check_command(31999, (N,) * 7) is None  # the vehicle answers UNSUPPORTED
    assert command_name(C.MAV_CMD_NAV_TAKEOFF) == "NAV_TAKEOFF" and command_name(31999) == "31999"
