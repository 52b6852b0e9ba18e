"""Vehicle telemetry: MAVLink builders from the controller's state and per-link rates.

Pure: a builder takes a :class:`TelemetryContext` and returns the messages (none
when the data is missing, e.g. positions before the first vehicle state). Frames
go through `bridge.frames`: positions/velocities NED, attitude FRD -> NED,
geodetic positions by PX4's projection about the configured origin.

=========================  ======  =============================================
message                    rate    content
=========================  ======  =============================================
HEARTBEAT (0)              1 Hz    MAV_TYPE_OCTOROTOR, MAV_AUTOPILOT_PX4, armed
                           fixed   bit, PX4 custom mode (`bridge.vehicle_modes`);
                                   system_status UNINIT (no state), STANDBY,
                                   ACTIVE (armed), CRITICAL (armed, state bad)
SYS_STATUS (1)             1 Hz    IMU/mag/baro/GPS/control bits present and
                                   enabled, healthy with a valid state; every
                                   absent component (geofence, battery, RC, ...)
                                   not present, not enabled and healthy (no error,
                                   PX4's rule); PREARM_CHECK healthy when arming
                                   would pass; battery unknown (UINT16_MAX, -1)
GPS_RAW_INT (24)           2 Hz    3D fix at the vehicle position, 10 satellites
ATTITUDE_QUATERNION (31)   10 Hz   q FRD -> NED (w, x, y, z), rates FRD
LOCAL_POSITION_NED (32)    10 Hz   position and velocity NED
GLOBAL_POSITION_INT (33)   10 Hz   degE7, mm AMSL, mm above home, cm/s NED, cdeg
MISSION_CURRENT (42)       1 Hz    items reached, total (65535: none), MISSION_STATE,
                           + on    mission mode (1 in MISSION, 2 otherwise); sent
                           change  whenever the progress or state changes
ODOMETRY (331)             off     as `bridge.hil.encode_odometry` (AUTOPILOT)
HOME_POSITION (242)        0.2 Hz  home (set at the first valid state and at
                                   arming), local NED and geodetic
EXTENDED_SYS_STATE (245)   1 Hz    landed state
NAMED_VALUE_FLOAT (251)    5 Hz    end-effector tracking error: ``EE_EPOS``
                                   |p_e,d - p_e| [m], ``EE_EORI`` angle of
                                   R_e,d R_e^T [rad]
DEBUG_VECT (250)           5 Hz    ``EE_EP_NED``: p_e,d - p_e in NED [m]
=========================  ======  =============================================

SET_MESSAGE_INTERVAL sets any of these but HEARTBEAT (fixed at 1 Hz) per link,
from 10 ms up (faster requests are clamped); -1 stops, 0 restores the default.
REQUEST_MESSAGE sends any of them once, and AUTOPILOT_VERSION.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from bridge.command_checks import param_int
from bridge.frames import (
    GeodeticOrigin,
    angular_rate_frd_from_flu,
    geodetic_from_world,
    ned_from_world,
    position_ned_from_world,
    quaternion_ned_frd_from_world_body,
    rotation_ned_frd_from_world_body,
    velocity_ned_from_world,
)
from bridge.pose_feed import PoseFeed, encode_odometry
from bridge.vehicle_modes import FlightMode, base_mode, custom_mode
from bridge.vehicle_state import CommanderStatus, VehicleState

Message = mavlink.MAVLink_message

#: What the vehicle can do (AUTOPILOT_VERSION.capabilities).
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)
#: amsitl 0.1.0 as PX4 encodes versions: major << 24 | minor << 16 | patch << 8 | 255 (release).
FLIGHT_SW_VERSION = (0 << 24) | (1 << 16) | (0 << 8) | 255
MIN_INTERVAL_US = 10_000

_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
)

#: Every component bit of SYS_STATUS's 32-bit fields (bit 31 says "extended fields used").
_ALL_BITS = 0xFFFF_FFFF & ~mavlink.MAV_SYS_STATUS_EXTENSION_USED


@dataclass(frozen=True)
class TelemetryContext:
    """Everything a builder may read.

    Attributes
    ----------
    time_boot_ms : milliseconds since the endpoint started.
    state : latest vehicle state, or None.
    state_ok : that state is fresh and valid.
    armable : arming would be accepted now.
    status : the commander's status.
    reached : items of the mission reached so far.
    origin : geodetic position of the world origin.
    """

    time_boot_ms: int
    state: VehicleState | None
    state_ok: bool
    armable: bool
    status: CommanderStatus
    reached: int
    origin: GeodeticOrigin


def _i32(v: float) -> int:
    return int(min(max(round(v), -(2**31)), 2**31 - 1))


def _i16(v: float) -> int:
    return int(min(max(round(v), -32768), 32767))


def _yaw_ned_cdeg(R_WB: np.ndarray) -> int:
    R = rotation_ned_frd_from_world_body(R_WB)
    return round(math.degrees(math.atan2(R[1, 0], R[0, 0])) * 100.0) % 36000


# -------------------------------------------------------------------- builders


def heartbeat(c: TelemetryContext) -> list[Message]:
    if c.state is None:
        system_status = mavlink.MAV_STATE_UNINIT
    elif c.status.armed:
        system_status = mavlink.MAV_STATE_ACTIVE if c.state_ok else mavlink.MAV_STATE_CRITICAL
    else:
        system_status = mavlink.MAV_STATE_STANDBY
    return [
        mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_OCTOROTOR,
            mavlink.MAV_AUTOPILOT_PX4,
            base_mode(armed=c.status.armed),
            custom_mode(c.status.mode),
            system_status,
            3,
        )
    ]


def autopilot_version(c: TelemetryContext) -> list[Message]:
    return [
        mavlink.MAVLink_autopilot_version_message(
            CAPABILITIES,
            FLIGHT_SW_VERSION,
            0,
            0,
            0,
            [0] * 8,
            [0] * 8,
            [0] * 8,
            0,
            0,
            1,  # uid: non-zero so that clients can tell it from "unknown"
            [0] * 18,
        )
    ]


def sys_status(c: TelemetryContext) -> list[Message]:
    """SYS_STATUS as PX4 fills it (``mavlink/streams/SYS_STATUS.hpp``).

    PX4 sets a component's health bit when it reports no error for it, present or
    not; so does this, for the components we lack: the geofence is not implemented
    and reported not present, not enabled and healthy (MAVProxy's fence module
    reads the health bit alone and says "fence breach" when it is clear).
    """
    present = _SENSORS | mavlink.MAV_SYS_STATUS_PREARM_CHECK
    health = _ALL_BITS & ~present  # absent: no error to report
    if c.state_ok:
        health |= _SENSORS
    if c.armable:
        health |= mavlink.MAV_SYS_STATUS_PREARM_CHECK
    return [
        mavlink.MAVLink_sys_status_message(
            present, present, health, 0, 65535, -1, -1, 0, 0, 0, 0, 0, 0, 0, 0, 0
        )
    ]


def gps_raw_int(c: TelemetryContext) -> list[Message]:
    s = c.state
    if s is None or not s.finite():
        return []
    lat, lon, alt = geodetic_from_world(s.p_WB_W_m, c.origin)
    v_N = velocity_ned_from_world(s.v_WB_W_m_s)
    ground = math.hypot(v_N[0], v_N[1])
    cog = round(math.degrees(math.atan2(v_N[1], v_N[0])) * 100.0) % 36000
    return [
        mavlink.MAVLink_gps_raw_int_message(
            c.time_boot_ms * 1000,
            mavlink.GPS_FIX_TYPE_3D_FIX,
            _i32(lat * 1e7),
            _i32(lon * 1e7),
            _i32(alt * 1000.0),
            30,
            40,
            min(round(ground * 100.0), 65534),
            cog if ground > 0.05 else 65535,
            10,
            _i32(alt * 1000.0),
            300,
            400,
            100,
            0,
            0,
        )
    ]


def attitude_quaternion(c: TelemetryContext) -> list[Message]:
    s = c.state
    if s is None or not s.finite():
        return []
    q = quaternion_ned_frd_from_world_body(s.R_WB)
    w = angular_rate_frd_from_flu(s.omega_B_rad_s)
    return [
        mavlink.MAVLink_attitude_quaternion_message(
            c.time_boot_ms, *(float(v) for v in q), *(float(v) for v in w), [0.0] * 4
        )
    ]


def local_position_ned(c: TelemetryContext) -> list[Message]:
    s = c.state
    if s is None or not s.finite():
        return []
    p, v = position_ned_from_world(s.p_WB_W_m), velocity_ned_from_world(s.v_WB_W_m_s)
    return [
        mavlink.MAVLink_local_position_ned_message(
            c.time_boot_ms, *(float(x) for x in p), *(float(x) for x in v)
        )
    ]


def global_position_int(c: TelemetryContext) -> list[Message]:
    s = c.state
    if s is None or not s.finite():
        return []
    lat, lon, alt = geodetic_from_world(s.p_WB_W_m, c.origin)
    home_z = float(c.status.home_W_m[2]) if c.status.home_W_m is not None else 0.0
    v = velocity_ned_from_world(s.v_WB_W_m_s) * 100.0
    return [
        mavlink.MAVLink_global_position_int_message(
            c.time_boot_ms,
            _i32(lat * 1e7),
            _i32(lon * 1e7),
            _i32(alt * 1000.0),
            _i32((float(s.p_WB_W_m[2]) - home_z) * 1000.0),
            *(_i16(x) for x in v),
            _yaw_ned_cdeg(s.R_WB),
        )
    ]


def home_position(c: TelemetryContext) -> list[Message]:
    home = c.status.home_W_m
    if home is None:
        return []
    lat, lon, alt = geodetic_from_world(home, c.origin)
    p = position_ned_from_world(home)
    return [
        mavlink.MAVLink_home_position_message(
            _i32(lat * 1e7),
            _i32(lon * 1e7),
            _i32(alt * 1000.0),
            *(float(x) for x in p),
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            c.time_boot_ms * 1000,
        )
    ]


def extended_sys_state(c: TelemetryContext) -> list[Message]:
    landed = c.state.landed if c.state is not None else mavlink.MAV_LANDED_STATE_UNDEFINED
    return [
        mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED, int(landed))
    ]


def mission_current(c: TelemetryContext) -> list[Message]:
    m = c.status.mission
    return [
        mavlink.MAVLink_mission_current_message(
            c.reached if m is not None else 0,
            len(m.items) if m is not None else 65535,  # common.xml: UINT16_MAX = no mission
            int(c.status.mission_state),
            1 if c.status.mode is FlightMode.MISSION else 2,
        )
    ]


def odometry(c: TelemetryContext) -> list[Message]:
    s = c.state
    if s is None or not s.finite():
        return []
    pose = PoseFeed(
        p_WB_W_m=s.p_WB_W_m, R_WB=s.R_WB, v_WB_W_m_s=s.v_WB_W_m_s, omega_B_rad_s=s.omega_B_rad_s
    )
    return [
        encode_odometry(
            time_usec=c.time_boot_ms * 1000,
            pose=pose,
            estimator_type=mavlink.MAV_ESTIMATOR_TYPE_AUTOPILOT,
        )
    ]


def ee_error_named(c: TelemetryContext) -> list[Message]:
    s = c.state
    if s is None:
        return []
    e = float(np.linalg.norm(s.ee_position_error_W_m))
    return [
        mavlink.MAVLink_named_value_float_message(c.time_boot_ms, b"EE_EPOS", e),
        mavlink.MAVLink_named_value_float_message(
            c.time_boot_ms, b"EE_EORI", float(s.ee_orientation_error_rad)
        ),
    ]


def ee_error_vector(c: TelemetryContext) -> list[Message]:
    s = c.state
    if s is None:
        return []
    e = ned_from_world(s.ee_position_error_W_m)
    return [
        mavlink.MAVLink_debug_vect_message(
            b"EE_EP_NED", c.time_boot_ms * 1000, *(float(x) for x in e)
        )
    ]


Builder = Callable[[TelemetryContext], list[Message]]

#: Streamable messages: id -> (builder, default interval [us], -1 = off).
STREAMS: dict[int, tuple[Builder, int]] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: (heartbeat, 1_000_000),
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: (sys_status, 1_000_000),
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: (gps_raw_int, 500_000),
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: (attitude_quaternion, 100_000),
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: (local_position_ned, 100_000),
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: (global_position_int, 100_000),
    mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: (mission_current, 1_000_000),
    mavlink.MAVLINK_MSG_ID_ODOMETRY: (odometry, -1),
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: (home_position, 5_000_000),
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: (extended_sys_state, 1_000_000),
    mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT: (ee_error_named, 200_000),
    mavlink.MAVLINK_MSG_ID_DEBUG_VECT: (ee_error_vector, 200_000),
}
#: Messages REQUEST_MESSAGE can produce besides the streams.
ON_REQUEST: dict[int, Builder] = {
    mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: autopilot_version,
    **{k: b for k, (b, _) in STREAMS.items()},
}


class TelemetryScheduler:
    """Per-link message intervals and due times (all times in seconds)."""

    def __init__(self) -> None:
        self._interval_us = {k: d for k, (_, d) in STREAMS.items()}
        self._next_s: dict[int, float] = {}

    def interval_us(self, msg_id: int) -> int:
        """Current interval [us]; -1 off, 0 if the message is not streamable."""
        return self._interval_us.get(msg_id, 0)

    def set_interval(self, msg_id: int, interval_us: float) -> tuple[int, str]:
        """SET_MESSAGE_INTERVAL: (MAV_RESULT, reason when refused)."""
        if msg_id not in STREAMS:
            return mavlink.MAV_RESULT_UNSUPPORTED, f"message {msg_id} is not streamed"
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return mavlink.MAV_RESULT_DENIED, "HEARTBEAT is fixed at 1 Hz"
        if not math.isfinite(interval_us):
            return mavlink.MAV_RESULT_DENIED, f"interval {interval_us} is not a number"
        if interval_us == 0:
            value = STREAMS[msg_id][1]
        elif interval_us < 0:
            value = -1
        else:
            value = max(int(interval_us), MIN_INTERVAL_US)
        self._interval_us[msg_id] = value
        self._next_s.pop(msg_id, None)  # restart the period now
        return mavlink.MAV_RESULT_ACCEPTED, ""

    def due(self, now_s: float) -> list[int]:
        """Ids to send now; each is scheduled again one interval later (no catch-up)."""
        out = []
        for msg_id, interval in self._interval_us.items():
            if interval <= 0:
                continue
            t = self._next_s.get(msg_id, now_s)
            if now_s >= t:
                out.append(msg_id)
                nxt = t + interval * 1e-6
                self._next_s[msg_id] = nxt if nxt > now_s else now_s + interval * 1e-6
        return out

    def next_due_s(self) -> float:
        """Earliest scheduled time [s] (inf when nothing is scheduled yet)."""
        return min(self._next_s.values(), default=math.inf)


#: The commands the telemetry answers itself (`telemetry_command`).
TELEMETRY_COMMANDS = frozenset(
    {
        mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
        mavlink.MAV_CMD_GET_MESSAGE_INTERVAL,
        mavlink.MAV_CMD_REQUEST_MESSAGE,
        mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
    }
)


def telemetry_command(
    command: int,
    p: tuple[float, ...],
    sched: TelemetryScheduler,
    context: Callable[[], TelemetryContext],
) -> tuple[int, list[Message], str]:
    """A command of `TELEMETRY_COMMANDS` on one link: its COMMAND_ACK result, what follows it.

    Parameters
    ----------
    command : MAV_CMD id; ``p`` its params 1-7.
    sched : the link's telemetry scheduler (message intervals).
    context : what a requested message is built from (called only if one is).

    Returns
    -------
    (result, after, why)
        MAV_RESULT, the messages sent after the ACK, a STATUSTEXT text ("" for none).
    """
    after: list[Message] = []
    why = ""
    if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
        result, refusal = sched.set_interval(param_int(p[0]), p[1])
        why = f"set message interval: {refusal}" if refusal else ""
    elif command == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
        result = mavlink.MAV_RESULT_ACCEPTED
        msg_id = param_int(p[0])
        after = [mavlink.MAVLink_message_interval_message(msg_id, sched.interval_us(msg_id))]
    else:
        msg_id = (
            param_int(p[0])
            if command == mavlink.MAV_CMD_REQUEST_MESSAGE
            else mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
        )
        builder = ON_REQUEST.get(msg_id)
        after = builder(context()) if builder is not None else []
        if command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES and p[0] == 0:
            result, after = mavlink.MAV_RESULT_ACCEPTED, []  # p1 0: nothing requested
        elif builder is None:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        else:
            result = (
                mavlink.MAV_RESULT_ACCEPTED if after else mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            )
    return result, after, why
