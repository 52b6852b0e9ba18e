"""The MAVLink enumerations the autopilot speaks, typed, with pymavlink's values.

The commander, the failure forwarding and the controller shell decide *which*
result, severity or command applies; the codec (pymavlink's ``common`` dialect)
is the one definition of the numbers. Each member is an `IntEnum`, so it goes on
the wire and compares with a decoded field as the plain integer does.
"""

from __future__ import annotations

from enum import IntEnum

from pymavlink.dialects.v20 import common as mavlink


class CommandResult(IntEnum):
    """MAV_RESULT, the result a COMMAND_ACK carries."""

    ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
    TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    DENIED = mavlink.MAV_RESULT_DENIED
    UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED
    FAILED = mavlink.MAV_RESULT_FAILED


class Severity(IntEnum):
    """MAV_SEVERITY of a STATUSTEXT."""

    CRITICAL = mavlink.MAV_SEVERITY_CRITICAL
    ERROR = mavlink.MAV_SEVERITY_ERROR
    WARNING = mavlink.MAV_SEVERITY_WARNING
    NOTICE = mavlink.MAV_SEVERITY_NOTICE
    INFO = mavlink.MAV_SEVERITY_INFO


class Command(IntEnum):
    """The MAV_CMD ids the autopilot acts on itself (the endpoint answers the rest)."""

    NAV_LOITER_UNLIM = mavlink.MAV_CMD_NAV_LOITER_UNLIM
    NAV_LAND = mavlink.MAV_CMD_NAV_LAND
    NAV_TAKEOFF = mavlink.MAV_CMD_NAV_TAKEOFF
    DO_SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
    DO_PAUSE_CONTINUE = mavlink.MAV_CMD_DO_PAUSE_CONTINUE
    MISSION_START = mavlink.MAV_CMD_MISSION_START
    COMPONENT_ARM_DISARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    INJECT_FAILURE = mavlink.MAV_CMD_INJECT_FAILURE


#: MAV_MODE_FLAG bit DO_SET_MODE's param1 must carry for a PX4 custom mode.
MODE_FLAG_CUSTOM_MODE_ENABLED = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


class FailureUnit(IntEnum):
    """FAILURE_UNIT of MAV_CMD_INJECT_FAILURE param1 (those the controller follows)."""

    SYSTEM_MOTOR = mavlink.FAILURE_UNIT_SYSTEM_MOTOR


class FailureType(IntEnum):
    """FAILURE_TYPE of MAV_CMD_INJECT_FAILURE param2 (those the controller follows)."""

    OK = mavlink.FAILURE_TYPE_OK
    OFF = mavlink.FAILURE_TYPE_OFF
    STUCK = mavlink.FAILURE_TYPE_STUCK
