"""plant/sensors.py: sensor models against hand-derived values and MuJoCo's own sensors."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from bridge import frames
from bridge.geometry import rotation_from_ypr
from plant import sensors
from plant.sensors import SensorConfig, SensorConfigError, SensorNoise

G = 9.81
NOISE_FREE = SensorConfig(noise=SensorNoise.none())


def _imu(R_WB, a_W, omega_B=(0.0, 0.0, 0.0), config=NOISE_FREE, rng=None, dt_s=0.004):
    return sensors.sample_imu(
        R_WB=R_WB,
        a_WB_W_m_s2=np.asarray(a_W),
        omega_B_rad_s=omega_B,
        dt_s=dt_s,
        config=config,
        rng=rng,
    )


# ------------------------------------------------------------------------- IMU


def test_at_rest_level_reads_plus_g_up_and_minus_g_frd() -> None:
    imu = _imu(np.eye(3), [0.0, 0.0, 0.0])
    np.testing.assert_allclose(imu.accel_B_m_s2, [0.0, 0.0, G])
    np.testing.assert_allclose(frames.specific_force_frd_from_flu(imu.accel_B_m_s2), [0, 0, -G])


def test_free_fall_reads_zero() -> None:
    R = rotation_from_ypr(np.array([0.3, -0.2, 0.5]))
    np.testing.assert_allclose(_imu(R, [0.0, 0.0, -G]).accel_B_m_s2, 0.0, atol=1e-15)


def test_tilted_at_rest_sees_gravity_in_body() -> None:
    # Rolled 30 deg (left side up): +g up in world is (0, g sin30, g cos30) in FLU body.
    R = rotation_from_ypr(np.array([0.0, 0.0, math.radians(30.0)]))
    np.testing.assert_allclose(
        _imu(R, [0.0, 0.0, 0.0]).accel_B_m_s2, [0.0, G * 0.5, G * math.sqrt(0.75)], atol=1e-12
    )


def test_forward_acceleration_and_gyro() -> None:
    R = rotation_from_ypr(np.array([math.pi / 2, 0.0, 0.0]))  # nose North
    imu = _imu(R, [0.0, 2.0, 0.0], omega_B=np.array([0.1, -0.2, 0.3]))
    np.testing.assert_allclose(imu.accel_B_m_s2, [2.0, 0.0, G], atol=1e-12)
    np.testing.assert_allclose(imu.gyro_B_rad_s, [0.1, -0.2, 0.3])


# ------------------------------------------------------------------ magnetometer


def test_magnetometer_level_facing_east_and_north() -> None:
    n, e, d = sensors.ZURICH_MAG_FIELD_NED_GAUSS
    # MuJoCo identity: nose East, left North, up Up -> (E, N, -D) in FLU, (E, -N, D) in FRD.
    m = sensors.sample_magnetometer(R_WB=np.eye(3), dt_s=0.01, config=NOISE_FREE, rng=None)
    np.testing.assert_allclose(m, [e, n, -d], atol=1e-15)
    np.testing.assert_allclose(frames.magnetic_field_frd_from_flu(m), [e, -n, d], atol=1e-15)
    # Nose North (PX4 yaw 0): FRD reading equals the NED field.
    R = rotation_from_ypr(np.array([math.pi / 2, 0.0, 0.0]))
    m = sensors.sample_magnetometer(R_WB=R, dt_s=0.01, config=NOISE_FREE, rng=None)
    np.testing.assert_allclose(frames.magnetic_field_frd_from_flu(m), [n, e, d], atol=1e-12)


def test_default_field_is_zurich_like() -> None:
    n, e, d = sensors.ZURICH_MAG_FIELD_NED_GAUSS
    assert 0.47 < math.sqrt(n * n + e * e + d * d) < 0.49
    assert 2.0 < math.degrees(math.atan2(e, n)) < 4.0  # declination
    assert 62.5 < math.degrees(math.atan2(d, math.hypot(n, e))) < 64.5  # inclination


# --------------------------------------------------------------------- barometer


def _isa_reference_hpa(h_m: float) -> float:
    """Textbook ISA form, written independently: 1013.25 (1 - 2.25577e-5 h)^5.25588."""
    return 1013.25 * (1.0 - 2.25577e-5 * h_m) ** 5.25588


def test_isa_sea_level() -> None:
    assert math.isclose(sensors.isa_pressure_pa(0.0), 101_325.0)
    assert math.isclose(sensors.isa_temperature_k(0.0) - 273.15, 15.0)


def test_barometer_at_home_altitude() -> None:
    config = SensorConfig(noise=SensorNoise.none(), home=frames.GeodeticOrigin(alt_msl_m=0.0))
    baro = sensors.sample_barometer(p_WB_W_m=np.zeros(3), config=config, rng=None)
    assert math.isclose(baro.abs_pressure_hpa, 1013.25)
    assert abs(baro.pressure_alt_m) < 1e-9

    # Default home is 488 m AMSL; 2 m above the origin is 490 m.
    baro = sensors.sample_barometer(
        p_WB_W_m=np.array([5.0, -3.0, 2.0]), config=NOISE_FREE, rng=None
    )
    assert math.isclose(baro.abs_pressure_hpa, _isa_reference_hpa(490.0), rel_tol=2e-6)
    assert 955.0 < _isa_reference_hpa(488.0) < 956.2
    assert math.isclose(baro.pressure_alt_m, 490.0, abs_tol=1e-6)
    assert math.isclose(baro.temperature_degc, 15.0 - 0.0065 * 490.0, rel_tol=1e-12)


def test_pressure_altitude_inverts_pressure() -> None:
    for h in (-100.0, 0.0, 488.0, 3000.0, 10_000.0):
        assert math.isclose(
            sensors.isa_pressure_altitude_m(sensors.isa_pressure_pa(h)), h, abs_tol=1e-6
        )


def test_barometer_saturates_outside_its_model_and_never_reads_complex() -> None:
    """1.6e5 m once gave a complex pressure (TypeError in the encoder, exit 1)."""
    lo, hi = (h - NOISE_FREE.home.alt_msl_m for h in sensors.BARO_ALT_RANGE_M)
    top = sensors.sample_barometer(p_WB_W_m=np.array([0, 0, hi]), config=NOISE_FREE, rng=None)
    bottom = sensors.sample_barometer(p_WB_W_m=np.array([0, 0, lo]), config=NOISE_FREE, rng=None)
    assert math.isclose(top.pressure_alt_m, 11_000.0, abs_tol=1e-6)
    assert top.abs_pressure_hpa == sensors.isa_pressure_pa(11_000.0) / 100.0  # 226.3 hPa
    for z in (1.6e5, 1e10, 1e300):
        assert (
            sensors.sample_barometer(p_WB_W_m=np.array([0, 0, z]), config=NOISE_FREE, rng=None)
            == top
        )
        assert (
            sensors.sample_barometer(p_WB_W_m=np.array([0, 0, -z]), config=NOISE_FREE, rng=None)
            == bottom
        )


def test_every_sensor_reads_real_and_finite_on_the_physics_guards_bounds() -> None:
    """The plant samples sensors only from states `plant.guards.physics_fault` passes:
    at its bounds (position 1 km any way, speed 200 m/s, rate 200 rad/s) all is finite."""
    from plant.guards import DEFAULT_STATE_BOUNDS as B

    rng = np.random.default_rng(0)
    config = SensorConfig()
    for _ in range(200):
        u = rng.normal(size=(3, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        p, v, w = B.max_distance_m * u[0], B.max_speed_m_s * u[1], B.max_body_rate_rad_s * u[2]
        R = rotation_from_ypr(rng.uniform(-math.pi, math.pi, 3))
        imu = _imu(R, 100.0 * v, w, config=config, rng=rng)
        mag = sensors.sample_magnetometer(R_WB=R, dt_s=0.004, config=config, rng=rng)
        baro = sensors.sample_barometer(p_WB_W_m=p, config=config, rng=rng)
        gps = sensors.sample_gps(p_WB_W_m=p, v_WB_W_m_s=v, config=config, rng=rng)
        values = [*imu.accel_B_m_s2, *imu.gyro_B_rad_s, *mag, *vars(baro).values()]
        values += [
            gps.lat_deg,
            gps.lon_deg,
            gps.alt_msl_m,
            *gps.v_W_m_s,
            gps.course_over_ground_deg,
        ]
        for x in values:
            assert isinstance(x, (float, np.floating)) and math.isfinite(x), (p, v, w)


# ---------------------------------------------------------------------------- GPS


def test_gps_of_home_is_home() -> None:
    gps = sensors.sample_gps(
        p_WB_W_m=np.zeros(3), v_WB_W_m_s=np.zeros(3), config=NOISE_FREE, rng=None
    )
    home = NOISE_FREE.home
    assert (gps.lat_deg, gps.lon_deg, gps.alt_msl_m) == (home.lat_deg, home.lon_deg, home.alt_msl_m)
    assert math.isnan(gps.course_over_ground_deg)  # standing still: course unknown
    assert gps.fix_type == 3 and gps.eph_m == 1.0 and gps.epv_m == 1.0


def test_gps_111_km_per_degree() -> None:
    # One degree of latitude is R pi / 180 = 111.19 km on PX4's sphere.
    gps = sensors.sample_gps(
        p_WB_W_m=np.array([0.0, 111_195.0, 0.0]),
        v_WB_W_m_s=np.zeros(3),
        config=NOISE_FREE,
        rng=None,
    )
    assert math.isclose(gps.lat_deg - NOISE_FREE.home.lat_deg, 1.0, abs_tol=1e-4)
    # 1 km East at 47.4 N is 1 / (111.19 cos 47.4) deg of longitude.
    gps = sensors.sample_gps(
        p_WB_W_m=np.array([1000.0, 0.0, 0.0]), v_WB_W_m_s=np.zeros(3), config=NOISE_FREE, rng=None
    )
    expected = 1.0 / (111.195 * math.cos(math.radians(NOISE_FREE.home.lat_deg)))
    assert math.isclose(gps.lon_deg - NOISE_FREE.home.lon_deg, expected, rel_tol=1e-4)


@pytest.mark.parametrize(
    ("v_W", "cog_deg"),
    [
        ([0.0, 5.0, 0.0], 0.0),
        ([5.0, 0.0, 0.0], 90.0),
        ([0.0, -5.0, 1.0], 180.0),
        ([-5.0, 0.0, 0.0], 270.0),
    ],
)
def test_gps_course_over_ground(v_W, cog_deg) -> None:
    gps = sensors.sample_gps(
        p_WB_W_m=np.zeros(3), v_WB_W_m_s=np.array(v_W), config=NOISE_FREE, rng=None
    )
    assert math.isclose(gps.course_over_ground_deg, cog_deg, abs_tol=1e-9)
    np.testing.assert_allclose(gps.v_W_m_s, v_W)


# -------------------------------------------------------------------------- noise


def test_noise_statistics_match_densities() -> None:
    # Given a seeded generator and 250 Hz samples, the sample std is density / sqrt(dt).
    rng = np.random.default_rng(42)
    config = SensorConfig()
    dt = 0.004
    n = 4000
    acc = np.array(
        [
            _imu(np.eye(3), np.zeros(3), config=config, rng=rng, dt_s=dt).accel_B_m_s2
            for _ in range(n)
        ]
    )
    rng = np.random.default_rng(43)
    gyr = np.array(
        [
            _imu(np.eye(3), np.zeros(3), config=config, rng=rng, dt_s=dt).gyro_B_rad_s
            for _ in range(n)
        ]
    )
    acc_std = config.noise.accel_density_m_s2_rt_hz / math.sqrt(dt)
    gyr_std = config.noise.gyro_density_rad_s_rt_hz / math.sqrt(dt)
    # std of a std estimate is std / sqrt(2n) ~ 1.1 %: allow 5 %
    np.testing.assert_allclose((acc - [0, 0, G]).std(axis=0), acc_std, rtol=0.05)
    np.testing.assert_allclose(gyr.std(axis=0), gyr_std, rtol=0.05)
    np.testing.assert_allclose(acc.mean(axis=0), [0, 0, G], atol=5 * acc_std / math.sqrt(n))
    np.testing.assert_allclose(gyr.mean(axis=0), 0.0, atol=5 * gyr_std / math.sqrt(n))
    assert math.isclose(gyr_std, 5.37e-3, rel_tol=1e-2)  # the value quoted in docs

    baro = [
        sensors.sample_barometer(p_WB_W_m=np.zeros(3), config=config, rng=rng) for _ in range(n)
    ]
    p_pa = np.array([b.abs_pressure_hpa for b in baro]) * 100.0
    assert math.isclose(p_pa.std(), config.noise.baro_pressure_std_pa, rel_tol=0.05)


def test_same_seed_same_samples_and_zero_noise_is_exact() -> None:
    def run(seed: int, config: SensorConfig) -> np.ndarray:
        rng = np.random.default_rng(seed)
        return np.concatenate(
            [_imu(np.eye(3), np.zeros(3), config=config, rng=rng).accel_B_m_s2 for _ in range(5)]
        )

    np.testing.assert_array_equal(run(7, SensorConfig()), run(7, SensorConfig()))
    assert not np.array_equal(run(7, SensorConfig()), run(8, SensorConfig()))
    np.testing.assert_array_equal(run(7, NOISE_FREE), np.tile([0.0, 0.0, G], 5))


def test_bad_configuration_raises() -> None:
    with pytest.raises(SensorConfigError, match="accel_density"):
        SensorNoise(accel_density_m_s2_rt_hz=-1.0)
    with pytest.raises(SensorConfigError, match="gps_eph_m"):
        SensorConfig(gps_eph_m=math.nan)
    with pytest.raises(SensorConfigError, match="sample period"):
        _imu(np.eye(3), np.zeros(3), dt_s=0.0)


def test_samples_feed_the_hil_encoders_by_field_name() -> None:
    from bridge import hil

    rng = np.random.default_rng(0)
    imu = _imu(np.eye(3), np.zeros(3), config=SensorConfig(), rng=rng)
    baro = sensors.sample_barometer(p_WB_W_m=np.zeros(3), config=SensorConfig(), rng=rng)
    mag = sensors.sample_magnetometer(R_WB=np.eye(3), dt_s=0.004, config=SensorConfig(), rng=rng)
    gps = sensors.sample_gps(
        p_WB_W_m=np.zeros(3), v_WB_W_m_s=np.zeros(3), config=SensorConfig(), rng=rng
    )
    msg = hil.encode_hil_sensor(time_usec=4000, **vars(imu), mag_B_gauss=mag, **vars(baro))
    assert msg.zacc == pytest.approx(-G, abs=0.5)
    assert hil.encode_hil_gps(time_usec=4000, **vars(gps)).fix_type == 3


# ------------------------------------------------------------------------- MuJoCo


def test_vehicle_kinematics_hover_and_free_fall(mj_model) -> None:
    data = mujoco.MjData(mj_model)
    mujoco.mj_resetDataKeyframe(mj_model, data, mj_model.key("hover").id)
    mujoco.mj_forward(mj_model, data)
    kin = sensors.vehicle_kinematics(mj_model, data)
    np.testing.assert_allclose(kin.a_WB_W_m_s2, 0.0, atol=1e-9)  # hover keyframe balances g
    np.testing.assert_allclose(kin.omega_B_rad_s, 0.0, atol=1e-12)
    np.testing.assert_allclose(kin.p_WB_W_m, data.qpos[0:3])

    data.ctrl[:] = 0.0
    data.act[:] = 0.0
    mujoco.mj_forward(mj_model, data)
    kin = sensors.vehicle_kinematics(mj_model, data)
    np.testing.assert_allclose(kin.a_WB_W_m_s2, [0.0, 0.0, -G], atol=1e-9)
    imu = _imu(kin.R_WB, kin.a_WB_W_m_s2)
    np.testing.assert_allclose(imu.accel_B_m_s2, 0.0, atol=1e-9)  # free fall reads zero


def test_vehicle_kinematics_match_mujoco_sensors(mj_model) -> None:
    # In a random moving state the specific force built from the helper equals MuJoCo's own
    # accelerometer at the IMU site (the vehicle origin), and the gyro equals MuJoCo's gyro.
    rng = np.random.default_rng(5)
    data = mujoco.MjData(mj_model)
    mujoco.mj_resetDataKeyframe(mj_model, data, mj_model.key("hover").id)
    data.qvel[:] = rng.normal(scale=0.5, size=mj_model.nv)
    data.ctrl[:] = data.ctrl * rng.uniform(0.5, 1.5, size=mj_model.nu)
    mujoco.mj_forward(mj_model, data)
    kin = sensors.vehicle_kinematics(mj_model, data)
    imu = _imu(kin.R_WB, kin.a_WB_W_m_s2, omega_B=kin.omega_B_rad_s)
    np.testing.assert_allclose(imu.accel_B_m_s2, data.sensor("imu_accel").data, atol=1e-9)
    np.testing.assert_allclose(imu.gyro_B_rad_s, data.sensor("imu_gyro").data, atol=1e-12)
    np.testing.assert_allclose(kin.v_WB_W_m_s, data.qvel[0:3], atol=1e-12)  # free joint: world
    np.testing.assert_allclose(kin.a_WB_W_m_s2, data.qacc[0:3], atol=1e-9)
