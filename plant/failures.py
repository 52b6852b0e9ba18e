"""Faults of the plant hardware: failure injection, physics divergence, crash detection.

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

Physics guards
--------------
`physics_fault` reads MuJoCo's warning counters after a frame: on a NaN,
infinite or huge (> 1e10) position, velocity or acceleration MuJoCo prints
"Nan, Inf or huge value in QACC/QVEL/QPOS", *resets the data* (time 0,
``qpos0``) and carries on. It also trips on any other MuJoCo warning and on a
finite but physically absurd state (`StateBounds`: far outside the workspace,
speeds and rates no vehicle reaches). The plant must not continue from either,
so the shell exits (`plant.node.EXIT_DIVERGED`) and the in-process run ends
with a ``diverged`` outcome (`deploy.scenario.Outcome`). `CrashDetector` reports the vehicle
hitting the floor faster than a limit, or tilting past a limit (a flip).
"""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass

import mujoco
import numpy as np

from plant.sensors import BaroSample, GpsSample, ImuSample

Array = np.ndarray

MAV_CMD_INJECT_FAILURE = 420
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

#: HIL_SENSOR ``fields_updated`` bits of each sensor (values of `bridge.hil`; no import needed).
SENSOR_BITS: dict[FailureUnit, int] = {
    FailureUnit.SENSOR_ACCEL: 0x7,
    FailureUnit.SENSOR_GYRO: 0x38,
    FailureUnit.SENSOR_MAG: 0x1C0,
    FailureUnit.SENSOR_BARO: 0x1A00,
}
HIL_SENSOR_ALL = 0x7 | 0x38 | 0x1C0 | 0x1A00
ODOMETRY_QUALITY_OK = 100
ODOMETRY_QUALITY_FAILED = -1  # MAVLink ODOMETRY.quality: "-1 = odometry has failed"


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

    def gps(self, fix: GpsSample) -> GpsSample | None:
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


# ------------------------------------------------------------------ physics guards

_STATE_WARNINGS = {
    mujoco.mjtWarning.mjWARN_BADQPOS: "QPOS",
    mujoco.mjtWarning.mjWARN_BADQVEL: "QVEL",
    mujoco.mjtWarning.mjWARN_BADQACC: "QACC",
}


@dataclass(frozen=True)
class StateBounds:
    """Bounds of a physically possible state of the aerial manipulator (docs/assumptions.md).

    Far beyond anything flight, a crash or a limp arm produces, and far below
    what breaks the sensor models (the ISA barometer holds to 11 km) or MuJoCo
    (1e10): a state outside them is a simulation that has lost the vehicle.

    Attributes
    ----------
    max_distance_m : vehicle CoM distance from the world origin [m] (the workspace is a few m).
    max_speed_m_s : vehicle CoM speed [m/s] (free fall from 1 km reaches ~140 m/s in vacuum;
        multirotors fly below ~40 m/s).
    max_body_rate_rad_s : vehicle angular rate [rad/s] (PX4's acro limit is 1800 deg/s = 31 rad/s).
    max_joint_rate_rad_s : any arm joint rate [rad/s] (servos turn below ~10 rad/s; a limp wrist
        under eq. (74) stays below ~20 rad/s, one without friction below ~700 rad/s).
    """

    max_distance_m: float = 1000.0
    max_speed_m_s: float = 200.0
    max_body_rate_rad_s: float = 200.0
    max_joint_rate_rad_s: float = 2000.0


DEFAULT_STATE_BOUNDS = StateBounds()


def physics_fault(data: mujoco.MjData, bounds: StateBounds = DEFAULT_STATE_BOUNDS) -> str | None:
    """Why the physics state can no longer be trusted after a step; None if it can.

    The one divergence test of the plant process (`plant.node`) and the
    in-process run (`deploy.scenario.run_in_process`). MuJoCo's check of
    qpos/qvel/qacc (NaN, Inf or > 1e10) resets the data and leaves its warning
    counter at 1 (the reset clears the counters, then the check counts
    itself), so any non-zero counter means "reset during the step". A NaN
    control (mjWARN_BADCTRL: MuJoCo zeroes the controls) means an invalid value
    got past the plant's validation, which is a bug worth stopping for too; so
    is any other MuJoCo warning (full contact or constraint buffers, a bad
    inertia). Non-finite qpos/qvel covers MuJoCo's auto-reset being off, and
    ``bounds`` a state that is finite but physically absurd.
    """
    counts = data.warning.number  # one array read: each data.warning[i] costs ~1 us
    if counts.any():
        for warning, what in _STATE_WARNINGS.items():
            if counts[warning]:
                return (
                    f"MuJoCo warning: a NaN, Inf or huge value in {what} at DOF "
                    f"{data.warning[warning].lastinfo}; MuJoCo reset the state"
                )
        if counts[mujoco.mjtWarning.mjWARN_BADCTRL]:
            return (
                "MuJoCo warning: a NaN, Inf or huge control reached actuator "
                f"{data.warning[mujoco.mjtWarning.mjWARN_BADCTRL].lastinfo}"
            )
        warning = mujoco.mjtWarning(int(np.flatnonzero(counts)[0]))
        return f"MuJoCo warning: {warning.name} (info {data.warning[warning].lastinfo})"
    qpos, qvel = data.qpos.tolist(), data.qvel.tolist()  # floats: math below is ~10x numpy's
    if not all(map(math.isfinite, qpos + qvel)):
        return "non-finite qpos or qvel"
    x, y, z = qpos[0:3]
    if (r := math.sqrt(x * x + y * y + z * z)) > bounds.max_distance_m:
        return (
            f"vehicle position {r:.3g} m from the origin, outside the workspace "
            f"(limit {bounds.max_distance_m:g} m)"
        )
    vx, vy, vz, wx, wy, wz = qvel[0:6]
    if (v := math.sqrt(vx * vx + vy * vy + vz * vz)) > bounds.max_speed_m_s:
        return f"vehicle speed {v:.3g} m/s (limit {bounds.max_speed_m_s:g} m/s)"
    if (w := math.sqrt(wx * wx + wy * wy + wz * wz)) > bounds.max_body_rate_rad_s:
        return f"vehicle angular rate {w:.3g} rad/s (limit {bounds.max_body_rate_rad_s:g} rad/s)"
    dq = max(map(abs, qvel[6:]))
    if dq > bounds.max_joint_rate_rad_s:
        i = [abs(v) for v in qvel[6:]].index(dq)
        return f"joint {i + 1} rate {dq:.3g} rad/s (limit {bounds.max_joint_rate_rad_s:g} rad/s)"
    return None


class CrashConfigError(ValueError):
    """An impossible crash-detection setting."""


@dataclass(frozen=True)
class CrashConfig:
    """What counts as a crash.

    Attributes
    ----------
    max_impact_speed_m_s : the vehicle touching the floor faster than this [m/s]
        (its speed at the end of the last frame without floor contact).
    max_tilt_rad : tilt of the body z axis from the world z axis beyond this [rad]
        (pi/2: upside down past horizontal, a flip).
    """

    max_impact_speed_m_s: float = 2.0
    max_tilt_rad: float = math.pi / 2

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_impact_speed_m_s) and self.max_impact_speed_m_s > 0.0):
            raise CrashConfigError(
                f"max impact speed must be finite and > 0 m/s, got {self.max_impact_speed_m_s}"
            )
        if not 0.0 < self.max_tilt_rad <= math.pi:
            raise CrashConfigError(
                f"max tilt must be in (0, 180] deg, got {math.degrees(self.max_tilt_rad):g} deg"
            )


@dataclass(frozen=True)
class Crash:
    """A crash: when [us, simulated] and why."""

    t_us: int
    reason: str


class CrashDetector:
    """Latches the first crash of a run (floor impact too fast, or tilt too large).

    Parameters
    ----------
    model : the MuJoCo model (``plant/mjcf.py``: a ``floor`` geom that only the
        robot's geoms touch, a free-flying ``vehicle`` body whose free joint is
        qpos[0:7], qvel[0:6]).
    config : the limits.
    """

    def __init__(self, model: mujoco.MjModel, config: CrashConfig | None = None) -> None:
        self.config = config or CrashConfig()
        self._floor = model.geom("floor").id
        self._speed_before = 0.0  # speed at the end of the last frame without floor contact
        self.crash: Crash | None = None

    def update(self, data: mujoco.MjData, t_us: int) -> Crash | None:
        """Judge the state after a frame at simulated time ``t_us`` [us]; a new crash or None."""
        v = data.qvel[0:3]
        speed = math.sqrt(v.dot(v))  # np.linalg.norm's arithmetic without its checks (~1.3 us)
        _, x, y, _ = data.qpos[3:7].tolist()  # quaternion w, x, y, z at qpos[3:7]
        tilt = math.acos(min(1.0, max(-1.0, 1.0 - 2.0 * (x * x + y * y))))
        ncon = data.ncon
        touching = bool(ncon) and bool(np.any(data.contact.geom[:ncon] == self._floor))
        reason = None
        if touching and self._speed_before > self.config.max_impact_speed_m_s:
            reason = (
                f"hit the floor at {self._speed_before:.2f} m/s "
                f"(limit {self.config.max_impact_speed_m_s:.2f} m/s)"
            )
        elif tilt > self.config.max_tilt_rad:
            reason = (
                f"tilted {math.degrees(tilt):.0f} deg "
                f"(limit {math.degrees(self.config.max_tilt_rad):.0f} deg)"
            )
        if not touching:
            self._speed_before = speed
        if reason is None or self.crash is not None:
            return None
        self.crash = Crash(t_us=t_us, reason=reason)
        return self.crash
