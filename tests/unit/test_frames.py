"""bridge/frames.py: the NED/FRD <-> ENU/FLU table, attitude mapping and geodesy."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridge import frames
from bridge.geometry import quat_wxyz_from_ypr, rotation_from_ypr

DEG = math.pi / 180.0


def _same_rotation_quat(q1: np.ndarray, q2: np.ndarray) -> bool:
    """q and -q are the same rotation."""
    return bool(np.allclose(q1, q2, atol=1e-12) or np.allclose(q1, -q2, atol=1e-12))


# ----------------------------------------------------------------- vector table

VECTOR_TABLE = [
    # (function, internal input, MAVLink output): each hand-derived from the axis definitions
    (frames.position_ned_from_world, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]),  # 1 m East
    (frames.position_ned_from_world, [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]),  # 1 m North
    (frames.position_ned_from_world, [0.0, 0.0, 1.0], [0.0, 0.0, -1.0]),  # 1 m Up
    (frames.position_ned_from_world, [1.0, 2.0, 3.0], [2.0, 1.0, -3.0]),
    (frames.velocity_ned_from_world, [4.0, -5.0, 6.0], [-5.0, 4.0, -6.0]),
    (frames.acceleration_ned_from_world, [0.0, 0.0, -9.81], [0.0, 0.0, 9.81]),
    # roll rate (about forward) keeps its sign; pitch and yaw rates flip
    (frames.angular_rate_frd_from_flu, [0.1, 0.2, 0.3], [0.1, -0.2, -0.3]),
    # at rest and level the accelerometer reads +g up (FLU), i.e. -g on FRD z
    (frames.specific_force_frd_from_flu, [0.0, 0.0, 9.81], [0.0, 0.0, -9.81]),
    (frames.magnetic_field_frd_from_flu, [0.2, 0.0, -0.4], [0.2, 0.0, 0.4]),
    (frames.velocity_frd_from_flu, [1.0, 1.0, 1.0], [1.0, -1.0, -1.0]),
]

INVERSES = {
    frames.position_ned_from_world: frames.position_world_from_ned,
    frames.velocity_ned_from_world: frames.velocity_world_from_ned,
    frames.acceleration_ned_from_world: frames.acceleration_world_from_ned,
    frames.angular_rate_frd_from_flu: frames.angular_rate_flu_from_frd,
    frames.specific_force_frd_from_flu: frames.specific_force_flu_from_frd,
    frames.magnetic_field_frd_from_flu: frames.magnetic_field_flu_from_frd,
    frames.velocity_frd_from_flu: frames.velocity_flu_from_frd,
}


@pytest.mark.parametrize(("fn", "internal", "mavlink"), VECTOR_TABLE)
def test_vector_table(fn, internal, mavlink) -> None:
    # Given an internal-frame vector, when converted, then it matches the hand-derived value
    np.testing.assert_allclose(fn(np.array(internal)), mavlink, atol=1e-15)
    # and the inverse brings it back
    np.testing.assert_allclose(INVERSES[fn](np.array(mavlink)), internal, atol=1e-15)


def test_vectors_convert_in_stacks() -> None:
    stack = np.arange(12.0).reshape(4, 3)
    np.testing.assert_allclose(
        frames.position_ned_from_world(stack),
        np.array([frames.position_ned_from_world(v) for v in stack]),
    )


# ------------------------------------------------------------------ attitude table

# (yaw, pitch, roll) of R_WB = Rz Ry Rx in ENU/FLU [deg] -> expected ZYX angles in NED/FRD [deg].
# Derived by hand: ENU yaw is counter-clockwise from East, NED yaw clockwise from North
# (so yaw_N = 90 - yaw_W); FLU pitch about the left axis is positive nose-down, FRD pitch
# about the right axis positive nose-up (so pitch flips); roll about forward keeps its sign.
ATTITUDE_TABLE = [
    ((0.0, 0.0, 0.0), (90.0, 0.0, 0.0)),  # MuJoCo identity: nose East = PX4 yaw +90
    ((90.0, 0.0, 0.0), (0.0, 0.0, 0.0)),  # nose North
    ((180.0, 0.0, 0.0), (-90.0, 0.0, 0.0)),  # nose West
    ((-90.0, 0.0, 0.0), (180.0, 0.0, 0.0)),  # nose South
    ((90.0, 10.0, 0.0), (0.0, -10.0, 0.0)),  # nose North, 10 deg nose down
    ((90.0, 0.0, 20.0), (0.0, 0.0, 20.0)),  # nose North, left side up = right wing down
    ((30.0, -15.0, 25.0), (60.0, 15.0, 25.0)),
]


@pytest.mark.parametrize(("ypr_W_deg", "ypr_N_deg"), ATTITUDE_TABLE)
def test_quaternion_table(ypr_W_deg, ypr_N_deg) -> None:
    R_WB = rotation_from_ypr(np.array(ypr_W_deg) * DEG)
    q = frames.quaternion_ned_frd_from_world_body(R_WB)
    expected = quat_wxyz_from_ypr(np.array(ypr_N_deg) * DEG)
    assert _same_rotation_quat(q, expected), (q, expected)


def test_identity_is_yaw_plus_90_in_mavlink() -> None:
    q = frames.quaternion_ned_frd_from_world_body(np.eye(3))
    np.testing.assert_allclose(q, [math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)], atol=1e-15)


def test_attitude_rotates_vectors_consistently() -> None:
    # A body vector rotated to world and then converted equals converting first and rotating
    # with R_NF: R_NF (D v_B) = P (R_WB v_B).
    rng = np.random.default_rng(1)
    for _ in range(20):
        R_WB = rotation_from_ypr(rng.uniform(-np.pi, np.pi, 3) * [1.0, 0.45, 1.0])
        v_B = rng.normal(size=3)
        R_NF = frames.rotation_ned_frd_from_world_body(R_WB)
        np.testing.assert_allclose(
            R_NF @ frames.frd_from_flu(v_B), frames.ned_from_world(R_WB @ v_B), atol=1e-12
        )


def test_attitude_round_trips() -> None:
    rng = np.random.default_rng(2)
    for _ in range(50):
        R_WB = rotation_from_ypr(rng.uniform(-np.pi, np.pi, 3) * [1.0, 0.45, 1.0])
        q = frames.quaternion_ned_frd_from_world_body(R_WB)
        assert q[0] >= 0.0 and math.isclose(np.linalg.norm(q), 1.0)
        np.testing.assert_allclose(
            frames.rotation_world_body_from_quaternion_ned_frd(q), R_WB, atol=1e-12
        )
        np.testing.assert_allclose(
            frames.rotation_world_body_from_ned_frd(frames.rotation_ned_frd_from_world_body(R_WB)),
            R_WB,
            atol=1e-15,
        )


# ---------------------------------------------------------------------- geodesy


def test_origin_maps_to_home() -> None:
    home = frames.PX4_SITL_HOME
    assert frames.geodetic_from_world(np.zeros(3)) == (home.lat_deg, home.lon_deg, home.alt_msl_m)
    np.testing.assert_allclose(
        frames.world_from_geodetic(home.lat_deg, home.lon_deg, home.alt_msl_m), 0.0, atol=1e-9
    )


def test_north_east_up_offsets() -> None:
    home = frames.PX4_SITL_HOME
    # 1 km North: dlat = 1000 / R rad, longitude unchanged
    lat, lon, alt = frames.geodetic_from_world(np.array([0.0, 1000.0, 5.0]))
    assert math.isclose(
        lat - home.lat_deg, math.degrees(1000.0 / frames.EARTH_RADIUS_M), rel_tol=1e-6
    )
    assert math.isclose(lon, home.lon_deg, abs_tol=1e-12)
    assert math.isclose(alt, home.alt_msl_m + 5.0)
    # 1 km East: dlon = 1000 / (R cos lat0) to first order, latitude nearly unchanged
    lat, lon, _ = frames.geodetic_from_world(np.array([1000.0, 0.0, 0.0]))
    dlon = math.degrees(1000.0 / (frames.EARTH_RADIUS_M * math.cos(math.radians(home.lat_deg))))
    assert math.isclose(lon - home.lon_deg, dlon, rel_tol=1e-5)
    assert abs(lat - home.lat_deg) < 1e-5


def test_geodetic_round_trip() -> None:
    rng = np.random.default_rng(3)
    for p_W in rng.uniform(-5000.0, 5000.0, (20, 3)):
        np.testing.assert_allclose(
            frames.world_from_geodetic(*frames.geodetic_from_world(p_W)), p_W, atol=1e-6
        )


def test_bad_origin_rejected() -> None:
    with pytest.raises(ValueError, match="out of range"):
        frames.GeodeticOrigin(lat_deg=95.0)
    with pytest.raises(ValueError, match="not finite"):
        frames.GeodeticOrigin(alt_msl_m=math.nan)
