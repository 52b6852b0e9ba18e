"""plant/failures.py: MAV_CMD_INJECT_FAILURE parsing and every failure's effect."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from bridge.hil import HIL_SENSOR_ALL
from bridge.hil_types import GpsFix
from bridge.pose_feed import ODOMETRY_QUALITY_FAILED, ODOMETRY_QUALITY_OK
from plant.failures import (
    SENSOR_BITS,
    SUPPORTED,
    FailureState,
    FailureType,
    FailureUnit,
    GarbageRanges,
    Injection,
    MavResult,
    Outcome,
    parse_injection,
)
from plant.sensors import BaroSample, ImuSample

U, T = FailureUnit, FailureType
ACC, DEN, UNS = MavResult.ACCEPTED, MavResult.DENIED, MavResult.UNSUPPORTED
SENSOR_UNITS = [U.SENSOR_GYRO, U.SENSOR_ACCEL, U.SENSOR_MAG, U.SENSOR_BARO]


# ---------------------------------------------------------------- fixtures


def _imu(k: float = 0.0) -> ImuSample:
    return ImuSample(
        accel_B_m_s2=np.array([0.1, 0.2, 9.81]) + k, gyro_B_rad_s=np.array([0.01, 0.02, 0.03]) + k
    )


def _mag(k: float = 0.0) -> np.ndarray:
    return np.array([0.2, 0.01, -0.43]) + k


def _baro(k: float = 0.0) -> BaroSample:
    return BaroSample(
        abs_pressure_hpa=955.0 + k, pressure_alt_m=490.0 + k, temperature_degc=12.0 + k
    )


def _gps(k: float = 0.0) -> GpsFix:
    return GpsFix(
        lat_deg=47.4 + k,
        lon_deg=8.5 + k,
        alt_msl_m=490.0 + k,
        v_W_m_s=np.array([0.1, 0.2, 0.0]) + k,
        course_over_ground_deg=math.nan,
        eph_m=0.5,
        epv_m=0.8,
    )


def _xi(k: float = 0.0) -> np.ndarray:
    return np.arange(12, dtype=float) * 0.1 + k


def _inject(fs: FailureState, unit: int, kind: int, instance: int = 0) -> Outcome:
    out = fs.inject(float(unit), float(kind), float(instance))
    assert out.result is ACC, out
    return out


def _readings(fs: FailureState, k: float = 0.0):
    return fs.hil_sensor(_imu(k), _mag(k), _baro(k))


def _sensor_vector(readings, unit: FailureUnit) -> np.ndarray:
    if unit is U.SENSOR_ACCEL:
        return readings.accel_B_m_s2
    if unit is U.SENSOR_GYRO:
        return readings.gyro_B_rad_s
    if unit is U.SENSOR_MAG:
        return readings.mag_B_gauss
    return np.array([readings.abs_pressure_hpa, readings.pressure_alt_m, readings.temperature_degc])


def _nominal_vector(unit: FailureUnit, k: float) -> np.ndarray:
    imu, baro = _imu(k), _baro(k)
    return {
        U.SENSOR_ACCEL: imu.accel_B_m_s2,
        U.SENSOR_GYRO: imu.gyro_B_rad_s,
        U.SENSOR_MAG: _mag(k),
        U.SENSOR_BARO: np.array(
            [baro.abs_pressure_hpa, baro.pressure_alt_m, baro.temperature_degc]
        ),
    }[unit]


# --------------------------------------------------- parsing: every combination


def _expected_result(unit: int, kind: int, instance: int) -> MavResult:
    """The table of plant/failures.py's notes, written out independently."""
    table = {
        0: (1, {0, 1, 2, 3}),
        1: (1, {0, 1, 2, 3}),
        2: (1, {0, 1, 2, 3}),
        3: (1, {0, 1, 2, 3}),
        4: (1, {0, 1, 2, 3}),
        6: (1, {0, 1, 2, 3}),
        101: (8, {0, 1, 2}),
        102: (0, {0, 1}),
    }
    if unit not in table or kind not in table[unit][1]:
        return UNS
    return ACC if 0 <= instance <= table[unit][0] else DEN


def test_every_unit_type_instance_combination_gets_the_documented_result() -> None:
    # Given every FAILURE_UNIT of common.xml (and ids around them), every type and instances
    units = [*sorted(mavlink.enums["FAILURE_UNIT"]), 9, 99, 107, 255]
    kinds = [*sorted(mavlink.enums["FAILURE_TYPE"]), 9]
    instances = [-1, 0, 1, 2, 6, 8, 9]
    n = 0
    for unit, kind, instance in itertools.product(units, kinds, instances):
        # When the command is parsed and applied to a fresh state
        result = FailureState().inject(float(unit), float(kind), float(instance)).result
        # Then it is the documented result
        assert result is _expected_result(unit, kind, instance), (unit, kind, instance)
        n += 1
    assert n == len(units) * len(kinds) * len(instances)


@pytest.mark.parametrize(
    "params",
    [
        (math.nan, 1, 0),
        (101, math.inf, 0),
        (101, 1, -math.inf),
        (101.5, 1, 0),
        (101, 1.25, 0),
        (101, 1, 0.5),
        (3e9, 1, 0),
        (101, 1, 1e300),
    ],
)
def test_non_integer_params_are_denied(params) -> None:
    out = parse_injection(*params)
    assert isinstance(out, Outcome) and out.result is DEN


def test_parse_returns_the_injection() -> None:
    assert parse_injection(101.0, 2.0, 3.0) == Injection(U.SYSTEM_MOTOR, T.STUCK, 3)


def test_disabled_injection_denies_everything_and_counts() -> None:
    fs = FailureState(enabled=False)
    assert fs.inject(101, 1, 0).result is DEN
    assert fs.rotor_thrusts_n(np.ones(8)).tolist() == [1.0] * 8
    assert fs.commands == 1 and fs.refused == 1


def test_supported_table_matches_the_module_notes() -> None:
    assert set(SUPPORTED) == {0, 1, 2, 3, 4, 6, 101, 102}
    assert SENSOR_BITS[U.SENSOR_ACCEL] | SENSOR_BITS[U.SENSOR_GYRO] == 0x3F
    assert HIL_SENSOR_ALL == 0x1BFF


# --------------------------------------------------------------------- motors


@pytest.mark.parametrize("instance", [0, *range(1, 9)])
def test_motor_off_gives_zero_thrust_on_that_rotor_and_ok_restores(instance) -> None:
    fs = FailureState()
    cmd = np.linspace(1.0, 8.0, 8)
    fs.rotor_thrusts_n(cmd)
    _inject(fs, U.SYSTEM_MOTOR, T.OFF, instance)
    off = np.arange(8) if instance == 0 else [instance - 1]
    expected = cmd.copy()
    expected[off] = 0.0
    np.testing.assert_array_equal(fs.rotor_thrusts_n(cmd), expected)
    assert len(fs.active()) == len(off)
    _inject(fs, U.SYSTEM_MOTOR, T.OK, instance)
    np.testing.assert_array_equal(fs.rotor_thrusts_n(cmd), cmd)
    assert fs.active() == []


def test_motor_stuck_holds_the_thrust_of_the_last_frame_whatever_the_command() -> None:
    # Given rotor 3 (instance 4) producing 2.5 N in the frame before the injection
    fs = FailureState()
    fs.rotor_thrusts_n(np.full(8, 2.5))
    _inject(fs, U.SYSTEM_MOTOR, T.STUCK, 4)
    # When the commands change (even to zero: disarmed or link lost)
    for cmd in (np.full(8, 7.0), np.zeros(8)):
        out = fs.rotor_thrusts_n(cmd)
        # Then rotor 3 keeps 2.5 N and the others follow the command
        assert out[3] == 2.5
        np.testing.assert_array_equal(np.delete(out, 3), np.delete(cmd, 3))
    assert fs.active() == ["SYSTEM_MOTOR4:STUCK"]


def test_motor_ok_on_one_rotor_after_all_off_restores_only_that_rotor() -> None:
    fs = FailureState()
    _inject(fs, U.SYSTEM_MOTOR, T.OFF, 0)
    _inject(fs, U.SYSTEM_MOTOR, T.OK, 2)
    out = fs.rotor_thrusts_n(np.ones(8))
    assert out.tolist() == [0, 1, 0, 0, 0, 0, 0, 0]


# ---------------------------------------------------------- HIL_SENSOR sensors


def test_no_failure_passes_every_reading_through() -> None:
    r = _readings(FailureState())
    assert r.fields_updated == HIL_SENSOR_ALL
    for unit in SENSOR_UNITS:
        np.testing.assert_array_equal(_sensor_vector(r, unit), _nominal_vector(unit, 0.0))


@pytest.mark.parametrize("unit", SENSOR_UNITS)
def test_sensor_off_clears_its_bits_and_nans_its_fields_only(unit) -> None:
    fs = FailureState()
    _inject(fs, unit, T.OFF, 1)
    r = _readings(fs)
    assert r.fields_updated == HIL_SENSOR_ALL & ~SENSOR_BITS[unit]
    assert np.all(np.isnan(_sensor_vector(r, unit)))
    for other in set(SENSOR_UNITS) - {unit}:
        np.testing.assert_array_equal(_sensor_vector(r, other), _nominal_vector(other, 0.0))
    _inject(fs, unit, T.OK, 0)
    assert _readings(fs).fields_updated == HIL_SENSOR_ALL


def test_all_four_off_still_gives_a_reading_with_no_fields() -> None:
    # HIL_SENSOR is PX4's clock: it is still built, with fields_updated = 0
    fs = FailureState()
    for unit in SENSOR_UNITS:
        _inject(fs, unit, T.OFF)
    assert _readings(fs).fields_updated == 0


@pytest.mark.parametrize("unit", SENSOR_UNITS)
def test_sensor_stuck_repeats_the_reading_at_injection(unit) -> None:
    fs = FailureState()
    _readings(fs, k=1.0)  # the last output before the injection
    _inject(fs, unit, T.STUCK)
    for k in (2.0, 3.0):
        r = _readings(fs, k=k)
        np.testing.assert_array_equal(_sensor_vector(r, unit), _nominal_vector(unit, 1.0))
        assert r.fields_updated == HIL_SENSOR_ALL  # a stuck sensor still claims fresh data
        for other in set(SENSOR_UNITS) - {unit}:
            np.testing.assert_array_equal(_sensor_vector(r, other), _nominal_vector(other, k))
    _inject(fs, unit, T.OK)
    np.testing.assert_array_equal(
        _sensor_vector(_readings(fs, 4.0), unit), _nominal_vector(unit, 4)
    )


def test_stuck_before_any_output_sticks_at_the_first_one() -> None:
    fs = FailureState()
    _inject(fs, U.SENSOR_GYRO, T.STUCK)
    first = _readings(fs, 5.0).gyro_B_rad_s
    np.testing.assert_array_equal(_readings(fs, 6.0).gyro_B_rad_s, first)


@pytest.mark.parametrize("unit", SENSOR_UNITS)
def test_sensor_garbage_is_finite_in_range_and_changes_every_frame(unit) -> None:
    fs, r = FailureState(seed=3), GarbageRanges()
    _inject(fs, unit, T.GARBAGE)
    samples = np.array([_sensor_vector(_readings(fs), unit) for _ in range(200)])
    assert np.all(np.isfinite(samples))
    assert len({tuple(s) for s in samples}) == 200
    if unit is U.SENSOR_BARO:
        assert np.all((r.pressure_hpa[0] <= samples[:, 0]) & (samples[:, 0] <= r.pressure_hpa[1]))
        assert np.all(samples[:, 2] >= r.temperature_degc[0])
    else:
        half = {U.SENSOR_GYRO: r.gyro_rad_s, U.SENSOR_ACCEL: r.accel_m_s2}.get(unit, r.mag_gauss)
        assert np.max(np.abs(samples)) <= half and np.max(np.abs(samples)) > 0.5 * half
    assert _readings(fs).fields_updated == HIL_SENSOR_ALL  # garbage claims to be valid


def test_garbage_is_reproducible_from_the_seed_and_does_not_touch_the_nominal() -> None:
    a, b = FailureState(seed=7), FailureState(seed=7)
    for fs in (a, b):
        _inject(fs, U.SENSOR_MAG, T.GARBAGE)
    np.testing.assert_array_equal(_readings(a).mag_B_gauss, _readings(b).mag_B_gauss)
    assert not np.array_equal(_readings(FailureState(seed=8)).mag_B_gauss, _readings(a).mag_B_gauss)


# ------------------------------------------------------------------------ GPS


def test_gps_off_stuck_garbage_ok() -> None:
    fs = FailureState()
    fix = _gps(1.0)
    assert fs.gps(fix) is fix
    _inject(fs, U.SENSOR_GPS, T.OFF)
    assert fs.gps(_gps(2.0)) is None  # HIL_GPS is not sent
    _inject(fs, U.SENSOR_GPS, T.STUCK)
    assert fs.gps(_gps(3.0)).lat_deg == _gps(1.0).lat_deg  # the last fix sent before the fault
    _inject(fs, U.SENSOR_GPS, T.GARBAGE)
    fixes = [fs.gps(_gps(4.0)) for _ in range(50)]
    lats = np.array([f.lat_deg for f in fixes])
    assert np.all(np.abs(lats) <= 90.0) and np.ptp(lats) > 30.0
    assert all(np.all(np.abs(f.v_W_m_s) <= 50.0) for f in fixes)
    assert all(f.fix_type == 3 and f.eph_m == 0.5 for f in fixes)  # still claims a good fix
    assert all(0.0 <= f.course_over_ground_deg < 360.0 for f in fixes)
    _inject(fs, U.SENSOR_GPS, T.OK)
    assert fs.gps(_gps(5.0)).lat_deg == _gps(5.0).lat_deg


# ------------------------------------------------------------------ pose feed


def test_pose_feed_off_nans_the_vehicle_pose_only_and_marks_it_failed() -> None:
    fs = FailureState()
    _inject(fs, U.SENSOR_VIO, T.OFF)
    out = fs.pose(_xi())
    assert np.all(np.isnan(out.xi[0:6]))
    np.testing.assert_array_equal(out.xi[6:12], _xi()[6:12])  # joint encoders are not the feed
    assert out.quality == ODOMETRY_QUALITY_FAILED and out.failed


def test_pose_feed_stuck_garbage_ok() -> None:
    fs = FailureState()
    fs.pose(_xi(1.0))
    _inject(fs, U.SENSOR_VIO, T.STUCK)
    out = fs.pose(_xi(2.0))
    np.testing.assert_array_equal(out.xi[0:6], _xi(1.0)[0:6])
    np.testing.assert_array_equal(out.xi[6:12], _xi(2.0)[6:12])
    assert out.quality == ODOMETRY_QUALITY_OK
    _inject(fs, U.SENSOR_VIO, T.GARBAGE)
    poses = np.array([fs.pose(_xi()).xi for _ in range(100)])
    assert np.all(np.isfinite(poses)) and np.max(np.abs(poses[:, 0:3])) <= 50.0
    assert np.all(np.abs(poses[:, 4]) <= math.pi / 2) and np.ptp(poses[:, 3]) > 3.0
    np.testing.assert_array_equal(poses[:, 6:12], np.tile(_xi()[6:12], (100, 1)))
    _inject(fs, U.SENSOR_VIO, T.OK)
    np.testing.assert_array_equal(fs.pose(_xi(3.0)).xi, _xi(3.0))


# ------------------------------------------------------------------------ arm


def test_servo_off_stops_the_arm_stream_and_ok_restores() -> None:
    fs = FailureState()
    assert not fs.arm_stream_off
    _inject(fs, U.SYSTEM_SERVO, T.OFF, 0)
    assert fs.arm_stream_off and fs.active() == ["SYSTEM_SERVO:OFF"]
    assert fs.inject(102, 1, 1).result is DEN  # one stream: no per-joint instance
    _inject(fs, U.SYSTEM_SERVO, T.OK, 0)
    assert not fs.arm_stream_off


def test_refused_commands_change_nothing() -> None:
    fs = FailureState()
    for params in [(101, 5, 0), (5, 1, 0), (101, 1, 9), (math.nan, 1, 0), (102, 2, 0)]:
        assert fs.inject(*params).result is not ACC
    assert fs.active() == [] and fs.refused == 5 and fs.commands == 5
    np.testing.assert_array_equal(fs.rotor_thrusts_n(np.ones(8)), np.ones(8))
