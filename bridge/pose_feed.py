"""The motion-capture pose feed on the wire: ODOMETRY, and the configuration xi it carries.

The plant sends the noisy vehicle pose of each frame as ODOMETRY
(`pose_feed_message`), the controller reads it back into xi
(`xi_from_pose_message`), and the in-process run models the wire with both
(`deploy.scenario`), so the feed is encoded and decoded in one place. The
codec below is also the vehicle's ODOMETRY telemetry (`bridge.vehicle_telemetry`).

ODOMETRY: ``frame_id = MAV_FRAME_LOCAL_NED`` (our world is north-aligned, so
no FRD heading offset), ``child_frame_id = MAV_FRAME_BODY_FRD`` (velocity in
body FRD, as with the angular rates), q FRD -> NED, covariance diagonals from
the stated standard deviations (NaN first element when unknown),
``estimator_type`` VISION by default (PX4 routes VISION to
``vehicle_visual_odometry``, which EKF2 fuses; MOCAP goes to
``vehicle_mocap_odometry``); ``quality`` 100, or -1 when the feed failed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from bridge.frames import (
    angular_rate_flu_from_frd,
    angular_rate_frd_from_flu,
    position_ned_from_world,
    position_world_from_ned,
    quaternion_ned_frd_from_world_body,
    rotation_world_body_from_quaternion_ned_frd,
    velocity_flu_from_frd,
    velocity_frd_from_flu,
    velocity_world_from_ned,
)
from bridge.geometry import rotation_from_ypr, ypr_from_rotation
from bridge.hil import Rejection

Array = np.ndarray

ODOMETRY_QUALITY_OK = 100
ODOMETRY_QUALITY_FAILED = -1  # MAVLink ODOMETRY.quality: "-1 = odometry has failed"


@dataclass(frozen=True)
class PoseFeed:
    """The (noisy) pose feed sent as ODOMETRY; standard deviations NaN when unknown.

    Attributes
    ----------
    p_WB_W_m, R_WB, v_WB_W_m_s, omega_B_rad_s : as in `bridge.hil_types.VehicleTruth`.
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


class PoseFeedStd(Protocol):
    """The pose feed's per-axis 1-sigma (e.g. `plant.physics.MeasurementNoise`)."""

    @property
    def vehicle_position_m(self) -> float: ...

    @property
    def vehicle_orientation_rad(self) -> float: ...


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
    quality: int = ODOMETRY_QUALITY_OK,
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


def pose_feed_message(
    t_us: int,
    xi_meas: Array,
    noise: PoseFeedStd | None,
    *,
    quality: int = ODOMETRY_QUALITY_OK,
) -> mavlink.MAVLink_odometry_message:
    """ODOMETRY of the noisy pose xi_meas (12,) at frame time ``t_us`` [us].

    The "motion capture" feed: position and attitude only (velocities NaN, not
    measured), with the feed's standard deviations (``noise``; None: exact) on
    the covariance diagonal. ``quality < 0`` (the feed failed, `plant.failures`)
    marks the covariance unknown as well.
    """
    nan3 = np.full(3, math.nan)
    if quality < 0:
        pos_std = att_std = math.nan
    else:
        pos_std = noise.vehicle_position_m if noise else 0.0
        att_std = noise.vehicle_orientation_rad if noise else 0.0
    pose = PoseFeed(
        p_WB_W_m=xi_meas[0:3],
        R_WB=rotation_from_ypr(xi_meas[3:6]),
        v_WB_W_m_s=nan3,
        omega_B_rad_s=nan3,
        position_std_m=pos_std,
        orientation_std_rad=att_std,
    )
    return encode_odometry(time_usec=t_us, pose=pose, quality=quality)


def xi_from_pose_message(msg: mavlink.MAVLink_odometry_message, q_rad: Array) -> Array:
    """The measured configuration xi (12,) of an ODOMETRY pose and the joint positions (6,).

    NaN where the codec rejects the message (``q_rad`` NaN when missing): the
    controller's loop skips such a sample.
    """
    decoded = decode_odometry(msg)
    xi = np.full(12, math.nan)
    if not isinstance(decoded, Rejection):
        pose = decoded[1]
        xi[0:3] = pose.p_WB_W_m
        xi[3:6] = ypr_from_rotation(pose.R_WB)
    xi[6:12] = q_rad
    return xi
