"""What the autopilot sends the plant on the simulator link besides its HIL controls.

PX4's greeting HEARTBEAT when it connects, and MAV_CMD_INJECT_FAILURE forwarded
to the plant (the autopilot's "hardware", `plant.failures`) as COMMAND_LONG, whose
COMMAND_ACK comes back on the same link (`controller.autopilot.failures`).
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

from bridge.mavlink_enums import Command

#: The plant's MAVLink address on the HIL link (`plant.node`: system 1, component 200).
PLANT_SYSTEM_ID = 1
PLANT_COMPONENT_ID = 200


def autopilot_heartbeat() -> mavlink.MAVLink_heartbeat_message:
    """PX4's greeting on the simulator link (quadrotor, PX4, active); the plant skips it."""
    return mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)


def plant_command(params: tuple[float, ...]) -> mavlink.MAVLink_command_long_message:
    """The COMMAND_LONG sent to the plant: params 1-3 copied, 4-7 zero, confirmation 0."""
    p1, p2, p3 = (float(x) for x in params[0:3])
    return mavlink.MAVLink_command_long_message(
        PLANT_SYSTEM_ID,
        PLANT_COMPONENT_ID,
        Command.INJECT_FAILURE,
        0,
        p1,
        p2,
        p3,
        0.0,
        0.0,
        0.0,
        0.0,
    )


def injection_result(msg: mavlink.MAVLink_message) -> int | None:
    """The MAV_RESULT of the plant's COMMAND_ACK to an injection, None for any other message."""
    if msg.get_type() != "COMMAND_ACK" or int(msg.command) != Command.INJECT_FAILURE:
        return None
    if msg.get_srcComponent() != PLANT_COMPONENT_ID:
        return None
    return int(msg.result)
