"""Failure injection into the plant hardware: MAV_CMD_INJECT_FAILURE and its effects.

Pure (no sockets, clocks or files): the plant shell (`plant.node`) hands in
commands and per-frame samples and gets back what the faulty hardware
produces. Random draws (garbage) come from a generator of this module's own,
seeded from the plant seed, so the pose-feed and sensor noise streams are the
same with and without failures.

Failure injection (MAV_CMD_INJECT_FAILURE, 420)
-----------------------------------------------
The autopilot forwards the command on the HIL TCP link as COMMAND_LONG
addressed to the plant (target system 1, component 200 or 0); the plant
answers COMMAND_ACK on the same link. param1 = unit, param2 = type,
param3 = instance (0 = all, else 1-based), as MAVSDK's failure plugin sends:

=================== ========== ======================== ==========================================
unit (param1)       instance   types (param2)           what fails
=================== ========== ======================== ==========================================
0 SENSOR_GYRO       0, 1       OFF, STUCK, GARBAGE      HIL_SENSOR gyro fields (bits 0x38)
1 SENSOR_ACCEL      0, 1       OFF, STUCK, GARBAGE      HIL_SENSOR accel fields (bits 0x7)
2 SENSOR_MAG        0, 1       OFF, STUCK, GARBAGE      HIL_SENSOR mag fields (bits 0x1C0)
3 SENSOR_BARO       0, 1       OFF, STUCK, GARBAGE      HIL_SENSOR baro fields (bits 0x1A00)
4 SENSOR_GPS        0, 1       OFF, STUCK, GARBAGE      HIL_GPS
6 SENSOR_VIO        0, 1       OFF, STUCK, GARBAGE      ODOMETRY, the motion-capture pose feed
101 SYSTEM_MOTOR    0, 1..8    OFF, STUCK               rotor i-1 (actuator ``rotor<i-1>``)
102 SYSTEM_SERVO    0          OFF                      the arm torque stream (all six joints)
=================== ========== ======================== ==========================================

``OK`` (0) restores every unit above (instance 0: all its instances).
Results: ACCEPTED (0); DENIED (2) for parameters that are not integers or an
instance outside the table, and when injection is disabled; UNSUPPORTED (3)
for any other unit (5, 7, 8, 100, 103-105, unknown) or type (WRONG, SLOW,
DELAYED, INTERMITTENT, unknown).

Effects, frame by frame:

* OFF, HIL_SENSOR sensors: the sensor's ``fields_updated`` bits are cleared
  and its fields are NaN. HIL_SENSOR itself is always sent: it is PX4's
  lockstep clock (PX4's ``SimulatorMavlink`` advances its clock on every
  HIL_SENSOR and publishes a sensor only when its bits are set), so a stopped
  gyro must not stop time. With all four off the message carries
  ``fields_updated = 0``.
* OFF, GPS: HIL_GPS is not sent.
* OFF, pose feed: ODOMETRY is still sent every frame, with position and
  attitude NaN, ``quality = -1`` (MAVLink: "odometry has failed") and the
  covariance unknown. A motion-capture system that loses its subject keeps
  streaming frames marked invalid, and our controller answers each frame on
  its ODOMETRY, so a missing message would stall strict lockstep rather than
  show what the controller does without a pose.
* STUCK: the output at the moment of injection repeats (fresh time stamps,
  ``fields_updated`` bits kept: a stuck sensor still claims fresh data). A
  rotor stuck keeps the thrust [N] it produced over the last frame before the
  injection, whatever the command, the arming state or the link.
* GARBAGE: values drawn uniformly over the sensor's full-scale range (see
  `GarbageRanges`) in frames with a valid CRC. Random bytes would only reach
  the parser, which is fuzzed on its own (``tests/unit/test_hil_fuzz.py``);
  in-range garbage reaches the consumer, which is the point of the test.
* OFF, rotor: thrust 0 (MuJoCo's motor lag, when configured, spins it down).
* OFF, servo (the arm): torque commands from Zenoh no longer reach the
  servos. They still count for the lockstep (the failure is on the servo
  bus, not on the simulation link), so the arm watchdog sees the command go
  stale and applies its stale action (hold or limp), as for a lost stream.

A command read while the plant waits for frame k's answers takes effect on
the controls of frame k (k -> k+1) and on every frame sent after it; in
strict lockstep this is deterministic when the autopilot sends the command
before its answer to frame k.

The physics guards (divergence, crash) are `plant.guards`.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass

import numpy as np

from bridge.hil import (
    HIL_SENSOR_ACCEL,
    HIL_SENSOR_ALL,
    HIL_SENSOR_BARO,
    HIL_SENSOR_GYRO,
    HIL_SENSOR_MAG,
)
from bridge.hil_types import GpsFix
from bridge.pose_feed import ODOMETRY_QUALITY_FAILED, ODOMETRY_QUALITY_OK
from plant.sensors import BaroSample, ImuSample

Array = np.ndarray

N_ROTORS = 8


class FailureUnit(enum.IntEnum):
    """MAVLink FAILURE_UNIT values the plant implements (common.xml)."""

    SENSOR_GYRO = 0
    SENSOR_ACCEL = 1
    SENSOR_MAG = 2
    SENSOR_BARO = 3
    SENSOR_GPS = 4
    SENSOR_VIO = 6  # our pose feed (ODOMETRY, "motion capture")
    SYSTEM_MOTOR = 101
    SYSTEM_SERVO = 102  # the arm's servos: their torque command stream


class FailureType(enum.IntEnum):
    """MAVLink FAILURE_TYPE values (common.xml); the plant implements OK, OFF, STUCK, GARBAGE."""

    OK = 0
    OFF = 1
    STUCK = 2
    GARBAGE = 3
    WRONG = 4
    SLOW = 5
    DELAYED = 6
    INTERMITTENT = 7


class MavResult(enum.IntEnum):
    """The MAV_RESULT values a COMMAND_ACK of the plant carries."""

    ACCEPTED = 0
    DENIED = 2
    UNSUPPORTED = 3


_SENSOR_TYPES = frozenset({FailureType.OK, FailureType.OFF, FailureType.STUCK, FailureType.GARBAGE})
#: Unit -> (instances it has, failure types implemented).
SUPPORTED: dict[FailureUnit, tuple[int, frozenset[FailureType]]] = {
    FailureUnit.SENSOR_GYRO: (1, _SENSOR_TYPES),
    FailureUnit.SENSOR_ACCEL: (1, _SENSOR_TYPES),
    FailureUnit.SENSOR_MAG: (1, _SENSOR_TYPES),
    FailureUnit.SENSOR_BARO: (1, _SENSOR_TYPES),
    FailureUnit.SENSOR_GPS: (1, _SENSOR_TYPES),
    FailureUnit.SENSOR_VIO: (1, _SENSOR_TYPES),
    FailureUnit.SYSTEM_MOTOR: (
        N_ROTORS,
        frozenset({FailureType.OK, FailureType.OFF, FailureType.STUCK}),
    ),
    # One stream for the whole arm: instance 0 only (1 would mean "joint 1", which it is not).
    FailureUnit.SYSTEM_SERVO: (0, frozenset({FailureType.OK, FailureType.OFF})),
}

#: HIL_SENSOR ``fields_updated`` bits of each sensor.
SENSOR_BITS: dict[FailureUnit, int] = {
    FailureUnit.SENSOR_ACCEL: HIL_SENSOR_ACCEL,
    FailureUnit.SENSOR_GYRO: HIL_SENSOR_GYRO,
    FailureUnit.SENSOR_MAG: HIL_SENSOR_MAG,
    FailureUnit.SENSOR_BARO: HIL_SENSOR_BARO,
}


@dataclass(frozen=True)
class Injection:
    """A parsed MAV_CMD_INJECT_FAILURE: unit, type and instance (0 = all)."""

    unit: FailureUnit
    failure_type: FailureType
    instance: int


@dataclass(frozen=True)
class Outcome:
    """The answer to one command: the MAV_RESULT and a sentence for the log."""

    result: MavResult
    text: str


@dataclass(frozen=True)
class GarbageRanges:
    """Full-scale ranges GARBAGE draws from (uniform, symmetric unless stated).

    Attributes
    ----------
    gyro_rad_s : +-34.9 rad/s (+-2000 deg/s, a typical MEMS full scale).
    accel_m_s2 : +-156.9 m/s^2 (+-16 g).
    mag_gauss : +-4 gauss.
    pressure_hpa : (lo, hi) absolute pressure [hPa], a barometer's range.
    pressure_alt_m : (lo, hi) pressure altitude [m], drawn independently.
    temperature_degc : (lo, hi) [deg C].
    gps_alt_msl_m : (lo, hi) altitude MSL [m]; latitude and longitude span the globe.
    gps_speed_m_s : +-speed per world axis [m/s].
    pose_position_m : +-position per world axis [m]; attitude is any yaw, pitch, roll.
    """

    gyro_rad_s: float = math.radians(2000.0)
    accel_m_s2: float = 16.0 * 9.80665
    mag_gauss: float = 4.0
    pressure_hpa: tuple[float, float] = (300.0, 1100.0)
    pressure_alt_m: tuple[float, float] = (-500.0, 9000.0)
    temperature_degc: tuple[float, float] = (-40.0, 85.0)
    gps_alt_msl_m: tuple[float, float] = (-500.0, 9000.0)
    gps_speed_m_s: float = 50.0
    pose_position_m: float = 50.0


@dataclass(frozen=True)
class HilSensorReadings:
    """What HIL_SENSOR carries, named as `bridge.hil.encode_hil_sensor`'s keywords.

    ``encode_hil_sensor(time_usec=t, **vars(readings))`` packs it. Body FLU (3,)
    vectors: specific force [m/s^2], rate [rad/s], field [gauss]; baro in hPa,
    m and deg C; ``fields_updated`` the bits of the sensors present.
    """

    accel_B_m_s2: Array
    gyro_B_rad_s: Array
    mag_B_gauss: Array
    abs_pressure_hpa: float
    pressure_alt_m: float
    temperature_degc: float
    fields_updated: int


@dataclass(frozen=True)
class PoseOutput:
    """The pose feed after failures: xi (12,) (vehicle pose NaN when off) and ODOMETRY quality."""

    xi: Array
    quality: int
    failed: bool  # True: covariance unknown (the feed lost its subject)


def _as_int(value: float) -> int | None:
    """``value`` as an int if it is a finite integer that fits a MAVLink int32; else None."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    if not math.isfinite(v) or v != math.floor(v) or abs(v) >= 2**31:
        return None
    return int(v)


def parse_injection(param1: float, param2: float, param3: float) -> Injection | Outcome:
    """Parse MAV_CMD_INJECT_FAILURE's params 1-3; an `Outcome` (DENIED/UNSUPPORTED) if refused.

    Integer checks come first (a non-integer field is a malformed command:
    DENIED), then support (UNSUPPORTED), then the instance range (DENIED).
    """
    unit_i, type_i, instance = _as_int(param1), _as_int(param2), _as_int(param3)
    if unit_i is None or type_i is None or instance is None:
        return Outcome(
            MavResult.DENIED, f"params must be integers, got {param1!r}, {param2!r}, {param3!r}"
        )
    try:
        unit = FailureUnit(unit_i)
    except ValueError:
        return Outcome(MavResult.UNSUPPORTED, f"failure unit {unit_i} not simulated")
    instances, types = SUPPORTED[unit]
    try:
        failure_type = FailureType(type_i)
    except ValueError:
        return Outcome(MavResult.UNSUPPORTED, f"failure type {type_i} unknown")
    if failure_type not in types:
        return Outcome(MavResult.UNSUPPORTED, f"{failure_type.name} not simulated for {unit.name}")
    if not 0 <= instance <= instances:
        return Outcome(
            MavResult.DENIED,
            f"{unit.name} instance {instance} out of range (0 = all"
            + (f", 1..{instances})" if instances else ")"),
        )
    return Injection(unit, failure_type, instance)


class FailureState:
    """The failures in force, and the faulty hardware they make (see the module notes).

    Parameters
    ----------
    seed : plant seed; GARBAGE draws from ``default_rng([seed, 2])``, a stream
        of its own (the pose feed uses ``seed``, the sensors ``[seed, 1]``).
    enabled : False answers every command DENIED (the analogue of PX4's
        ``SYS_FAILURE_EN = 0``).
    ranges : GARBAGE ranges.
    """

    def __init__(
        self, *, seed: int = 0, enabled: bool = True, ranges: GarbageRanges | None = None
    ) -> None:
        self.enabled = enabled
        self.ranges = ranges or GarbageRanges()
        self._rng = np.random.default_rng([seed, 2])
        self._unit: dict[FailureUnit, FailureType] = {}  # single-instance units in failure
        self._rotor = [FailureType.OK] * N_ROTORS
        self._last: dict[FailureUnit, object] = {}  # last output, per unit (STUCK's memory)
        self._stuck: dict[FailureUnit, object] = {}
        self._last_thrust_n = np.zeros(N_ROTORS)
        self._stuck_thrust_n = np.zeros(N_ROTORS)
        self.commands = 0  # MAV_CMD_INJECT_FAILURE handled
        self.refused = 0  # of which DENIED or UNSUPPORTED

    # ------------------------------------------------------------- commands
    def inject(self, param1: float, param2: float, param3: float) -> Outcome:
        """Handle one MAV_CMD_INJECT_FAILURE (params 1-3); the ACK's result and a log line."""
        self.commands += 1
        outcome = self._inject(param1, param2, param3)
        self.refused += outcome.result is not MavResult.ACCEPTED
        return outcome

    def _inject(self, param1: float, param2: float, param3: float) -> Outcome:
        if not self.enabled:
            return Outcome(MavResult.DENIED, "failure injection is disabled")
        parsed = parse_injection(param1, param2, param3)
        if isinstance(parsed, Outcome):
            return parsed
        unit, kind, instance = parsed.unit, parsed.failure_type, parsed.instance
        if unit is FailureUnit.SYSTEM_MOTOR:
            rotors = range(N_ROTORS) if instance == 0 else [instance - 1]
            for i in rotors:
                self._rotor[i] = kind
                self._stuck_thrust_n[i] = self._last_thrust_n[i]
            where = "all rotors" if instance == 0 else f"rotor {instance - 1}"
            return Outcome(MavResult.ACCEPTED, f"{unit.name} {kind.name}: {where}")
        if kind is FailureType.OK:
            self._unit.pop(unit, None)
            self._stuck.pop(unit, None)
        else:
            self._unit[unit] = kind
            if kind is FailureType.STUCK:
                self._stuck[unit] = self._last.get(unit)  # None: stuck at the next output
        return Outcome(MavResult.ACCEPTED, f"{unit.name} {kind.name}")

    # ---------------------------------------------------------------- query
    def mode(self, unit: FailureUnit) -> FailureType:
        """The failure in force on a single-instance unit (OK when none)."""
        return self._unit.get(unit, FailureType.OK)

    def rotor_mode(self, rotor: int) -> FailureType:
        """The failure in force on rotor ``rotor`` (0-based)."""
        return self._rotor[rotor]

    @property
    def arm_stream_off(self) -> bool:
        """True while torque commands must not reach the arm's servos."""
        return self.mode(FailureUnit.SYSTEM_SERVO) is FailureType.OFF

    def active(self) -> list[str]:
        """The failures in force, e.g. ``["SENSOR_GPS:OFF", "SYSTEM_MOTOR3:STUCK"]``."""
        out = [f"{u.name}:{t.name}" for u, t in sorted(self._unit.items())]
        out += [
            f"SYSTEM_MOTOR{i + 1}:{t.name}"
            for i, t in enumerate(self._rotor)
            if t != FailureType.OK
        ]
        return out

    # ------------------------------------------------------------ per frame
    def rotor_thrusts_n(self, commanded_n: Array) -> Array:
        """Thrusts (8,) [N] the rotors produce for the commanded ones (8,): OFF 0, STUCK held."""
        out = np.array(commanded_n, dtype=float)
        for i, kind in enumerate(self._rotor):
            if kind is FailureType.OFF:
                out[i] = 0.0
            elif kind is FailureType.STUCK:
                out[i] = self._stuck_thrust_n[i]
        self._last_thrust_n = out.copy()
        return out

    def hil_sensor(self, imu: ImuSample, mag_B_gauss: Array, baro: BaroSample) -> HilSensorReadings:
        """HIL_SENSOR readings of the faulty IMU, magnetometer and barometer."""
        values = {
            FailureUnit.SENSOR_ACCEL: np.array(imu.accel_B_m_s2, dtype=float),
            FailureUnit.SENSOR_GYRO: np.array(imu.gyro_B_rad_s, dtype=float),
            FailureUnit.SENSOR_MAG: np.array(mag_B_gauss, dtype=float),
            FailureUnit.SENSOR_BARO: np.array(
                [baro.abs_pressure_hpa, baro.pressure_alt_m, baro.temperature_degc]
            ),
        }
        fields = HIL_SENSOR_ALL
        for unit, nominal in values.items():
            out = self._filter(unit, nominal)
            if out is None:
                fields &= ~SENSOR_BITS[unit]
                out = np.full(3, math.nan)  # missing means NaN, for readers ignoring the bits
            values[unit] = out
        p_hpa, alt_m, temp_c = (float(v) for v in values[FailureUnit.SENSOR_BARO])
        return HilSensorReadings(
            accel_B_m_s2=values[FailureUnit.SENSOR_ACCEL],
            gyro_B_rad_s=values[FailureUnit.SENSOR_GYRO],
            mag_B_gauss=values[FailureUnit.SENSOR_MAG],
            abs_pressure_hpa=p_hpa,
            pressure_alt_m=alt_m,
            temperature_degc=temp_c,
            fields_updated=fields,
        )

    def gps(self, fix: GpsFix) -> GpsFix | None:
        """The faulty receiver's fix; None: HIL_GPS is not sent."""
        return self._filter(FailureUnit.SENSOR_GPS, fix)

    def pose(self, xi_meas: Array) -> PoseOutput:
        """The pose feed of the noisy configuration xi_meas (12,): only xi[0:6] can fail.

        The joint positions xi[6:12] are the servos' encoders (Zenoh joint_state), not the feed.
        """
        xi = np.array(xi_meas, dtype=float)
        out = self._filter(FailureUnit.SENSOR_VIO, xi[0:6].copy())
        if out is None:
            xi[0:6] = math.nan
            return PoseOutput(xi=xi, quality=ODOMETRY_QUALITY_FAILED, failed=True)
        xi[0:6] = out
        return PoseOutput(xi=xi, quality=ODOMETRY_QUALITY_OK, failed=False)

    # ------------------------------------------------------------ internals
    def _filter(self, unit: FailureUnit, nominal):
        """The unit's output for the nominal sample: itself, None (OFF), stuck or garbage."""
        kind = self.mode(unit)
        if kind is FailureType.OFF:
            return None
        if kind is FailureType.STUCK:
            if self._stuck.get(unit) is None:  # injected before any output: stuck at this one
                self._stuck[unit] = nominal
            out = self._stuck[unit]
        elif kind is FailureType.GARBAGE:
            out = self._garbage(unit, nominal)
        else:
            out = nominal
        self._last[unit] = out
        return out

    def _garbage(self, unit: FailureUnit, nominal):
        rng, r = self._rng, self.ranges

        def sym(half: float, n: int = 3) -> Array:
            return rng.uniform(-half, half, size=n)

        if unit is FailureUnit.SENSOR_GYRO:
            return sym(r.gyro_rad_s)
        if unit is FailureUnit.SENSOR_ACCEL:
            return sym(r.accel_m_s2)
        if unit is FailureUnit.SENSOR_MAG:
            return sym(r.mag_gauss)
        if unit is FailureUnit.SENSOR_BARO:
            return np.array(
                [rng.uniform(*r.pressure_hpa), rng.uniform(*r.pressure_alt_m),
                 rng.uniform(*r.temperature_degc)]
            )  # fmt: skip
        if unit is FailureUnit.SENSOR_GPS:
            # The receiver still claims a good 3D fix (its nominal accuracies): the worst case.
            v = sym(r.gps_speed_m_s)
            return dataclasses.replace(
                nominal,
                lat_deg=float(rng.uniform(-90.0, 90.0)),
                lon_deg=float(rng.uniform(-180.0, 180.0)),
                alt_msl_m=float(rng.uniform(*r.gps_alt_msl_m)),
                v_W_m_s=v,
                course_over_ground_deg=float(math.degrees(math.atan2(v[0], v[1])) % 360.0),
            )
        # SENSOR_VIO: position in a box, any yaw/roll, pitch within +-90 deg (ZYX: [psi, theta, phi])
        ypr = np.array(
            [rng.uniform(-math.pi, math.pi), rng.uniform(-math.pi / 2, math.pi / 2),
             rng.uniform(-math.pi, math.pi)]
        )  # fmt: skip
        return np.concatenate([sym(r.pose_position_m), ypr])
