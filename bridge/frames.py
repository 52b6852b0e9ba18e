"""MAVLink frames (NED world, FRD body) <-> the project's z-up frames: the one place for them.

Internal frames (ARCHITECTURE.md, "Coordinates and frames"):

* world W: z-up, taken as ENU (x East, y North, z Up); it is MuJoCo's world and
  the paper's Sigma;
* body B: FLU (x forward, y left, z up; thrust along +z_B).

MAVLink and PX4 use a local NED world N (x North, y East, z Down) and an FRD
body F (x forward, y right, z down). Both changes of axes are constant
involutions (each its own inverse and transpose)::

    v_N = P v_W,  P = [[0, 1, 0], [1, 0, 0], [0, 0, -1]]   (swap x/y, flip z)
    v_F = D v_B,  D = diag(1, -1, -1)                      (half turn about x)
    R_NF = P R_WB D                                        (attitude, body -> world)

With R_WB = I the vehicle's nose points East, so PX4 reads a MuJoCo identity
attitude as yaw +90 deg. In ZYX angles, (yaw, pitch, roll) in W/B maps to
(90 deg - yaw, -pitch, roll) in N/F (`tests/unit/test_frames.py` pins the table).

Geodetic coordinates use PX4's azimuthal equidistant projection about a home
point (``lib/geo`` ``MapProjection::project/reproject``, Earth radius
6 371 000 m), so PX4 maps our latitude/longitude back onto the same local
north/east metres; altitude is home altitude plus the world z.

All functions are pure numpy and accept a single vector (3,) or a stack (N, 3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bridge.geometry import quat_wxyz_from_rotation, rotation_from_quat_wxyz

Array = np.ndarray

#: v_N = P_NW v_W (ENU world -> NED world); P_NW is symmetric and its own inverse.
P_NW = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
#: v_F = D_FB v_B (FLU body -> FRD body); D_FB is symmetric and its own inverse.
D_FB = np.diag([1.0, -1.0, -1.0])

#: Earth radius of PX4's map projection (``CONSTANTS_RADIUS_OF_EARTH``) [m].
EARTH_RADIUS_M = 6_371_000.0

_SWAP_XY = [1, 0, 2]
_FLIP_Z = np.array([1.0, 1.0, -1.0])
_FLIP_YZ = np.array([1.0, -1.0, -1.0])


# ------------------------------------------------------------------ world <-> NED


def ned_from_world(v_W: Array) -> Array:
    """Any world vector in NED axes: (x_E, y_N, z_U) -> (N, E, D); shape (..., 3)."""
    v = np.asarray(v_W, dtype=float)
    return v[..., _SWAP_XY] * _FLIP_Z


def world_from_ned(v_N: Array) -> Array:
    """Inverse of `ned_from_world`: (N, E, D) -> (x_E, y_N, z_U); shape (..., 3)."""
    return ned_from_world(v_N)  # P is an involution


def position_ned_from_world(p_W_m: Array) -> Array:
    """Position [m] of the world origin's local NED frame from world ENU, shape (..., 3)."""
    return ned_from_world(p_W_m)


def position_world_from_ned(p_N_m: Array) -> Array:
    """World ENU position [m] from local NED, shape (..., 3)."""
    return world_from_ned(p_N_m)


def velocity_ned_from_world(v_W_m_s: Array) -> Array:
    """NED velocity [m/s] from world ENU velocity, shape (..., 3)."""
    return ned_from_world(v_W_m_s)


def velocity_world_from_ned(v_N_m_s: Array) -> Array:
    """World ENU velocity [m/s] from NED velocity, shape (..., 3)."""
    return world_from_ned(v_N_m_s)


def acceleration_ned_from_world(a_W_m_s2: Array) -> Array:
    """NED acceleration [m/s^2] from world ENU acceleration, shape (..., 3)."""
    return ned_from_world(a_W_m_s2)


def acceleration_world_from_ned(a_N_m_s2: Array) -> Array:
    """World ENU acceleration [m/s^2] from NED acceleration, shape (..., 3)."""
    return world_from_ned(a_N_m_s2)


# ------------------------------------------------------------------- FLU <-> FRD


def frd_from_flu(v_B: Array) -> Array:
    """Any body vector in FRD axes: (x_F, y_L, z_U) -> (x_F, y_R, z_D); shape (..., 3)."""
    return np.asarray(v_B, dtype=float) * _FLIP_YZ


def flu_from_frd(v_F: Array) -> Array:
    """Inverse of `frd_from_flu`, shape (..., 3)."""
    return frd_from_flu(v_F)  # D is an involution


def angular_rate_frd_from_flu(omega_B_rad_s: Array) -> Array:
    """Body angular velocity [rad/s] FLU -> FRD (roll, pitch, yaw rates), shape (..., 3)."""
    return frd_from_flu(omega_B_rad_s)


def angular_rate_flu_from_frd(omega_F_rad_s: Array) -> Array:
    """Body angular velocity [rad/s] FRD -> FLU, shape (..., 3)."""
    return flu_from_frd(omega_F_rad_s)


def specific_force_frd_from_flu(f_B_m_s2: Array) -> Array:
    """Accelerometer specific force [m/s^2] FLU -> FRD (at rest, level: z = -g), shape (..., 3)."""
    return frd_from_flu(f_B_m_s2)


def specific_force_flu_from_frd(f_F_m_s2: Array) -> Array:
    """Accelerometer specific force [m/s^2] FRD -> FLU, shape (..., 3)."""
    return flu_from_frd(f_F_m_s2)


def magnetic_field_frd_from_flu(m_B_gauss: Array) -> Array:
    """Magnetometer reading [gauss] FLU -> FRD, shape (..., 3)."""
    return frd_from_flu(m_B_gauss)


def magnetic_field_flu_from_frd(m_F_gauss: Array) -> Array:
    """Magnetometer reading [gauss] FRD -> FLU, shape (..., 3)."""
    return flu_from_frd(m_F_gauss)


def velocity_frd_from_flu(v_B_m_s: Array) -> Array:
    """Body-axes velocity [m/s] FLU -> FRD, shape (..., 3)."""
    return frd_from_flu(v_B_m_s)


def velocity_flu_from_frd(v_F_m_s: Array) -> Array:
    """Body-axes velocity [m/s] FRD -> FLU, shape (..., 3)."""
    return flu_from_frd(v_F_m_s)


# -------------------------------------------------------------------- attitude


def rotation_ned_frd_from_world_body(R_WB: Array) -> Array:
    """R_NF = P R_WB D (3, 3): FRD body -> NED world, from FLU body -> ENU world."""
    return P_NW @ np.asarray(R_WB, dtype=float) @ D_FB


def rotation_world_body_from_ned_frd(R_NF: Array) -> Array:
    """R_WB = P R_NF D (3, 3), inverse of `rotation_ned_frd_from_world_body`."""
    return P_NW @ np.asarray(R_NF, dtype=float) @ D_FB


def quaternion_ned_frd_from_world_body(R_WB: Array) -> Array:
    """MAVLink attitude quaternion [w, x, y, z] (FRD -> NED, w >= 0) of R_WB (3, 3).

    This is what HIL_STATE_QUATERNION ``attitude_quaternion`` and ODOMETRY ``q``
    carry; R_WB = I gives yaw +90 deg, q = [cos 45 deg, 0, 0, sin 45 deg].
    """
    return quat_wxyz_from_rotation(rotation_ned_frd_from_world_body(R_WB))


def rotation_world_body_from_quaternion_ned_frd(q_NF_wxyz: Array) -> Array:
    """R_WB (3, 3) from a MAVLink quaternion [w, x, y, z] (FRD -> NED); normalised first."""
    return rotation_world_body_from_ned_frd(rotation_from_quat_wxyz(q_NF_wxyz))


# -------------------------------------------------------------------- geodetic


@dataclass(frozen=True)
class GeodeticOrigin:
    """WGS84 point where the world origin sits; default: PX4's SITL home (Zurich).

    ``PX4_HOME_LAT/LON/ALT`` defaults of PX4's simulators: 47.397742 N,
    8.545594 E, 488 m above mean sea level.
    """

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_msl_m: float = 488.0

    def __post_init__(self) -> None:
        if not (-90.0 < self.lat_deg < 90.0 and -180.0 <= self.lon_deg <= 180.0):
            raise ValueError(f"geodetic origin out of range: {self.lat_deg}, {self.lon_deg} deg")
        if not math.isfinite(self.alt_msl_m):
            raise ValueError(f"geodetic origin altitude not finite: {self.alt_msl_m}")


#: PX4's default SITL home, the default origin everywhere.
PX4_SITL_HOME = GeodeticOrigin()


def geodetic_from_world(
    p_W_m: Array, origin: GeodeticOrigin = PX4_SITL_HOME
) -> tuple[float, float, float]:
    """Latitude, longitude [deg] and altitude MSL [m] of a world position (3,) [m].

    PX4 ``MapProjection::reproject`` (azimuthal equidistant) of the local north
    and east metres; altitude = origin altitude + world z (z-up).
    """
    north_m, east_m, down_m = position_ned_from_world(p_W_m)
    lat0, lon0 = math.radians(origin.lat_deg), math.radians(origin.lon_deg)
    x_rad, y_rad = north_m / EARTH_RADIUS_M, east_m / EARTH_RADIUS_M
    c = math.hypot(x_rad, y_rad)
    if c < 1e-15:  # the projection is singular at the origin itself
        lat, lon = lat0, lon0
    else:
        sin_c, cos_c = math.sin(c), math.cos(c)
        sin_lat0, cos_lat0 = math.sin(lat0), math.cos(lat0)
        lat = math.asin(cos_c * sin_lat0 + x_rad * sin_c * cos_lat0 / c)
        lon = lon0 + math.atan2(y_rad * sin_c, c * cos_lat0 * cos_c - x_rad * sin_lat0 * sin_c)
    return math.degrees(lat), math.degrees(lon), origin.alt_msl_m - float(down_m)


def world_from_geodetic(
    lat_deg: float, lon_deg: float, alt_msl_m: float, origin: GeodeticOrigin = PX4_SITL_HOME
) -> Array:
    """World position (3,) [m] of a WGS84 point: PX4 ``MapProjection::project``, inverse above."""
    lat0, lon0 = math.radians(origin.lat_deg), math.radians(origin.lon_deg)
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    sin_lat0, cos_lat0 = math.sin(lat0), math.cos(lat0)
    sin_lat, cos_lat = math.sin(lat), math.cos(lat)
    cos_d_lon = math.cos(lon - lon0)
    arg = min(max(sin_lat0 * sin_lat + cos_lat0 * cos_lat * cos_d_lon, -1.0), 1.0)
    c = math.acos(arg)
    k = c / math.sin(c) if abs(c) > 1e-12 else 1.0
    north_m = k * (cos_lat0 * sin_lat - sin_lat0 * cos_lat * cos_d_lon) * EARTH_RADIUS_M
    east_m = k * cos_lat * math.sin(lon - lon0) * EARTH_RADIUS_M
    return position_world_from_ned(np.array([north_m, east_m, origin.alt_msl_m - alt_msl_m]))
