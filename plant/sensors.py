"""Sensor models of the plant: IMU, magnetometer, barometer and GPS from the true state.

Pure functions (no sockets, clocks or files): the true state goes in, a sample
comes out, and every random draw comes from the ``numpy.random.Generator``
passed in (``rng=None`` means noise-free). Vectors stay in the project's frames
(world W z-up ENU, body B FLU, ``bridge/frames.py``); MAVLink's NED/FRD axes
and integer units are applied only by the codec (``bridge/hil.py``). The GPS fix
and the true kinematics are the codec's own types (`bridge.hil_types.GpsFix`,
`bridge.hil_types.VehicleTruth`), and the other samples use its keyword names,
so ``encode_hil_sensor(time_usec=t, **vars(imu), mag_B_gauss=mag, **vars(baro))``
and ``encode_hil_gps(time_usec=t, **vars(gps))`` need no glue.

Models (all noise white, zero-mean Gaussian, independent per axis):

* accelerometer: specific force f_B = R_WBᵀ (a_W - g_W), FLU, m/s²
  (at rest and level: (0, 0, +g); in free fall: 0);
* gyroscope: body angular velocity omega_B, rad/s;
* magnetometer: a constant Earth field at the home location rotated into the
  body, m_B = R_WBᵀ m_W, gauss;
* barometer: International Standard Atmosphere (troposphere, < 11 km) at home
  altitude + world height: absolute pressure hPa, pressure altitude m (the
  ISA altitude of the *measured* pressure, so it carries the pressure noise),
  temperature °C (noise-free); outside the model's range (`BARO_ALT_RANGE_M`)
  it saturates at the range's end, as a real sensor at the end of its range,
  so that no altitude gives a complex or non-finite reading;
* GPS: latitude/longitude by PX4's projection about home
  (`bridge.frames.geodetic_from_world`), altitude MSL, world velocity, course
  over ground (NaN when slower than a threshold), claimed accuracies.

Noise defaults follow PX4's Gazebo Classic plugins: the ADIS16448 densities
of ``gazebo_imu_plugin`` (gyro 2 * 35 deg/h/√Hz = 3.39e-4 rad/s/√Hz, accel
4e-3 m/s²/√Hz), the magnetometer plugin's 4e-4 gauss/√Hz and the barometer
plugin's 1 Pa RMS. A density n becomes a per-sample standard deviation
n / √dt for a sample period dt (250 Hz: gyro 5.4e-3 rad/s, accel 0.063 m/s²).
Gazebo's bias random walks and turn-on biases are not modelled.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, fields

import numpy as np

from bridge.frames import (
    PX4_SITL_HOME,
    GeodeticOrigin,
    geodetic_from_world,
    velocity_ned_from_world,
    world_from_ned,
)
from bridge.hil_types import GpsFix, VehicleTruth
from bridge.robot_description import GRAVITY_M_S2

Array = np.ndarray

# International Standard Atmosphere, troposphere (ISO 2533 / ICAO).
ISA_SEA_LEVEL_PRESSURE_PA = 101_325.0
ISA_SEA_LEVEL_TEMPERATURE_K = 288.15
ISA_LAPSE_RATE_K_M = 0.0065
_ISA_G0_M_S2 = 9.80665
_ISA_MOLAR_MASS_KG_MOL = 0.0289644
_ISA_GAS_CONSTANT_J_MOL_K = 8.3144598
#: p = p0 (T / T0)^n with n = g0 M / (R L) = 5.2559.
ISA_EXPONENT = (
    _ISA_G0_M_S2 * _ISA_MOLAR_MASS_KG_MOL / (_ISA_GAS_CONSTANT_J_MOL_K * ISA_LAPSE_RATE_K_M)
)
_KELVIN_OFFSET = 273.15
#: Altitudes MSL [m] the barometer model covers: the ISA troposphere (to 11 km) and
#: the Dead Sea shore (-430 m) with margin. Beyond 44.3 km the formula's base turns
#: negative and the power complex.
BARO_ALT_RANGE_M = (-1000.0, 11_000.0)

#: Earth field at PX4's SITL home (47.40 N, 8.55 E), NED [gauss]: declination
#: about +3.0 deg, inclination about +63.4 deg, total about 0.481 gauss (WMM,
#: 2020s; rounded). PX4's own tables give the same declination, so its
#: heading checks agree with this field.
ZURICH_MAG_FIELD_NED_GAUSS = (0.2151, 0.0113, 0.4301)


class SensorConfigError(ValueError):
    """A sensor parameter is out of its valid range."""


@dataclass(frozen=True)
class SensorNoise:
    """White-noise intensities; densities are per √Hz, the rest per sample (std)."""

    accel_density_m_s2_rt_hz: float = 4.0e-3
    gyro_density_rad_s_rt_hz: float = 2.0 * 35.0 / 3600.0 / 180.0 * math.pi
    mag_density_gauss_rt_hz: float = 4.0e-4
    baro_pressure_std_pa: float = 1.0
    gps_horizontal_std_m: float = 0.1
    gps_vertical_std_m: float = 0.15
    gps_velocity_std_m_s: float = 0.05

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (math.isfinite(value) and value >= 0.0):
                raise SensorConfigError(
                    f"SensorNoise.{f.name} must be finite and >= 0, got {value}"
                )

    @classmethod
    def none(cls) -> SensorNoise:
        """All intensities zero: samples equal the true values even with a generator."""
        return cls(**{f.name: 0.0 for f in fields(cls)})


@dataclass(frozen=True)
class SensorConfig:
    """Where the vehicle is and how its sensors behave.

    Attributes
    ----------
    home : geodetic position of the world origin (PX4's default SITL home).
    mag_field_ned_gauss : Earth field at home, north/east/down [gauss].
    noise : white-noise intensities.
    gravity_m_s2 : magnitude of g, the plant's (MuJoCo) value.
    gps_eph_m, gps_epv_m : accuracies the GPS claims [m] (Gazebo's 1 m), not its noise.
    gps_satellites : satellites reported.
    gps_cog_min_speed_m_s : below this ground speed the course over ground is unknown.
    """

    home: GeodeticOrigin = PX4_SITL_HOME
    mag_field_ned_gauss: tuple[float, float, float] = ZURICH_MAG_FIELD_NED_GAUSS
    noise: SensorNoise = field(default_factory=SensorNoise)
    gravity_m_s2: float = GRAVITY_M_S2
    gps_eph_m: float = 1.0
    gps_epv_m: float = 1.0
    gps_satellites: int = 10
    gps_cog_min_speed_m_s: float = 0.1

    def __post_init__(self) -> None:
        if len(self.mag_field_ned_gauss) != 3 or not all(
            math.isfinite(v) for v in self.mag_field_ned_gauss
        ):
            raise SensorConfigError(
                f"mag_field_ned_gauss must be 3 finite values, got {self.mag_field_ned_gauss}"
            )
        for name in ("gravity_m_s2", "gps_eph_m", "gps_epv_m", "gps_cog_min_speed_m_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise SensorConfigError(f"SensorConfig.{name} must be finite and >= 0, got {value}")
        if not 0 <= self.gps_satellites <= 254:
            raise SensorConfigError(
                f"gps_satellites must be in [0, 254], got {self.gps_satellites}"
            )

    @functools.cached_property
    def gravity_W_m_s2(self) -> Array:
        """g_W (3,) in the z-up world [m/s²] (read-only: computed once, read every frame)."""
        return _read_only(np.array([0.0, 0.0, -self.gravity_m_s2]))

    @functools.cached_property
    def mag_field_W_gauss(self) -> Array:
        """Earth field (3,) in world axes [gauss] (read-only: computed once, read every frame)."""
        return _read_only(world_from_ned(np.asarray(self.mag_field_ned_gauss, dtype=float)))


def _read_only(a: Array) -> Array:
    """``a``, flagged read-only (a cached value shared by every caller)."""
    a.setflags(write=False)
    return a


# --------------------------------------------------------------------- samples


@dataclass(frozen=True)
class ImuSample:
    """Accelerometer specific force (3,) [m/s²] and gyro rate (3,) [rad/s], body FLU."""

    accel_B_m_s2: Array
    gyro_B_rad_s: Array


@dataclass(frozen=True)
class BaroSample:
    """Absolute pressure [hPa], pressure altitude [m] (ISA), temperature [°C]."""

    abs_pressure_hpa: float
    pressure_alt_m: float
    temperature_degc: float


# ---------------------------------------------------------------------- models


def _white(rng: np.random.Generator | None, std: float, n: int = 3) -> Array:
    """Zero-mean Gaussian draw (n,), or zeros when ``rng`` is None."""
    if rng is None:
        return np.zeros(n)
    return rng.normal(0.0, std, n)


def _std_from_density(density_per_rt_hz: float, dt_s: float) -> float:
    """Per-sample std of white noise of the given density sampled every dt_s: n / √dt."""
    if not dt_s > 0.0:
        raise SensorConfigError(f"sample period must be > 0 s, got {dt_s}")
    return density_per_rt_hz / math.sqrt(dt_s)


def specific_force_B(*, R_WB: Array, a_WB_W_m_s2: Array, gravity_W_m_s2: Array) -> Array:
    """Specific force f_B = R_WBᵀ (a_W - g_W) (3,) [m/s²], body FLU.

    Parameters
    ----------
    R_WB : (3, 3) body -> world rotation.
    a_WB_W_m_s2 : (3,) kinematic acceleration of the sensor point, world axes.
    gravity_W_m_s2 : (3,) gravity, world axes ((0, 0, -9.81) in the z-up world).
    """
    return np.asarray(R_WB).T @ (np.asarray(a_WB_W_m_s2) - gravity_W_m_s2)


def sample_imu(
    *,
    R_WB: Array,
    a_WB_W_m_s2: Array,
    omega_B_rad_s: Array,
    dt_s: float,
    config: SensorConfig,
    rng: np.random.Generator | None,
) -> ImuSample:
    """Accelerometer and gyro sample, body FLU; ``dt_s`` is the IMU sample period [s]."""
    noise = config.noise
    f_B = specific_force_B(R_WB=R_WB, a_WB_W_m_s2=a_WB_W_m_s2, gravity_W_m_s2=config.gravity_W_m_s2)
    accel = f_B + _white(rng, _std_from_density(noise.accel_density_m_s2_rt_hz, dt_s))
    gyro = np.asarray(omega_B_rad_s, dtype=float) + _white(
        rng, _std_from_density(noise.gyro_density_rad_s_rt_hz, dt_s)
    )
    return ImuSample(accel_B_m_s2=accel, gyro_B_rad_s=gyro)


def magnetic_field_B(R_WB: Array, field_W_gauss: Array) -> Array:
    """Earth field in body FLU axes, m_B = R_WBᵀ m_W (3,) [gauss]."""
    return np.asarray(R_WB).T @ field_W_gauss


def sample_magnetometer(
    *, R_WB: Array, dt_s: float, config: SensorConfig, rng: np.random.Generator | None
) -> Array:
    """Magnetometer sample (3,) [gauss], body FLU; ``dt_s`` is its sample period [s]."""
    std = _std_from_density(config.noise.mag_density_gauss_rt_hz, dt_s)
    return magnetic_field_B(R_WB, config.mag_field_W_gauss) + _white(rng, std)


def isa_temperature_k(alt_msl_m: float) -> float:
    """ISA temperature T = T0 - L h [K] at geopotential altitude h [m] (troposphere)."""
    return ISA_SEA_LEVEL_TEMPERATURE_K - ISA_LAPSE_RATE_K_M * alt_msl_m


def isa_pressure_pa(alt_msl_m: float) -> float:
    """ISA pressure p = p0 (1 - L h / T0)^(g0 M / (R L)) [Pa] (troposphere)."""
    return (
        ISA_SEA_LEVEL_PRESSURE_PA
        * (isa_temperature_k(alt_msl_m) / ISA_SEA_LEVEL_TEMPERATURE_K) ** ISA_EXPONENT
    )


def isa_pressure_altitude_m(pressure_pa: float) -> float:
    """Inverse of `isa_pressure_pa`: h = (T0 / L) (1 - (p / p0)^(1/n)) [m]."""
    ratio = max(pressure_pa, 0.0) / ISA_SEA_LEVEL_PRESSURE_PA
    return ISA_SEA_LEVEL_TEMPERATURE_K / ISA_LAPSE_RATE_K_M * (1.0 - ratio ** (1.0 / ISA_EXPONENT))


def sample_barometer(
    *, p_WB_W_m: Array, config: SensorConfig, rng: np.random.Generator | None
) -> BaroSample:
    """Barometer sample at altitude home + world z; pressure noise is per sample [Pa].

    The altitude saturates at the ends of `BARO_ALT_RANGE_M` (every reading real and finite
    for any finite position).
    """
    lo, hi = BARO_ALT_RANGE_M
    alt_m = min(max(config.home.alt_msl_m + float(p_WB_W_m[2]), lo), hi)
    noise_pa = float(_white(rng, config.noise.baro_pressure_std_pa, 1)[0])
    pressure_pa = isa_pressure_pa(alt_m) + noise_pa
    return BaroSample(
        abs_pressure_hpa=pressure_pa / 100.0,
        pressure_alt_m=isa_pressure_altitude_m(pressure_pa),
        temperature_degc=isa_temperature_k(alt_m) - _KELVIN_OFFSET,
    )


def course_over_ground_deg(v_W_m_s: Array, min_speed_m_s: float) -> float:
    """Direction of horizontal motion [deg] in [0, 360), from north clockwise; NaN if slower."""
    v_N = velocity_ned_from_world(v_W_m_s)
    if math.hypot(v_N[0], v_N[1]) < min_speed_m_s:
        return math.nan
    return math.degrees(math.atan2(v_N[1], v_N[0])) % 360.0


def sample_gps(
    *,
    p_WB_W_m: Array,
    v_WB_W_m_s: Array,
    config: SensorConfig,
    rng: np.random.Generator | None,
) -> GpsFix:
    """GPS fix from the true world position (3,) [m] and velocity (3,) [m/s]."""
    noise = config.noise
    h, v = noise.gps_horizontal_std_m, noise.gps_vertical_std_m
    dp = _white(rng, 1.0) * np.array([h, h, v])
    vel = np.asarray(v_WB_W_m_s, dtype=float) + _white(rng, noise.gps_velocity_std_m_s)
    lat_deg, lon_deg, alt_msl_m = geodetic_from_world(np.asarray(p_WB_W_m) + dp, config.home)
    return GpsFix(
        lat_deg=lat_deg,
        lon_deg=lon_deg,
        alt_msl_m=alt_msl_m,
        v_W_m_s=vel,
        course_over_ground_deg=course_over_ground_deg(vel, config.gps_cog_min_speed_m_s),
        eph_m=config.gps_eph_m,
        epv_m=config.gps_epv_m,
        satellites_visible=config.gps_satellites,
    )


# ---------------------------------------------------------------------- MuJoCo


def vehicle_kinematics(model, data, *, body: str = "vehicle") -> VehicleTruth:
    """True kinematics of a MuJoCo body (default: the ``vehicle`` of ``plant/mjcf.py``).

    Reads MuJoCo's derived quantities, so it describes the state they were
    computed at: call ``mujoco.mj_forward`` first for the current qpos/qvel
    (after ``mj_step`` they still describe the start of that step).

    MuJoCo's ``cacc`` gives the world body the acceleration -g, so the linear
    part of ``mj_objectAcceleration`` is the proper acceleration a - g (what its
    accelerometer sensor reads); g is added back here to return a.
    ``mj_rnePostConstraint`` is run first so that ``cacc`` is filled even in a
    model without acceleration sensors.
    """
    import mujoco

    bid = model.body(body).id
    mujoco.mj_rnePostConstraint(model, data)
    vel_local = np.zeros(6)  # [angular; linear] in body axes at the body origin
    acc_world = np.zeros(6)  # [angular; linear] in world axes at the body origin
    mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, bid, vel_local, 1)
    mujoco.mj_objectAcceleration(model, data, mujoco.mjtObj.mjOBJ_BODY, bid, acc_world, 0)
    R_WB = data.xmat[bid].reshape(3, 3).copy()
    return VehicleTruth(
        p_WB_W_m=data.xpos[bid].copy(),
        R_WB=R_WB,
        v_WB_W_m_s=R_WB @ vel_local[3:6],
        omega_B_rad_s=vel_local[0:3].copy(),
        a_WB_W_m_s2=acc_world[3:6] + model.opt.gravity,
    )
