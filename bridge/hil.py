"""Codec of PX4's simulator MAVLink messages (HIL), for the plant and for its peer.

Pure: message objects in and out, no sockets or clocks. Builders take
plain numpy arrays and small dataclasses in the project's frames (world ENU
z-up, body FLU) and SI units; every axis change goes through `bridge.frames`
and the MAVLink units are applied here:

===================== ============================================================
HIL_SENSOR            accel specific force m/s² FRD (≈ -9.81 on z at rest), gyro
                      rad/s FRD, mag gauss FRD, abs pressure hPa, pressure alt m,
                      temperature °C; ``id = 0`` drives PX4's clock;
                      ``fields_updated`` accel 0x7 | gyro 0x38 | mag 0x1C0 |
                      baro 0x1A00 (abs pressure, pressure alt, temperature)
HIL_GPS               lat/lon degE7, alt mm MSL, eph/epv cm (PX4 reads cm, not
                      common.xml's "HDOP * 100"), vel/vn/ve/vd cm/s NED,
                      cog cdeg (65535 unknown)
HIL_STATE_QUATERNION  ground truth only: q (w, x, y, z) FRD -> NED, rates rad/s
                      FRD, degE7, mm, velocities cm/s NED, accelerations mm/s²
                      NED (common.xml says mG; PX4's ``SimulatorMavlink`` divides
                      by 1000 into ``vehicle_local_position.ax`` [m/s²], so mm/s²
                      of the kinematic NED acceleration is what it reads)
ODOMETRY              the noisy pose feed: `bridge.pose_feed`
HEARTBEAT             MAV_TYPE_GENERIC, MAV_AUTOPILOT_INVALID, MAV_STATE_ACTIVE
HIL_ACTUATOR_CONTROLS from PX4: ``controls[0:8]`` are the rotor commands in
                      [0, 1], ``mode`` bit 128 = armed, ``flags`` bit 0 = lockstep
===================== ============================================================

Identity: the simulator speaks as system 1, component 200 (MAV_COMP_ID_IMU),
the ids PX4's Gazebo Classic ``mavlink_interface`` (and the simulators modelled
on it) pack its HIL messages with; PX4's simulator module ignores them.

Frames go through `bridge.mavlink_stream` (`HilEncoder`, `HilDecoder`); the
pose feed's ODOMETRY is `bridge.pose_feed`; the types the plant produces are
`bridge.hil_types`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from bridge.frames import (
    PX4_SITL_HOME,
    GeodeticOrigin,
    acceleration_ned_from_world,
    acceleration_world_from_ned,
    angular_rate_flu_from_frd,
    angular_rate_frd_from_flu,
    geodetic_from_world,
    magnetic_field_flu_from_frd,
    magnetic_field_frd_from_flu,
    quaternion_ned_frd_from_world_body,
    rotation_world_body_from_quaternion_ned_frd,
    specific_force_flu_from_frd,
    specific_force_frd_from_flu,
    velocity_ned_from_world,
    velocity_world_from_ned,
    world_from_geodetic,
)
from bridge.hil_types import GpsFix, VehicleTruth

Array = np.ndarray

BASE_PORT = 4560  # PX4's simulator TCP port: the plant of instance N listens on 4560 + N
SIM_SYSTEM_ID = 1
SIM_COMPONENT_ID = mavlink.MAV_COMP_ID_IMU  # 200

HIL_SENSOR_ACCEL = (
    mavlink.HIL_SENSOR_UPDATED_XACC
    | mavlink.HIL_SENSOR_UPDATED_YACC
    | mavlink.HIL_SENSOR_UPDATED_ZACC
)  # 0x7
HIL_SENSOR_GYRO = (
    mavlink.HIL_SENSOR_UPDATED_XGYRO
    | mavlink.HIL_SENSOR_UPDATED_YGYRO
    | mavlink.HIL_SENSOR_UPDATED_ZGYRO
)  # 0x38
HIL_SENSOR_MAG = (
    mavlink.HIL_SENSOR_UPDATED_XMAG
    | mavlink.HIL_SENSOR_UPDATED_YMAG
    | mavlink.HIL_SENSOR_UPDATED_ZMAG
)  # 0x1C0
HIL_SENSOR_BARO = (
    mavlink.HIL_SENSOR_UPDATED_ABS_PRESSURE
    | mavlink.HIL_SENSOR_UPDATED_PRESSURE_ALT
    | mavlink.HIL_SENSOR_UPDATED_TEMPERATURE
)  # 0x1A00, PX4's SensorSource::BARO
HIL_SENSOR_ALL = HIL_SENSOR_ACCEL | HIL_SENSOR_GYRO | HIL_SENSOR_MAG | HIL_SENSOR_BARO

ACTUATOR_MODE_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED  # 128
ACTUATOR_FLAG_LOCKSTEP = mavlink.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP  # 1
N_MOTORS = 8
N_ACTUATOR_CHANNELS = 16
#: Float slack on the [0, 1] motor range before a command is rejected (then clipped).
MOTOR_RANGE_TOLERANCE = 1e-6

UINT16_UNKNOWN = 65535
_INT16 = (-32768, 32767)
_INT32 = (-(2**31), 2**31 - 1)


def _clamp_int(value: float, lo: int, hi: int) -> int:
    """Round to the nearest integer inside [lo, hi] (MAVLink integer fields saturate here)."""
    return int(min(max(round(value), lo), hi))


def _uint16_or_unknown(value: float) -> int:
    """Non-negative uint16 field; NaN -> 65535 (MAVLink's "unknown")."""
    if not math.isfinite(value):
        return UINT16_UNKNOWN
    return _clamp_int(value, 0, UINT16_UNKNOWN - 1)


def _deg_e7(angle_deg: float) -> int:
    return _clamp_int(angle_deg * 1e7, *_INT32)


# ------------------------------------------------------------------ dataclasses


@dataclass(frozen=True)
class HilSensorData:
    """Contents of a HIL_SENSOR frame in the project's frames (body FLU) and SI units."""

    time_usec: int
    accel_B_m_s2: Array
    gyro_B_rad_s: Array
    mag_B_gauss: Array
    abs_pressure_hpa: float
    pressure_alt_m: float
    temperature_degc: float
    fields_updated: int
    sensor_id: int = 0


@dataclass(frozen=True)
class ActuatorCommand:
    """A validated HIL_ACTUATOR_CONTROLS: rotor commands (8,) in [0, 1]."""

    time_usec: int
    motors: Array
    armed: bool
    lockstep: bool
    mode: int
    flags: int


@dataclass(frozen=True)
class Rejection:
    """Why a decoded message was not accepted."""

    msg_type: str
    reason: str


# --------------------------------------------------------------------- builders


def encode_heartbeat() -> mavlink.MAVLink_heartbeat_message:
    """The simulator's HEARTBEAT (PX4 needs none; it tells tools who is on the link)."""
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_GENERIC,
        mavlink.MAV_AUTOPILOT_INVALID,
        0,
        0,
        mavlink.MAV_STATE_ACTIVE,
        3,
    )


def encode_hil_sensor(
    *,
    time_usec: int,
    accel_B_m_s2: Array,
    gyro_B_rad_s: Array,
    mag_B_gauss: Array,
    abs_pressure_hpa: float,
    pressure_alt_m: float,
    temperature_degc: float,
    fields_updated: int = HIL_SENSOR_ALL,
    sensor_id: int = 0,
) -> mavlink.MAVLink_hil_sensor_message:
    """HIL_SENSOR from body-FLU readings (3,): specific force [m/s²], rate [rad/s], field [gauss].

    ``sensor_id = 0`` is the IMU that drives PX4's lockstep clock; its
    ``time_usec`` must increase strictly with a steady step (the caller's job).
    """
    a = specific_force_frd_from_flu(accel_B_m_s2)
    w = angular_rate_frd_from_flu(gyro_B_rad_s)
    m = magnetic_field_frd_from_flu(mag_B_gauss)
    return mavlink.MAVLink_hil_sensor_message(
        int(time_usec),
        *(float(v) for v in a),
        *(float(v) for v in w),
        *(float(v) for v in m),
        float(abs_pressure_hpa),
        0.0,  # diff_pressure [hPa]: no airspeed sensor (bit 0x400 stays clear)
        float(pressure_alt_m),
        float(temperature_degc),
        int(fields_updated),
        int(sensor_id),
    )


def decode_hil_sensor(msg: mavlink.MAVLink_hil_sensor_message) -> HilSensorData:
    """Inverse of `encode_hil_sensor` (float32 precision)."""
    return HilSensorData(
        time_usec=int(msg.time_usec),
        accel_B_m_s2=specific_force_flu_from_frd(np.array([msg.xacc, msg.yacc, msg.zacc])),
        gyro_B_rad_s=angular_rate_flu_from_frd(np.array([msg.xgyro, msg.ygyro, msg.zgyro])),
        mag_B_gauss=magnetic_field_flu_from_frd(np.array([msg.xmag, msg.ymag, msg.zmag])),
        abs_pressure_hpa=float(msg.abs_pressure),
        pressure_alt_m=float(msg.pressure_alt),
        temperature_degc=float(msg.temperature),
        fields_updated=int(msg.fields_updated),
        sensor_id=int(msg.id),
    )


def encode_hil_gps(
    *,
    time_usec: int,
    lat_deg: float,
    lon_deg: float,
    alt_msl_m: float,
    v_W_m_s: Array,
    course_over_ground_deg: float,
    eph_m: float,
    epv_m: float,
    fix_type: int = 3,
    satellites_visible: int = 10,
    gps_id: int = 0,
) -> mavlink.MAVLink_hil_gps_message:
    """HIL_GPS from a fix in SI units; world velocity (3,) [m/s] goes out as cm/s NED.

    The keywords are `bridge.hil_types.GpsFix`'s fields: ``encode_hil_gps(time_usec=t,
    **vars(fix))``. NaN accuracies or course map to 65535 ("unknown"); integer fields
    saturate.
    """
    v_N_cm_s = velocity_ned_from_world(v_W_m_s) * 100.0
    cog = UINT16_UNKNOWN
    if math.isfinite(course_over_ground_deg):
        cog = _clamp_int((course_over_ground_deg % 360.0) * 100.0, 0, 36000) % 36000
    return mavlink.MAVLink_hil_gps_message(
        int(time_usec),
        int(fix_type),
        _deg_e7(lat_deg),
        _deg_e7(lon_deg),
        _clamp_int(alt_msl_m * 1000.0, *_INT32),
        _uint16_or_unknown(eph_m * 100.0),
        _uint16_or_unknown(epv_m * 100.0),
        _uint16_or_unknown(math.hypot(v_N_cm_s[0], v_N_cm_s[1])),
        *(_clamp_int(v, *_INT16) for v in v_N_cm_s),
        cog,
        int(satellites_visible),
        int(gps_id),
        0,  # yaw: 0 = not available (no dual-antenna heading)
    )


def decode_hil_gps(msg: mavlink.MAVLink_hil_gps_message) -> tuple[int, GpsFix]:
    """Inverse of `encode_hil_gps`: (time_usec, fix), to 1e-7 deg, mm, cm/s and cdeg."""

    def unknown_or(value: int, scale: float) -> float:
        return math.nan if value == UINT16_UNKNOWN else value * scale

    return int(msg.time_usec), GpsFix(
        lat_deg=msg.lat * 1e-7,
        lon_deg=msg.lon * 1e-7,
        alt_msl_m=msg.alt * 1e-3,
        v_W_m_s=velocity_world_from_ned(np.array([msg.vn, msg.ve, msg.vd]) * 0.01),
        course_over_ground_deg=unknown_or(msg.cog, 0.01),
        eph_m=unknown_or(msg.eph, 0.01),
        epv_m=unknown_or(msg.epv, 0.01),
        fix_type=int(msg.fix_type),
        satellites_visible=int(msg.satellites_visible),
        gps_id=int(msg.id),
    )


def encode_hil_state_quaternion(
    *, time_usec: int, truth: VehicleTruth, origin: GeodeticOrigin = PX4_SITL_HOME
) -> mavlink.MAVLink_hil_state_quaternion_message:
    """HIL_STATE_QUATERNION (ground truth) of the true state, world origin at ``origin``."""
    q = quaternion_ned_frd_from_world_body(truth.R_WB)
    w = angular_rate_frd_from_flu(truth.omega_B_rad_s)
    lat_deg, lon_deg, alt_msl_m = geodetic_from_world(truth.p_WB_W_m, origin)
    v_N_cm_s = velocity_ned_from_world(truth.v_WB_W_m_s) * 100.0
    a_N_mm_s2 = acceleration_ned_from_world(truth.a_WB_W_m_s2) * 1000.0
    speed_cm_s = _uint16_or_unknown(float(np.linalg.norm(v_N_cm_s)))  # no wind: air = ground
    return mavlink.MAVLink_hil_state_quaternion_message(
        int(time_usec),
        [float(v) for v in q],
        *(float(v) for v in w),
        _deg_e7(lat_deg),
        _deg_e7(lon_deg),
        _clamp_int(alt_msl_m * 1000.0, *_INT32),
        *(_clamp_int(v, *_INT16) for v in v_N_cm_s),
        speed_cm_s,
        speed_cm_s,
        *(_clamp_int(v, *_INT16) for v in a_N_mm_s2),
    )


def decode_hil_state_quaternion(
    msg: mavlink.MAVLink_hil_state_quaternion_message, *, origin: GeodeticOrigin = PX4_SITL_HOME
) -> tuple[int, VehicleTruth]:
    """Inverse of `encode_hil_state_quaternion`: (time_usec, truth) to field resolution."""
    p_W = world_from_geodetic(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3, origin)
    truth = VehicleTruth(
        p_WB_W_m=p_W,
        R_WB=rotation_world_body_from_quaternion_ned_frd(np.array(msg.attitude_quaternion)),
        v_WB_W_m_s=velocity_world_from_ned(np.array([msg.vx, msg.vy, msg.vz]) * 0.01),
        omega_B_rad_s=angular_rate_flu_from_frd(
            np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed])
        ),
        a_WB_W_m_s2=acceleration_world_from_ned(np.array([msg.xacc, msg.yacc, msg.zacc]) * 1e-3),
    )
    return int(msg.time_usec), truth


def encode_hil_actuator_controls(
    *, time_usec: int, motors: Array, armed: bool, lockstep: bool = True
) -> mavlink.MAVLink_hil_actuator_controls_message:
    """HIL_ACTUATOR_CONTROLS as PX4 sends it: motors (<= 16,) first, zeros after.

    ``mode`` = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (128 if armed), as PX4's
    ``SimulatorMavlink::actuator_controls_from_outputs``.
    """
    motors = np.asarray(motors, dtype=float)
    controls = [0.0] * N_ACTUATOR_CHANNELS
    controls[: motors.size] = [float(u) for u in motors]
    mode = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (ACTUATOR_MODE_ARMED if armed else 0)
    flags = ACTUATOR_FLAG_LOCKSTEP if lockstep else 0
    return mavlink.MAVLink_hil_actuator_controls_message(int(time_usec), controls, mode, flags)


def decode_hil_actuator_controls(
    msg: mavlink.MAVLink_hil_actuator_controls_message,
) -> ActuatorCommand | Rejection:
    """Validate PX4's actuator message: channels 0..7 finite and in [0, 1].

    Channels 8..15 are not ours (PX4 may leave unused ones at any value) and are
    not checked. Values within `MOTOR_RANGE_TOLERANCE` of the range are clipped.
    """
    controls = list(msg.controls)
    if len(controls) < N_MOTORS:
        return Rejection("HIL_ACTUATOR_CONTROLS", f"{len(controls)} channels, need {N_MOTORS}")
    motors = np.array(controls[:N_MOTORS], dtype=float)
    for i, u in enumerate(motors):
        if not math.isfinite(u):
            return Rejection("HIL_ACTUATOR_CONTROLS", f"motor {i} command is {u} (not finite)")
        if not -MOTOR_RANGE_TOLERANCE <= u <= 1.0 + MOTOR_RANGE_TOLERANCE:
            return Rejection("HIL_ACTUATOR_CONTROLS", f"motor {i} command {u!r} outside [0, 1]")
    return ActuatorCommand(
        time_usec=int(msg.time_usec),
        motors=np.clip(motors, 0.0, 1.0),
        armed=bool(msg.mode & ACTUATOR_MODE_ARMED),
        lockstep=bool(msg.flags & ACTUATOR_FLAG_LOCKSTEP),
        mode=int(msg.mode),
        flags=int(msg.flags),
    )
