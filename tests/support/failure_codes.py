"""MAV_CMD_INJECT_FAILURE's units and types (common.xml's FAILURE_UNIT, FAILURE_TYPE), short.

The failure tests schedule ``(unit, type, instance)`` triples with these names.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

MOTOR = mavlink.FAILURE_UNIT_SYSTEM_MOTOR
SERVO = mavlink.FAILURE_UNIT_SYSTEM_SERVO
GYRO = mavlink.FAILURE_UNIT_SENSOR_GYRO
GPS = mavlink.FAILURE_UNIT_SENSOR_GPS
VIO = mavlink.FAILURE_UNIT_SENSOR_VIO
OK = mavlink.FAILURE_TYPE_OK
OFF = mavlink.FAILURE_TYPE_OFF
STUCK = mavlink.FAILURE_TYPE_STUCK
GARBAGE = mavlink.FAILURE_TYPE_GARBAGE
SLOW = mavlink.FAILURE_TYPE_SLOW
