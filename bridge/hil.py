"""Codec of PX4's simulator MAVLink messages (HIL), for the plant and for its peer.

Pure: message objects and bytes in and out, no sockets or clocks. Builders take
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
ODOMETRY              the noisy pose feed: ``frame_id = MAV_FRAME_LOCAL_NED``
                      (our world is north-aligned, so no FRD heading offset),
                      ``child_frame_id = MAV_FRAME_BODY_FRD`` (velocity in body
                      FRD, as with the angular rates), q FRD -> NED, covariance
                      diagonals from the stated standard deviations (NaN first
                      element when unknown), ``estimator_type`` VISION by default
                      (PX4 routes VISION to ``vehicle_visual_odometry``, which
                      EKF2 fuses; MOCAP goes to ``vehicle_mocap_odometry``)
HEARTBEAT             MAV_TYPE_GENERIC, MAV_AUTOPILOT_INVALID, MAV_STATE_ACTIVE
HIL_ACTUATOR_CONTROLS from PX4: ``controls[0:8]`` are the rotor commands in
                      [0, 1], ``mode`` bit 128 = armed, ``flags`` bit 0 = lockstep
===================== ============================================================

Identity: the simulator speaks as system 1, component 200 (MAV_COMP_ID_IMU),
the ids PX4's Gazebo Classic ``mavlink_interface`` (and the simulators modelled
on it) pack its HIL messages with; PX4's simulator module ignores them.

`HilDecoder` is an incremental parser for the TCP byte stream. Unlike
pymavlink's own parser, which after a bad frame drops everything the bad header
claimed, it rescans from the byte after a rejected start marker, so a stray
0xFD/0xFE in garbage never swallows the valid frame behind it. Frames with an
unknown id cannot be CRC-checked (no CRC_EXTRA); they are skipped whole only if
a start marker (or the end of the data) follows them and no frame of a known id
with a valid CRC starts inside them, otherwise their marker is treated as
garbage (a truncated frame followed by a valid one can otherwise read as an
unknown id whose length ends exactly at the next marker). Likewise an
incomplete candidate is given up as soon as a complete valid frame has arrived
inside the length it claims: a truncated frame must not hold back the valid
frame behind it (in strict lockstep that would stall the link until the
timeout). The price: a frame whose payload tunnels a whole MAVLink frame, and
that arrives in pieces, is lost, its inner frame decoded instead; nothing on
the HIL link does that. Signed frames are accepted without checking the signature
(this link is local, unsigned by PX4).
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
    position_ned_from_world,
    position_world_from_ned,
    quaternion_ned_frd_from_world_body,
    rotation_world_body_from_quaternion_ned_frd,
    specific_force_flu_from_frd,
    specific_force_frd_from_flu,
    velocity_flu_from_frd,
    velocity_frd_from_flu,
    velocity_ned_from_world,
    velocity_world_from_ned,
    world_from_geodetic,
)

Array = np.ndarray
Message = mavlink.MAVLink_message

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
class GpsFix:
    """Contents of a HIL_GPS frame: WGS84 degrees, metres MSL, world velocity (3,) [m/s]."""

    time_usec: int
    lat_deg: float
    lon_deg: float
    alt_msl_m: float
    v_W_m_s: Array
    course_over_ground_deg: float  # [0, 360) from north clockwise, NaN unknown
    eph_m: float
    epv_m: float
    fix_type: int
    satellites_visible: int
    gps_id: int = 0


@dataclass(frozen=True)
class VehicleTruth:
    """True vehicle state (what HIL_STATE_QUATERNION carries), project frames.

    Attributes
    ----------
    p_WB_W_m : (3,) position of the body origin, world.
    R_WB : (3, 3) body FLU -> world rotation.
    v_WB_W_m_s : (3,) velocity, world.
    omega_B_rad_s : (3,) angular velocity, body.
    a_WB_W_m_s2 : (3,) kinematic acceleration, world (free fall: (0, 0, -g)).
    """

    p_WB_W_m: Array
    R_WB: Array
    v_WB_W_m_s: Array
    omega_B_rad_s: Array
    a_WB_W_m_s2: Array


@dataclass(frozen=True)
class PoseFeed:
    """The (noisy) pose feed sent as ODOMETRY; standard deviations NaN when unknown.

    Attributes
    ----------
    p_WB_W_m, R_WB, v_WB_W_m_s, omega_B_rad_s : as in `VehicleTruth`.
    position_std_m, orientation_std_rad, velocity_std_m_s, angular_rate_std_rad_s :
        per-axis 1-sigma of the feed, put on the covariance diagonals.
    """

    p_WB_W_m: Array
    R_WB: Array
    v_WB_W_m_s: Array
    omega_B_rad_s: Array
    position_std_m: float = math.nan
    orientation_std_rad: float = math.nan
    velocity_std_m_s: float = math.nan
    angular_rate_std_rad_s: float = math.nan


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


@dataclass
class DecoderStats:
    """Counters of a `HilDecoder` (monotonic over its lifetime, across `HilDecoder.restart`)."""

    bytes_in: int = 0
    frames: int = 0  # frames decoded and returned
    garbage_bytes: int = 0  # bytes that started no valid frame
    bad_crc: int = 0  # frames of a known id whose checksum failed
    bad_frames: int = 0  # frames of a known id that pymavlink could not decode
    unknown_id: int = 0  # well-framed messages of ids not in common.xml, skipped
    actuator_rejected: int = 0
    last_rejection: str = ""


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

    NaN accuracies or course map to 65535 ("unknown"); integer fields saturate.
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


def decode_hil_gps(msg: mavlink.MAVLink_hil_gps_message) -> GpsFix:
    """Inverse of `encode_hil_gps` (to the field resolutions: 1e-7 deg, mm, cm/s, cdeg)."""

    def unknown_or(value: int, scale: float) -> float:
        return math.nan if value == UINT16_UNKNOWN else value * scale

    return GpsFix(
        time_usec=int(msg.time_usec),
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


def _diagonal_covariance(std_a: float, std_b: float) -> list[float]:
    """Upper triangle (21,) of diag(a, a, a, b, b, b)²; NaN first element if unknown."""
    cov = [0.0] * 21
    if not (math.isfinite(std_a) and math.isfinite(std_b)):
        cov[0] = math.nan  # MAVLink: "If unknown, assign NaN value to first element"
        return cov
    for k, index in enumerate((0, 6, 11, 15, 18, 20)):  # diagonal of a row-major triangle
        cov[index] = (std_a if k < 3 else std_b) ** 2
    return cov


def _diagonal_std(cov: list[float]) -> tuple[float, float]:
    """(std of the first three, std of the last three) diagonal entries, NaN if unknown."""
    if not math.isfinite(cov[0]):
        return math.nan, math.nan
    return math.sqrt(max(cov[0], 0.0)), math.sqrt(max(cov[15], 0.0))


def encode_odometry(
    *,
    time_usec: int,
    pose: PoseFeed,
    estimator_type: int = mavlink.MAV_ESTIMATOR_TYPE_VISION,
    reset_counter: int = 0,
    quality: int = 100,
) -> mavlink.MAVLink_odometry_message:
    """ODOMETRY of the pose feed: pose in LOCAL_NED, twist in BODY_FRD (see module notes)."""
    R_WB = np.asarray(pose.R_WB, dtype=float)
    p_N = position_ned_from_world(pose.p_WB_W_m)
    v_F = velocity_frd_from_flu(R_WB.T @ np.asarray(pose.v_WB_W_m_s, dtype=float))
    w_F = angular_rate_frd_from_flu(pose.omega_B_rad_s)
    return mavlink.MAVLink_odometry_message(
        int(time_usec),
        mavlink.MAV_FRAME_LOCAL_NED,
        mavlink.MAV_FRAME_BODY_FRD,
        *(float(v) for v in p_N),
        [float(v) for v in quaternion_ned_frd_from_world_body(R_WB)],
        *(float(v) for v in v_F),
        *(float(v) for v in w_F),
        _diagonal_covariance(pose.position_std_m, pose.orientation_std_rad),
        _diagonal_covariance(pose.velocity_std_m_s, pose.angular_rate_std_rad_s),
        int(reset_counter),
        int(estimator_type),
        int(quality),
    )


def decode_odometry(msg: mavlink.MAVLink_odometry_message) -> tuple[int, PoseFeed] | Rejection:
    """Inverse of `encode_odometry`; twist may be BODY_FRD or LOCAL_NED, pose LOCAL_NED only."""
    if msg.frame_id != mavlink.MAV_FRAME_LOCAL_NED:
        return Rejection("ODOMETRY", f"unsupported frame_id {msg.frame_id} (need LOCAL_NED)")
    R_WB = rotation_world_body_from_quaternion_ned_frd(np.array(msg.q))
    v = np.array([msg.vx, msg.vy, msg.vz])
    if msg.child_frame_id == mavlink.MAV_FRAME_BODY_FRD:
        v_W = R_WB @ velocity_flu_from_frd(v)
    elif msg.child_frame_id == mavlink.MAV_FRAME_LOCAL_NED:
        v_W = velocity_world_from_ned(v)
    else:
        return Rejection("ODOMETRY", f"unsupported child_frame_id {msg.child_frame_id}")
    pos_std, att_std = _diagonal_std(list(msg.pose_covariance))
    vel_std, rate_std = _diagonal_std(list(msg.velocity_covariance))
    pose = PoseFeed(
        p_WB_W_m=position_world_from_ned(np.array([msg.x, msg.y, msg.z])),
        R_WB=R_WB,
        v_WB_W_m_s=v_W,
        omega_B_rad_s=angular_rate_flu_from_frd(
            np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed])
        ),
        position_std_m=pos_std,
        orientation_std_rad=att_std,
        velocity_std_m_s=vel_std,
        angular_rate_std_rad_s=rate_std,
    )
    return int(msg.time_usec), pose


def odometry_pose_round_trip(p_WB_W_m: Array, R_WB: Array) -> tuple[Array, Array]:
    """Position (3,) [m] and R_WB (3, 3) as `decode_odometry` reads `encode_odometry`'s back.

    What the link does to the pose, without building, packing and parsing the
    frame: ODOMETRY carries the NED position and the FRD -> NED quaternion as
    float32, the only rounding on the way, so this is the codec's own conversions
    around a float32 cast (which rounds to nearest, as ``struct``'s ``<f`` does).
    The in-process run models the wire with it; tests pin it to the codec's bits.
    """
    p_N = position_ned_from_world(p_WB_W_m).astype(np.float32)
    q = quaternion_ned_frd_from_world_body(R_WB).astype(np.float32)
    return (
        position_world_from_ned(p_N.astype(float)),
        rotation_world_body_from_quaternion_ned_frd(q.astype(float)),
    )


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


# ------------------------------------------------------------------- byte level


class HilEncoder:
    """Packs messages into MAVLink 2 frames from one system/component, counting ``seq``."""

    def __init__(
        self, *, system_id: int = SIM_SYSTEM_ID, component_id: int = SIM_COMPONENT_ID
    ) -> None:
        self._mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)

    def pack(self, msg: Message) -> bytes:
        """One frame (bytes) of ``msg``; the sequence number advances by one."""
        frame = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        return frame


_V1 = mavlink.PROTOCOL_MARKER_V1  # 0xFE
_V2 = mavlink.PROTOCOL_MARKER_V2  # 0xFD
_MARKERS = (_V1, _V2)
_NEED_MORE, _SKIP_BYTE, _UNKNOWN, _FRAME = range(4)


class HilDecoder:
    """Incremental MAVLink parser: ``feed(bytes) -> [messages]``, never losing framing.

    Returns every frame of a message id known to ``common.xml`` whose CRC
    checks (HEARTBEAT, COMMAND_LONG, HIL_ACTUATOR_CONTROLS, ...); everything
    else is skipped and counted in `stats`. The internal buffer holds at most
    an incomplete frame, or an unknown-id frame and the incomplete candidate
    starting inside it (< 2 x 280 bytes).
    """

    def __init__(self) -> None:
        self._mav = mavlink.MAVLink(None)
        self._buf = bytearray()
        self.stats = DecoderStats()

    def restart(self) -> None:
        """A new stream (a reconnection): drop any half frame; `stats` keep counting."""
        self._buf.clear()

    def feed(self, data: bytes) -> list[Message]:
        """Append stream bytes; return the messages completed by them, in order."""
        self.stats.bytes_in += len(data)
        buf = self._buf
        buf.extend(data)
        out: list[Message] = []
        pos = 0
        while pos < len(buf):
            if buf[pos] not in _MARKERS:
                nxt = self._next_marker(buf, pos + 1)
                self.stats.garbage_bytes += nxt - pos
                pos = nxt
                continue
            status, length, msg = self._frame_at(buf, pos)
            if status == _NEED_MORE:
                break
            if status == _SKIP_BYTE:  # a false start marker: rescan from the next byte
                self.stats.garbage_bytes += 1
                pos += 1
            elif status == _UNKNOWN:
                self.stats.unknown_id += 1
                pos += length
            else:
                self.stats.frames += 1
                out.append(msg)
                pos += length
        del buf[:pos]
        return out

    def decode_actuator_controls(
        self, msg: mavlink.MAVLink_hil_actuator_controls_message
    ) -> ActuatorCommand | Rejection:
        """`decode_hil_actuator_controls`, counting rejections in `stats`."""
        result = decode_hil_actuator_controls(msg)
        if isinstance(result, Rejection):
            self.stats.actuator_rejected += 1
            self.stats.last_rejection = result.reason
        return result

    @staticmethod
    def _next_marker(buf: bytearray, start: int) -> int:
        hits = [i for i in (buf.find(_V1, start), buf.find(_V2, start)) if i >= 0]
        return min(hits) if hits else len(buf)

    def _complete_frame_after(self, buf: bytearray, pos: int) -> bool:
        """True if a complete, CRC-valid frame of a known id starts after ``buf[pos]``.

        The candidate at ``pos`` is incomplete; if its claimed length covers a
        whole valid frame that has already arrived, the candidate is a truncated
        frame or garbage. Waiting for it would hold that frame back (in strict
        lockstep: a stall until the timeout), so its marker is skipped instead.
        """
        inner = self._next_marker(buf, pos + 1)
        while inner < len(buf):
            if self._frame_at(buf, inner, probe=True)[0] == _FRAME:
                return True
            inner = self._next_marker(buf, inner + 1)
        return False

    def _frame_at(
        self, buf: bytearray, pos: int, *, probe: bool = False
    ) -> tuple[int, int, Message | None]:
        """Classify the candidate frame starting at ``buf[pos]`` (a start marker).

        ``probe``: only ask whether a CRC-valid frame of a known id starts here
        (no counting, no decoding, unknown ids are not frames).
        """
        avail = len(buf) - pos
        if buf[pos] == _V2:
            if avail >= 3 and buf[pos + 2] & ~mavlink.MAVLINK_IFLAG_SIGNED:
                return _SKIP_BYTE, 0, None  # incompatibility flags we cannot parse
            if avail < mavlink.HEADER_LEN_V2:
                return _NEED_MORE, 0, None
            header_len = mavlink.HEADER_LEN_V2
            msg_id = buf[pos + 7] | buf[pos + 8] << 8 | buf[pos + 9] << 16
            signed = buf[pos + 2] & mavlink.MAVLINK_IFLAG_SIGNED
            tail = 2 + (mavlink.MAVLINK_SIGNATURE_BLOCK_LEN if signed else 0)
        else:
            if avail < mavlink.HEADER_LEN_V1:
                return _NEED_MORE, 0, None
            header_len = mavlink.HEADER_LEN_V1
            msg_id = buf[pos + 5]
            tail = 2
        payload_len = buf[pos + 1]
        length = header_len + payload_len + tail
        msg_type = mavlink.mavlink_map.get(msg_id)
        if msg_type is not None and payload_len > msg_type.unpacker.size:
            return _SKIP_BYTE, 0, None  # longer than the message can be: not a frame
        if avail < length:
            if not probe and self._complete_frame_after(buf, pos):
                return _SKIP_BYTE, 0, None
            return _NEED_MORE, 0, None
        if msg_type is None:
            if probe:
                return _SKIP_BYTE, 0, None
            end = pos + length
            if not (end == len(buf) or buf[end] in _MARKERS):
                return _SKIP_BYTE, 0, None
            inner = self._next_marker(buf, pos + 1)
            while inner < end:  # a valid frame inside wins: this marker was garbage
                status, _, _ = self._frame_at(buf, inner, probe=True)
                if status == _FRAME:
                    return _SKIP_BYTE, 0, None
                if status == _NEED_MORE:
                    return _NEED_MORE, 0, None
                inner = self._next_marker(buf, inner + 1)
            return _UNKNOWN, length, None
        crc_at = pos + header_len + payload_len
        crc = mavlink.x25crc(buf[pos + 1 : crc_at])
        crc.accumulate(bytes([msg_type.crc_extra]))
        if crc.crc != buf[crc_at] | buf[crc_at + 1] << 8:
            if not probe:
                self.stats.bad_crc += 1
            return _SKIP_BYTE, 0, None
        if probe:
            return _FRAME, length, None
        try:
            msg = self._mav.decode(bytearray(buf[pos : pos + length]))
        except mavlink.MAVError:
            self.stats.bad_frames += 1
            return _SKIP_BYTE, 0, None
        return _FRAME, length, msg
